"""A resumable pipeline: named stages whose finished results are skipped while inputs are unchanged.

Each stage has a *key*: the sha256 of its resolved settings and of the content hashes of its
inputs (dataset manifests, checkpoints, source files). ``DIR/pipeline.json`` records the key and
outputs of every finished stage; a re-run skips a stage whose key and outputs are unchanged and
re-runs it (and so everything downstream, whose input hashes then change) otherwise.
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


@dataclass
class Stage:
    """``run()`` does the work and returns a dict of output paths (str); ``key_inputs()``
    returns what the stage depends on (settings and input hashes), evaluated just before it
    runs so that it sees the outputs of the stages before it."""

    name: str
    key_inputs: Callable[[], Any]
    run: Callable[[], dict[str, str]]


@dataclass
class StageOutcome:
    name: str
    status: str  # "ran" | "skipped" | "not selected"
    outputs: dict[str, str]


def run_stages(out: Path, stages: Sequence[Stage], selected: Sequence[str] | None = None,
               log: Callable[[str], None] = print) -> list[StageOutcome]:
    """Run ``stages`` in order inside ``out`` (restricted to ``selected`` names if given)."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    names = [stage.name for stage in stages]
    if selected:
        unknown = sorted(set(selected) - set(names))
        if unknown:
            raise UsageError(f"unknown stage(s) {', '.join(unknown)}; stages: {', '.join(names)}")
    state_path = out / STATE_NAME
    state = read_json(state_path) if state_path.is_file() else {"stages": {}}
    outcomes = []
    for stage in stages:
        recorded = state["stages"].get(stage.name)
        if selected and stage.name not in selected:
            outcomes.append(StageOutcome(stage.name, "not selected",
                                         recorded["outputs"] if recorded else {}))
            continue
        key = sha256_json(stage.key_inputs())
        if recorded and recorded["key"] == key and all(
                Path(p).exists() for p in recorded["outputs"].values()):
            log(f"[{stage.name}] up to date, skipped")
            outcomes.append(StageOutcome(stage.name, "skipped", recorded["outputs"]))
            continue
        log(f"[{stage.name}] running")
        outputs = stage.run()
        state["stages"][stage.name] = {"key": key, "outputs": outputs}
        write_json_atomic(state_path, state)
        outcomes.append(StageOutcome(stage.name, "ran", outputs))
    return outcomes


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
