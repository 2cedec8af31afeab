"""The one training loop every trainer uses (VAE, prior, BC, V-MPO's learner).

A model exposes ``loss(batch) -> dict[str, Tensor]`` with a scalar ``"loss"`` to minimize (other
entries are logged), optionally ``optimizer_groups()`` -> Adam parameter groups, each with an
optional ``lr_scale`` (its learning rate over the schedule's), and optionally
``set_training_step(step)``, called before each step's loss (for annealed loss terms).
`train_loop` reads top to bottom: restore the latest checkpoint, wrap for DDP, then per step
fetch a batch, take an optimizer step, log, checkpoint; each concern is a named helper below.
Random numbers drawn inside ``loss`` come from the torch generator reseeded at every step from
(seed, step, rank), so a resumed run draws what an uninterrupted one would.

Learners with per-process state outside the model (an RL learner's environments) pass
``state``: an object with ``state_dict()`` / ``load_state_dict()`` whose every rank's state goes
into each checkpoint and is restored on resume (when the world size is unchanged).
``log_extras()`` (every rank, at each log row) adds figures measured outside the loss (e.g. where
a batch's time went); each row also has ``batch_s`` and ``update_s``, the mean seconds per step
spent getting the batch and in the update, and ``threads``, the torch threads in use.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Any, Callable, Protocol

import torch
from torch import nn
from torch.nn.parallel import DistributedDataParallel

from mocapkit import provenance as prov
from mocapkit.errors import MocapkitError
from mocapkit.interrupts import raise_if_pending
from mocapkit.progress import Progress
from mocapkit.threads import ThreadChoice, ThreadGovernor
from mocapkit.train.config import TrainConfig, config_to_dict
from mocapkit.train.distributed import DistContext, all_gather_objects, all_reduce_mean, barrier
from mocapkit.train.run_dir import (
    CsvLog,
    RunDir,
    load_checkpoint,
    rng_state,
    set_rng_state,
    tensorboard_writer,
)
from mocapkit.train.sampling import BatchSource, step_seed, to_device

Validate = Callable[[nn.Module], dict[str, float]]
Update = Callable[[int, Callable[[Any], dict[str, torch.Tensor]]], dict[str, torch.Tensor]]


class Stateful(Protocol):
    def state_dict(self) -> dict[str, Any]: ...

    def load_state_dict(self, state: dict[str, Any]) -> None: ...


@dataclass
class LoopResult:
    step: int  # steps completed
    final_checkpoint: Any  # Path of checkpoints/final.pt
    terms: dict[str, float]  # loss terms averaged over the last log interval

    def summary(self) -> dict[str, Any]:
        """The head of every trainer's metrics.json: ``steps`` and the ``final_train_*`` terms."""
        return {"steps": self.step, **{f"final_train_{k}": v for k, v in self.terms.items()}}


def train_loop(model: nn.Module, batches: BatchSource | None, config: TrainConfig, run: RunDir,
               ctx: DistContext, *, provenance: dict[str, str] | None = None,
               validate: Validate | None = None, state: Stateful | None = None,
               log_extras: Callable[[], dict[str, float]] | None = None,
               update: Update | None = None) -> LoopResult:
    """Train ``model`` to ``config.steps`` steps, resuming from ``run``'s latest checkpoint.

    ``provenance`` is stored in every checkpoint and must match a resumed checkpoint's.
    ``validate(model)`` (rank 0, eval mode) adds ``val_*`` columns every ``eval_every`` steps.
    ``state`` and ``log_extras``: see the module docstring. ``update(step, optimizer_step)``
    replaces "next batch, then `optimizer_step`" for learners whose step is more than that (an
    RL update collects its own batch: `mocapkit.rl.vmpo.update`); ``batches`` is then None.
    """
    model.to(ctx.device)
    optimizer = make_optimizer(model, config)
    provenance = dict(provenance or {})
    start = restore(run, model, optimizer, state, provenance, ctx)
    forward = ddp_forward(model, ctx)
    log = LoopLog(run, config, start, ctx, log_extras)
    governor = ThreadGovernor(ThreadChoice(torch.get_num_threads(),
                                           "--threads" if config.threads else "auto"))
    model.train()
    stream = batches(start, config.steps) if batches is not None else None
    for step in range(start, config.steps):
        raise_if_pending()
        governor.tick()
        timer = _StepTimer()
        take_step = timer.time(lambda batch: optimizer_step(forward, model, optimizer, batch,
                                                            config, step, ctx))
        terms = update(step, take_step) if update is not None else take_step(next(stream))
        done = step + 1
        log.add(done, terms, *timer.split())
        evaluate = validate is not None and (done == config.steps or _every(config.eval_every,
                                                                             done))
        if evaluate or _every(config.log_every, done) or done == config.steps:
            log.write(done, learning_rate(config, step), governor.threads,
                      validation=_evaluate(validate, model) if evaluate and ctx.is_main else None)
        if _every(config.checkpoint_every, done) and done < config.steps:
            save_checkpoint(run, model, optimizer, state, done, config, provenance, ctx)
    log.close()
    final = run.final_checkpoint
    if start < config.steps or not final.exists():
        final = save_checkpoint(run, model, optimizer, state, max(start, config.steps), config,
                                provenance, ctx, final=True) or final
    barrier(ctx)
    return LoopResult(max(start, config.steps), final, log.last_terms)


def _every(period: int, done: int) -> bool:
    return bool(period) and done % period == 0


class _StepTimer:
    """Seconds of a step spent in the optimizer step (``update_s``) and before it, getting the
    batch (``batch_s``)."""

    def __init__(self) -> None:
        self.start = time.perf_counter()
        self.update_s = 0.0

    def time(self, function: Callable) -> Callable:
        def timed(*args):
            tick = time.perf_counter()
            try:
                return function(*args)
            finally:
                self.update_s += time.perf_counter() - tick
        return timed

    def split(self) -> tuple[float, float]:
        """(batch_s, update_s)."""
        return time.perf_counter() - self.start - self.update_s, self.update_s


# -- the optimizer -------------------------------------------------------------------------------
def learning_rate(config: TrainConfig, step: int) -> float:
    """Linear warm-up over ``warmup_steps`` (step 0 gets lr / warmup_steps), then constant, or
    with ``lr_schedule = "cosine"`` half a cosine from lr (the end of the warm-up) down to
    ``lr_final_fraction * lr`` (the last step, ``steps - 1``)."""
    scale = min(1.0, (step + 1) / config.warmup_steps) if config.warmup_steps > 0 else 1.0
    if config.lr_schedule == "cosine":
        start, last = min(config.warmup_steps, config.steps - 1), config.steps - 1
        progress = min(1.0, max(0.0, (step - start) / (last - start))) if last > start else 1.0
        final = config.lr_final_fraction
        scale *= final + (1.0 - final) * 0.5 * (1.0 + math.cos(math.pi * progress))
    return config.lr * scale


def make_optimizer(model: nn.Module, config: TrainConfig) -> torch.optim.Optimizer:
    """Adam over the model's ``optimizer_groups()`` (or all its parameters)."""
    groups = model.optimizer_groups() if hasattr(model, "optimizer_groups") else None
    return torch.optim.Adam(groups or model.parameters(), lr=config.lr)


def optimizer_step(forward: nn.Module, model: nn.Module, optimizer: torch.optim.Optimizer,
                   batch: Any, config: TrainConfig, step: int, ctx: DistContext
                   ) -> dict[str, torch.Tensor]:
    """One update at the scheduled learning rate, the loss's random numbers seeded by (seed,
    step, rank); returns the loss terms (and ``grad_norm`` when clipping)."""
    lr = learning_rate(config, step)
    for group in optimizer.param_groups:
        group["lr"] = lr * group.get("lr_scale", 1.0)
    if hasattr(model, "set_training_step"):  # losses with step-dependent (annealed) terms
        model.set_training_step(step)
    torch.manual_seed(step_seed(config.seed, step, ctx.rank))
    terms = forward(to_device(batch, ctx.device))
    optimizer.zero_grad(set_to_none=True)
    terms["loss"].backward()
    if config.grad_clip is not None:
        terms["grad_norm"] = nn.utils.clip_grad_norm_(model.parameters(), config.grad_clip)
    optimizer.step()
    return terms


class _LossForward(nn.Module):
    """Routes ``forward`` to ``model.loss`` so DDP's gradient hooks see the call."""

    def __init__(self, model: nn.Module):
        super().__init__()
        self.model = model

    def forward(self, batch: Any) -> dict[str, torch.Tensor]:
        return self.model.loss(batch)


def ddp_forward(model: nn.Module, ctx: DistContext) -> nn.Module:
    """``model.loss`` as a module call, under DDP when there are several ranks."""
    wrapped: nn.Module = _LossForward(model)
    if ctx.distributed:
        wrapped = DistributedDataParallel(
            wrapped, device_ids=[ctx.device.index] if ctx.device.type == "cuda" else None)
    return wrapped


# -- checkpoints ---------------------------------------------------------------------------------
def restore(run: RunDir, model: nn.Module, optimizer: torch.optim.Optimizer,
            state: Stateful | None, provenance: dict[str, str], ctx: DistContext) -> int:
    """Load the latest checkpoint (model, optimizer, RNG states, this rank's ``state``) after
    checking its provenance against ``provenance``; returns its step (0 without one)."""
    latest = run.latest_checkpoint()
    if latest is None:
        return 0
    saved = load_checkpoint(latest, ctx.device)
    prov.check(saved.get("provenance", {}), provenance, f"checkpoint {latest}",
               "the inputs given now")
    model.load_state_dict(saved["model"])
    optimizer.load_state_dict(saved["optimizer"])
    set_rng_state(saved["rng"])
    if state is not None and len(saved.get("rank_states", ())) == ctx.world_size:
        state.load_state_dict(saved["rank_states"][ctx.rank])
    return int(saved["step"])


def save_checkpoint(run: RunDir, model: nn.Module, optimizer: torch.optim.Optimizer,
                    state: Stateful | None, step: int, config: TrainConfig,
                    provenance: dict[str, str], ctx: DistContext, final: bool = False) -> Any:
    """Every rank calls this (the ranks' ``state`` is gathered); rank 0 writes and returns the
    path."""
    rank_states = all_gather_objects(state.state_dict(), ctx) if state is not None else None
    if not ctx.is_main:
        return None
    saved = {"model": model.state_dict(), "optimizer": optimizer.state_dict(), "step": step,
             "rng": rng_state(), "config": config_to_dict(config), "provenance": provenance}
    if rank_states is not None:
        saved["rank_states"] = rank_states
    return run.save_checkpoint(saved, final=final, keep=config.keep_checkpoints)


# -- logging -------------------------------------------------------------------------------------
class LoopLog:
    """Loss terms averaged over each log interval (all ranks), written as log.csv rows and
    TensorBoard scalars on rank 0, with the progress display; fails on a non-finite loss."""

    def __init__(self, run: RunDir, config: TrainConfig, start: int, ctx: DistContext,
                 log_extras: Callable[[], dict[str, float]] | None):
        self.run, self.config, self.ctx, self.log_extras = run, config, ctx, log_extras
        self.csv = CsvLog(run.log_path, resume_step=start) if ctx.is_main else None
        self.board = tensorboard_writer(run) if ctx.is_main else None
        self.progress = Progress("train", config.steps, start, enabled=ctx.is_main)
        self.last_terms: dict[str, float] = {}
        self._reset()

    def _reset(self) -> None:
        self.sums: dict[str, torch.Tensor] = {}
        self.count, self.batch_s, self.update_s = 0, 0.0, 0.0
        self.tick = time.perf_counter()

    def add(self, done: int, terms: dict[str, torch.Tensor], batch_s: float,
            update_s: float) -> None:
        for name, value in terms.items():
            self.sums[name] = self.sums.get(name, 0.0) + value.detach()
        self.count += 1
        self.batch_s += batch_s
        self.update_s += update_s
        self.progress.update(done, loss=terms["loss"].detach())

    def write(self, done: int, lr: float, threads: int,
              validation: dict[str, float] | None = None) -> None:
        """One row: the interval's mean terms (all ranks), rates and ``val_*`` figures."""
        elapsed = time.perf_counter() - self.tick
        figures = {k: (v / self.count).item() for k, v in self.sums.items()}
        figures.update(batch_s=self.batch_s / self.count, update_s=self.update_s / self.count)
        if self.log_extras is not None:
            figures.update(self.log_extras())
        figures = all_reduce_mean(figures, self.ctx)
        self.last_terms = {name: figures[name] for name in self.sums}
        if not math.isfinite(self.last_terms["loss"]):
            raise MocapkitError(
                f"training diverged: loss {self.last_terms['loss']} by step {done} (last "
                f"checkpoint {self.run.latest_checkpoint()}); train again with a lower --lr")
        row = {"step": done, "lr": lr, "threads": threads, "steps_per_s": self.count / elapsed,
               "samples_per_s": (self.count * self.config.samples_per_step
                                 * self.ctx.world_size / elapsed), **figures}
        row.update({f"val_{k}": v for k, v in (validation or {}).items()})
        if self.csv is not None:
            self.csv.write(row)
        if self.board is not None:
            for name, value in row.items():
                if name != "step":
                    self.board.add_scalar(name, value, done)
        self._reset()

    def close(self) -> None:
        self.progress.close()
        if self.board is not None:
            self.board.close()


def _evaluate(validate: Validate, model: nn.Module) -> dict[str, float]:
    model.eval()
    try:
        with torch.no_grad():
            return validate(model)
    finally:
        model.train()
