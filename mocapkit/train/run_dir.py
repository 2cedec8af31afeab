"""A training run's directory and what goes in it.

    RUN/config.json           the resolved config (`config_to_dict`)
    RUN/checkpoints/step_00001000.pt, ..., final.pt
                              model, optimiser, step, RNG states, config, provenance;
                              written atomically (temporary file, then rename)
    RUN/log.csv               one row per ``log_every`` steps (step, lr, samples/s, loss terms)
    RUN/metrics.json          the final evaluation figures
    RUN/tensorboard/          TensorBoard events, when `torch.utils.tensorboard` imports

Checkpoints load with ``torch.load(weights_only=True)``: RNG states are stored as tensors,
ints and tuples only.
"""

from __future__ import annotations

import csv
import io
import random
import re
from pathlib import Path
from typing import Any

import numpy as np
import torch

from mocapkit.errors import UsageError
from mocapkit.fileio import atomic_path, is_occupied, read_json, write_json_atomic
from mocapkit.outputs import check_not_being_written, pause_for_tests
from mocapkit.train.config import config_from_dict, config_to_dict, key_dict

FINAL = "final.pt"
_STEP_FILE = re.compile(r"^step_(\d+)\.pt$")
RESUMABLE_CHANGES = frozenset({"steps", "samples", "checkpoint_every", "log_every",
                               "eval_every", "keep_checkpoints", "num_workers", "device", "data",
                               "latents", "threads", "threads_chosen", "torch_threads",
                               "eval_envs", "teacher_processes"})
"""Settings a resumed run may change without changing its results (input paths included: a
moved dataset is still checked by its manifest hash, the checkpoint's provenance); ``steps``
and ``samples`` extend a run as if it had been started with the new count."""


class RunDir:
    """Paths and files of one run directory (see the module docstring)."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.config_path = self.path / "config.json"
        self.checkpoints = self.path / "checkpoints"
        self.metrics_path = self.path / "metrics.json"
        self.log_path = self.path / "log.csv"

    # -- creation -------------------------------------------------------------------------------
    def check_new_or_resumable(self, config: Any, resume: bool) -> None:
        """Refuse an existing non-empty directory without ``resume``, and a resume whose config
        differs from the stored one in anything but `RESUMABLE_CHANGES` (UsageError)."""
        if not resume:
            if is_occupied(self.path):
                raise UsageError(f"{self.path} exists and is not empty: pass --resume to continue "
                                 "that run, or choose another --out")
            return
        if not self.config_path.exists():
            raise UsageError(f"{self.path}: not a run directory (no config.json) to resume")
        # the stored settings as this version reads them (renamed settings, settings added
        # since at their legacy or default values), compared without added defaults
        stored = key_dict(config_from_dict(read_json(self.config_path), type(config)))
        given = key_dict(config)
        changed = sorted(k for k in set(stored) | set(given)
                         if stored.get(k) != given.get(k) and k not in RESUMABLE_CHANGES)
        if changed:
            raise UsageError(f"{self.path}: --resume with different settings {changed}; "
                             "resume continues the run as configured")

    def write_config(self, config: Any) -> None:
        self.checkpoints.mkdir(parents=True, exist_ok=True)
        write_json_atomic(self.config_path, config_to_dict(config))

    def read_config(self, cls: type) -> Any:
        if not self.config_path.exists():
            raise UsageError(f"{self.path}: not a run directory (no config.json)")
        return config_from_dict(read_json(self.config_path), cls)

    # -- checkpoints ----------------------------------------------------------------------------
    def step_checkpoints(self) -> list[Path]:
        """Step checkpoints, oldest first."""
        if not self.checkpoints.is_dir():
            return []
        return sorted((p for p in self.checkpoints.iterdir() if _STEP_FILE.match(p.name)),
                      key=_step_of)

    @property
    def final_checkpoint(self) -> Path:
        return self.checkpoints / FINAL

    def finished_checkpoint(self) -> Path:
        """``final.pt`` of a finished run; UsageError when training has not finished or the run
        is being trained right now (`OutputLocked`)."""
        check_not_being_written(self.path)
        if not self.final_checkpoint.exists():
            raise UsageError(f"{self.path}: no checkpoints/final.pt (training not finished; "
                             "continue it with --resume)")
        return self.final_checkpoint

    def latest_checkpoint(self) -> Path | None:
        """The checkpoint with the most steps: ``final.pt``, unless a step checkpoint is further
        on (a finished run extended with ``--steps`` and stopped before its new end, whose
        ``final.pt`` is the old end); None without checkpoints."""
        steps = self.step_checkpoints()
        if not self.final_checkpoint.exists():
            return steps[-1] if steps else None
        if steps and _step_of(steps[-1]) > checkpoint_step(self.final_checkpoint):
            return steps[-1]
        return self.final_checkpoint

    def save_checkpoint(self, state: dict[str, Any], final: bool = False, keep: int = 2) -> Path:
        """Write ``state`` atomically as ``final.pt`` or ``step_<step>.pt``; keep the newest
        ``keep`` step checkpoints."""
        self.checkpoints.mkdir(parents=True, exist_ok=True)
        path = self.final_checkpoint if final else self.checkpoints / f"step_{state['step']:08d}.pt"
        buffer = io.BytesIO()
        torch.save(state, buffer)
        with atomic_path(path) as tmp:
            tmp.write_bytes(buffer.getvalue())
            pause_for_tests("checkpoint")
        for old in self.step_checkpoints()[:-keep] if keep > 0 else self.step_checkpoints():
            old.unlink()
        return path

    def write_metrics(self, metrics: dict[str, Any]) -> None:
        write_json_atomic(self.metrics_path, metrics)


def load_checkpoint(path: str | Path, map_location: str | torch.device = "cpu") -> dict[str, Any]:
    return torch.load(path, map_location=map_location, weights_only=True)


def checkpoint_step(path: str | Path) -> int:
    """The ``step`` stored in a checkpoint (memory-mapped: the tensors are not read)."""
    return int(torch.load(path, map_location="cpu", weights_only=True, mmap=True)["step"])


def _step_of(path: Path) -> int:
    return int(_STEP_FILE.match(path.name).group(1))


# -- RNG states --------------------------------------------------------------------------------
def rng_state() -> dict[str, Any]:
    """Python, numpy and torch (CPU, CUDA) global RNG states in weights-only-loadable form."""
    kind, keys, pos, has_gauss, cached = np.random.get_state()
    state = {"python": random.getstate(),
             "numpy": (kind, torch.from_numpy(keys.astype(np.int64)), pos, has_gauss, cached),
             "torch": torch.get_rng_state()}
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: dict[str, Any]) -> None:
    version, internal, gauss = state["python"]
    random.setstate((version, tuple(internal), gauss))
    kind, keys, pos, has_gauss, cached = state["numpy"]
    np.random.set_state((kind, keys.numpy().astype(np.uint32), pos, has_gauss, cached))
    torch.set_rng_state(state["torch"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


# -- logs ----------------------------------------------------------------------------------------
class CsvLog:
    """Append-only ``log.csv``; a resumed run first drops rows past its checkpoint's step.
    New columns rewrite the header (earlier rows get empty cells)."""

    def __init__(self, path: Path, resume_step: int = 0):
        self.path = path
        self.columns: list[str] = []
        if path.exists():
            with open(path, newline="") as handle:
                reader = csv.DictReader(handle)
                self.columns = list(reader.fieldnames or [])
                rows = [r for r in reader if int(float(r["step"])) <= resume_step]
            self._rewrite(rows)

    def _rewrite(self, rows: list[dict[str, Any]]) -> None:
        with atomic_path(self.path) as tmp, open(tmp, "w", newline="") as handle:
            writer = csv.DictWriter(handle, self.columns, extrasaction="ignore")
            writer.writeheader()
            writer.writerows(rows)

    def write(self, row: dict[str, Any]) -> None:
        new = [k for k in row if k not in self.columns]
        if new or not self.path.exists():
            rows = []
            if self.path.exists():
                with open(self.path, newline="") as handle:
                    rows = list(csv.DictReader(handle))
            self.columns += new
            self._rewrite(rows)
        with open(self.path, "a", newline="") as handle:
            csv.DictWriter(handle, self.columns, extrasaction="ignore").writerow(row)


def tensorboard_writer(run: RunDir):
    """A `SummaryWriter` under RUN/tensorboard, or None when tensorboard is not installed."""
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError:
        return None
    return SummaryWriter(str(run.path / "tensorboard"))
