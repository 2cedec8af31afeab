"""A planning teacher for the tracking environment: model-predictive path integral control
(MPPI) with the simulator itself as the model.

Every control step, for each humanoid of a `TrackingEnv`, `MPPITracker.act` rolls
``candidates`` control plans of ``horizon`` steps out from the humanoid's exact simulation
state: the previous plan (shifted by a step) plus noise of std ``sigma`` on the chosen
actuators, ramped linearly between two random knots over the horizon. Each plan's cost sums,
over its frames, the reference's termination error (`rewards.tracking_error`), the squared
distance of the centre of mass from the reference's and of its velocity from the reference's,
``fail_penalty`` for every frame whose error is past ``fail_error`` (the termination
threshold) and ``control_weight`` x the mean squared distance of its controls from the
reference-following ones. The executed controls are the first step of the candidates'
softmin-weighted mean (temperature: ``temperature`` x the gap between the median and the best
cost).

The control weight makes the labels a function of the state: without it, the many plans that
track about equally well are told apart by the noise each accepted, which the plan carries on,
so the same state gets labels 0.02-0.08 apart in mean squared control from one seed to another
(10 updates from the same start), as far apart as a DAgger student's error on new states; a
weight of 5 halves that at no cost in tracking (docs/lowlevel.md).

Each humanoid's plans draw their noise from a generator of its own (seeded by the seed and
its index), so the controls do not depend on ``processes``: with more than one, the humanoids'
plans are made in that many worker processes (`mocapkit.workers.pool`).

No learning: it keeps the V2020 humanoid up where learned policies fall within 2 s (the whole
10 s of a standing clip and of the DeepMimic walk: docs/lowlevel.md), at about 1 s of compute per
control step with the defaults (64 x 30 steps: 11,520 physics steps). It labels states for a
student policy (DAgger), not a controller to ship.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass
from typing import NamedTuple

import mujoco
import numpy as np

from mocapkit import workers
from mocapkit.checks import above, at_least, check_fields, one_of, optional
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
    control_weight: float = 0.0  # per mean squared control away from the reference-following ones
    actuators: str = "legs"  # legs | all
    rollout_timestep: float | None = None  # s per physics step in the plans (None: the env's)

    def __post_init__(self) -> None:
        check_fields(self, candidates=at_least(1), horizon=at_least(1), sigma=above(0.0),
                     temperature=above(0.0), actuators=one_of(*PERTURBED_ACTUATORS),
                     rollout_timestep=optional(above(0.0)))


class Rollouts(NamedTuple):
    """What a plan's rollouts need besides the model: the tracked quantities' addresses and
    the stepping (picklable, for the worker processes)."""

    joint_qpos_adr: np.ndarray  # (56,) qpos addresses of the hinges
    tracked_bodies: np.ndarray  # (31,) bodies whose positions the error compares
    root_frame: int  # the body whose subtree is the walker (centre of mass)
    substeps: int  # physics steps per control step
    control_timestep: float  # s


def rollout_costs(model: mujoco.MjModel, scratch: mujoco.MjData, state: np.ndarray,
                  candidates: np.ndarray, reference: dict[str, np.ndarray],
                  rollouts: Rollouts, config: MPPIConfig) -> np.ndarray:
    """(K,) cost of each of ``candidates`` (K, H, 56) rolled out in ``scratch`` from the
    integration ``state`` (``mj_getState``) against ``reference`` (`MPPITracker.reference`)."""
    costs = np.zeros(len(candidates))
    kind = mujoco.mjtState.mjSTATE_INTEGRATION
    for k, plan in enumerate(candidates):
        mujoco.mj_setState(model, scratch, state, kind)
        mujoco.mj_kinematics(model, scratch)
        mujoco.mj_comPos(model, scratch)
        previous = scratch.subtree_com[rollouts.root_frame].copy()
        for h, controls in enumerate(plan):
            scratch.ctrl[:] = controls
            for _ in range(rollouts.substeps):
                mujoco.mj_step(model, scratch)
            mujoco.mj_kinematics(model, scratch)
            mujoco.mj_comPos(model, scratch)
            com = scratch.subtree_com[rollouts.root_frame]
            error = tracking_error(scratch.qpos[rollouts.joint_qpos_adr],
                                   reference["joints"][h],
                                   scratch.xpos[rollouts.tracked_bodies].reshape(-1),
                                   reference["body_positions"][h])
            com_error = com - reference["center_of_mass"][h]
            velocity_error = ((com - previous) / rollouts.control_timestep
                              - reference["center_of_mass_velocity"][h])
            previous = com.copy()
            costs[k] += (error + config.com_weight * com_error @ com_error
                         + config.com_velocity_weight * velocity_error @ velocity_error
                         + config.fail_penalty * (error > config.fail_error))
    if config.control_weight:
        away = candidates - reference["controls"][None]
        costs += config.control_weight * np.square(away).mean(axis=2).sum(axis=1)
    return costs


def improve_plan(model: mujoco.MjModel, scratch: mujoco.MjData, state: np.ndarray,
                 plan: np.ndarray, reference: dict[str, np.ndarray], rng: np.random.Generator,
                 perturbed: np.ndarray, rollouts: Rollouts, config: MPPIConfig) -> np.ndarray:
    """One MPPI update of ``plan`` (H, 56) from ``state``: the softmin-weighted mean (H, 56)
    of the plan and ``config.candidates - 1`` noisy variants of the ``perturbed`` controls."""
    horizon = config.horizon
    ramp = np.linspace(0.0, 1.0, horizon)[None, :, None]
    knots = config.sigma * rng.standard_normal((config.candidates, 2, len(perturbed)))
    noise = np.zeros((config.candidates, horizon, model.nu))
    noise[:, :, perturbed] = knots[:, :1] * (1.0 - ramp) + knots[:, 1:] * ramp
    noise[0] = 0.0  # the previous plan itself is a candidate
    candidates = (plan[None] + noise).clip(-1.0, 1.0)
    costs = rollout_costs(model, scratch, state, candidates, reference, rollouts, config)
    spread = max(1e-9, config.temperature * (np.median(costs) - costs.min()))
    weights = np.exp(-(costs - costs.min()) / spread)
    return np.einsum("k,khu->hu", weights / weights.sum(), candidates)


_WORKER_ROLLOUTS: tuple[mujoco.MjModel, mujoco.MjData] | None = None


def _start_worker(model: mujoco.MjModel) -> None:
    global _WORKER_ROLLOUTS
    _WORKER_ROLLOUTS = (model, mujoco.MjData(model))


def _improve(task: tuple, model: mujoco.MjModel, scratch: mujoco.MjData
             ) -> tuple[np.ndarray, dict]:
    """`improve_plan` on a picklable task (its generator travels as its state); the new plan
    and the generator's state after it."""
    state, plan, reference, rng_state, perturbed, rollouts, config = task
    rng = np.random.default_rng()
    rng.bit_generator.state = rng_state
    plan = improve_plan(model, scratch, state, plan, reference, rng, perturbed, rollouts,
                        config)
    return plan, rng.bit_generator.state


def _improve_in_worker(task: tuple) -> tuple[np.ndarray, dict]:
    return _improve(task, *_WORKER_ROLLOUTS)


class MPPITracker:
    """Plans controls for every humanoid of ``env`` (a `TrackingEnv`); ``seed`` seeds the
    candidates' noise (same seed and states, same controls, whatever ``processes``). Call
    `act` before each ``env.step`` and `restart` for the humanoids whose episodes the step
    ended; `close` stops the worker processes."""

    def __init__(self, env: TrackingEnv, config: MPPIConfig = MPPIConfig(), seed: int = 0,
                 processes: int = 1):
        self.env, self.config, self.processes = env, config, processes
        self.model = env.physics.model
        self.rollout_model, substeps = self.model, env.substeps
        if config.rollout_timestep is not None:  # a coarser simulation for the plans
            self.rollout_model = copy.copy(self.model)
            self.rollout_model.opt.timestep = config.rollout_timestep
            substeps = max(1, int(round(env.control_timestep / config.rollout_timestep)))
        index = env.physics.index
        self.rollouts = Rollouts(index.joint_qpos_adr, index.tracked_bodies,
                                 int(self.model.body_parentid[index.root_body]), substeps,
                                 env.control_timestep)
        self.scratch = mujoco.MjData(self.rollout_model)
        self._kind = mujoco.mjtState.mjSTATE_INTEGRATION
        self._rngs = [np.random.default_rng([seed, env_id]) for env_id in range(env.num_envs)]
        names = [self.model.actuator(i).name for i in range(self.model.nu)]
        parts = PERTURBED_ACTUATORS[config.actuators]
        self.perturbed = np.array([i for i, name in enumerate(names)
                                   if any(part in name for part in parts)])
        self.plans = np.zeros((env.num_envs, config.horizon, self.model.nu))
        self._pool = None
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

    def get_state(self) -> dict:
        """The plans and the noise generators (a resumed labelling goes on identically)."""
        return {"plans": self.plans.copy(), "rngs": [r.bit_generator.state for r in self._rngs]}

    def set_state(self, state: dict) -> None:
        self.plans[:] = np.asarray(state["plans"])
        for rng, saved in zip(self._rngs, state["rngs"]):
            rng.bit_generator.state = saved

    def state_of(self, env_id: int) -> np.ndarray:
        """Humanoid ``env_id``'s integration state (``mj_getState``), where its plans start."""
        state = np.empty(mujoco.mj_stateSize(self.model, self._kind))
        mujoco.mj_getState(self.model, self.env.physics.datas[env_id], state, self._kind)
        return state

    def act(self) -> np.ndarray:
        """(N, 56) controls for the next ``env.step``; every plan moves on a step."""
        env_ids = range(self.env.num_envs)
        starts = [int(self.env.time_step[env_id]) for env_id in env_ids]
        tasks = [(self.state_of(env_id), self.plans[env_id], self.reference(env_id, start),
                  self._rngs[env_id].bit_generator.state, self.perturbed, self.rollouts,
                  self.config) for env_id, start in zip(env_ids, starts)]
        if self.processes > 1:
            if self._pool is None:
                self._pool = workers.pool(self.processes, _start_worker, (self.rollout_model,))
            results = self._pool.map(_improve_in_worker, tasks)
        else:
            results = [_improve(task, self.rollout_model, self.scratch) for task in tasks]
        controls = np.empty((self.env.num_envs, self.model.nu))
        for env_id, start, (plan, rng_state) in zip(env_ids, starts, results):
            self._rngs[env_id].bit_generator.state = rng_state
            controls[env_id] = plan[0]
            self.plans[env_id] = np.concatenate(
                [plan[1:], self.following(env_id, start + self.config.horizon, 1)])
        return controls

    def close(self) -> None:
        """Stop the worker processes (if any)."""
        if self._pool is not None:
            self._pool.terminate()
            self._pool.join()
            self._pool = None

    def plan_costs(self, state: np.ndarray, candidates: np.ndarray,
                   reference: dict[str, np.ndarray]) -> np.ndarray:
        """(K,) cost of each of ``candidates`` (K, H, 56) from ``state`` (`state_of`)."""
        return rollout_costs(self.rollout_model, self.scratch, state, candidates, reference,
                             self.rollouts, self.config)

    def reference(self, env_id: int, start: int) -> dict[str, np.ndarray]:
        """The reference over the plan's frames start + 1 ... start + horizon: joints (H, 56),
        body_positions (H, 93), center_of_mass (H, 3) and its velocity (H, 3) m/s, and the
        controls (H, 56) that aim at its poses (`following`)."""
        refs, clip = self.env.references, self.env.clip_index[env_id]
        frames = np.clip(start + np.arange(self.config.horizon + 1), 0, refs.last_step[clip])
        rows = refs.rows(np.full(len(frames), clip), frames)
        com = refs.get("center_of_mass", rows)
        return {"joints": refs.get("joints", rows[1:]),
                "body_positions": refs.get("body_positions", rows[1:]),
                "center_of_mass": com[1:],
                "center_of_mass_velocity": np.diff(com, axis=0) / self.env.control_timestep,
                "controls": self.following(env_id, start, self.config.horizon)}
