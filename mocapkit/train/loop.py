"""The one training loop every trainer uses (VAE, prior, V-MPO's learner, BC).

A model exposes ``loss(batch) -> dict[str, Tensor]`` with a scalar ``"loss"`` to minimise (other
entries are logged), and optionally ``optimizer_groups()`` -> Adam parameter groups, each with an
optional ``lr_scale`` (its learning rate over the schedule's). `train_loop` runs Adam with a
linear warm-up on batches from a `sampling.BatchSource`, under DDP when the process group has
several ranks, and handles the run directory: checkpoints every ``checkpoint_every`` steps and
``final.pt`` at the end, log rows, a progress bar, exact resume. Random numbers drawn inside
``loss`` come from the torch generator reseeded at every step from (seed, step, rank), so a
resumed run draws what an uninterrupted one would.

Learners with per-process state outside the model (an RL learner's environments) pass
``state``: an object with ``state_dict()`` / ``load_state_dict()`` whose every rank's state goes
into each checkpoint and is restored on resume (when the world size is unchanged).
``log_extras()`` (every rank, at each log row) adds figures measured outside the loss (e.g. where
a batch's time went); each row also has ``batch_s`` and ``update_s``, the mean seconds per step
spent getting the batch and in the update.
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass
from typing import Any, Callable, Protocol

import torch
from torch import nn
from torch.nn.parallel import DistributedDataParallel

from mocapkit import threads
from mocapkit.errors import MocapkitError
from mocapkit.interrupts import raise_if_pending
from mocapkit.progress import Progress
from mocapkit import provenance as prov
from mocapkit.train.config import TrainConfig, config_to_dict
from mocapkit.train.distributed import DistContext, all_gather_objects, all_reduce_mean, barrier
from mocapkit.train.run_dir import (
    CsvLog, RunDir, load_checkpoint, rng_state, set_rng_state, tensorboard_writer,
)
from mocapkit.train.sampling import BatchSource, step_seed, to_device


class _LossForward(nn.Module):
    """Routes ``forward`` to ``model.loss`` so DDP's gradient hooks see the call."""

    def __init__(self, model: nn.Module):
        super().__init__()
        self.model = model

    def forward(self, batch: Any) -> dict[str, torch.Tensor]:
        return self.model.loss(batch)


class Stateful(Protocol):
    def state_dict(self) -> dict[str, Any]: ...

    def load_state_dict(self, state: dict[str, Any]) -> None: ...


def learning_rate(config: TrainConfig, step: int) -> float:
    """Linear warm-up over ``warmup_steps`` (step 0 gets lr / warmup_steps), then constant."""
    if config.warmup_steps <= 0:
        return config.lr
    return config.lr * min(1.0, (step + 1) / config.warmup_steps)


@dataclass
class LoopResult:
    step: int  # steps completed
    final_checkpoint: Any  # Path of checkpoints/final.pt
    terms: dict[str, float]  # loss terms averaged over the last log interval

    def summary(self) -> dict[str, Any]:
        """The head of every trainer's metrics.json: ``steps`` and the ``final_train_*`` terms."""
        return {"steps": self.step, **{f"final_train_{k}": v for k, v in self.terms.items()}}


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


def train_loop(model: nn.Module, batches: BatchSource, config: TrainConfig, run: RunDir,
               ctx: DistContext, *, provenance: dict[str, str] | None = None,
               validate: Callable[[nn.Module], dict[str, float]] | None = None,
               progress: bool = True, state: Stateful | None = None,
               log_extras: Callable[[], dict[str, float]] | None = None) -> LoopResult:
    """Train ``model`` to ``config.steps`` steps, resuming from ``run``'s latest checkpoint.

    ``provenance`` is stored in every checkpoint and must match a resumed checkpoint's.
    ``validate(model)`` (rank 0, eval mode) adds ``val_*`` columns every ``eval_every`` steps.
    ``state`` and ``log_extras``: see the module docstring.
    """
    model.to(ctx.device)
    groups = model.optimizer_groups() if hasattr(model, "optimizer_groups") else None
    optimizer = torch.optim.Adam(groups or model.parameters(), lr=config.lr)
    provenance = dict(provenance or {})
    start = 0
    latest = run.latest_checkpoint()
    if latest is not None:
        saved = load_checkpoint(latest, ctx.device)
        prov.check(saved.get("provenance", {}), provenance, f"checkpoint {latest}",
                   "the inputs given now")
        model.load_state_dict(saved["model"])
        optimizer.load_state_dict(saved["optimizer"])
        set_rng_state(saved["rng"])
        start = int(saved["step"])
        if state is not None and len(saved.get("rank_states", ())) == ctx.world_size:
            state.load_state_dict(saved["rank_states"][ctx.rank])
    wrapped: nn.Module = _LossForward(model)
    if ctx.distributed:
        wrapped = DistributedDataParallel(
            wrapped, device_ids=[ctx.device.index] if ctx.device.type == "cuda" else None)

    def checkpoint(step: int, final: bool) -> Any:
        """Every rank calls this (the ranks' ``state`` is gathered); rank 0 writes."""
        rank_states = all_gather_objects(state.state_dict(), ctx) if state is not None else None
        if not ctx.is_main:
            return None
        saved = {"model": model.state_dict(), "optimizer": optimizer.state_dict(),
                 "step": step, "rng": rng_state(), "config": config_to_dict(config),
                 "provenance": provenance}
        if rank_states is not None:
            saved["rank_states"] = rank_states
        return run.save_checkpoint(saved, final=final, keep=config.keep_checkpoints)

    governor = threads.ThreadGovernor(threads.ThreadChoice(
        torch.get_num_threads(), "--threads" if config.threads else "auto"))
    log = CsvLog(run.log_path, resume_step=start) if ctx.is_main else None
    board = tensorboard_writer(run) if ctx.is_main else None
    bar = Progress("train", config.steps, start, enabled=progress and ctx.is_main)
    sums: dict[str, torch.Tensor] = {}
    count, last_terms, tick = 0, {}, time.perf_counter()
    batch_seconds = update_seconds = 0.0
    samples_per_step = config.samples_per_step
    model.train()
    stream = batches(start, config.steps)
    for step in range(start, config.steps):
        raise_if_pending()
        governor.tick()
        fetch = time.perf_counter()
        batch = next(stream)
        update = time.perf_counter()
        batch_seconds += update - fetch
        lr = learning_rate(config, step)
        for group in optimizer.param_groups:
            group["lr"] = lr * group.get("lr_scale", 1.0)
        torch.manual_seed(step_seed(config.seed, step, ctx.rank))
        terms = wrapped(to_device(batch, ctx.device))
        optimizer.zero_grad(set_to_none=True)
        terms["loss"].backward()
        if config.grad_clip is not None:
            terms["grad_norm"] = nn.utils.clip_grad_norm_(model.parameters(), config.grad_clip)
        optimizer.step()
        update_seconds += time.perf_counter() - update
        for name, value in terms.items():
            sums[name] = sums.get(name, 0.0) + value.detach()
        count += 1
        done = step + 1
        bar.update(done, loss=terms["loss"].detach())
        evaluate = validate is not None and (
            done == config.steps or (config.eval_every and done % config.eval_every == 0))
        if evaluate or done % config.log_every == 0 or done == config.steps:
            elapsed = time.perf_counter() - tick
            figures = {k: (v / count).item() for k, v in sums.items()}
            figures.update(batch_s=batch_seconds / count, update_s=update_seconds / count)
            if log_extras is not None:
                figures.update(log_extras())
            figures = all_reduce_mean(figures, ctx)
            last_terms = {name: figures[name] for name in sums}
            if not math.isfinite(last_terms["loss"]):
                raise MocapkitError(
                    f"training diverged: loss {last_terms['loss']} by step {done} (last "
                    f"checkpoint {run.latest_checkpoint()}); train again with a lower --lr")
            row = {"step": done, "lr": lr, "threads": governor.threads,
                   "steps_per_s": count / elapsed,
                   "samples_per_s": count * samples_per_step * ctx.world_size / elapsed,
                   **figures}
            if evaluate and ctx.is_main:
                row.update({f"val_{k}": v for k, v in _evaluate(validate, model).items()})
            if log is not None:
                log.write(row)
            if board is not None:
                for name, value in row.items():
                    if name != "step":
                        board.add_scalar(name, value, done)
            sums, count, tick = {}, 0, time.perf_counter()
            batch_seconds = update_seconds = 0.0
        if done % config.checkpoint_every == 0 and done < config.steps:
            checkpoint(done, final=False)
    bar.close()
    if board is not None:
        board.close()
    final = run.final_checkpoint
    if start < config.steps or not final.exists():
        final = checkpoint(max(start, config.steps), final=True) or final
    barrier(ctx)
    return LoopResult(max(start, config.steps), final, last_terms)


def _evaluate(validate: Callable[[nn.Module], dict[str, float]], model: nn.Module
              ) -> dict[str, float]:
    model.eval()
    try:
        with torch.no_grad():
            return validate(model)
    finally:
        model.train()
