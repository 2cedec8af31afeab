"""A resumable pipeline: named stages whose finished results are skipped while inputs are unchanged.

Each stage has a *key*: the sha256 of its resolved settings (`train.config.key_dict`: a setting
added later and left at its default changes none) and of the content hashes of its inputs
(dataset manifests, checkpoints, source files). ``DIR/pipeline.json`` records the key and
outputs of every finished stage; a re-run skips a stage whose key and outputs are unchanged and
re-runs it (and so everything downstream, whose input hashes then change) otherwise, but only
with ``force`` while later stages' outputs exist: never is finished work deleted.

Outputs are recorded relative to DIR (``"version": 2``), so a pipeline folder moved elsewhere
(a laptop's to a cluster) still finds them; version-1 files (paths as given, before
2026-12-24) are upgraded on read. A stage whose key inputs changed form lists the forms older
code keyed it by (``earlier_keys``): a record made under one counts as unchanged and is
rewritten under today's key.
"""

from __future__ import annotations

import dataclasses
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Sequence

from mocapkit import provenance as prov
from mocapkit.errors import UsageError
from mocapkit.fileio import read_json, sha256_json, write_json_atomic
from mocapkit.train.run_dir import RunDir, load_checkpoint

STATE_NAME = "pipeline.json"
STATE_VERSION = 2


@dataclass
class Stage:
    """``run()`` does the work and returns a dict of output paths (str); ``key_inputs()``
    returns what the stage depends on (settings and input hashes), evaluated just before it
    runs so that it sees the outputs of the stages before it."""

    name: str
    key_inputs: Callable[[], Any]
    run: Callable[[], dict[str, str]]
    earlier_keys: Callable[[], Sequence[Any]] = lambda: ()
    """The key inputs in the forms older mocapkit computed them (see the module docstring)."""


@dataclass
class StageOutcome:
    name: str
    status: str  # "ran" | "skipped" | "not selected"
    outputs: dict[str, str]


def run_stages(out: Path, stages: Sequence[Stage], selected: Sequence[str] | None = None,
               log: Callable[[str], None] = print, force: bool = False) -> list[StageOutcome]:
    """Run ``stages`` in order inside ``out`` (restricted to ``selected`` names if given).

    A stage whose key changed since it last finished re-runs; while outputs of later stages
    exist (they were made from its old outputs) that stops with a `UsageError` naming them,
    unless ``force``: then theirs are moved aside and its own copied aside (it may continue its
    run), never deleted (`move_aside`)."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    names = [stage.name for stage in stages]
    if selected:
        unknown = sorted(set(selected) - set(names))
        if unknown:
            raise UsageError(f"unknown stage(s) {', '.join(unknown)}; stages: {', '.join(names)}")
    state_path = out / STATE_NAME
    state = _read_state(state_path)
    outcomes = []
    for position, stage in enumerate(stages):
        recorded = state["stages"].get(stage.name)
        outputs = _in_out(out, recorded["outputs"]) if recorded else {}
        if selected and stage.name not in selected:
            outcomes.append(StageOutcome(stage.name, "not selected", outputs))
            continue
        key = sha256_json(stage.key_inputs())
        unchanged = recorded is not None and (recorded["key"] == key or recorded["key"] in {
            sha256_json(earlier) for earlier in stage.earlier_keys()})
        if unchanged and all(Path(p).exists() for p in outputs.values()):
            log(f"[{stage.name}] up to date, skipped")
            if recorded["key"] != key:
                recorded["key"] = key
                write_json_atomic(state_path, state)
            outcomes.append(StageOutcome(stage.name, "skipped", outputs))
            continue
        if recorded and not unchanged:
            _protect_dependants(out, state, stage.name, names[position + 1:], force, log)
        log(f"[{stage.name}] running")
        outputs = stage.run()
        state["stages"][stage.name] = {"key": key, "outputs": _relative_to(out, outputs)}
        write_json_atomic(state_path, state)
        outcomes.append(StageOutcome(stage.name, "ran", outputs))
    return outcomes


def _read_state(path: Path) -> dict:
    """pipeline.json, its outputs relative to its folder (a version-1 file's, recorded as
    given, made relative where they lie inside it)."""
    if not path.is_file():
        return {"version": STATE_VERSION, "stages": {}}
    state = read_json(path)
    if state.get("version", 1) < STATE_VERSION:
        for recorded in state["stages"].values():
            recorded["outputs"] = _relative_to(path.parent, recorded["outputs"])
        state["version"] = STATE_VERSION
    return state


def _relative_to(out: Path, outputs: dict[str, str]) -> dict[str, str]:
    """Output paths inside ``out`` as relative POSIX paths; others as given."""
    base = out.resolve()
    relative = {}
    for name, path in outputs.items():
        try:
            relative[name] = Path(path).resolve().relative_to(base).as_posix()
        except ValueError:
            relative[name] = str(path)
    return relative


def _in_out(out: Path, recorded: dict[str, str]) -> dict[str, str]:
    """Recorded output paths as paths from here (relative ones are inside ``out``)."""
    return {name: str(out / path) for name, path in recorded.items()}


def _protect_dependants(out: Path, state: dict, name: str, later: Sequence[str], force: bool,
                        log: Callable[[str], None]) -> None:
    """Before stage ``name`` re-runs with a changed key: stop while later stages' recorded
    outputs exist, or with ``force`` move them aside and copy ``name``'s own aside."""
    def existing(stage: str) -> list[Path]:
        recorded = state["stages"].get(stage) or {"outputs": {}}
        return [Path(p) for p in _in_out(out, recorded["outputs"]).values() if Path(p).exists()]

    dependants = [path for stage in later for path in existing(stage)]
    if not dependants:
        return
    if not force:
        shown = ", ".join(str(p) for p in dependants[:3]) + (
            f" and {len(dependants) - 3} more" if len(dependants) > 3 else "")
        raise UsageError(f"[{name}] its settings or inputs changed: re-running it would replace "
                         f"what {shown} were made from; pass --force to move the old outputs "
                         "aside (nothing is deleted) and re-run from there")
    for path in existing(name):  # the stage may continue its own run (more steps): a copy
        log(f"[{name}] copied aside: {path} -> {move_aside(path, copy=True)}")
    for path in dict.fromkeys(dependants):
        log(f"[{name}] moved aside: {path} -> {move_aside(path)}")


def move_aside(path: Path, copy: bool = False) -> Path:
    """Rename (or ``copy``) ``path`` to a free sibling ``<name>.replaced-<n>``; returns it."""
    path = Path(path)
    for n in range(1, 10_000):
        target = path.with_name(f"{path.name}.replaced-{n}")
        if not target.exists():
            if not copy:
                path.rename(target)
            elif path.is_dir():
                shutil.copytree(path, target, symlinks=True)
            else:
                shutil.copy2(path, target)
            return target
    raise UsageError(f"{path}: too many old copies beside it (.replaced-N); remove some")


# -- helpers for stages -------------------------------------------------------------------------
def remove_output(path: Path) -> None:
    """Delete a stale stage output (they all live inside the pipeline directory)."""
    if path.is_dir():
        shutil.rmtree(path)
    elif path.exists():
        path.unlink()


def with_path(name: str, path: Path) -> Callable[[Any], Any]:
    """For `resumable_run`'s ``resolve``: the config with the input ``name`` set to ``path``'s
    absolute form, as the trainer writes it."""
    return lambda config: dataclasses.replace(config, **{name: str(Path(path).resolve())})


def resumable_run(run_path: Path, config: Any, data_sha256: str,
                  resolve: Callable[[Any], Any] = lambda config: config,
                  data_key: str = prov.DATA_MANIFEST) -> bool:
    """Whether the training run in ``run_path`` can be continued with ``config`` on data of
    manifest ``data_sha256`` (recorded in its checkpoints under ``data_key``): the settings
    ``resolve(config)`` gives equal the run's but for `RESUMABLE_CHANGES`, it has not taken
    more steps than asked for, and its checkpoints are of the same data. Otherwise its
    directory is removed (the run starts afresh) and the answer is False."""
    run = RunDir(run_path)
    if not run.path.exists():
        return False
    if _continues(run, resolve(config), data_sha256, data_key):
        return True
    remove_output(run.path)
    return False


def _continues(run: RunDir, config: Any, data_sha256: str, data_key: str) -> bool:
    latest = run.latest_checkpoint() if run.config_path.is_file() else None
    if latest is None:
        return False
    try:
        run.check_new_or_resumable(config, resume=True)
    except UsageError:
        return False
    state = load_checkpoint(latest)
    return int(state["step"]) <= config.final_step() and \
        state.get("provenance", {}).get(data_key) == data_sha256
