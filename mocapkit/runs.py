"""Every kind of run, and `load_run(RUN)`: the one way to get back what a run trained.

A run directory's config.json names its ``kind``; `RUN_KINDS` maps each kind to its config class
and its trainer's loader, explicitly (no registration by import side effect). Later stages and
the CLI call `load_run`; library code below this layer is handed loaded runs.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any, Callable

import torch

from mocapkit.errors import UsageError
from mocapkit.fileio import read_json
from mocapkit.highlevel.config import HighLevelTrainConfig
from mocapkit.highlevel.trainer import load_highlevel
from mocapkit.offline.models import BCTrainConfig
from mocapkit.offline.training import load_bc
from mocapkit.rl.antgoal import AntGoalTrainConfig
from mocapkit.rl.goal_policy import load_antgoal
from mocapkit.rl.lowlevel import LowLevelTrainConfig
from mocapkit.rl.policy import load_lowlevel
from mocapkit.train.config import PriorTrainConfig, VAETrainConfig
from mocapkit.train.run_dir import RunDir
from mocapkit.train.trainer import TrainedRun
from mocapkit.train.trainers import load_prior, load_vae


@dataclass(frozen=True)
class RunKind:
    config_class: type
    load: Callable[[str | Path, str | torch.device], TrainedRun]
    what: str  # the command that makes such runs


RUN_KINDS: dict[str, RunKind] = {
    "vae": RunKind(VAETrainConfig, load_vae, "train vae"),
    "prior": RunKind(PriorTrainConfig, load_prior, "train prior"),
    "bc": RunKind(BCTrainConfig, load_bc, "train bc"),
    "lowlevel": RunKind(LowLevelTrainConfig, load_lowlevel, "train lowlevel"),
    "highlevel": RunKind(HighLevelTrainConfig, load_highlevel, "train highlevel"),
    "antgoal": RunKind(AntGoalTrainConfig, load_antgoal, "train antgoal"),
}


SHIPPED = "shipped"
"""The RUN that names the humanoid runs mocapkit ships: ``lowlevel`` (the controller), ``vae``
(whose latents it reads) and ``prior`` (trained on those latents), folders of `shipped_root`
written by `mocapkit.bundle.write_bundle`."""
SHIPPED_KINDS = ("lowlevel", "vae", "prior")
SHIPPED_ROOT_VARIABLE = "MOCAPKIT_SHIPPED_HUMANOID"
"""An environment variable naming another bundle folder to use as the shipped one."""


def shipped_root() -> Path:
    """mocapkit/assets/humanoid/ (or ``$MOCAPKIT_SHIPPED_HUMANOID``)."""
    override = os.environ.get(SHIPPED_ROOT_VARIABLE)
    if override:
        return Path(override)
    return Path(str(resources.files("mocapkit").joinpath("assets/humanoid")))


def locate_run(run: str | Path, expect: str | tuple[str, ...] | None = None,
               flag: str = "") -> str | Path:
    """``run`` itself, or for ``shipped`` the shipped run of the one humanoid kind of
    ``expect`` (UsageError when nothing of that kind ships; a folder named shipped is
    ``./shipped``)."""
    if str(run) != SHIPPED:
        return run
    wanted = (expect,) if isinstance(expect, str) else tuple(expect or ())
    kinds = [kind for kind in wanted if kind in SHIPPED_KINDS]
    if len(kinds) != 1:
        raise UsageError(f"{flag}shipped: mocapkit ships a humanoid {', '.join(SHIPPED_KINDS)} "
                         "only; give a run directory")
    path = shipped_root() / kinds[0]
    if not (path / "config.json").is_file():
        raise UsageError(f"{flag}shipped: no humanoid {kinds[0]} ships with this mocapkit "
                         "(the controller has not reached its floor yet: docs/lowlevel.md); "
                         "give a run directory")
    return path


def run_kind(run: str | Path) -> str:
    """The ``kind`` recorded in RUN/config.json (UsageError when RUN is not a run)."""
    path = Path(run) / "config.json"
    if not path.is_file():
        raise UsageError(f"{run}: not a run directory (no config.json)")
    kind = read_json(path).get("kind")
    if kind not in RUN_KINDS:
        raise UsageError(f"{run}: unknown run kind {kind!r} (known: {', '.join(RUN_KINDS)})")
    return kind


def _checked_kind(run: str | Path, expect: str | tuple[str, ...] | None, flag: str) -> str:
    kind = run_kind(run)
    wanted = (expect,) if isinstance(expect, str) else expect
    if wanted and kind not in wanted:
        names = " or ".join(f"a {RUN_KINDS[k].what} run" for k in wanted)
        raise UsageError(f"{flag}{run} is a {kind} run; expected {names}")
    return kind


def read_run_config(run: str | Path, expect: str | tuple[str, ...] | None = None,
                    flag: str = "") -> Any:
    """RUN/config.json as its kind's config dataclass (``shipped``: `locate_run`)."""
    run = locate_run(run, expect, flag)
    kind = _checked_kind(run, expect, flag)
    return RunDir(run).read_config(RUN_KINDS[kind].config_class)


def load_run(run: str | Path, device: str | torch.device = "cpu",
             expect: str | tuple[str, ...] | None = None, flag: str = "") -> TrainedRun:
    """What the finished run RUN trained (its model in eval mode, config, provenance,
    checkpoint), by its kind; ``expect`` restricts the kinds accepted (a UsageError names
    ``flag``, e.g. ``"--prior "``, and the kind found otherwise); ``shipped``: `locate_run`."""
    run = locate_run(run, expect, flag)
    kind = _checked_kind(run, expect, flag)
    return RUN_KINDS[kind].load(run, device)
