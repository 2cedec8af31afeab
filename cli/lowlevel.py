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
    steps: int = typer.Option(None, "--steps", min=1, help="Optimizer updates in total (V-MPO "
                              "updates; PPO minibatch steps, epochs x minibatches per "
                              "iteration)."),
    envs: int = typer.Option(None, "--envs", min=1,
                             help="Environments per process = trajectories per update and "
                                  "process (paper: 160 in total)."),
    unroll: int = typer.Option(None, "--unroll", min=1, help="Steps per trajectory and update "
                               "(paper: 32)."),
    lr: float = LR, seed: int = SEED, device: str = DEVICE,
    val_clips: str = typer.Option(None, "--val-clips", help="Clips held out of training, "
                                  "comma-separated IDs: evaluated apart (heldout_* figures)."),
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
    preset: str = typer.Option(None, "--preset", help="Defaults to start from: paper (V-MPO, "
                               "the paper's public config) or cpu (PPO that learns on a CPU; "
                               "see README); flags given override them, --resume keeps the "
                               "run's. Without it: mocapkit's V-MPO defaults."),
    termination_threshold: float = typer.Option(None, "--termination-threshold", min=0.0,
                                                help="Tracking error (m / rad) that ends an "
                                                     "episode (paper: 0.3)."),
    init_std: float = typer.Option(None, "--init-std", min=0.0, help="Initial action "
                                   "standard deviation (V-MPO: 0.3, cpu preset: 0.2)."),
    assist_iterations: int = typer.Option(None, "--assist-iterations", min=0, help="PPO: "
                                          "iterations over which a training-only root "
                                          "wrench toward the reference anneals from full to "
                                          "none (a balance curriculum; default 0: none)."),
    dagger_rounds: int = typer.Option(None, "--dagger-rounds", min=0, help="PPO: rounds of "
                                      "DAgger from --teacher before RL (RUN/dagger/, resumable; "
                                      "default 0: none)."),
    teacher: str = typer.Option(None, "--teacher", help="DAgger's teacher: mppi (the planning "
                                "teacher, about 1-2 s a label) or references (the reference-"
                                "following controls)."),
    dagger_shares: str = typer.Option(None, "--dagger-shares", help="The teacher's share of the "
                                      "acting in each DAgger round, comma-separated, the last "
                                      "repeated (default 1,0.5,0.25,0)."),
    dagger_humanoids: int = typer.Option(None, "--dagger-humanoids", min=1, help="Humanoids "
                                         "labelled at once (default 8)."),
    dagger_rollout_steps: int = typer.Option(None, "--dagger-rollout-steps", min=1,
                                             help="Control steps per DAgger round and "
                                                  "humanoid (default 25)."),
    dagger_gradient_steps: int = typer.Option(None, "--dagger-gradient-steps", min=0,
                                              help="Gradient steps per DAgger round, on every "
                                                   "label so far (default 1000)."),
    teacher_processes: int = typer.Option(None, "--teacher-processes", min=1, help="Processes "
                                          "the planning teacher plans in (one per core; the "
                                          "labels are the same; --resume may change it)."),
    mppi_candidates: int = typer.Option(None, "--mppi-candidates", min=1, help="The planning "
                                        "teacher's candidate plans per step (default 64)."),
    mppi_horizon: int = typer.Option(None, "--mppi-horizon", min=1, help="Its plans' length in "
                                     "control steps (default 30)."),
    mppi_control_weight: float = typer.Option(None, "--mppi-control-weight", min=0.0, help="Its "
                                              "cost per mean squared control away from the "
                                              "reference-following ones (0: none)."),
    mppi_rollout_timestep: float = typer.Option(None, "--mppi-rollout-timestep", min=0.0,
                                                help="Seconds per physics step in its plans "
                                                     "(default: the env's 0.005; 0.01 halves "
                                                     "the cost)."),
    epsilon_alpha_mu: float = typer.Option(None, "--kl-mean-bound", min=0.0, help="V-MPO: "
                                           "bound on the mean part of KL(pi_old || pi)."),
    epsilon_alpha_sigma: float = typer.Option(None, "--kl-std-bound", min=0.0, help="V-MPO: "
                                              "bound on the std part of KL(pi_old || pi)."),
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

    Example: mocapkit train lowlevel --preset cpu --data data/dm --latents data/dm_latents --out
    runs/lowlevel_cpu

    Example (DAgger from the planning teacher first, resumable per round): mocapkit train
    lowlevel --preset cpu --data data/dm --latents data/dm_latents --dagger-rounds 40
    --mppi-rollout-timestep 0.01 --teacher-processes 2 --out runs/lowlevel_dagger
    """
    from mocapkit.errors import UsageError
    from mocapkit.pipelines.lowlevel import train_lowlevel_stage
    from mocapkit.rl.lowlevel import LowLevelTrainConfig, lowlevel_preset
    from mocapkit.train.config import replace_config
    from mocapkit.train.run_dir import RunDir

    run, resumed = resolve_run(out, resume)
    if resumed:
        base = RunDir(run).read_config(LowLevelTrainConfig)
        if preset is not None and preset != base.preset:
            raise UsageError(f"--preset {preset}: {run} was started from --preset "
                             f"{base.preset} (--resume keeps the run's settings)")
    else:
        base = lowlevel_preset(preset) if preset else LowLevelTrainConfig()
    ppo = base.algorithm == "ppo"
    config = replace_config(
        base, steps=steps, batch_size=envs, lr=lr, seed=seed, device=device,
        val_clips=val_clips, hidden=hidden,
        layers=layers, policy=policy, latent_offset=latent_offset, time_limit=time_limit,
        checkpoint_every=checkpoint_every, log_every=log_every, eval_every=eval_every,
        keep_checkpoints=keep_checkpoints, threads=threads,
        termination_threshold=termination_threshold, assist_iterations=assist_iterations,
        **{"ppo.unroll" if ppo else "vmpo.unroll": unroll,
           "ppo.init_std" if ppo else "vmpo.init_std": init_std,
           "vmpo.target_update_period": target_update_period,
           "vmpo.epsilon_alpha_mu": epsilon_alpha_mu,
           "vmpo.epsilon_alpha_sigma": epsilon_alpha_sigma,
           "teacher_processes": teacher_processes, "dagger.rounds": dagger_rounds,
           "dagger.teacher": teacher,
           "dagger.shares": _numbers(dagger_shares, "--dagger-shares"),
           "dagger.humanoids": dagger_humanoids, "dagger.rollout_steps": dagger_rollout_steps,
           "dagger.gradient_steps": dagger_gradient_steps,
           "dagger.mppi.candidates": mppi_candidates, "dagger.mppi.horizon": mppi_horizon,
           "dagger.mppi.rollout_timestep": mppi_rollout_timestep,
           "dagger.mppi.control_weight": mppi_control_weight})
    run_trainer(lambda ctx: train_lowlevel_stage(data, latents, run, config, resume=resumed,
                                                 ctx=ctx), run, config.device)


def _numbers(text: str | None, flag: str) -> tuple[float, ...] | None:
    from mocapkit.errors import UsageError
    if text is None:
        return None
    try:
        return tuple(float(item) for item in text.split(","))
    except ValueError:
        raise UsageError(f"{flag} {text!r}: comma-separated numbers expected") from None


@command(writes=True, reads=True)
def lowlevel_report(
    run: Path = typer.Argument(..., help="A finished `train lowlevel` run, or shipped (the "
                               "controller mocapkit ships)."),
    data: Path = typer.Option(..., "--data", help="Motion dataset whose clips it tracks."),
    out: Path = typer.Option(..., "--out", "-o", help="New directory for report.json, the "
                             "pictures and the simulated motion dataset."),
    latents: Path = typer.Option(None, "--latents", help="The latent dataset of --data "
                                 "(default: the run's own)."),
    vae: Path = typer.Option(None, "--vae", help="Or encode --data here with this `train vae` "
                             "run (the one the controller's latents came from; default for "
                             "RUN shipped: the shipped VAE)."),
    prior: Path = typer.Option(None, "--prior", help="A `train prior` run on those latents, "
                               "or shipped: random walks driven by its samples too."),
    episodes: int = typer.Option(10, "--episodes", min=1, help="Tracking episodes per clip "
                                 "(random starts, 10 s or to the clip's end)."),
    seed: int = SEED, threads: int = THREADS,
) -> None:
    """Show what a low-level controller does in physics: report.json (per clip: reward per step
    over the frames played and over the full length, completion, seconds to the first
    termination, MPJPE; random walks; controllability), tracking.png (the simulated humanoid
    over its reference), walks.png (XY paths of random-latent walks from a standing start,
    the paper's Fig. 9), controllability.png (Fig. 11) and motion/ (the simulated episodes as
    a motion dataset, MCAP viewable in Foxglove).

    Example: mocapkit lowlevel-report runs/lowlevel --data data/dm --out runs/lowlevel-report

    Example: mocapkit lowlevel-report shipped --data data/dm --out runs/shipped-report
    """
    from mocapkit import threads as thread_rule
    from mocapkit.cli.common import console
    from mocapkit.pipelines.lowlevel import report_lowlevel

    thread_rule.apply(thread_rule.choose_threads(threads or 0, large_work=False))
    report = report_lowlevel(run, data, out, latents=latents, vae=vae, prior=prior,
                             episodes=episodes, seed=seed or 0)
    for clip, figures in report["per_clip"].items():
        console.print(f"{clip}: reward/step {figures['reward_per_step']:.3f} (full "
                      f"{figures['reward_per_step_full']:.3f}), completion "
                      f"{figures['completion_rate']:.0%}, "
                      f"{figures['seconds_to_termination']:.1f} s, MPJPE "
                      f"{figures['mpjpe_cm']:.1f} cm", highlight=False)
    console.print(f"-> {out}", highlight=False)
