"""N gymnasium Ants simulated side by side with plain `mujoco` (one MjData each, one shared
MjModel), built and stepped exactly as gymnasium-robotics 1.4.2's ``AntMazeEnv`` builds and
steps its ant, in an open arena (no maze blocks).

``AntMazeEnv`` loads gymnasium's ``envs/mujoco/assets/ant.xml`` (RK4, timestep 0.01 s, 8 motors
of gear 150 with ctrlrange [-1, 1]), adds the maze's box geoms and a target site, and wraps it in
gymnasium's ``AntEnv`` (frame_skip 5: one control step = 0.05 s; ``reset_noise_scale=0``;
positions kept in the observation; its unhealthy termination is ignored by the maze). Here the
same XML is loaded unchanged: without blocks the arena is the XML's floor plane, and the
target site has no physical effect.

* reset (``MujocoEnv.reset`` + ``AntEnv.reset_model``): ``mj_resetData``, qpos = the model's
  qpos0 with the torso at the given xy (z 0.75 m, upright, joints 0), qvel = 0, ``mj_forward``;
* step (``MujocoEnv.do_simulation``): ctrl = action (MuJoCo clamps it to [-1, 1]), then
  ``mj_step`` x 5. gymnasium's extra ``mj_rnePostConstraint`` only fills cacc/cfrc fields that
  neither the dynamics nor the 27-d observation read, so it is skipped;
* observation (AntMaze's ``observation``): qpos[2:] (13: torso z, quaternion wxyz, 8 hinges)
  and qvel (14: world linear velocity, body-frame angular velocity, 8 hinges) = 27 float64;
  AntMaze's ``achieved_goal`` is qpos[:2].

Measured here (1 core, 64 ants): this serial loop and `mujoco.rollout` (1 thread, state copied
in and out every control step) both step ~4,200 control steps/s; physics (RK4 x 5) dominates,
and rollout cannot carry the solver warm start across calls, so the loop (bit-identical to
gymnasium) is used. `benchmarks/antgoal.py` measures it against gymnasium's own env.
"""

from __future__ import annotations

from pathlib import Path

import mujoco
import numpy as np

from mocapkit.envs.mjdata_batch import get_states, reset_datas, set_states

FRAME_SKIP = 5
"""Physics steps per control step (gymnasium's ``AntEnv``)."""
OBSERVATION_SIZE = 27
"""AntMaze's ``observation``: qpos[2:] (13) + qvel (14)."""
ACTION_SIZE = 8
NQ, NV = 15, 14


def ant_xml_path() -> Path:
    """gymnasium's ``envs/mujoco/assets/ant.xml``: the file ``AntMazeEnv`` builds its ant from."""
    import gymnasium.envs.mujoco

    return Path(gymnasium.envs.mujoco.__file__).parent / "assets" / "ant.xml"


def load_ant_model() -> mujoco.MjModel:
    """The gymnasium Ant's MjModel (timestep 0.01 s)."""
    return mujoco.MjModel.from_xml_path(str(ant_xml_path()))


def observations_of(qpos: np.ndarray, qvel: np.ndarray) -> np.ndarray:
    """(..., 27) AntMaze observations from qpos (..., 15) and qvel (..., 14)."""
    return np.concatenate([qpos[..., 2:], qvel], axis=-1)


class AntBatch:
    """N ants on a floor (a `vector.PhysicsBatch`). ``qpos`` (N, 15) and ``qvel`` (N, 14)
    float64 are refreshed by every `reset`, `place`, `step` and `set_state`;
    ``control_timestep`` is 0.05 s."""

    def __init__(self, num_envs: int):
        self.model = load_ant_model()
        self.datas = tuple(mujoco.MjData(self.model) for _ in range(num_envs))
        self.num_envs = num_envs
        self.control_timestep = float(self.model.opt.timestep) * FRAME_SKIP
        self.init_qpos = self.model.qpos0.copy()  # gymnasium's init_qpos: z 0.75, upright
        self.qpos = np.zeros((num_envs, self.model.nq))
        self.qvel = np.zeros((num_envs, self.model.nv))
        self._warnings = np.zeros(num_envs, dtype=np.int64)

    def reset(self, env_ids: np.ndarray, xy: np.ndarray | None = None) -> None:
        """Reset ants ``env_ids`` (K,) to AntMaze's start state with the torso at ``xy``
        (K, 2) m (default the origin)."""
        qpos = np.tile(self.init_qpos, (len(env_ids), 1))
        if xy is not None:
            qpos[:, :2] = xy
        self.place(env_ids, qpos, np.zeros((len(env_ids), self.model.nv)))

    def place(self, env_ids: np.ndarray, qpos: np.ndarray, qvel: np.ndarray) -> None:
        """gymnasium's reset of ants ``env_ids`` (K,) to qpos (K, 15), qvel (K, 14):
        ``mj_resetData``, set, ``mj_forward``."""
        reset_datas(self.model, self.datas, env_ids, qpos, qvel, self._warnings)
        for env in env_ids:
            self.qpos[env] = self.datas[env].qpos
            self.qvel[env] = self.datas[env].qvel

    def step(self, actions: np.ndarray) -> np.ndarray:
        """Apply actions (N, 8) (clamped to [-1, 1] by MuJoCo) for `FRAME_SKIP` physics steps.
        Returns (N,) bool: MuJoCo raised a warning (e.g. a diverged, auto-reset state)."""
        model, step = self.model, mujoco.mj_step
        qpos, qvel, warnings = self.qpos, self.qvel, self._warnings
        diverged = np.zeros(self.num_envs, dtype=bool)
        for env, data in enumerate(self.datas):
            data.ctrl[:] = actions[env]
            step(model, data, FRAME_SKIP)
            qpos[env] = data.qpos
            qvel[env] = data.qvel
            count = data.warning.number.sum()
            diverged[env] = count != warnings[env]
            warnings[env] = count
        return diverged

    def observations(self) -> np.ndarray:
        """(N, 27) float64 AntMaze observations."""
        return observations_of(self.qpos, self.qvel)

    @property
    def xy(self) -> np.ndarray:
        """(N, 2) torso xy (m; AntMaze's ``achieved_goal``), a view of ``qpos``."""
        return self.qpos[:, :2]

    # -- checkpointing -----------------------------------------------------------------------------
    def get_state(self) -> np.ndarray:
        """(N, S) float64 ``mj_getState(mjSTATE_INTEGRATION)`` of every ant (time, qpos, qvel,
        warm start, controls, ...): enough to continue bit for bit (`set_state`)."""
        return get_states(self.model, self.datas)

    def set_state(self, states: np.ndarray) -> None:
        """Restore `get_state`'s (N, S) states (then ``mj_forward``)."""
        set_states(self.model, self.datas, states, self._warnings, "ant")
        for env, data in enumerate(self.datas):
            self.qpos[env] = data.qpos
            self.qvel[env] = data.qvel
