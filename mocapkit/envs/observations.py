"""Observations of the tracking environment, batched: (N, size) float arrays by name.

Proprioception uses dm_control's V2020 walker observable names and definitions (without the
``walker/`` prefix); joint-indexed observations are in actuator (alphabetical) order like
dm_control's ``observable_joints``:

  joints_pos (56) rad, joints_vel (56) rad/s, actuator_activation (56) filtered controls,
  body_height (1) m root z, end_effectors_pos (12) m root frame (rradius, lradius, rfoot,
  lfoot), appendages_pos (15) m root frame (end effectors + head), world_zaxis (3) world z in
  the root frame, sensors_gyro (3) rad/s, sensors_velocimeter (3) m/s, sensors_accelerometer (3)
  m/s^2, sensors_touch (10) 1.0 where contact force > 1e-3 N, sensors_torque (6)
  tanh(2 torque / 60) at the shoulders.

Reference observations of dm_control's tracking task, for reference frames t + s, s in
``ref_steps`` (S steps, frame-major then body): reference_rel_joints (56 S),
reference_rel_bodies_pos_global (93 S), reference_rel_bodies_pos_local (93 S),
reference_rel_bodies_quats (124 S), reference_ego_bodies_quats (124 S),
reference_rel_root_quat (4 S), reference_rel_root_pos_local (3 S), reference_appendages_pos
(15 S). Quaternion differences are conj(source) * target, wxyz.

Task observations (mocapkit's, not dm_control's): reference_latent (d) z at frame t + k;
reference_xy_offset (2) m, reference root XY at frame t minus the walker's root XY, expressed in
the walker's heading frame (forward = root z axis projected on the floor, then left).
"""

from __future__ import annotations

import numpy as np

from mocapkit.envs.physics import TORQUE_SCALE, TOUCH_THRESHOLD, PhysicsState, SensorSlices
from mocapkit.envs.references import ReferenceClips
from mocapkit.kinematics import quaternions as quat
from mocapkit.kinematics.v2020 import ModelIndex

PROPRIOCEPTION: dict[str, int] = {
    "joints_pos": 56, "joints_vel": 56, "actuator_activation": 56, "body_height": 1,
    "end_effectors_pos": 12, "appendages_pos": 15, "world_zaxis": 3, "sensors_gyro": 3,
    "sensors_velocimeter": 3, "sensors_accelerometer": 3, "sensors_touch": 10,
    "sensors_torque": 6,
}
"""Proprioceptive observation names and sizes."""

REFERENCE_OBSERVATIONS: dict[str, int] = {
    "reference_rel_joints": 56, "reference_rel_bodies_pos_global": 93,
    "reference_rel_bodies_pos_local": 93, "reference_rel_bodies_quats": 124,
    "reference_ego_bodies_quats": 124, "reference_rel_root_quat": 4,
    "reference_rel_root_pos_local": 3, "reference_appendages_pos": 15,
}
"""dm_control reference observation names and sizes per reference step."""


def quat_diff(source: np.ndarray, target: np.ndarray) -> np.ndarray:
    """conj(source) * target of wxyz quaternions (..., 4), broadcasting: the rotation from
    source to target (dm_control's)."""
    product = quat.multiply(quat.conjugate(np.moveaxis(source, -1, 0)),
                            np.moveaxis(target, -1, 0))
    return np.moveaxis(product, 0, -1)


def walker_motion_arrays(state: PhysicsState, index: ModelIndex) -> dict[str, np.ndarray]:
    """The humanoids' state as the clip arrays of the same names (`motion_arrays`; dm_control's
    walker `get_features`), float64 (N, dim): position,
    quaternion, joints, joints_velocity, center_of_mass, appendages (15, root frame),
    body_positions (93), body_quaternions (124)."""
    num_envs = state.num_envs
    root_position = state.xpos[:, index.root_body]
    appendages = np.einsum("nbi,nij->nbj",
                           state.xpos[:, index.appendage_bodies] - root_position[:, None],
                           state.root_xmat)
    return {
        "position": state.qpos[:, 0:3],
        "quaternion": state.qpos[:, 3:7],
        "joints": state.qpos[:, 7:],
        "joints_velocity": state.qvel[:, 6:],
        "center_of_mass": state.center_of_mass,
        "appendages": appendages.reshape(num_envs, -1),
        "body_positions": state.xpos[:, index.tracked_bodies].reshape(num_envs, -1),
        "body_quaternions": state.xquat[:, index.tracked_bodies].reshape(num_envs, -1),
    }


def proprioception(state: PhysicsState, walker: dict[str, np.ndarray], index: ModelIndex,
                   sensors: SensorSlices) -> dict[str, np.ndarray]:
    """`PROPRIOCEPTION` observations (N, size) float64 of the humanoids."""
    joint_order = index.actuator_joint
    data = state.sensordata
    return {
        "joints_pos": walker["joints"][:, joint_order],
        "joints_vel": walker["joints_velocity"][:, joint_order],
        "actuator_activation": state.act,
        "body_height": state.xpos[:, index.root_body, 2:3],
        "end_effectors_pos": data[:, sensors.end_effectors],
        "appendages_pos": walker["appendages"],
        "world_zaxis": state.root_xmat[:, 2, :],
        "sensors_gyro": data[:, sensors.gyro],
        "sensors_velocimeter": data[:, sensors.velocimeter],
        "sensors_accelerometer": data[:, sensors.accelerometer],
        "sensors_touch": (data[:, sensors.touch] > TOUCH_THRESHOLD).astype(np.float64),
        "sensors_torque": np.tanh(2.0 * data[:, sensors.torque] / TORQUE_SCALE),
    }


def reference_observations(names: tuple[str, ...], state: PhysicsState,
                           walker: dict[str, np.ndarray], index: ModelIndex,
                           references: ReferenceClips, rows: np.ndarray) -> dict[str, np.ndarray]:
    """dm_control reference observations ``names`` (N, size * S), float64, for reference
    table rows (N, S) of the frames t + ref_steps."""
    num_envs = len(rows)
    root_xmat = state.root_xmat
    out = {}

    def bodies(values: np.ndarray, width: int) -> np.ndarray:  # (N, S, 31 w) -> (N, S, 31, w)
        return values.reshape(num_envs, values.shape[1], -1, width)

    def flat(values: np.ndarray) -> np.ndarray:
        return values.reshape(num_envs, -1)

    for name in names:
        if name == "reference_rel_joints":
            diff = references.get("joints", rows) - walker["joints"][:, None]
            value = diff[..., index.actuator_joint]
        elif name in ("reference_rel_bodies_pos_global", "reference_rel_bodies_pos_local"):
            value = bodies(references.get("body_positions", rows)
                           - walker["body_positions"][:, None], 3)
            if name.endswith("local"):
                value = np.einsum("nsbi,nij->nsbj", value, root_xmat)
        elif name == "reference_rel_bodies_quats":
            value = quat_diff(bodies(walker["body_quaternions"][:, None], 4),
                              bodies(references.get("body_quaternions", rows), 4))
        elif name == "reference_ego_bodies_quats":
            value = quat_diff(references.get("quaternion", rows)[:, :, None],
                              bodies(references.get("body_quaternions", rows), 4))
        elif name == "reference_rel_root_quat":
            value = quat_diff(walker["quaternion"][:, None], references.get("quaternion", rows))
        elif name == "reference_rel_root_pos_local":
            value = np.einsum("nsi,nij->nsj",
                              references.get("position", rows) - walker["position"][:, None],
                              root_xmat)
        elif name == "reference_appendages_pos":
            value = references.get("appendages", rows)
        else:
            raise KeyError(f"unknown reference observation {name!r}")
        out[name] = flat(value)
    return out


def xy_offset_in_heading_frame(state: PhysicsState, reference_position: np.ndarray
                               ) -> np.ndarray:
    """(N, 2) m: reference root XY minus walker root XY as (forward, left) in the walker's
    heading frame; world axes where the root z axis is vertical (no heading)."""
    offset = reference_position[:, :2] - state.qpos[:, :2]
    forward = state.root_xmat[:, :2, 2]  # root z axis (body forward), world XY
    norm = np.linalg.norm(forward, axis=-1, keepdims=True)
    forward = np.where(norm > 1e-6, forward / np.maximum(norm, 1e-12), [1.0, 0.0])
    left = np.stack([-forward[:, 1], forward[:, 0]], axis=-1)
    return np.stack([np.sum(offset * forward, axis=-1), np.sum(offset * left, axis=-1)], axis=-1)
