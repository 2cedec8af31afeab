"""N V2020 humanoids from a standing start, for tasks in which something other than a reference
clip drives the low level (a planner, a high-level policy): the common part of the humanoid
transfer tasks (`bipedal-skills` 2.0 facts; no code of it is used).

- The physics of the tracking environment (`HumanoidBatch`, 6 x 0.005 s per 0.03 s control
  step), so these tasks run at its speed.
- The start: V2020 standing with its feet on the ground (all hinges 0, facing +x, root at
  `STANDING_ROOT_HEIGHT`), then bisk's start noise: qpos + U(-0.1, 0.1) in every coordinate
  (the root quaternion renormalised), qvel + N(0, 0.1^2). bisk's own start quaternion belongs to
  its model's frame, so it is not used.
- The position a task measures is the lower neck's (bisk's ``robot_pos`` for its humanoids); a
  humanoid has fallen when the lower neck is below `FALL_HEIGHT` (0.9 m) above the terrain
  under it.
- `lowlevel_observations(xy_offset)` are the low level's inputs: its proprioception
  (`observations.PROPRIOCEPTION`) and the reference XY offset given, (forward, left) m in the
  heading frame. ``body_height`` is measured from the terrain under the root
  (`terrain_height`; 0 on the floor), so that the top of a flight of stairs reads like flat
  ground (bisk's "relz" features).
- A task with its own geometry passes one model per humanoid (`task_scene`).
- A `vector.VectorEnv` that never resets on its own (``resets_ended`` False): `reset` the
  humanoids whose episodes ended. This class is the task with no reward and no end but a
  divergence; the transfer tasks subclass it, their ``step`` starting with `advance` (the
  physics step alone) and their state listed in ``state_fields`` for `get_state`.

Example::

    env = HumanoidTaskEnv(num_envs=4, seed=0)
    observations = env.reset()
    observations, reward, terminated, truncated, info = env.step(
        lowlevel.act(observations, latents).numpy())
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import ClassVar

import mujoco
import numpy as np

from mocapkit.envs import observations as obs_lib
from mocapkit.envs.physics import HumanoidBatch
from mocapkit.envs.vector import VectorStep
from mocapkit.errors import UsageError
from mocapkit.kinematics import v2020

STANDING_ROOT_HEIGHT = 1.1148
"""m: the root height of `v2020.rest_qpos` with its feet on the floor (`place_on_ground`)."""
FALL_HEIGHT = 0.9
"""m: below this lower-neck height a humanoid has fallen (bisk)."""
START_QPOS_NOISE = 0.1  # U(-0.1, 0.1) on every qpos coordinate (bisk)
START_QVEL_NOISE = 0.1  # N(0, 0.1^2) on every qvel coordinate (bisk)
SUBSTEPS = int(round(v2020.CONTROL_TIMESTEP / v2020.PHYSICS_TIMESTEP))


def standing_qpos() -> np.ndarray:
    """(63,) float64: V2020 standing, all hinges 0, facing +x, feet on the floor."""
    return v2020.rest_qpos(STANDING_ROOT_HEIGHT)


class HumanoidTaskEnv:
    """N humanoids from a standing start; see the module docstring.

    Args:
      num_envs: number of humanoids N.
      seed: seeds the start noise (same seed and actions, same numbers).
      start_noise: False starts every humanoid exactly standing.
      models: one scene model per humanoid (`task_scene.copies`); default the plain floor.
    """

    control_timestep = v2020.CONTROL_TIMESTEP
    action_size = v2020.NU
    task_observation = ""  # the name of a task's own observation (set by each task)
    resets_ended = False  # the caller resets the humanoids whose episodes ended
    state_fields: ClassVar[tuple[str, ...]] = ("episode_step",)
    """The (N, ...) arrays besides the physics that `get_state` keeps (each task adds its own)."""

    def __init__(self, num_envs: int, seed: int = 0, start_noise: bool = True,
                 models: Sequence[mujoco.MjModel] | None = None):
        if num_envs < 1:
            raise UsageError(f"num_envs must be at least 1, got {num_envs}")
        self.num_envs = num_envs
        self.physics = HumanoidBatch(num_envs, models=models)
        self.start_noise = start_noise
        self._rng = np.random.default_rng(seed)
        model = self.physics.model
        self._lower_neck = model.body(v2020.WALKER_PREFIX + "lowerneck").id
        self._torso = model.body(v2020.WALKER_PREFIX + "thorax").id
        self.episode_step = np.zeros(num_envs, dtype=np.int64)

    def reseed(self, seed: int) -> None:
        """Restart the random stream of start noise and task instances from ``seed``."""
        self._rng = np.random.default_rng(seed)

    def reset(self, env_ids: np.ndarray | None = None) -> dict[str, np.ndarray]:
        """Start humanoids ``env_ids`` (default all) standing, with the start noise; every
        humanoid's observations (`observe`)."""
        self.start(self._ids(env_ids))
        return self.observe()

    def _ids(self, env_ids: np.ndarray | None) -> np.ndarray:
        """``env_ids`` as an array, every humanoid's for None."""
        return np.arange(self.num_envs) if env_ids is None else np.asarray(env_ids)

    def start(self, ids: np.ndarray) -> None:
        """Place humanoids ``ids`` standing, with the start noise (what `reset` begins with)."""
        qpos = np.repeat(standing_qpos()[None], len(ids), axis=0)
        qvel = np.zeros((len(ids), v2020.NV))
        if self.start_noise:
            qpos += self._rng.uniform(-START_QPOS_NOISE, START_QPOS_NOISE, qpos.shape)
            qpos[:, 3:7] /= np.linalg.norm(qpos[:, 3:7], axis=-1, keepdims=True)
            qvel += START_QVEL_NOISE * self._rng.standard_normal(qvel.shape)
        self.place(ids, qpos, qvel)
        self.episode_step[ids] = 0

    def place(self, env_ids: np.ndarray, qpos: np.ndarray, qvel: np.ndarray) -> None:
        """Set humanoids ``env_ids`` (K,) to qpos (K, 63) and qvel (K, 62) (a start, or a
        state to test from); tasks with terrain also make the boxes near them collide."""
        self.physics.place(np.asarray(env_ids), qpos, qvel)

    def advance(self, actions: np.ndarray) -> np.ndarray:
        """Apply (N, 56) low-level actions in [-1, 1] for one control step, the physics alone;
        returns (N,) bool, MuJoCo reported a divergence."""
        actions = np.asarray(actions, dtype=np.float64)
        if actions.shape != (self.num_envs, self.action_size):
            raise UsageError(f"actions must be ({self.num_envs}, {self.action_size}), "
                             f"got {actions.shape}")
        self.episode_step += 1
        return self.physics.step(actions.clip(-1.0, 1.0), SUBSTEPS)

    def step(self, actions: np.ndarray) -> VectorStep:
        """`advance`, then the observations; no reward, and only a divergence ends an
        episode (info: ``diverged`` (N,) bool)."""
        diverged = self.advance(actions)
        return VectorStep(self.observe(), np.zeros(self.num_envs), diverged,
                          np.zeros(self.num_envs, dtype=bool), {"diverged": diverged})

    def observe(self) -> dict[str, np.ndarray]:
        """The observations (name -> (N, size) float32): the low level's with a zero XY
        offset, and the task's own (``task_observation``)."""
        return self.lowlevel_observations(np.zeros((self.num_envs, 2)))

    # ----------------------------------------------------------------------------- state
    def get_state(self) -> dict:
        """Everything that decides the future given the actions: the simulation states, the
        random generator, the ``state_fields`` and the scene (`_scene_state`)."""
        return {"physics": self.physics.get_state(), "rng": self._rng.bit_generator.state,
                **{name: getattr(self, name).copy() for name in self.state_fields},
                **self._scene_state()}

    def set_state(self, state: dict) -> None:
        """Restore a `get_state` of a task with the same ``num_envs``: the same actions then
        give the same numbers as the saved task would have."""
        for name in self.state_fields:
            getattr(self, name)[...] = np.asarray(state[name])
        self._rng.bit_generator.state = state["rng"]
        self._restore_scene(state)
        self.physics.set_state(np.asarray(state["physics"]))

    def _scene_state(self) -> dict:
        """What of the humanoids' models a task changes during episodes (none here)."""
        return {}

    def _restore_scene(self, state: dict) -> None:
        """Lay the models out as `get_state` saw them (the ``state_fields`` already restored)."""

    # ----------------------------------------------------------------------------- reading
    @property
    def qpos(self) -> np.ndarray:
        """(N, 63) float64 generalised positions."""
        return self.physics.state.qpos

    @property
    def lower_neck(self) -> np.ndarray:
        """(N, 3) m: the lower neck's world position (what the tasks measure)."""
        return self.physics.state.xpos[:, self._lower_neck]

    @property
    def torso_xmat(self) -> np.ndarray:
        """(N, 3, 3): the torso (thorax) frame's rotation, body to world."""
        return np.stack([data.xmat[self._torso].reshape(3, 3) for data in self.physics.datas])

    @property
    def fallen(self) -> np.ndarray:
        """(N,) bool: the lower neck is below `FALL_HEIGHT` above the terrain under it."""
        neck = self.lower_neck
        return neck[:, 2] - self.terrain_height(neck[:, :2]) < FALL_HEIGHT

    @property
    def score(self) -> np.ndarray:
        """(N,) what the task counts in the current episode (goals, platforms, spheres, steps;
        0 where it counts nothing)."""
        return np.zeros(self.num_envs, np.int64)

    def goal_points(self, env_id: int) -> np.ndarray:
        """(K, 2) m: the world XY of what humanoid ``env_id`` aims at now (goals, spheres; none
        where the task has no such points), for pictures."""
        return np.zeros((0, 2))

    def terrain_height(self, xy: np.ndarray) -> np.ndarray:
        """(N,) m: the height of the ground under each humanoid's world point ``xy`` (N, 2);
        0 on the floor (tasks with terrain override this)."""
        return np.zeros(len(xy))

    def lowlevel_observations(self, xy_offset: np.ndarray) -> dict[str, np.ndarray]:
        """The low level's observations (name -> (N, size) float32): proprioception, and
        ``xy_offset`` (N, 2), the planned root XY minus the humanoid's, (forward, left) m in
        its heading frame (0 when nothing is planned: the paper's C.3)."""
        state = self.physics.state
        walker = obs_lib.walker_motion_arrays(state, self.physics.index)
        out = obs_lib.proprioception(state, walker, self.physics.index, self.physics.sensors)
        root_xy = state.xpos[:, self.physics.index.root_body, :2]
        out["body_height"] = out["body_height"] - self.terrain_height(root_xy)[:, None]
        out["reference_xy_offset"] = np.asarray(xy_offset, dtype=np.float64)
        return {name: np.asarray(value, dtype=np.float32) for name, value in out.items()}

    def xy_offset_to(self, target_xy: np.ndarray) -> np.ndarray:
        """(N, 2): ``target_xy`` (N, 2) world XY minus the root's, in the heading frame."""
        target = np.concatenate([target_xy, np.zeros((self.num_envs, 1))], axis=-1)
        return obs_lib.xy_offset_in_heading_frame(self.physics.state, target)


class LatentControl:
    """Latents as a humanoid task's actions, for a high level: ``step(latents)`` (N, Z) has the
    frozen ``lowlevel`` (anything with ``act(observations, latent)`` -> (N, 56), e.g. a
    `LowLevelPolicy`) act on the task's low-level observations, whose XY offset is 0 (the
    paper's C.3), then steps ``env`` (a task such as `goal_tasks.GoalTaskEnv`) with those
    actions and returns what its ``step`` returns."""

    def __init__(self, env, lowlevel):
        self.env, self.lowlevel = env, lowlevel
        self.num_envs = env.num_envs

    def reset(self, env_ids: np.ndarray | None = None):
        return self.env.reset(env_ids)

    def step(self, latents):
        observations = self.env.lowlevel_observations(np.zeros((self.num_envs, 2)))
        actions = self.lowlevel.act(observations, latents)
        actions = actions.cpu().numpy() if hasattr(actions, "cpu") else np.asarray(actions)
        return self.env.step(actions)
