"""What both batched simulators (`envs.ant.AntBatch`, `envs.physics.HumanoidBatch`) do to
their N ``MjData`` over one shared ``MjModel``."""

from __future__ import annotations

import mujoco
import numpy as np


def reset_datas(model: mujoco.MjModel, datas: list[mujoco.MjData], env_ids: np.ndarray,
                qpos: np.ndarray, qvel: np.ndarray, warnings: np.ndarray) -> None:
    """Reset ``datas[env]`` for each of ``env_ids`` (K,) as MuJoCo environments do:
    ``mj_resetData``, qpos (K, nq) and qvel (K, nv) set, ``mj_forward``; ``warnings[env]``
    becomes the number of MuJoCo warnings that raised."""
    for k, env in enumerate(env_ids):
        data = datas[env]
        mujoco.mj_resetData(model, data)
        data.qpos[:] = qpos[k]
        data.qvel[:] = qvel[k]
        mujoco.mj_forward(model, data)
        warnings[env] = data.warning.number.sum()
