"""`mocapkit train lowlevel`: the latent-conditioned low-level tracking policy (V-MPO)."""

from __future__ import annotations

from pathlib import Path

import typer

from mocapkit.cli.common import command
from mocapkit.cli.train import (
    CHECKPOINT_EVERY,
    DEVICE,
    KEEP_CHECKPOINTS,
    LOG_EVERY,
    LR,
    OUT,
    RESUME,
    SEED,
    THREADS,
    resolve_run,
    run_trainer,
)


@command(writes=True, reads=True)
def train_lowlevel(
    data: Path = typer.Option(None, "--data", help="Motion dataset (from `mocapkit convert`): "
                              "the reference clips."),
    latents: Path = typer.Option(None, "--latents", help="Its latent dataset (from `mocapkit "
                                 "encode`); must encode --data. Optional with --policy comic."),
    out: Path = OUT, resume: Path = RESUME,
    steps: int = typer.Option(None, "--steps", min=1, help="V-MPO updates in total."),
    envs: int = typer.Option(None, "--envs", min=1,
                             help="Environments per process = trajectories per update and "
                                  "process (paper: 160 in total)."),
    unroll: int = typer.Option(None, "--unroll", min=1, help="Steps per trajectory and update "
                               "(paper: 32)."),
    lr: float = LR, seed: int = SEED, device: str = DEVICE,
    hidden: int = typer.Option(None, "--hidden", min=1, help="Units per hidden layer "
                               "(paper: 1024)."),
    layers: int = typer.Option(None, "--layers", min=1, help="Hidden layers (paper: 4)."),
    policy: str = typer.Option(None, "--policy-kind", help="vmpo-latent (the paper's: conditioned "
                               "on the reference latent z_{t+k}) or comic (a CoMic-style "
                               "encoder over the next 5 reference frames)."),
    latent_offset: int = typer.Option(None, "--latent-offset", min=0,
                                      help="k of the latent z_{t+k} (frames)."),
    time_limit: float = typer.Option(None, "--time-limit", min=0.0, help="Episode time limit "
                                     "in seconds (a truncation; default: clip end)."),
    target_update_period: int = typer.Option(None, "--target-update-period", min=1,
                                             help="Updates between target-policy refreshes."),
    checkpoint_every: int = CHECKPOINT_EVERY, log_every: int = LOG_EVERY,
    eval_every: int = typer.Option(None, "--eval-every", min=0, help="Updates between "
                                   "evaluations from clip starts logged to log.csv (0: at the "
                                   "end only)."),
    keep_checkpoints: int = KEEP_CHECKPOINTS, threads: int = THREADS,
) -> None:
    """Train the low-level tracking policy with V-MPO on the batched V2020 tracking env.

    Each process steps its own --envs humanoids (random reference-state starts, CoMic reward,
    one value head per reward term) and learns on them; under ``torchrun --nproc-per-node N
    -m mocapkit.cli.app train lowlevel ...`` the processes average their gradients (gloo on
    CPU, nccl on CUDA). log.csv reports env samples/s (samples_per_s) and where an update's
    time goes (stepping_s, inference_s, update_s). metrics.json gets eval_reward_per_step and
    eval_episode_length from every clip's first frame, and the same for zero actions
    (zero_action_*). The trained policy loads with ``mocapkit.runs.load_run(RUN)``.

    Example: mocapkit train lowlevel --data data/v2020 --latents data/latents --out runs/lowlevel
    """
    from mocapkit.pipelines.lowlevel import train_lowlevel_stage
    from mocapkit.rl.lowlevel import LowLevelTrainConfig
    from mocapkit.train.config import replace_config
    from mocapkit.train.run_dir import RunDir

    run, resumed = resolve_run(out, resume)
    base = RunDir(run).read_config(LowLevelTrainConfig) if resumed else LowLevelTrainConfig()
    config = replace_config(
        base, steps=steps, batch_size=envs, lr=lr, seed=seed, device=device, hidden=hidden,
        layers=layers, policy=policy, latent_offset=latent_offset, time_limit=time_limit,
        checkpoint_every=checkpoint_every, log_every=log_every, eval_every=eval_every,
        keep_checkpoints=keep_checkpoints, threads=threads,
        **{"vmpo.unroll": unroll, "vmpo.target_update_period": target_update_period})
    run_trainer(lambda ctx: train_lowlevel_stage(data, latents, run, config, resume=resumed,
                                                 ctx=ctx), run, config.device)
