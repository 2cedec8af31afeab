"""A planning teacher for the tracking environment: model-predictive path integral control
(MPPI) with the simulator itself as the model.

Every control step, for each humanoid of a `TrackingEnv`, `MPPITracker.act` rolls
``candidates`` control plans of ``horizon`` steps out from the humanoid's exact simulation
state: the previous plan (shifted by a step) plus noise of std ``sigma`` on the chosen
actuators, ramped linearly between two random knots over the horizon. Each plan's cost sums,
over its frames, the reference's termination error (`rewards.tracking_error`), the squared
distance of the centre of mass from the reference's and of its velocity from the reference's,
and ``fail_penalty`` for every frame whose error is past ``fail_error`` (the termination
threshold). The executed controls are the first step of the candidates' softmin-weighted mean
(temperature: ``temperature`` x the gap between the median and the best cost).

No learning: it keeps the V2020 humanoid up where learned policies fall within 2 s (the whole
10 s of a standing clip and of the DeepMimic walk: docs/lowlevel.md), at about 1 s of compute per
control step with the defaults (64 x 30 steps: 11,520 physics steps). It labels states for a
student policy (DAgger), not a controller to ship.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from mocapkit.checks import above, at_least, check_fields, one_of
from mocapkit.envs.rewards import tracking_error
from mocapkit.envs.tracking import TrackingEnv

PERTURBED_ACTUATORS = {"legs": ("femur", "tibia", "foot", "back"), "all": ("",)}
"""Actuators whose controls the candidates vary (name parts): the legs and the back, or all."""


@dataclass(frozen=True)
class MPPIConfig:
    """`MPPITracker`'s settings (see the module docstring); weights per frame of the plan."""

    candidates: int = 64
    horizon: int = 30  # control steps (0.9 s at 0.03 s)
    sigma: float = 0.3  # control noise std on the perturbed actuators (controls in [-1, 1])
    temperature: float = 0.1  # softmin temperature over (median - best) cost
    com_weight: float = 10.0  # per m^2 of centre-of-mass error
    com_velocity_weight: float = 0.03  # per (m/s)^2 of centre-of-mass velocity error
    fail_error: float = 0.3  # the termination error past which a frame counts as failed
    fail_penalty: float = 10.0  # added per failed frame
    actuators: str = "legs"  # legs | all

    def __post_init__(self) -> None:
        check_fields(self, candidates=at_least(1), horizon=at_least(1), sigma=above(0.0),
                     temperature=above(0.0), actuators=one_of(*PERTURBED_ACTUATORS))


class MPPITracker:
    """Plans controls for every humanoid of ``env`` (a `TrackingEnv`); ``seed`` seeds the
    candidates' noise (same seed and states, same controls). Call `act` before each
    ``env.step`` and `restart` for the humanoids whose episodes the step ended."""

    def __init__(self, env: TrackingEnv, config: MPPIConfig = MPPIConfig(), seed: int = 0):
        self.env, self.config = env, config
        self.model = env.physics.model
        self._scratch = mujoco.MjData(self.model)
        self._kind = mujoco.mjtState.mjSTATE_INTEGRATION
        self._state = np.empty(mujoco.mj_stateSize(self.model, self._kind))
        self._rng = np.random.default_rng(seed)
        names = [self.model.actuator(i).name for i in range(self.model.nu)]
        parts = PERTURBED_ACTUATORS[config.actuators]
        self.perturbed = np.array([i for i, name in enumerate(names)
                                   if any(part in name for part in parts)])
        self._ramp = np.linspace(0.0, 1.0, config.horizon)[None, :, None]
        self.plans = np.zeros((env.num_envs, config.horizon, self.model.nu))
        self.restart(np.arange(env.num_envs))

    def following(self, env_id: int, start: int, count: int) -> np.ndarray:
        """(count, 56) controls aiming at the reference poses of frames start + 1 ... of
        humanoid ``env_id``'s clip (held at its last frame)."""
        clips = np.full(count, self.env.clip_index[env_id])
        return self.env.reference_controls(clips, start + 1 + np.arange(count))

    def restart(self, env_ids: np.ndarray) -> None:
        """Start the plans of humanoids ``env_ids`` afresh: the reference-following controls."""
        for env_id in np.asarray(env_ids, dtype=np.int64):
            self.plans[env_id] = self.following(env_id, int(self.env.time_step[env_id]),
                                                self.config.horizon)

    def act(self) -> np.ndarray:
        """(N, 56) controls for the next ``env.step``; every plan moves on a step."""
        return np.stack([self._plan(env_id) for env_id in range(self.env.num_envs)])

    def _plan(self, env_id: int) -> np.ndarray:
        config, model = self.config, self.model
        mujoco.mj_getState(model, self.env.physics.datas[env_id], self._state, self._kind)
        start = int(self.env.time_step[env_id])
        reference = self._reference(env_id, start)
        knots = config.sigma * self._rng.standard_normal((config.candidates, 2,
                                                          len(self.perturbed)))
        noise = np.zeros((config.candidates, config.horizon, model.nu))
        noise[:, :, self.perturbed] = knots[:, :1] * (1.0 - self._ramp) + knots[:, 1:] * \
            self._ramp
        noise[0] = 0.0  # the previous plan itself is a candidate
        candidates = (self.plans[env_id][None] + noise).clip(-1.0, 1.0)
        costs = self.plan_costs(candidates, reference)
        spread = max(1e-9, config.temperature * (np.median(costs) - costs.min()))
        weights = np.exp(-(costs - costs.min()) / spread)
        plan = np.einsum("k,khu->hu", weights / weights.sum(), candidates)
        self.plans[env_id] = np.concatenate([plan[1:], self.following(env_id, start +
                                                                      config.horizon, 1)])
        return plan[0]

    def plan_costs(self, candidates: np.ndarray, reference: dict[str, np.ndarray]
                   ) -> np.ndarray:
        """(K,) cost of each of ``candidates`` (K, H, 56) rolled out from the state `_plan`
        saved, against ``reference`` (`_reference`)."""
        config, model, scratch = self.config, self.model, self._scratch
        index, substeps = self.env.physics.index, self.env.substeps
        dt = self.env.control_timestep
        root_frame = int(model.body_parentid[index.root_body])
        costs = np.zeros(len(candidates))
        for k, plan in enumerate(candidates):
            mujoco.mj_setState(model, scratch, self._state, self._kind)
            mujoco.mj_kinematics(model, scratch)
            mujoco.mj_comPos(model, scratch)
            previous = scratch.subtree_com[root_frame].copy()
            for h, controls in enumerate(plan):
                scratch.ctrl[:] = controls
                for _ in range(substeps):
                    mujoco.mj_step(model, scratch)
                mujoco.mj_kinematics(model, scratch)
                mujoco.mj_comPos(model, scratch)
                com = scratch.subtree_com[root_frame]
                error = tracking_error(scratch.qpos[index.joint_qpos_adr],
                                       reference["joints"][h],
                                       scratch.xpos[index.tracked_bodies].reshape(-1),
                                       reference["body_positions"][h])
                com_error = com - reference["center_of_mass"][h]
                velocity_error = (com - previous) / dt - reference["center_of_mass_velocity"][h]
                previous = com.copy()
                costs[k] += (error + config.com_weight * com_error @ com_error
                             + config.com_velocity_weight * velocity_error @ velocity_error
                             + config.fail_penalty * (error > config.fail_error))
        return costs

    def _reference(self, env_id: int, start: int) -> dict[str, np.ndarray]:
        """The reference over the plan's frames start + 1 ... start + horizon: joints (H, 56),
        body_positions (H, 93), center_of_mass (H, 3) and its velocity (H, 3) m/s."""
        refs, clip = self.env.references, self.env.clip_index[env_id]
        frames = np.clip(start + np.arange(self.config.horizon + 1), 0, refs.last_step[clip])
        rows = refs.rows(np.full(len(frames), clip), frames)
        com = refs.get("center_of_mass", rows)
        return {"joints": refs.get("joints", rows[1:]),
                "body_positions": refs.get("body_positions", rows[1:]),
                "center_of_mass": com[1:],
                "center_of_mass_velocity": np.diff(com, axis=0) / self.env.control_timestep}
