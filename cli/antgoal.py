"""`mocapkit train antgoal`: the goal-reaching ant policy for AntMaze data collection (PPO)."""

from __future__ import annotations

import shlex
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

DEFAULT_SAMPLES = 30_000_000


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
    from mocapkit.rl.antgoal import AntGoalData, AntGoalTrainConfig, train_antgoal
    from mocapkit.runs import load_run
    from mocapkit.train.config import replace_config
    from mocapkit.train.run_dir import RunDir

    run, resumed = resolve_run(out, resume)
    base = RunDir(run).read_config(AntGoalTrainConfig) if resumed else AntGoalTrainConfig()
    ppo = replace_config(base.ppo, unroll=unroll, epochs=epochs, minibatches=minibatches,
                         hidden=hidden, layers=layers)
    task = replace_config(base.task, flip_penalty=flip_penalty, flip_up_z=flip_up_z)
    per = ppo.steps_per_iteration
    per_iteration = (envs or base.batch_size) * ppo.unroll

    def whole(value: int | None, default: int | None) -> int | None:
        """Loop steps of the whole iterations nearest ``value`` samples (None: keep)."""
        value = value if value is not None else (None if resumed else default)
        return None if value is None else max(1, round(value / per_iteration)) * per

    total = samples if samples is not None else (None if resumed else DEFAULT_SAMPLES)
    config = replace_config(
        base, ppo=ppo, task=task, batch_size=envs, lr=lr, seed=seed, device=device,
        steps=None if total is None else -(-int(total) // per_iteration) * per,
        eval_every=whole(eval_every, 1_000_000), checkpoint_every=whole(checkpoint_every, 250_000),
        log_every=None if resumed else 5 * per, eval_goals=eval_goals, eval_steps=eval_steps,
        init_from=str(init_from.resolve()) if init_from is not None else None,
        keep_checkpoints=keep_checkpoints, threads=threads)
    given = {"--out": out, "--resume": resume, "--samples": samples, "--seed": seed,
             "--envs": envs, "--lr": lr, "--device": device, "--unroll": unroll,
             "--epochs": epochs, "--minibatches": minibatches, "--hidden": hidden,
             "--layers": layers, "--eval-every": eval_every,
             "--checkpoint-every": checkpoint_every, "--eval-goals": eval_goals,
             "--eval-steps": eval_steps, "--init-from": init_from,
             "--flip-penalty": flip_penalty, "--flip-up-z": flip_up_z,
             "--keep-checkpoints": keep_checkpoints, "--threads": threads}
    command = shlex.join(["mocapkit", "train", "antgoal"] + [
        str(part) for flag, value in given.items() if value is not None
        for part in (flag, f"{value:g}" if isinstance(value, float) else value)])
    # a warm-started run's provenance names its start, also when it is resumed
    start = (load_run(config.init_from, expect="antgoal", flag="--init-from ")
             if config.init_from else None)
    data = AntGoalData(init_from=start, command=command)
    run_trainer(lambda ctx: train_antgoal(config, run, resume=resumed, data=data, ctx=ctx), run,
                config.device)
