"""The one shape of every trainer, and loading back what it trained.

A trainer is a function ``fit(config, data, run, ctx) -> metrics``: ``config`` its typed
`TrainConfig`, ``data`` whatever it learns from (windows in memory, clips, an environment), ``run``
the prepared `RunDir`, ``ctx`` this process's `DistContext`; it trains (usually through
`loop.train_loop`), evaluates, and returns the figures of RUN/metrics.json on rank 0 ({} on other
ranks). `train(fit, config, data, out)` runs any of them the same way: it joins torchrun's
process group when there is one, holds OUT's output lock (rank 0), checks that OUT is new or
resumable, applies the thread rule, writes config.json, fits and writes metrics.json and the
learning curves (RUN/curves.png, `curves.plot_curves`).

Each trainer also has a ``load(run, device)`` that returns a `TrainedRun` (its model in eval
mode, the config, the provenance and checkpoint it came from); `mocapkit.runs.load_run` picks
the right one from RUN/config.json's ``kind``.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import torch
from torch import nn

from mocapkit import threads
from mocapkit.fileio import sha256_file
from mocapkit.outputs import output_lock
from mocapkit.train.config import TrainConfig
from mocapkit.train.curves import CURVES_NAME, plot_curves
from mocapkit.train.distributed import DistContext, barrier, setup_distributed
from mocapkit.train.run_dir import RunDir, load_checkpoint

Fit = Callable[[Any, Any, RunDir, DistContext], dict[str, Any]]


def prepare_run(run: RunDir, config: TrainConfig, resume: bool, ctx: DistContext
                ) -> TrainConfig:
    """Every rank checks the directory and applies the thread rule (`mocapkit.threads`); then
    rank 0 writes config.json (with ``threads_chosen``). Returns the config as written."""
    run.check_new_or_resumable(config, resume)
    choice = threads.choose_threads(config.threads, type(config).large_work)
    threads.apply(choice)
    config = dataclasses.replace(config, threads_chosen=choice.threads)
    barrier(ctx)
    if ctx.is_main:
        run.write_config(config)
    barrier(ctx)
    return config


def train(fit: Fit, config: TrainConfig, data: Any, out: str | Path, *, resume: bool = False,
          ctx: DistContext | None = None) -> dict[str, Any]:
    """Run the trainer ``fit`` into the run directory ``out`` (see the module docstring);
    ``resume`` continues the run there from its latest checkpoint. Returns the metrics (rank 0;
    {} elsewhere). The process group of a torchrun launch is joined, not torn down."""
    ctx = ctx or setup_distributed(config.device)
    run = RunDir(out)
    with output_lock(run.path):
        config = prepare_run(run, config, resume, ctx)
        metrics = fit(config, data, run, ctx)
        if ctx.is_main:
            run.write_metrics(metrics)
            if run.log_path.is_file() and not type(config).draws_own_curves:
                plot_curves(run.log_path, run.path / CURVES_NAME,
                            x_label=type(config).step_unit, title=f"{run.path.name} "
                            f"({type(config).kind})")
    return metrics if ctx.is_main else {}


@dataclass
class TrainedRun:
    """A finished run loaded back: its model (eval mode), resolved config, the provenance its
    checkpoint records, and that checkpoint with its sha256 (what later stages record)."""

    model: nn.Module
    config: Any
    provenance: dict[str, str]
    checkpoint: Path
    checkpoint_sha256: str

    @property
    def run(self) -> Path:
        """The run directory, absolute (``RUN`` of ``RUN/checkpoints/final.pt``)."""
        return Path(self.checkpoint).resolve().parent.parent


def load_trained(run: str | Path, config_class: type, build_model: Callable[[Any], nn.Module],
                 device: str | torch.device = "cpu") -> TrainedRun:
    """The model of ``RUN/checkpoints/final.pt``: ``build_model(config)`` from RUN/config.json
    (read as ``config_class``), its weights loaded, moved to ``device``, in eval mode."""
    run_dir = RunDir(run)
    config = run_dir.read_config(config_class)
    path = run_dir.finished_checkpoint()
    state = load_checkpoint(path, device)
    model = build_model(config)
    model.load_state_dict(state["model"])
    model.to(device).eval()
    return TrainedRun(model, config, dict(state.get("provenance", {})), path, sha256_file(path))
