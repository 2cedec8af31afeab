"""`mocapkit plan`: reach goals by planning with the latent prior (App. F), no task training."""

from __future__ import annotations

from pathlib import Path

import typer

from mocapkit.cli.common import command
from mocapkit.cli.train import SEED, THREADS


@command(writes=True, reads=True)
def plan(
    task: str = typer.Option(..., "--task", help="gotosphere (one goal 4 m away, the episode "
                             "ends there) or gototargets (goals in [-8, 8]^2 m, one after "
                             "another)."),
    prior: Path = typer.Option(..., "--prior", help="A `train prior` run on the VAE's latents."),
    out: Path = typer.Option(..., "--out", "-o", help="Directory for the episodes, "
                             "metrics.json, plans.png and motion/; rerun to continue it."),
    lowlevel: Path = typer.Option(None, "--lowlevel", help="A `train lowlevel` run that tracks "
                                  "the plans in physics (default: the kinematic follower, "
                                  "which executes the decoded plans themselves)."),
    vae: Path = typer.Option(None, "--vae", help="The VAE that decodes (default: the encoder "
                             "of the prior's latents)."),
    episodes: int = typer.Option(10, "--episodes", min=1, help="Episodes (one goal each "
                                 "on gotosphere)."),
    episode_steps: int = typer.Option(1000, "--episode-steps", min=1, help="Control steps per "
                                      "episode (0.03 s each)."),
    preset: str = typer.Option(None, "--preset", help="cpu (the default: 64 candidates x 32 "
                               "latents, re-plan every 8 steps) or paper (1,024 x 64, every "
                               "4)."),
    candidates: int = typer.Option(None, "--candidates", min=1, help="Continuations sampled "
                                   "per re-plan."),
    horizon: int = typer.Option(None, "--horizon", min=1, help="Latents per continuation."),
    replan_every: int = typer.Option(None, "--replan-every", min=1, help="Control steps "
                                     "between re-plans."),
    logit_temperature: float = typer.Option(None, "--logit-temperature", min=0.0,
                                            help="The prior's mixture logits are divided by "
                                                 "this (default 9, the paper's text)."),
    std_scale: float = typer.Option(None, "--std-scale", min=0.0, help="The prior's component "
                                    "stds are multiplied by this (default 3)."),
    seed: int = SEED, threads: int = THREADS,
) -> None:
    """Steer the humanoid to goals with the latent prior as the only model: each re-plan
    samples continuations of the encoded recent motion from the prior, decodes them with the
    VAE into root paths, scores each by its best tolerance on the goal distance and executes
    the best (docs/planning.md). Finished episodes are kept: rerun the same command to go on.

    Example: mocapkit plan --task gotosphere --prior runs/prior --lowlevel runs/lowlevel
    --episodes 20 --out runs/plan
    """
    from mocapkit import threads as thread_rule
    from mocapkit.cli.common import console
    from mocapkit.pipelines.plan import PlanConfig, plan_stage
    from mocapkit.planning.planner import planner_preset

    thread_rule.apply(thread_rule.choose_threads(threads or 0, large_work=False))
    preset = preset or "cpu"
    planner = planner_preset(preset, candidates=candidates, horizon=horizon,
                             replan_every=replan_every, logit_temperature=logit_temperature,
                             std_scale=std_scale, seed=seed)
    config = PlanConfig(task=task, prior=str(prior), out=str(out),
                        vae=None if vae is None else str(vae),
                        lowlevel=None if lowlevel is None else str(lowlevel),
                        episodes=episodes, steps=episode_steps, preset=preset, planner=planner)

    def progress(index: int, result) -> None:
        reached = (f"goal at step {result.reached_at[0]}" if result.reached_at
                   else "goal not reached")
        console.print(f"episode {index}: {reached} ({result.seconds:.0f} s)", highlight=False)

    metrics = plan_stage(config, progress=progress)
    console.print(f"success within 500 steps {metrics['success_within_500']:.0%}, within "
                  f"1,000 {metrics['success_within_1000']:.0%} ({metrics['follower']} "
                  f"follower) -> {out}", highlight=False)
