"""The high-level stage: a frozen low level (a ``train bc`` run; for the humanoid transfer tasks
a ``train lowlevel`` run), optionally a prior trained on its latents -> a high-level policy run
(`mocapkit train highlevel`).

``train_highlevel_stage(config, lowlevel, prior, out)`` loads both runs (`load_run`), checks
that the prior models this low level's latents (`check_prior_for`: the prior's checkpoints
record the encoder checkpoint's sha256, else `ProvenanceError`), resolves the task's
environment and dimensions from the low level (`resolve_highlevel_config`) and trains
(`mocapkit.highlevel.trainer.fit_highlevel`). Checkpoints record the low level's checkpoint
(as the encoder), its dataset's manifest and the prior's checkpoint; a resume with other
inputs is refused. `train_highlevel_runs` trains several such runs, one after another or
``workers`` processes at once (the train_highlevel stage of `mocapkit run`).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any, Sequence

from mocapkit import provenance
from mocapkit.errors import ProvenanceError, UsageError
from mocapkit.fileio import is_occupied, write_json_atomic
from mocapkit.highlevel.config import HighLevelTrainConfig, resolve_highlevel_config
from mocapkit.highlevel.evaluation import evaluate
from mocapkit.highlevel.tasks import antmaze_map, task_family
from mocapkit.highlevel.trainer import HighLevelData, build_integration, build_task, fit_highlevel
from mocapkit.interrupts import raise_if_pending
from mocapkit.kinematics import v2020
from mocapkit.offline.evaluate import check_prior_for
from mocapkit.outputs import install_staged_dir, make_staging_dir, writes
from mocapkit.pipelines.lowlevel_report import Episode, view_of, write_motion
from mocapkit.pipelines.representation import input_path
from mocapkit.plots.antmaze import plot_maze_paths
from mocapkit.plots.motion import plot_filmstrip, plot_task_paths
from mocapkit.runs import SHIPPED, load_run
from mocapkit.train.distributed import DistContext, resolve_device
from mocapkit.train.trainer import train
from mocapkit.workers import Worker, stop, wait_any


@writes("out")
def train_highlevel_stage(config: HighLevelTrainConfig, lowlevel: str | Path | None,
                          prior: str | Path | None, out: str | Path, resume: bool = False, *,
                          ctx: DistContext | None = None) -> dict[str, Any]:
    """Train the high-level policy of ``config`` over the ``train bc`` run ``lowlevel`` with
    the ``train prior`` run ``prior`` (needed by every integration but ``none``) into the run
    ``out``. With ``resume``, missing paths come from the run's config. Returns the
    metrics."""
    humanoid = task_family(config.task) == "humanoid"
    kind = "lowlevel" if humanoid else "bc"
    lowlevel_path = input_path(lowlevel, config.lowlevel if resume else None,
                               f"--lowlevel is required (a train {kind} run: the frozen low "
                               "level)")
    prior_path = input_path(prior, config.prior if resume else None)
    if config.integration != "none" and prior_path is None:
        raise UsageError(f"--integration {config.integration} needs --prior RUN (a train prior "
                         "run on the low level's latents)")
    low = load_run(lowlevel_path, expect=kind, flag="--lowlevel ")
    prior_run = None if prior_path is None else load_run(prior_path, expect="prior",
                                                         flag="--prior ")
    if prior_run is not None:
        (check_prior_of_lowlevel if humanoid else check_prior_for)(prior_run, low)
    def recorded(path: Path, trained: Any) -> str:  # shipped stays shipped: portable
        return SHIPPED if str(path) == SHIPPED else str(trained.run)

    config = dataclasses.replace(resolve_highlevel_config(config, low),
                                 lowlevel=recorded(lowlevel_path, low),
                                 prior=None if prior_run is None else recorded(prior_path,
                                                                               prior_run))
    record = {provenance.ENCODER_CHECKPOINT: low.checkpoint_sha256,
              provenance.DATA_MANIFEST: low.provenance.get(provenance.DATA_MANIFEST, "")}
    if prior_run is not None:
        record[provenance.PRIOR_CHECKPOINT] = prior_run.checkpoint_sha256
    data = HighLevelData(low if humanoid else low.model,
                         None if prior_run is None else prior_run.model, record)
    build_integration(config, data.prior, config.envs)  # settings the prior cannot take
    return train(fit_highlevel, config, data, out, resume=resume, ctx=ctx)


def check_prior_of_lowlevel(prior: Any, lowlevel: Any) -> None:
    """A humanoid task's prior must model the VAE latents the ``train lowlevel`` run was
    trained on: both record that VAE's checkpoint (`ProvenanceError` otherwise)."""
    vae = lowlevel.provenance.get(provenance.ENCODER_CHECKPOINT)
    if not vae:
        raise ProvenanceError(f"--lowlevel {lowlevel.run} records no VAE checkpoint: cannot "
                              f"tell whether prior {prior.run} models its latents")
    provenance.check(prior.provenance, {provenance.ENCODER_CHECKPOINT: vae},
                     f"prior {prior.run}", f"low level {lowlevel.run}'s latents")
    if prior.model.config.latent_dim != lowlevel.latent_size:
        raise ProvenanceError(f"prior {prior.run} models {prior.model.config.latent_dim}-d "
                              f"latents, low level {lowlevel.run} takes {lowlevel.latent_size}")


WORKER_STOP_S = 1.0
"""Seconds stopped workers have to end by themselves (so that the command ends within 2 s)."""
HighLevelJob = tuple[HighLevelTrainConfig, Path, "Path | None", Path, bool]
"""One run of `train_highlevel_runs`: (config, low level, prior, out, resume)."""


def train_highlevel_runs(jobs: Sequence[HighLevelJob], workers: int = 1) -> None:
    """`train_highlevel_stage` for each of ``jobs``: in this process one after another, or,
    with ``workers`` > 1, each in a spawned process of its own (`mocapkit.workers`, handling
    signals as a command does), that many at once (progress as lines; a run's numbers do not
    depend on ``workers``). The first failure is raised here after the other runs are stopped;
    stopped runs (and all of them on an interrupt) end as an interrupted command does, so a
    re-run continues them from their latest checkpoint."""
    if workers <= 1 or len(jobs) <= 1:
        for job in jobs:
            train_highlevel_stage(*job)
        return
    raise_if_pending()  # and from here a signal interrupts the waiting at once
    waiting, running = list(jobs), []
    try:
        while waiting or running:
            while waiting and len(running) < workers:
                job = waiting.pop(0)
                running.append(Worker(train_highlevel_stage, job, signals="command",
                                      name=f"the train_highlevel worker for {job[3]}"))
            wait_any(running)
            for worker in [worker for worker in running if not worker.is_alive()]:
                running.remove(worker)
                error = worker.error()
                if error is not None:
                    raise error
    finally:  # stop the others: SIGTERM, then SIGKILL for any still running after 1 s
        stop([worker.process for worker in running], WORKER_STOP_S)


ROLLOUT_JSON = "eval.json"
ROLLOUT_PATHS = "paths.png"


@writes("out")
def rollout_highlevel(run: str | Path, episodes: int, out: str | Path, *,
                      max_steps: int | None = None, device: str = "auto") -> dict[str, Any]:
    """Roll the finished ``train highlevel`` run ``run`` out ``episodes`` times with its
    deterministic policy (episode i resets with seed i, as its evaluations) into the new folder
    ``out``: ``eval.json`` (the figures and a record per episode) and, on AntMaze,
    ``paths.png`` (the ant's XY paths over the maze). Returns eval.json's content."""
    out = Path(out)
    if is_occupied(out):
        raise UsageError(f"--out {out} exists and is not empty: choose another --out")
    if episodes < 1:
        raise UsageError("--episodes must be at least 1")
    torch_device = resolve_device(device)
    high = load_run(run, torch_device, expect="highlevel", flag="RUN ")
    config = dataclasses.replace(high.config, eval_episodes=episodes,
                                 max_episode_steps=max_steps or high.config.max_episode_steps)
    humanoid = task_family(config.task) == "humanoid"
    low = load_run(config.lowlevel, torch_device, expect="lowlevel" if humanoid else "bc",
                   flag="the run's low level ")
    prior = None if config.prior is None else load_run(config.prior, torch_device,
                                                       expect="prior", flag="the run's prior ")
    data = HighLevelData(low if humanoid else low.model, None if prior is None else prior.model)
    learner = high.model.to(torch_device)
    task = build_task(config, data, min(config.eval_envs, episodes), torch_device)
    if humanoid:
        task.record_motion = True  # the episodes' motion, for motion/ and the pictures
    records: list[dict[str, Any]] = []
    try:
        figures = evaluate(config, task, learner,
                           lambda envs: build_integration(config, data.prior, envs, True),
                           torch_device, records)
    finally:
        task.close()
    staging = make_staging_dir(out)  # the folder appears complete or not at all
    report = {"run": str(high.run), "checkpoint_sha256": high.checkpoint_sha256,
              "task": config.task, "integration": config.integration, "episodes": episodes,
              "max_steps": config.max_episode_steps, **figures,
              "per_episode": [{k: v for k, v in r.items() if k not in MOTION_ENTRIES}
                              for r in records]}
    if config.task.startswith("antmaze"):
        records.sort(key=lambda r: r["episode"])
        maze_map = antmaze_map(config.env_id, config.env_kwargs)
        plot_maze_paths(maze_map, [r["xy"] for r in records], [r["goal"] for r in records],
                        staging / ROLLOUT_PATHS, eval_map=maze_map,
                        title=f"{high.run.name}: {config.integration}, {episodes} episodes, "
                              f"success {figures['success_rate']:.0%}")
        report["paths"] = str(out / ROLLOUT_PATHS)
    if humanoid:
        report.update(_humanoid_pictures(records, staging, out, config, high.run.name))
    write_json_atomic(staging / ROLLOUT_JSON, report)
    install_staged_dir(staging, out)
    return report


MOTION_ENTRIES = ("xy", "goal", "goals", "qpos")
"""Per-episode record entries kept out of eval.json (arrays: the pictures and motion have them)."""
ROLLOUT_MOTION, ROLLOUT_FILMSTRIP = "motion", "filmstrip.png"


def _humanoid_pictures(records: list[dict[str, Any]], staging: Path, out: Path,
                       config: HighLevelTrainConfig, name: str) -> dict[str, str]:
    """A humanoid task's rollout outputs in ``staging``: the episodes as a ``motion`` dataset
    (HDF5 and MCAP shards), a filmstrip of the first episode and the paths with the goals."""
    records.sort(key=lambda r: r["episode"])
    dt = v2020.CONTROL_TIMESTEP
    episodes = [Episode(f"episode_{r['episode']:03d}", r["qpos"], dt) for r in records]
    write_motion(episodes, staging / ROLLOUT_MOTION,
                 {"kind": "highlevel rollout", "task": config.task, "run": name},
                 {"task": config.task, "integration": config.integration})
    plot_filmstrip(view_of(episodes[0].label, episodes[0].qpos, dt),
                   staging / ROLLOUT_FILMSTRIP)
    plot_task_paths([r["xy"] for r in records], [r["goals"] for r in records],
                    staging / ROLLOUT_PATHS, title=f"{name}: {config.task}, "
                    f"{config.integration}, {len(records)} episodes")
    return {"motion": str(out / ROLLOUT_MOTION), "filmstrip": str(out / ROLLOUT_FILMSTRIP),
            "paths": str(out / ROLLOUT_PATHS)}
