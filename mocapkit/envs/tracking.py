"""A batched V2020 motion-tracking environment: N humanoids per process, CoMic reward.

Same task as dm_control's ``MultiClipMocapTracking(reward_type='comic')`` (rewards, tracking
error, episode starts and ends, physics and observations tested equal to it), built directly on
`mujoco` with no composer objects and no recompiles, and vectorised over the N humanoids.

One control step = one clip frame (clip dt, e.g. 0.03 s = 6 physics steps of 0.005 s). After an
action the humanoid is compared with reference frame t + 1, where t was the frame of the
previous observation. An episode

* is **terminated** (not bootstrapped) when the tracking error exceeds ``termination_threshold``
  or MuJoCo reports a divergence (reward 0 then, as dm_control);
* is **truncated** (bootstrap from ``info['final_observation']``) at the end of its clip — the
  reference frame T - L - 1 of a clip of T frames with lookahead L, where dm_control ends it
  with discount 1 — or at ``time_limit``.

Finished humanoids are reset inside `step` to a new random reference state (clip and start
frame drawn like dm_control's, from ``seed``).

Example::

    env = TrackingEnv(clips, num_envs=16, config=TrackingEnvConfig())
    obs = env.reset()
    obs, reward, terminated, truncated, info = env.step(actions)   # actions (16, 56) in [-1, 1]
    policy_input = np.concatenate([obs[k] for k in env.policy_observations], axis=-1)
"""

from __future__ import annotations

import functools
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from mocapkit.clip import Clip
from mocapkit.envs import observations as obs_lib
from mocapkit.envs.assist import root_assist_wrench
from mocapkit.envs.physics import HumanoidBatch, PhysicsState, joint_targets_to_controls
from mocapkit.envs.references import ReferenceClips
from mocapkit.envs.rewards import REWARD_TERMS, comic_reward_terms, tracking_error
from mocapkit.envs.vector import VectorStep
from mocapkit.errors import UsageError
from mocapkit.kinematics import v2020

VALUE_OBSERVATIONS: tuple[str, ...] = ("reference_rel_root_pos_local",)
"""Observations meant for the value function only (privileged reference information)."""


@dataclass(frozen=True)
class TrackingEnvConfig:
    """Task settings.

    ref_steps: reference frames t + s the reference observations look at (value function:
      reference root positions of the next frames; dm_control's ``ref_steps``).
    latent_offset: k of the latent observation z_{t+k}, frames.
    latent_dim: size of ``reference_latent``; zeros of this size when no latents are given,
      must equal the latents' size otherwise.
    termination_threshold: tracking error (m / rad) above which an episode terminates.
    min_steps: shortest possible episode; starts are limited to leave this many steps.
    init_at_clip_start: start every episode at its clip's first frame (evaluation).
    time_limit: seconds after which an episode is truncated (None: only at clip end).
    reference_observations: extra dm_control reference observations for the policy
      (`observations.REFERENCE_OBSERVATIONS` names, e.g. for a CoMic-style reference encoder).
    observation_dtype: dtype of the observation arrays (rewards are always float64).
    exact_acceleration_sensors: accelerometer, touch and torque observations of the new state
      exactly as dm_control reports them (an ``mj_forward`` per control step, ~10 % slower);
      False reads them from the last physics substep. Rewards and dynamics are unaffected.
    physics_timestep: seconds per physics step; the clip dt must be a whole multiple.
    """

    ref_steps: tuple[int, ...] = (1, 2, 3, 4, 5)
    latent_offset: int = 1
    latent_dim: int = 32
    termination_threshold: float = 0.3
    min_steps: int = 10
    init_at_clip_start: bool = False
    time_limit: float | None = None
    reference_observations: tuple[str, ...] = field(default_factory=tuple)
    observation_dtype: str = "float32"
    exact_acceleration_sensors: bool = True
    physics_timestep: float = v2020.PHYSICS_TIMESTEP

    @property
    def lookahead(self) -> int:
        """Largest number of frames ahead of t that the observations read."""
        return max(max(self.ref_steps), self.latent_offset)


def policy_observation_names(config: TrackingEnvConfig) -> tuple[str, ...]:
    """Names the policy sees: proprioception, latent, XY offset, configured references."""
    return (tuple(obs_lib.PROPRIOCEPTION) + ("reference_latent", "reference_xy_offset")
            + tuple(config.reference_observations))


def value_observation_names(config: TrackingEnvConfig) -> tuple[str, ...]:
    """Names the value function sees: the policy's plus `VALUE_OBSERVATIONS`."""
    policy = policy_observation_names(config)
    return policy + tuple(name for name in VALUE_OBSERVATIONS if name not in policy)


def _reference_names(config: TrackingEnvConfig) -> tuple[str, ...]:
    """The dm_control reference observations computed: the configured ones and the value's."""
    return tuple(dict.fromkeys(config.reference_observations + VALUE_OBSERVATIONS))


def observation_sizes(config: TrackingEnvConfig) -> dict[str, int]:
    """Observation name -> size (each observation is (N, size)) of a `TrackingEnv` with
    ``config``, in the order of its observation dicts."""
    sizes = dict(obs_lib.PROPRIOCEPTION)
    sizes["reference_latent"] = config.latent_dim
    sizes["reference_xy_offset"] = 2
    for name in _reference_names(config):
        sizes[name] = obs_lib.REFERENCE_OBSERVATIONS[name] * len(config.ref_steps)
    return sizes


class TrackingEnv:
    """N V2020 humanoids tracking reference clips; see the module docstring for the task.

    Args:
      clips: motion clips with the dm_control arrays (`references.REFERENCE_ARRAYS`),
        (T, dim) float32 or float64, all with one dt.
      num_envs: number of humanoids N.
      config: task settings.
      latents: optional per-clip latent arrays (T_c, latent_dim), aligned with ``clips``.
      seed: seeds every random choice (episode starts); same seed and actions, same numbers.
      clip_weights: optional per-clip sampling weights (dm_control's ClipCollection weights).
    """

    reward_terms: tuple[str, ...] = REWARD_TERMS
    action_size: int = v2020.NU
    resets_ended = True  # `step` starts the next episode of those it ends (`vector.VectorEnv`)

    def __init__(self, clips: Sequence[Clip], num_envs: int, config: TrackingEnvConfig,
                 latents: Sequence[np.ndarray] | None = None, seed: int = 0,
                 clip_weights: Sequence[float] | None = None):
        if num_envs < 1:
            raise UsageError(f"num_envs must be at least 1, got {num_envs}")
        if min(config.ref_steps) < 1 or config.latent_offset < 0:
            raise UsageError("ref_steps must be >= 1 and latent_offset >= 0")
        unknown = set(config.reference_observations) - set(obs_lib.REFERENCE_OBSERVATIONS)
        if unknown:
            raise UsageError(f"unknown reference observations {sorted(unknown)}; known: "
                             f"{sorted(obs_lib.REFERENCE_OBSERVATIONS)}")
        self.config = config
        self.num_envs = num_envs
        self.references = ReferenceClips(clips, config.lookahead, config.min_steps,
                                         config.init_at_clip_start, clip_weights, latents)
        if latents is not None and self.references.latents.shape[1] != config.latent_dim:
            raise UsageError(f"latents have size {self.references.latents.shape[1]}, "
                             f"config.latent_dim is {config.latent_dim}")
        self.control_timestep = self.references.dt
        self.substeps = int(round(self.control_timestep / config.physics_timestep))
        if self.substeps < 1 or abs(self.substeps * config.physics_timestep
                                    - self.control_timestep) > 1e-9:
            raise UsageError(f"clip dt {self.control_timestep} s is not a whole multiple of the "
                             f"physics step {config.physics_timestep} s")
        self.physics = HumanoidBatch(num_envs, config.physics_timestep)
        self._rng = np.random.default_rng(seed)
        self._ref_steps = np.asarray(sorted(config.ref_steps))
        self._reference_names = _reference_names(config)
        self.clip_index = np.zeros(num_envs, dtype=np.int64)
        """(N,) clip of each humanoid's episode."""
        self.time_step = np.zeros(num_envs, dtype=np.int64)
        """(N,) reference frame t (within the clip) of each humanoid's last observation."""
        self.episode_step = np.zeros(num_envs, dtype=np.int64)
        self._episode_return = np.zeros(num_envs)
        self.assist = 0.0
        """Scale of the balance curriculum's root wrench (`envs.assist`; 0: none, the task)."""
        self._assisted = False

    # ----------------------------------------------------------------------------- spaces
    @functools.cached_property
    def observation_sizes(self) -> dict[str, int]:
        """Observation name -> size (each observation is (N, size))."""
        return observation_sizes(self.config)

    @property
    def policy_observations(self) -> tuple[str, ...]:
        """`policy_observation_names` of this environment's config."""
        return policy_observation_names(self.config)

    @property
    def value_observations(self) -> tuple[str, ...]:
        """`value_observation_names` of this environment's config."""
        return value_observation_names(self.config)

    # ----------------------------------------------------------------------------- resets
    def reset(self, env_ids: np.ndarray | None = None) -> dict[str, np.ndarray]:
        """Start an episode on humanoids ``env_ids`` (default every one) at a random
        reference state; every humanoid's observations."""
        env_ids = np.arange(self.num_envs) if env_ids is None else np.asarray(env_ids, np.int64)
        self._start_episodes(env_ids, *self._sample_starts(len(env_ids)))
        return self._observe(self.physics.state)

    def reset_at(self, clip_index: np.ndarray, start_step: np.ndarray) -> dict[str, np.ndarray]:
        """Start every humanoid's episode at frame ``start_step`` (N,) of clip ``clip_index``
        (N,) (e.g. clip starts for evaluation); observations."""
        clip_index = np.asarray(clip_index, dtype=np.int64)
        start_step = np.asarray(start_step, dtype=np.int64)
        if clip_index.shape != (self.num_envs,) or start_step.shape != (self.num_envs,):
            raise UsageError(f"need ({self.num_envs},) clip indices and start steps")
        last = self.references.last_step[clip_index]
        if (start_step < 0).any() or (start_step >= last).any():
            raise UsageError("start_step must lie in [0, last_step) of its clip")
        self._start_episodes(np.arange(self.num_envs), clip_index, start_step)
        return self._observe(self.physics.state)

    def _sample_starts(self, count: int) -> tuple[np.ndarray, np.ndarray]:
        return self.references.sample_starts(self._rng, count)

    def _start_episodes(self, env_ids: np.ndarray, clip_index: np.ndarray,
                        start_step: np.ndarray) -> None:
        """Put humanoids ``env_ids`` at their reference state (qpos, qvel of the frame)."""
        refs = self.references
        rows = refs.rows(clip_index, start_step)
        qpos = np.concatenate([refs.get("position", rows), refs.get("quaternion", rows),
                               refs.get("joints", rows)], axis=-1)
        qvel = np.concatenate([refs.get("velocity", rows), refs.get("angular_velocity", rows),
                               refs.get("joints_velocity", rows)], axis=-1)
        self.physics.place(env_ids, qpos, qvel)
        self.clip_index[env_ids] = clip_index
        self.time_step[env_ids] = start_step
        self.episode_step[env_ids] = 0
        self._episode_return[env_ids] = 0.0

    def reference_controls(self, clip_index: np.ndarray, frames: np.ndarray) -> np.ndarray:
        """(K, 56) controls in [-1, 1] that aim every actuator at the reference pose of frames
        ``frames`` (K,) of clips ``clip_index`` (K,), each held at its clip's last frame."""
        refs = self.references
        rows = refs.rows(clip_index, np.minimum(frames, refs.last_step[clip_index]))
        return joint_targets_to_controls(refs.get("joints", rows),
                                         self.physics.index).clip(-1.0, 1.0)

    # ----------------------------------------------------------------------------- state
    def get_state(self) -> dict:
        """Everything that decides the environment's future given the actions: simulation
        states, episode bookkeeping and the random generator (numpy arrays and plain data)."""
        return {"physics": self.physics.get_state(), "clip_index": self.clip_index.copy(),
                "time_step": self.time_step.copy(), "episode_step": self.episode_step.copy(),
                "episode_return": self._episode_return.copy(),
                "rng": self._rng.bit_generator.state}

    def set_state(self, state: dict) -> None:
        """Restore a `get_state` of an environment with the same clips and ``num_envs``: the
        same actions then give the same numbers as the saved environment would have."""
        self.physics.set_state(np.asarray(state["physics"]))
        for name in ("clip_index", "time_step", "episode_step"):
            getattr(self, name)[:] = np.asarray(state[name])
        self._episode_return[:] = np.asarray(state["episode_return"])
        self._rng.bit_generator.state = state["rng"]
        self._assisted = True  # the restored applied forces are re-set at the next step

    # ----------------------------------------------------------------------------- stepping
    def step(self, actions: np.ndarray) -> VectorStep:
        """Advance all humanoids by one control step (a `vector.VectorStep`).

        Args:
          actions: (N, 56) in [-1, 1], actuator (alphabetical) order like the V2020 walker's
            action spec; MuJoCo clips values outside the control range.

        Returns:
          obs: observations after the step; rows of finished episodes already belong to the
            next episode.
          reward: (N,) float64, the sum of ``info['reward_terms']``.
          terminated: (N,) bool, failure (no bootstrap).
          truncated: (N,) bool, clip end or time limit (bootstrap from the final observation).
          info: ``reward_terms`` (N, 5) in `reward_terms` order, ``tracking_error`` (N,),
            ``mpjpe`` (N,) m (mean distance of the 31 tracked bodies from the reference's),
            ``final_observation`` (dict like obs: the observation before any reset),
            ``clip_end`` (N,) bool, ``diverged`` (N,) bool, ``episode_return`` and
            ``episode_length`` (N,) of the episodes that just ended (0 elsewhere), ``clip_index``
            and ``time_step`` (N,) of the reference frame compared.
        """
        actions = np.asarray(actions, dtype=np.float64)
        if actions.shape != (self.num_envs, self.action_size):
            raise UsageError(f"actions must be ({self.num_envs}, {self.action_size}), "
                             f"got {actions.shape}")
        self._apply_assist()
        diverged = self.physics.step(actions, self.substeps,
                                     self.config.exact_acceleration_sensors)
        self.time_step += 1
        self.episode_step += 1
        refs, state = self.references, self.physics.state
        walker = obs_lib.walker_motion_arrays(state, self.physics.index)
        rows = refs.rows(self.clip_index, self.time_step)
        reference = {name: refs.get(name, rows) for name in
                     ("joints", "body_positions", "appendages", "body_quaternions",
                      "center_of_mass", "joints_velocity")}
        error = tracking_error(walker["joints"], reference["joints"],
                               walker["body_positions"], reference["body_positions"])
        terms = comic_reward_terms(walker, reference, error, self.config.termination_threshold)
        terms[diverged] = 0.0
        reward = terms.sum(axis=-1)
        self._episode_return += reward

        terminated = (error > self.config.termination_threshold) | diverged
        clip_end = self.time_step == refs.last_step[self.clip_index]
        out_of_time = np.zeros(self.num_envs, dtype=bool)
        if self.config.time_limit is not None:
            out_of_time = (self.episode_step * self.control_timestep
                           >= self.config.time_limit - 1e-9)
        truncated = (clip_end | out_of_time) & ~terminated
        done = terminated | truncated

        final_observation = self._observe(state, walker)
        body_error = (walker["body_positions"] - reference["body_positions"]).reshape(
            self.num_envs, -1, 3)
        info = {
            "reward_terms": terms,
            "tracking_error": error,
            "mpjpe": np.linalg.norm(body_error, axis=-1).mean(axis=-1),
            "final_observation": final_observation,
            "clip_end": clip_end,
            "diverged": diverged,
            "episode_return": np.where(done, self._episode_return, 0.0),
            "episode_length": np.where(done, self.episode_step, 0),
            "clip_index": self.clip_index.copy(),
            "time_step": self.time_step.copy(),
        }
        obs = final_observation
        if done.any():
            finished = np.flatnonzero(done)
            self._start_episodes(finished, *self._sample_starts(len(finished)))
            fresh = self._observe(self.physics.state.take(finished), rows=finished)
            obs = {name: value.copy() for name, value in final_observation.items()}
            for name, value in fresh.items():
                obs[name][finished] = value
        return VectorStep(obs, reward, terminated, truncated, info)

    def _apply_assist(self) -> None:
        """Set (or clear) the root wrench of the balance curriculum (`assist`) for this step:
        toward the reference frame t + 1 that the step is compared with."""
        root, scale = self.physics.index.root_body, self.assist
        if scale <= 0.0 and not self._assisted:
            return
        wrench = np.zeros((self.num_envs, 6))
        if scale > 0.0:
            refs = self.references
            rows = refs.rows(self.clip_index, np.minimum(self.time_step + 1,
                                                         refs.last_step[self.clip_index]))
            wrench = root_assist_wrench(self.physics.state, refs.get("position", rows),
                                        refs.get("quaternion", rows),
                                        refs.get("velocity", rows), scale)
        for env, data in enumerate(self.physics.datas):
            data.xfrc_applied[root] = wrench[env]
        self._assisted = scale > 0.0

    # ----------------------------------------------------------------------------- observing
    def _observe(self, state: PhysicsState, walker: dict[str, np.ndarray] | None = None,
                 rows: np.ndarray | None = None) -> dict[str, np.ndarray]:
        """Observations of humanoids ``rows`` (default all), whose simulation state is
        ``state`` (and its `walker_motion_arrays` ``walker``, computed when not given)."""
        refs, index = self.references, self.physics.index
        rows = np.arange(self.num_envs) if rows is None else rows
        clip_index, time_step = self.clip_index[rows], self.time_step[rows]
        if walker is None:
            walker = obs_lib.walker_motion_arrays(state, index)
        out = obs_lib.proprioception(state, walker, index, self.physics.sensors)
        future_rows = refs.rows(clip_index[:, None], time_step[:, None] + self._ref_steps)
        out.update(obs_lib.reference_observations(self._reference_names, state, walker, index,
                                                  refs, future_rows))
        if refs.latents is None:
            out["reference_latent"] = np.zeros((len(rows), self.config.latent_dim))
        else:
            out["reference_latent"] = refs.latents[
                refs.rows(clip_index, time_step + self.config.latent_offset)]
        out["reference_xy_offset"] = obs_lib.xy_offset_in_heading_frame(
            state, refs.get("position", refs.rows(clip_index, time_step)))
        dtype = np.dtype(self.config.observation_dtype)
        return {name: np.array(out[name], dtype=dtype)  # copies: never a view of the state
                for name in self.observation_sizes}
