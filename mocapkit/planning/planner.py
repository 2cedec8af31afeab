"""Planning with the latent prior (paper App. F, Algorithm 1): random shooting in latent space,
no physics in the rollouts, no task training.

Each re-plan, at frame t of an episode:
1. the last ``history`` frames of the motion so far are encoded with the VAE (at the start, the
   start pose repeated);
2. the context is the ``context`` latents ending at frame a = t - ``plan_offset``: the latents
   of the last frames see less of the future than in training (the encoder looks ten frames
   ahead), so the plan starts a few frames back; ``candidates`` continuations of ``horizon``
   latents are sampled from the prior (logits divided by ``logit_temperature``, component stds
   times ``std_scale``; `LatentPrior.generate` with its key/value cache);
3. context and continuations are decoded together by the VAE, and the decoded root velocities
   (speed capped at ``max_root_speed``) integrated into world XY paths from frame a's real
   pose, then moved so that each passes through the humanoid's root at frame t;
4. each candidate scores the best over its frames of dm_control's ``rewards.tolerance`` on the
   goal distance (bounds (0, 0), ``margin`` m, reciprocal sigmoid) (`score_paths`);
5. the best plan is executed (`Plan.latent_for`, `Plan.xy_for`): at step s after the re-plan the
   low level gets the plan's latent of frame t + s + k (k: its latent offset) and, as its XY
   offset input, the planned root XY of frame t + s minus the humanoid's (the paper's
   ``supply_deltas``);
6. every ``replan_every`` steps it re-plans.

The paper's text gives 9 for the logit temperature; its released code divides the logits by 3.
The default is the text's 9.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from dm_control.utils import rewards

from mocapkit.checks import above, at_least, check_fields
from mocapkit.errors import UsageError
from mocapkit.kinematics.vae_features import (
    FEATURE_SLICES,
    integrate_root,
    start_pose,
    vae_features,
)
from mocapkit.models.prior import LatentPrior
from mocapkit.models.vae import MotionVAE


@dataclass
class PlannerConfig:
    """`LatentPlanner` settings (defaults: the ``cpu`` preset, `PLANNER_PRESETS`)."""

    candidates: int = 64  # continuations sampled per re-plan
    horizon: int = 32  # latents per continuation
    replan_every: int = 8  # control steps between re-plans
    history: int = 32  # frames of past motion encoded
    context: int = 1  # latents the prior is conditioned on (the paper's config)
    plan_offset: int = 6  # the plan starts this many frames before now
    logit_temperature: float = 9.0  # mixture logits are divided by this
    std_scale: float = 3.0  # component standard deviations are multiplied by this
    margin: float = 3.0  # m, the tolerance's margin on the goal distance
    seed: int = 0

    def __post_init__(self) -> None:
        check_fields(self, candidates=at_least(1), horizon=at_least(1),
                     replan_every=at_least(1), history=at_least(1), context=at_least(1),
                     plan_offset=at_least(0), logit_temperature=above(0.0),
                     std_scale=above(0.0), margin=above(0.0))
        if self.context > self.history - self.plan_offset:
            raise UsageError(f"--context {self.context} needs at least that many encoded frames "
                             f"before the plan offset ({self.history} - {self.plan_offset})")

    def check_executable(self, latent_offset: int) -> None:
        """UsageError unless every step between re-plans has a planned latent."""
        need = self.replan_every - 1 + self.plan_offset + latent_offset
        if need >= self.horizon:
            raise UsageError(f"--horizon {self.horizon} is too short: re-planning every "
                             f"{self.replan_every} steps from offset {self.plan_offset} with a "
                             f"latent offset of {latent_offset} needs {need + 1} latents")


PLANNER_PRESETS: dict[str, dict[str, Any]] = {
    "cpu": {},
    "paper": {"candidates": 1024, "horizon": 64, "replan_every": 4},
}
"""`mocapkit plan --preset NAME`: the settings that differ from `PlannerConfig`'s defaults.
``paper``: App. F's 1,024 candidates x 64 latents, re-planning every 4 steps; ``cpu``: 64 x 32,
every 8."""


def planner_preset(name: str, **overrides: Any) -> PlannerConfig:
    if name not in PLANNER_PRESETS:
        raise UsageError(f"--preset {name!r}: must be one of {', '.join(PLANNER_PRESETS)}")
    settings = {**PLANNER_PRESETS[name], **{k: v for k, v in overrides.items() if v is not None}}
    return dataclasses.replace(PlannerConfig(), **settings)


def tolerance_scores(distances: np.ndarray, margin: float) -> np.ndarray:
    """dm_control's ``rewards.tolerance(d, bounds=(0, 0), margin, sigmoid="reciprocal")``
    of distances (...,) m: 1 at the goal, 0.1 at ``margin``."""
    return rewards.tolerance(distances, bounds=(0.0, 0.0), margin=margin, sigmoid="reciprocal")


def score_paths(paths: np.ndarray, goal: np.ndarray, margin: float) -> np.ndarray:
    """(C,) scores of C candidate XY paths (C, T, 2) m toward ``goal`` (2,): the best over each
    path's frames of `tolerance_scores` on its distance to the goal (not its last frame's)."""
    distances = np.linalg.norm(paths - np.asarray(goal)[None, None], axis=-1)
    return tolerance_scores(distances, margin).max(axis=1)


@dataclass
class Plan:
    """One re-plan's outcome, at frame ``now`` of the episode.

    ``latents`` (C, horizon, D): every candidate's continuation, in (-1, 1);
    ``paths`` (C, horizon + 1, 2) m: their root XY from frame a = now - plan_offset on
    (index 0 is frame a); ``qpos`` (horizon + 1, 63): the chosen plan's decoded motion over the
    same frames; ``scores`` (C,); ``best`` the chosen candidate."""

    now: int
    plan_offset: int
    latents: np.ndarray
    paths: np.ndarray
    qpos: np.ndarray
    scores: np.ndarray
    best: int

    def latent_for(self, step: int, latent_offset: int) -> np.ndarray:
        """(D,) the chosen plan's latent of frame now + ``step`` + ``latent_offset``."""
        return self.latents[self.best, step + self.plan_offset + latent_offset - 1]

    def xy_for(self, step: int) -> np.ndarray:
        """(2,) m: the chosen plan's root XY at frame now + ``step``."""
        return self.paths[self.best, step + self.plan_offset]

    def qpos_for(self, step: int) -> np.ndarray:
        """(63,) the chosen plan's decoded pose at frame now + ``step``."""
        return self.qpos[step + self.plan_offset]


class LatentPlanner:
    """`plan(history, goal)` -> `Plan` with a VAE and a prior on its latents (module docstring).

    ``max_root_speed`` (m/s) caps the decoded root speed before integration: the largest root
    speed of the training data (`max_root_speed`)."""

    def __init__(self, vae: MotionVAE, prior: LatentPrior, config: PlannerConfig,
                 max_root_speed: float, dt: float):
        if prior.config.latent_dim != vae.config.latent_dim:
            raise UsageError(f"the prior's latents have size {prior.config.latent_dim}, the "
                             f"VAE's {vae.config.latent_dim}")
        self.vae, self.prior, self.config = vae.eval(), prior.eval(), config
        self.max_root_speed, self.dt = float(max_root_speed), float(dt)
        self.generator = torch.Generator().manual_seed(config.seed)

    def reseed(self, seed: int) -> None:
        """Seed the candidates' sampling (each episode reseeds: episodes do not depend on the
        ones before them)."""
        self.generator.manual_seed(seed)

    @torch.no_grad()
    def plan(self, history: np.ndarray, goal: np.ndarray, now: int) -> Plan:
        """Re-plan at frame ``now`` from ``history`` (H, 63) qpos, the motion's last frames
        (fewer than ``history`` at the start: the first is repeated before them)."""
        config, vae = self.config, self.vae
        history = np.asarray(history, dtype=np.float64)[-config.history:]
        if len(history) < config.history:
            pad = np.repeat(history[:1], config.history - len(history), axis=0)
            history = np.concatenate([pad, history])
        features = torch.as_tensor(vae_features(history, self.dt), dtype=vae.feature_mean.dtype)
        mean, _ = vae.encode(vae.normalize(features)[None])
        end = config.history - 1 - config.plan_offset  # frame a
        context = torch.tanh(mean[:, end - config.context + 1:end + 1])
        context = context.expand(config.candidates, -1, -1)
        generated = self.prior.generate(context, config.horizon, config.logit_temperature,
                                        self.generator, std_scale=config.std_scale,
                                        cache=True)
        decoded = vae.denormalize(vae.decode(torch.cat((context, generated), dim=1))).double()
        tail = decoded[:, config.context - 1:]  # frame a on: its velocity moves to frame a + 1
        velocity = tail[..., FEATURE_SLICES["root_velocity_heading"]]
        speed = velocity.norm(dim=-1, keepdim=True)
        tail = tail.clone()
        tail[..., FEATURE_SLICES["root_velocity_heading"]] = velocity * torch.clamp(
            self.max_root_speed / speed.clamp_min(1e-9), max=1.0)
        xy, yaw = start_pose(history[end:end + 1])
        root_pos, root_quat, joints = integrate_root(
            tail, self.dt, start_xy=torch.as_tensor(xy).expand(config.candidates, 2),
            start_yaw=torch.full((config.candidates,), yaw, dtype=torch.float64))
        # anchor every path at the humanoid's root at frame now (index plan_offset): the
        # decoded frames a + 1 .. now re-decode the past and need not end where it did
        root_pos[..., :2] += (torch.as_tensor(history[-1, :2])
                              - root_pos[:, config.plan_offset, :2])[:, None]
        paths = root_pos[..., :2].numpy()
        scores = score_paths(paths[:, 1:], goal, config.margin)
        best = int(np.argmax(scores))
        qpos = torch.cat((root_pos[best], root_quat[best], joints[best]), dim=-1).numpy()
        return Plan(now, config.plan_offset, generated.numpy(), paths, qpos, scores, best)


def max_root_speed(qpos_clips: list[np.ndarray], dt: float) -> float:
    """m/s: the largest root XY speed over clips of (T, 63) qpos at step ``dt``."""
    speeds = [np.linalg.norm(np.diff(q[:, :2], axis=0), axis=-1).max() / dt
              for q in qpos_clips if len(q) > 1]
    if not speeds:
        raise UsageError("no clip of two frames or more to measure the root speed on")
    return float(max(speeds))
