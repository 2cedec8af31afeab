"""`mocapkit plan`: goal tasks solved by planning with the latent prior (App. F), no task
training. Episodes are written one at a time to OUT/episodes/ and kept: rerunning the command
continues with the episodes still missing. When all are there, OUT gets metrics.json,
plans.png (the first re-plan's candidates, the chosen plan and the path taken, in XY: the
paper's Fig. 13a) and motion/ (the executed motion as a `motion` dataset)."""

from __future__ import annotations

import dataclasses
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from mocapkit.bundle import data_summary
from mocapkit.envs.goal_tasks import goal_task
from mocapkit.errors import UsageError
from mocapkit.fileio import atomic_path, read_json, write_json_atomic
from mocapkit.kinematics import v2020
from mocapkit.outputs import install_staged_dir, make_staging_dir, writes
from mocapkit.pipelines.lowlevel_report import Episode, write_motion
from mocapkit.pipelines.representation import check_prior_of_vae, default_vae, open_dataset
from mocapkit.planning.episodes import EpisodeResult, run_episode
from mocapkit.planning.planner import LatentPlanner, Plan, PlannerConfig, max_root_speed
from mocapkit.plots.motion import _new_figure, _save
from mocapkit.runs import load_run, read_run_config

SUCCESS_WITHIN = (500, 1000)  # control steps


@dataclass
class PlanConfig:
    """One `mocapkit plan` job (the resolved form is OUT/config.json)."""

    task: str
    prior: str
    out: str
    vae: str | None = None  # default: the encoder of the prior's latents
    lowlevel: str | None = None  # None: the kinematic follower (the decoded plan itself)
    episodes: int = 20
    steps: int = 1000
    preset: str = "cpu"
    planner: PlannerConfig = dataclasses.field(default_factory=PlannerConfig)
    max_root_speed: float | None = None  # m/s; default: the VAE's training data's largest


def _episode_path(out: Path, index: int) -> Path:
    return out / "episodes" / f"episode-{index:03d}.npz"


@writes("config.out")
def plan_stage(config: PlanConfig, progress=None) -> dict[str, Any]:
    """Run the missing episodes of ``config`` and write OUT's results; returns metrics.json."""
    task = goal_task(config.task)
    out = Path(config.out)
    prior = load_run(config.prior, expect="prior", flag="--prior ")
    vae_path = config.vae or default_vae(config.prior, prior.config)
    vae = load_run(vae_path, expect="vae", flag="--vae ")
    check_prior_of_vae(prior, vae, config.prior, str(vae_path))
    speed = config.max_root_speed
    if speed is None:
        summary = data_summary(vae.run)
        if summary is not None:  # a bundled VAE: its data is not at hand
            speed = float(summary["max_root_speed"])
        else:
            data = read_run_config(vae.run, expect="vae", flag="--vae ").data
            dataset = open_dataset(data, "motion", "the VAE's --data")
            speed = max_root_speed([clip.arrays["qpos"] for clip in
                                    dataset.iter_clips(["qpos"], full_precision=True)],
                                   vae.config.model.dt)
    lowlevel = None
    if config.lowlevel is not None:
        lowlevel = load_run(config.lowlevel, expect="lowlevel", flag="--lowlevel ")
        if lowlevel.latent_size != vae.config.model.latent_dim:
            raise UsageError(f"--lowlevel {config.lowlevel} reads {lowlevel.latent_size}-d "
                             f"latents, --vae {vae_path} makes "
                             f"{vae.config.model.latent_dim}-d ones")
    resolved = dataclasses.replace(config, vae=str(vae.run), prior=str(prior.run),
                                   lowlevel=None if lowlevel is None else str(lowlevel.run),
                                   max_root_speed=speed, out=str(out.resolve()))
    _check_same_job(out, resolved)
    planner = LatentPlanner(vae.model, prior.model, config.planner, speed, vae.config.model.dt)
    for index in range(config.episodes):
        path = _episode_path(out, index)
        if path.exists():
            continue
        result = run_episode(planner, task, config.steps, seed=config.planner.seed * 100_003
                             + index, lowlevel=lowlevel)
        _save_episode(path, result)
        if progress is not None:
            progress(index, result)
    results = [_load_episode(_episode_path(out, i)) for i in range(config.episodes)]
    metrics = plan_metrics(results, config.task)
    metrics.update(follower="physics" if lowlevel is not None else "kinematic",
                   max_root_speed=speed)
    _plot_plans(results[:4], out / "plans.png")
    _write_motion(results, out / "motion")
    write_json_atomic(out / "metrics.json", metrics)
    return metrics


def _check_same_job(out: Path, config: PlanConfig) -> None:
    """Write OUT/config.json, or check a rerun is the same job (more episodes allowed)."""
    stored = dataclasses.asdict(config)
    path = out / "config.json"
    if path.exists():
        before = read_json(path)
        if {k: v for k, v in before.items() if k != "episodes"} != {
                k: v for k, v in stored.items() if k != "episodes"}:
            raise UsageError(f"--out {out} holds another plan job (its config.json differs): "
                             "choose a new --out")
    elif out.exists() and any(out.iterdir()):
        raise UsageError(f"--out {out} exists and is not a plan job: choose a new --out")
    out.mkdir(parents=True, exist_ok=True)
    write_json_atomic(path, stored)


def plan_metrics(results: list[EpisodeResult], task: str) -> dict[str, Any]:
    """Success within `SUCCESS_WITHIN` steps (the share of episodes whose first goal was
    reached by then), mean steps to it (of those that reached it), goals per episode."""
    first = [r.steps_to_first_goal() for r in results]
    reached = [s for s in first if s is not None]
    metrics: dict[str, Any] = {"task": task, "episodes": len(results)}
    for limit in SUCCESS_WITHIN:
        metrics[f"success_within_{limit}"] = float(np.mean([s is not None and s <= limit
                                                            for s in first]))
    metrics["mean_steps_to_goal"] = float(np.mean(reached)) if reached else None
    metrics["goals_per_episode"] = float(np.mean([len(r.reached_at) for r in results]))
    metrics["seconds_per_episode"] = float(np.mean([r.seconds for r in results]))
    return metrics


def _save_episode(path: Path, result: EpisodeResult) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    plan = result.first_plan
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as handle:
            np.savez(handle, neck_xy=result.neck_xy, qpos=result.qpos, goals=result.goals,
                     reached_at=np.asarray(result.reached_at, dtype=np.int64),
                     seconds=result.seconds, plan_paths=plan.paths, plan_best=plan.best,
                     plan_scores=plan.scores)


def _load_episode(path: Path) -> EpisodeResult:
    with np.load(path) as saved:
        plan = Plan(0, 0, np.zeros((0,)), saved["plan_paths"], np.zeros((0, v2020.NQ)),
                    saved["plan_scores"], int(saved["plan_best"]))
        return EpisodeResult(saved["neck_xy"], saved["qpos"], saved["goals"],
                             [int(s) for s in saved["reached_at"]], plan,
                             float(saved["seconds"]))


def _plot_plans(results: list[EpisodeResult], out: Path) -> None:
    figure = _new_figure(3.2 * len(results), 3.4)
    for index, (axes, result) in enumerate(zip(np.atleast_1d(figure.subplots(1, len(results))),
                                               results)):
        plan = result.first_plan
        for candidate in plan.paths:
            axes.plot(candidate[:, 0], candidate[:, 1], color="0.8", lw=0.5)
        best = plan.paths[plan.best]
        axes.plot(best[:, 0], best[:, 1], color="tab:blue", lw=1.5, label="first plan")
        axes.plot(result.neck_xy[:, 0], result.neck_xy[:, 1], color="black", lw=1.0,
                  label="path taken")
        for goal in result.goals:
            axes.add_patch(_circle(goal))
        axes.set_aspect("equal")
        axes.set_title(f"episode {index}: " + (f"goal at step {result.reached_at[0]}"
                                               if result.reached_at else "goal not reached"),
                       fontsize=8)
        if index == 0:
            axes.legend(fontsize=6, loc="lower left")
    _save(figure, out)


def _circle(goal: np.ndarray):
    from matplotlib.patches import Circle

    return Circle(tuple(goal), 0.5, color="tab:red", alpha=0.4)


def _write_motion(results: list[EpisodeResult], out: Path) -> None:
    """OUT/motion, replaced whole: every episode's executed qpos."""
    staging = make_staging_dir(out)
    write_motion([Episode(f"plan_{index:03d}", result.qpos, v2020.CONTROL_TIMESTEP)
                  for index, result in enumerate(results)], staging, {"planned": True},
                 {"plan": True})
    if out.exists():
        shutil.rmtree(out)
    install_staged_dir(staging, out)
