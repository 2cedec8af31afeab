"""Kinematic plausibility figures of generated V2020 motion (reported, never corrected).

- joint limits: hinge angles outside `ModelIndex.joint_range`;
- feet: `retarget.ground.ground_offset` on the motion as it stands (the clip is not re-placed):
  the offset that would put the feet on the floor, foot skate over contact frames, contact
  fraction; and the deepest foot point below z = 0 as the motion stands.
"""

from __future__ import annotations

import mujoco
import numpy as np

from mocapkit.kinematics import v2020
from mocapkit.kinematics.ground import foot_points, ground_offset
from mocapkit.kinematics.motion_arrays import BodyKinematics, body_kinematics


def joint_limit_report(qpos: np.ndarray, joint_range: np.ndarray) -> dict[str, float]:
    """(T, 63) qpos against (56, 2) hinge ranges (rad): frames with any hinge out of range,
    their fraction, the out-of-range values and the largest excess (degrees)."""
    joints = np.asarray(qpos)[:, 7:]
    low, high = joint_range[:, 0], joint_range[:, 1]
    excess = np.maximum(low - joints, 0.0) + np.maximum(joints - high, 0.0)
    outside = excess > 1e-6
    return {
        "joint_limit_violation_frames": int(outside.any(axis=1).sum()),
        "joint_limit_violation_fraction": float(outside.any(axis=1).mean()) if len(joints) else 0.0,
        "joint_limit_violation_values": int(outside.sum()),
        "max_joint_limit_violation_deg": float(np.degrees(excess.max(initial=0.0))),
    }


def feet_report(kinematics: BodyKinematics, dt: float) -> dict[str, float]:
    """Foot skate (cm/s), ground offset (cm) and penetration (cm) of the motion as it stands."""
    offset, report = ground_offset(kinematics, dt)
    lowest = float(foot_points(kinematics)[..., 2].min())
    return {
        "foot_skate_cm_per_s": report["foot_skate_cm_per_s"],
        "contact_fraction": report["contact_fraction"],
        "ground_offset_cm": 100.0 * offset,
        "max_penetration_cm": 100.0 * max(0.0, -lowest),
    }


def plausibility(qpos: np.ndarray, dt: float, model: mujoco.MjModel | None = None,
                 kinematics: BodyKinematics | None = None) -> dict[str, float]:
    """Joint-limit and feet figures of (T, 63) qpos at step dt (s); ``kinematics``:
    `body_kinematics(model, qpos)` if already computed."""
    if model is None:
        model, index = v2020.shared_model()
    else:
        index = v2020.ModelIndex.of(model)
    kinematics = kinematics if kinematics is not None else body_kinematics(model, qpos)
    return {**joint_limit_report(qpos, index.joint_range), **feet_report(kinematics, dt)}
