"""What both batched simulators (`envs.ant.AntBatch`, `envs.physics.HumanoidBatch`) do to
their N ``MjData`` over one shared ``MjModel``: resets, and the states checkpoints keep."""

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


STATE_SPEC = mujoco.mjtState.mjSTATE_INTEGRATION
"""What a checkpoint keeps of each simulation: time, qpos, qvel, act, warm start, controls,
applied forces; enough to continue bit for bit."""


def get_states(model: mujoco.MjModel, datas: list[mujoco.MjData]) -> np.ndarray:
    """(N, S) float64 ``mj_getState(STATE_SPEC)`` of every data."""
    states = np.empty((len(datas), mujoco.mj_stateSize(model, STATE_SPEC)))
    for env, data in enumerate(datas):
        mujoco.mj_getState(model, data, states[env], STATE_SPEC)
    return states


def set_states(model: mujoco.MjModel, datas: list[mujoco.MjData], states: np.ndarray,
               warnings: np.ndarray, what: str) -> None:
    """Restore `get_states`'s (N, S) ``states`` into ``datas`` (then ``mj_forward``);
    ``warnings[env]`` becomes each data's MuJoCo warning count. ValueError names ``what``
    (e.g. "ant") when the shape is not (N, S)."""
    states = np.ascontiguousarray(states, dtype=np.float64)
    expected = (len(datas), mujoco.mj_stateSize(model, STATE_SPEC))
    if states.shape != expected:
        raise ValueError(f"expected {expected} {what} states, got {states.shape}")
    for env, data in enumerate(datas):
        mujoco.mj_setState(model, data, states[env], STATE_SPEC)
        mujoco.mj_forward(model, data)
        warnings[env] = data.warning.number.sum()
