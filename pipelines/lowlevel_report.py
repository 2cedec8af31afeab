"""`mocapkit lowlevel-report`: what a trained low-level controller does in physics.

- **Tracking, per clip** (`rollout.evaluate_tracking`): reward per step over the frames played
  and over the full lengths, completion, time to the first termination, MPJPE.
- **A filmstrip** of the simulated humanoid (blue) over its reference (grey) from the first
  frame of each clip, both in the reference's heading frame, so drift shows.
- **Random walks** (the paper's Fig. 9): episodes from a standing start (the first frame of a
  walking clip where --data has one, held still) driven by latents drawn
  uniformly in (-1, 1)^d at every step, and, with a prior, by latents it samples; the XY
  offset input is 0 (paper C.3) and nothing terminates them but a fall (root below
  `FALL_HEIGHT`).
- **Controllability** (Fig. 11): for random latent pairs, the cosine similarity of the latents
  against that of the actions they produce (each action less the mean action over all the
  latents drawn, so the shared pose-holding part does not make every pair look alike), in a
  standing state and mid-stride.
- **Decoded references** (the paper's second and third tracking figures), with the VAE: the
  same tracking of each clip's motion encoded and decoded by the VAE (``vae_decoded``) and,
  with a prior too, of the prior's continuations of each clip's first `CONTEXT_FRAMES` frames
  decoded by the VAE (``prior_sampled``; the paper: 0.78 reward per step), the controller
  reading the latents that made each reference.
- The simulated episodes as a `motion` dataset (HDF5 + MCAP: viewable in Foxglove).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from mocapkit.clip import Clip
from mocapkit.envs.tracking import TrackingEnv
from mocapkit.fileio import write_json_atomic
from mocapkit.kinematics import motion_arrays, v2020
from mocapkit.plots.motion import MotionView, _new_figure, _save, draw_filmstrip
from mocapkit.rl.policy import LowLevelPolicy
from mocapkit.rl.rollout import evaluate_tracking, observation_vector
from mocapkit.shards.writer import DatasetWriter

FALL_HEIGHT = 0.6
"""Root height (m) below which a random walk counts as a fall and ends."""
WALK_SECONDS = 10.0
FILMSTRIP_SECONDS = 6.0
CONTEXT_FRAMES = 32
"""Frames of each clip the prior continues for the ``prior_sampled`` references."""


@dataclasses.dataclass(frozen=True)
class Episode:
    """A simulated episode: qpos (T, 63) of the humanoid at dt; ``label``."""

    label: str
    qpos: np.ndarray
    dt: float


def _actor(policy: LowLevelPolicy):
    return lambda vectors: policy.model(vectors.to(policy.device)).mean


def view_of(label: str, qpos: np.ndarray, dt: float) -> MotionView:
    """The `MotionView` of simulated qpos (T, 63) at dt s."""
    model, index = v2020.shared_model()
    kinematics = motion_arrays.body_kinematics(model, qpos)
    return MotionView(label, qpos[:, :3], qpos[:, 3:7],
                      kinematics.xpos[:, index.tracked_bodies], dt)


def track_clip_start(policy: LowLevelPolicy, clips: Sequence[Clip],
                     latents: Sequence[np.ndarray], seconds: float) -> list[Episode]:
    """One episode per clip from its first frame, acting with the policy's mean until it
    terminates, the clip ends or ``seconds`` pass; the simulated qpos."""
    config = dataclasses.replace(policy.config.eval_env_config(), time_limit=seconds)
    env = TrackingEnv(clips, len(clips), config, latents=latents)
    observations = env.reset_at(np.arange(len(clips)), np.zeros(len(clips), np.int64))
    trajectory = [env.physics.state.qpos.copy()]
    running = np.ones(len(clips), dtype=bool)
    lengths = np.full(len(clips), int(round(seconds / env.control_timestep)))
    actor = _actor(policy)
    with torch.no_grad():
        while running.any():
            vector = torch.from_numpy(observation_vector(observations, policy.layout))
            actions = actor(vector).clamp(-1.0, 1.0).cpu().numpy().astype(np.float64)
            before = env.physics.state.qpos.copy()
            observations, _, terminated, truncated, _ = env.step(actions)
            ended = running & (terminated | truncated)
            state = env.physics.state.qpos.copy()
            state[ended] = before[ended]  # a finished humanoid was reset: keep its last pose
            trajectory.append(state)
            lengths[ended] = len(trajectory) - 1
            running &= ~ended
    qpos = np.stack(trajectory, axis=1)  # (N, T, 63)
    return [Episode(clip.clip_id, qpos[k, :lengths[k] + 1], env.control_timestep)
            for k, clip in enumerate(clips)]


def latent_walks(policy: LowLevelPolicy, clip: Clip, latent: np.ndarray, episodes: int,
                 seconds: float, seed: int, latents_of=None) -> list[Episode]:
    """``episodes`` walks from the first frame of ``clip`` held still (zero velocities), each
    step's latent from ``latents_of(step, count, generator)`` (default: uniform in (-1, 1)),
    the XY offset 0; a walk ends at a fall (root below `FALL_HEIGHT`) or after ``seconds``."""
    config = dataclasses.replace(policy.config.env_config(), termination_threshold=1e9,
                                 time_limit=None)
    standing = dataclasses.replace(clip, arrays={
        **clip.arrays, **{name: np.zeros_like(clip.arrays[name]) for name in
                          ("velocity", "angular_velocity", "joints_velocity")}})
    env = TrackingEnv([standing], episodes, config, latents=[latent])
    observations = env.reset_at(np.zeros(episodes, np.int64), np.zeros(episodes, np.int64))
    generator = torch.Generator().manual_seed(seed)
    dimension = policy.latent_size
    if latents_of is None:
        def latents_of(step, count, generator):
            return 2.0 * torch.rand(count, dimension, generator=generator) - 1.0
    steps = min(int(round(seconds / env.control_timestep)), standing.num_frames - 2)
    trajectory, alive = [env.physics.state.qpos.copy()], np.ones(episodes, dtype=bool)
    lengths = np.full(episodes, steps)
    for step in range(steps):
        observations["reference_xy_offset"] = np.zeros_like(observations["reference_xy_offset"])
        actions = policy.act(observations, latents_of(step, episodes, generator))
        observations, *_ = env.step(actions.clamp(-1.0, 1.0).cpu().numpy().astype(np.float64))
        qpos = env.physics.state.qpos.copy()
        qpos[~alive] = trajectory[-1][~alive]
        trajectory.append(qpos)
        fallen = alive & (qpos[:, 2] < FALL_HEIGHT)
        lengths[fallen] = step + 1
        alive &= ~fallen
    qpos = np.stack(trajectory, axis=1)
    return [Episode(f"walk_{k:02d}", qpos[k, :lengths[k] + 1], env.control_timestep)
            for k in range(episodes)]


def controllability(policy: LowLevelPolicy, clip: Clip, latent: np.ndarray, frame: int,
                    pairs: int, seed: int) -> dict[str, np.ndarray]:
    """Cosine similarities (pairs,) of random latent pairs and of the actions (less their
    mean) they produce in the reference state of ``clip``'s ``frame``."""
    env = TrackingEnv([clip], 2 * pairs, policy.config.env_config(), latents=[latent])
    observations = env.reset_at(np.zeros(2 * pairs, np.int64), np.full(2 * pairs, frame))
    observations["reference_xy_offset"] = np.zeros_like(observations["reference_xy_offset"])
    generator = torch.Generator().manual_seed(seed)
    latents = 2.0 * torch.rand(2 * pairs, policy.latent_size, generator=generator) - 1.0
    actions = policy.act(observations, latents).cpu()
    actions = actions - actions.mean(0, keepdim=True)

    def cosine(x: torch.Tensor) -> np.ndarray:
        first, second = x[:pairs], x[pairs:]
        return torch.nn.functional.cosine_similarity(first, second, dim=-1).numpy()

    return {"latent_cosine": cosine(latents), "action_cosine": cosine(actions)}


def _path_figure(walks: dict[str, list[Episode]], out: Path) -> Path:
    figure = _new_figure(5.5 * len(walks), 5.0)
    for axes, (title, episodes) in zip(np.atleast_1d(figure.subplots(1, len(walks))),
                                       walks.items()):
        for episode in episodes:
            xy = episode.qpos[:, :2] - episode.qpos[0, :2]
            line, = axes.plot(xy[:, 0], xy[:, 1], linewidth=1.2)
            if episode.qpos[-1, 2] < FALL_HEIGHT:
                axes.plot(xy[-1, 0], xy[-1, 1], "x", color=line.get_color())
        axes.plot(0, 0, "ko", markersize=4)
        axes.set_aspect("equal", adjustable="datalim")
        axes.set_title(f"{title}: {len(episodes)} walks (x: a fall)", fontsize=9)
        axes.set_xlabel("x (m)")
        axes.set_ylabel("y (m)")
        axes.grid(alpha=0.3)
    return _save(figure, out)


def _controllability_figure(figures: dict[str, dict[str, np.ndarray]], out: Path) -> Path:
    figure = _new_figure(4.5 * len(figures), 4.2)
    for axes, (state, values) in zip(np.atleast_1d(figure.subplots(1, len(figures))),
                                     figures.items()):
        axes.scatter(values["latent_cosine"], values["action_cosine"], s=6, alpha=0.6)
        r = float(np.corrcoef(values["latent_cosine"], values["action_cosine"])[0, 1])
        axes.set_title(f"{state}: correlation {r:.2f}", fontsize=9)
        axes.set_xlabel("cosine similarity of the latents")
        axes.set_ylabel("cosine similarity of the actions")
        axes.grid(alpha=0.3)
    return _save(figure, out)


def _filmstrip_figure(episodes: list[Episode], clips: Sequence[Clip], out: Path,
                      frames: int = 8) -> Path:
    figure = _new_figure(1.6 * frames, 2.9 * len(episodes))
    rows = figure.subfigures(len(episodes), 1) if len(episodes) > 1 else [figure]
    for row, episode, clip in zip(rows, episodes, clips):
        simulated = view_of(episode.label, episode.qpos, episode.dt)
        count = len(episode.qpos)
        reference = MotionView.of_arrays("reference", {k: v[:count] for k, v in
                                                       clip.arrays.items()}, clip.dt)
        row.suptitle(f"{episode.label}: simulated (blue) over the reference (grey), "
                     f"{(count - 1) * episode.dt:.1f} s", fontsize=9)
        draw_filmstrip(row.subplots(1, frames), simulated, reference=reference)
    return _save(figure, out)


def write_motion(episodes: Sequence[Episode], out: Path, source: dict[str, Any],
                 config: dict[str, Any]) -> None:
    """The ``motion`` dataset ``out`` of ``episodes`` (a clip each, its label the clip id,
    those under two frames left out), each clip's provenance ``source``."""
    model, _ = v2020.shared_model()
    with DatasetWriter(out, "motion", motion_arrays.MOTION_ARRAYS, config=config) as writer:
        for episode in episodes:
            if len(episode.qpos) < 2:
                continue
            arrays = motion_arrays.motion_arrays(episode.qpos, episode.dt, model)
            writer.add(Clip(clip_id=episode.label, dt=episode.dt, arrays=arrays,
                            source=source, report={}, license="", citation=""))


def reference_of(clip_id: str, qpos: np.ndarray, dt: float) -> Clip:
    """A tracking reference (every motion array) of (T, 63) qpos."""
    model, _ = v2020.shared_model()
    return Clip(clip_id, dt, motion_arrays.motion_arrays(qpos, dt, model))


def decoded_references(vae, clips: Sequence[Clip], latents: Sequence[np.ndarray],
                       features: Sequence[np.ndarray], prior=None, seconds: float = 10.0,
                       seed: int = 0) -> dict[str, tuple[list[Clip], list[np.ndarray]]]:
    """Tracking references made by the VAE (``vae_decoded``: each clip's ``latents`` (T, d),
    its encoding by ``vae``, decoded from its first pose) and, with ``prior``, by the prior
    (``prior_sampled``: ``seconds`` continuing each clip's first `CONTEXT_FRAMES` frames of
    ``features`` (T, 66) `vae_features`, decoded with the context), each with the latents
    (T, d) that made it."""
    from mocapkit.models.continuation import continue_latents, decode_motion

    made: dict[str, tuple[list[Clip], list[np.ndarray]]] = {"vae_decoded": ([], [])}
    if prior is not None:
        made["prior_sampled"] = ([], [])
    for clip, clip_latents, clip_features in zip(clips, latents, features):
        first = np.concatenate([clip.arrays[k][0] for k in ("position", "quaternion",
                                                             "joints")])
        references = [("vae_decoded", torch.as_tensor(clip_latents)[None])]
        if prior is not None:
            context = clip_features[:CONTEXT_FRAMES]
            steps = int(round(seconds / clip.dt))
            references.append(("prior_sampled", continue_latents(
                vae.model, prior.model, context, steps, 1, seed=seed)))
        for kind, made_latents in references:
            qpos = decode_motion(vae.model, made_latents, first)[0]
            made[kind][0].append(reference_of(f"{clip.clip_id}_{kind}", qpos, clip.dt))
            made[kind][1].append(made_latents[0].cpu().numpy().astype(np.float32))
    return made


def _summary(values: np.ndarray) -> dict[str, float]:
    return {"mean": float(np.mean(values)), "min": float(np.min(values)),
            "max": float(np.max(values))}


def lowlevel_report(policy: LowLevelPolicy, clips: Sequence[Clip],
                    latents: Sequence[np.ndarray], out: str | Path, *, prior=None, vae=None,
                    features: Sequence[np.ndarray] | None = None,
                    episodes_per_clip: int = 8, seconds: float = 10.0, walks: int = 10,
                    pairs: int = 256, seed: int = 0) -> dict[str, Any]:
    """Write ``out``/report.json, tracking.png (filmstrips), walks.png, controllability.png and
    the simulated ``motion`` dataset ``out``/motion; returns report.json's content. With the
    ``vae`` (a loaded run) and each clip's ``features``, also the tracking of decoded
    references (`decoded_references`, with ``prior`` too)."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    env_config = policy.config.eval_env_config()
    actor = _actor(policy)
    per_clip = {clip.clip_id: evaluate_tracking(actor, [clip], [latent], env_config,
                                                policy.layout, episodes_per_clip, seconds,
                                                seed=seed)
                for clip, latent in zip(clips, latents)}
    tracked = track_clip_start(policy, clips, latents, FILMSTRIP_SECONDS)
    _filmstrip_figure(tracked, clips, out / "tracking.png")
    # walks start from, and controllability looks at, a walking clip where there is one
    k = next((i for i, clip in enumerate(clips) if "walk" in clip.clip_id.lower()), 0)
    walk, walk_latent = clips[k], latents[k]
    walked = {"uniform latents": latent_walks(policy, walk, walk_latent, walks, WALK_SECONDS,
                                              seed)}
    if prior is not None:
        walked["prior samples"] = latent_walks(policy, walk, walk_latent, walks, WALK_SECONDS,
                                               seed, latents_of=_prior_latents(prior,
                                                                               walk_latent))
    _path_figure(walked, out / "walks.png")
    middle = walk.num_frames // 2
    states = {"standing": controllability(policy, walk, walk_latent, 0, pairs, seed),
              f"{walk.clip_id} at {middle * walk.dt:.1f} s":
                  controllability(policy, walk, walk_latent, middle, pairs, seed)}
    _controllability_figure(states, out / "controllability.png")
    episodes = [dataclasses.replace(e, label=f"{e.label}_tracked") for e in tracked] + [
        dataclasses.replace(e, label=f"{kind.split()[0]}_{e.label}")
        for kind, group in walked.items() for e in group]
    write_motion(episodes, out / "motion", {"simulated": True}, {"lowlevel_report": True})
    report = {
        "per_clip": per_clip,
        "decoded_references": {} if vae is None or features is None else {
            kind: evaluate_tracking(actor, made, made_latents, env_config, policy.layout,
                                    episodes_per_clip * len(made), seconds, seed=seed)
            for kind, (made, made_latents) in decoded_references(
                vae, clips, latents, features, prior, seconds, seed).items()},
        "random_walks": {kind: {
            "episodes": len(group),
            "fall_rate": float(np.mean([e.qpos[-1, 2] < FALL_HEIGHT for e in group])),
            "seconds": _summary(np.array([(len(e.qpos) - 1) * e.dt for e in group])),
            "distance_m": _summary(np.array([np.linalg.norm(e.qpos[-1, :2] - e.qpos[0, :2])
                                             for e in group]))}
            for kind, group in walked.items()},
        "controllability": {state: {"correlation": float(np.corrcoef(
            values["latent_cosine"], values["action_cosine"])[0, 1]), "pairs": pairs}
            for state, values in states.items()},
        "files": ["tracking.png", "walks.png", "controllability.png", "motion/"],
    }
    write_json_atomic(out / "report.json", report)
    return report


def _prior_latents(prior, context: np.ndarray):
    """latents_of for `latent_walks`: the prior continues the clip's first latent, one step at a
    time, independently per walk."""
    state: dict[str, torch.Tensor] = {}

    def latents_of(step: int, count: int, generator: torch.Generator) -> torch.Tensor:
        if "frames" not in state:
            state["frames"] = torch.as_tensor(context[:1], dtype=torch.float32)[None].repeat(
                count, 1, 1)
        nxt = prior.model.generate(state["frames"], 1, generator=generator)
        state["frames"] = torch.cat([state["frames"], nxt], dim=1)
        return nxt[:, 0]
    return latents_of
