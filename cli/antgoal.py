"""`mocapkit train antgoal`: the goal-reaching ant policy for AntMaze data collection (PPO)."""

from __future__ import annotations

from pathlib import Path

import typer

from mocapkit.cli.common import command
from mocapkit.cli.train import (
    DEVICE,
    KEEP_CHECKPOINTS,
    LR,
    OUT,
    RESUME,
    SEED,
    THREADS,
    resolve_run,
    run_trainer,
)


@command(writes=True)
def train_antgoal(
    out: Path = OUT, resume: Path = RESUME,
    samples: int = typer.Option(None, "--samples", min=1, help="Environment steps in total "
                                  "(rounded up to whole PPO iterations; default 30M). With "
                                  "--resume: the new total."),
    seed: int = SEED, envs: int = typer.Option(None, "--envs", min=1, help="Ants stepped "
                                               "together (default 64)."),
    lr: float = LR, device: str = DEVICE,
    unroll: int = typer.Option(None, "--unroll", min=1, help="Steps per ant and PPO "
                               "iteration (default 64)."),
    epochs: int = typer.Option(None, "--epochs", min=1, help="PPO passes per iteration."),
    minibatches: int = typer.Option(None, "--minibatches", min=1,
                                    help="Minibatches per pass."),
    hidden: int = typer.Option(None, "--hidden", min=1, help="Units per hidden layer."),
    layers: int = typer.Option(None, "--layers", min=1, help="Hidden layers."),
    eval_every: int = typer.Option(None, "--eval-every", min=1, help="Environment steps "
                                     "between evaluations (rounded to whole iterations)."),
    checkpoint_every: int = typer.Option(None, "--checkpoint-every", min=1,
                                           help="Environment steps between checkpoints "
                                                "(rounded to whole iterations)."),
    eval_goals: int = typer.Option(None, "--eval-goals", min=1, help="Fixed-seed goals per "
                                   "evaluation (default 100)."),
    eval_steps: int = typer.Option(None, "--eval-steps", min=1, help="Steps an evaluation "
                                   "episode may take to reach its goal (default 500)."),
    init_from: Path = typer.Option(None, "--init-from", help="A finished train antgoal run: "
                                   "start from its networks (warm start with new settings)."),
    flip_penalty: float = typer.Option(None, "--flip-penalty", min=0.0, help="Training "
                                       "reward lost when the ant flips (default 50)."),
    flip_up_z: float = typer.Option(None, "--flip-up-z", min=-1.0, max=1.0, help="Training "
                                    "only: the ant counts as flipped (episode terminated, "
                                    "penalty) when its torso's up axis has a world z below "
                                    "this (default 0: past horizontal; 0.5: tilted past "
                                    "60 deg)."),
    keep_checkpoints: int = KEEP_CHECKPOINTS, threads: int = THREADS,
) -> None:
    """Train the goal-reaching ant (PPO on N batched open-arena AntMaze ants).

    The policy sees AntMaze's 27-d observation and the 2-d vector to the goal; goals lie at
    10 x U(0, 1) m and a uniform angle from the ant; reward 10 x progress towards the goal; a
    new goal after each one reached within 0.2 m. Evaluation (log.csv val_*, metrics.json):
    100 fixed-seed goals from AntMaze's start state, success within 0.45 m within 500 steps
    (success_rate, mean_steps_to_goal; noisy_*: with N(0, 0.2^2) action noise). RUN/best/
    keeps the best evaluated policy; RUN/curves.png plots the learning curve. Resume a run
    (also a finished one, with a larger --samples) with --resume RUN. The policy loads with
    ``mocapkit.rl.goal_policy.load_antgoal_policy(RUN or RUN/best)``.

    Example: mocapkit train antgoal --out runs/antgoal --samples 6000000
    """
    from mocapkit.pipelines.antgoal import antgoal_config, command_line, train_antgoal_stage

    run, resumed = resolve_run(out, resume)
    config = antgoal_config(
        run, resumed, samples=samples, eval_every=eval_every, checkpoint_every=checkpoint_every,
        ppo={"unroll": unroll, "epochs": epochs, "minibatches": minibatches, "hidden": hidden,
             "layers": layers},
        task={"flip_penalty": flip_penalty, "flip_up_z": flip_up_z}, init_from=init_from,
        batch_size=envs, lr=lr, seed=seed, device=device, eval_goals=eval_goals,
        eval_steps=eval_steps, keep_checkpoints=keep_checkpoints, threads=threads)
    command = command_line({
        "--out": out, "--resume": resume, "--samples": samples, "--seed": seed, "--envs": envs,
        "--lr": lr, "--device": device, "--unroll": unroll, "--epochs": epochs,
        "--minibatches": minibatches, "--hidden": hidden, "--layers": layers,
        "--eval-every": eval_every, "--checkpoint-every": checkpoint_every,
        "--eval-goals": eval_goals, "--eval-steps": eval_steps, "--init-from": init_from,
        "--flip-penalty": flip_penalty, "--flip-up-z": flip_up_z,
        "--keep-checkpoints": keep_checkpoints, "--threads": threads})
    run_trainer(lambda ctx: train_antgoal_stage(config, run, resumed, command, ctx=ctx), run,
                config.device)
