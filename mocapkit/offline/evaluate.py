"""`evaluate`: what ``mocapkit d4rl eval`` does — a trained encoder + BC policy rolled out in the
real environment, per latent source, scored and written to ``RUN/eval.json``.

Latent sources: ``reenactment`` (AntMaze: rollout episode i starts in dataset episode i mod N's
own start state — the ant's stored qpos and qvel, its goal — and replays the encoder's latents
of that episode, step by step) and, with a prior run, ``prior`` (latents sampled
autoregressively from the prior over the policy's own latent history, each episode starting
from the same state and the first latent of the same dataset episode). Where a dataset records
no states (Kitchen's infos hold none) the first source is ``replayed_latents``: the latents
replayed from an ordinary reset. Every source runs the same episodes: episode i resets with seed
``seed + i``. The environment is rebuilt from the dataset's Minari env spec (its
``eval_env_spec`` when it has one), so the maze, reward type, tasks and time limit are the
data's.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Callable

from mocapkit.errors import InputError, UsageError
from mocapkit.fileio import write_json_atomic
from mocapkit.offline.envs import env_family
from mocapkit.offline.models import OfflineBC
from mocapkit.offline.rollout import (  # check_prior_for: re-exported for its callers
    STATE_INFOS,
    AntMazeStarts,
    PriorLatents,
    ReenactmentLatents,
    RolloutResult,
    check_prior_for,
    numpy_policy,
    rollout,
)
from mocapkit.offline.steps import OfflineSteps
from mocapkit.offline.training import open_offline
from mocapkit.shards.dataset import Dataset
from mocapkit.train.trainer import TrainedRun

EVAL_NAME = "eval.json"
SOURCES = ("reenactment", "replayed_latents", "prior")


def env_spec_of(dataset: Dataset) -> tuple[str, dict[str, Any]]:
    """(env id, gym.make keyword arguments) of an imported dataset's evaluation environment:
    Minari's ``eval_env_spec`` if recorded, else its ``env_spec`` (kwargs and time limit)."""
    metadata = dataset.manifest.config.get("minari_metadata", {})
    spec = metadata.get("eval_env_spec") or metadata.get("env_spec")
    if not isinstance(spec, dict) or "id" not in spec:
        raise InputError(dataset.root, "the imported Minari dataset records no environment spec "
                                       "to evaluate in")
    kwargs = dict(spec.get("kwargs") or {})
    if spec.get("max_episode_steps"):
        kwargs["max_episode_steps"] = int(spec["max_episode_steps"])
    return str(spec["id"]), kwargs


def evaluate(policy: TrainedRun, prior: TrainedRun | None = None, episodes: int = 10,
             seed: int = 0, data: str | Path | None = None, max_steps: int | None = None,
             temperature: float = 1.0, device: str = "cpu",
             progress: Callable[[str], None] | None = None) -> dict[str, Any]:
    """Roll the ``train bc`` run ``policy`` out ``episodes`` times per latent source and write
    ``RUN/eval.json`` (returned; the caller holds RUN's output lock): ``sources`` -> {source:
    `RolloutResult.to_json`} (``return_mean``, ``episodes``, ``success_rate`` (AntMaze) or
    ``completed_subtasks_mean`` (Kitchen), per-episode records) and the settings used.

    ``prior``: a prior trained on this policy's latents (checked, `check_prior_for`). ``data``:
    the offline dataset whose episodes are re-enacted (default: the one the policy was trained
    on, from RUN/config.json). ``max_steps`` caps episodes below the env's time limit;
    ``temperature`` scales the prior's sampling.
    """
    if episodes < 1:
        raise UsageError("--episodes must be at least 1")
    if not isinstance(policy.model, OfflineBC):
        raise UsageError(f"--policy {policy.run} is a {type(policy.config).kind} run, not a "
                         "train bc run")
    if prior is not None:
        check_prior_for(prior, policy)
    if data is None and policy.config.data is None:
        raise UsageError(f"{policy.run}: no dataset recorded in config.json; pass --data")
    dataset = open_offline(data if data is not None else policy.config.data)
    env_id, env_kwargs = env_spec_of(dataset)
    config = policy.model.config
    steps = OfflineSteps(dataset, history=1, future=config.future)
    if not len(steps):
        raise InputError(dataset.root, "no steps to re-enact")
    clips = [i for i, count in enumerate(steps.steps_per_clip) if count > 0]
    reenact = ReenactmentLatents(policy.model, steps, clips=clips, device=device)
    recorded = {spec.name for spec in dataset.features}
    start = (AntMazeStarts(steps, clips) if env_family(env_id) == "antmaze"
             and set(STATE_INFOS) <= recorded else None)
    sources: dict[str, Any] = {"reenactment" if start else "replayed_latents": reenact}
    if prior is not None:
        sources["prior"] = PriorLatents(prior.model, [reenact.latents[c][0] for c in clips],
                                        seed=seed, temperature=temperature, device=device)
    results: dict[str, RolloutResult] = {}
    policy_fn = numpy_policy(policy.model, device)
    for name, latents in sources.items():
        if progress:
            progress(name)
        results[name] = rollout(env_id, policy_fn, latents, episodes, seed=seed,
                                history=config.history, max_steps=max_steps,
                                env_kwargs=env_kwargs, start=start)
    report = {
        "policy_run": str(policy.run), "prior_run": None if prior is None else str(prior.run),
        "policy_checkpoint_sha256": policy.checkpoint_sha256,
        "prior_checkpoint_sha256": None if prior is None else prior.checkpoint_sha256,
        "data": str(dataset.root), "data_manifest_sha256": dataset.manifest_sha256,
        "env_id": env_id, "episodes": episodes, "seed": seed, "max_steps": max_steps,
        "temperature": temperature,
        "sources": {name: result.to_json() for name, result in results.items()},
    }
    write_json_atomic(policy.run / EVAL_NAME, report)
    return report

