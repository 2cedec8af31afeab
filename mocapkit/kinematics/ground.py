"""Ground placement and (opt-in) canonical start pose of V2020 clips; source-agnostic.

`place_on_ground` shifts a whole clip vertically by one constant so that its feet touch z = 0
where they are in contact. Feet are V2020's real foot and toe geoms (capsules and spheres, as
MuJoCo places them; boxes are handled too). A foot is *in contact* in a frame when the lowest
point of its geoms is both

- low: within `CONTACT_HEIGHT_M` of the clip's floor level (the `FLOOR_QUANTILE` quantile of
  the lowest point over slow frames), and
- slow: the lowest geom point moves slower than `CONTACT_SPEED_M_S` (central differences).

A jump's apex is slow but not low, so it never counts. Per contact frame the lowest point of
the feet in contact is taken; the offset puts the `CONTACT_QUANTILE` quantile of those at z = 0
(a low quantile: feet in contact barely penetrate, yet a few odd frames cannot lift the clip).
"""

from __future__ import annotations

import mujoco
import numpy as np

from mocapkit.kinematics import quaternions as quat
from mocapkit.kinematics import v2020
from mocapkit.kinematics.motion_arrays import BodyKinematics, body_kinematics, rotation_matrices

CONTACT_HEIGHT_M = 0.05
CONTACT_SPEED_M_S = 0.35
FLOOR_QUANTILE = 0.10
CONTACT_QUANTILE = 0.05


def foot_geom_groups(model: mujoco.MjModel) -> dict[str, np.ndarray]:
    """Geom ids of each foot (``"left"``: lfoot + ltoes, ``"right"``: rfoot + rtoes)."""
    groups = {}
    for side, prefix in (("left", "l"), ("right", "r")):
        bodies = [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, v2020.WALKER_PREFIX + name)
                  for name in (f"{prefix}foot", f"{prefix}toes")]
        groups[side] = np.flatnonzero(np.isin(model.geom_bodyid, bodies))
    return groups


def lowest_points(model: mujoco.MjModel, geoms: np.ndarray, xpos: np.ndarray,
                  xmat: np.ndarray) -> np.ndarray:
    """(T, G, 3) world point of lowest z of each geom (sphere, capsule or box)."""
    types = model.geom_type[geoms]
    sizes = model.geom_size[geoms]
    points = xpos.copy()
    down = np.zeros(3)
    down[2] = -1.0
    sphere = types == mujoco.mjtGeom.mjGEOM_SPHERE
    capsule = types == mujoco.mjtGeom.mjGEOM_CAPSULE
    box = types == mujoco.mjtGeom.mjGEOM_BOX
    unsupported = ~(sphere | capsule | box)
    if unsupported.any():
        raise ValueError(f"foot geom types {sorted(set(types[unsupported]))} not supported")
    radius = np.where(sphere | capsule, sizes[:, 0], 0.0)
    # capsule: the lower end of its axis (local z, half-length size[1]), then the radius down
    axis = xmat[..., :, 2]
    half = np.where(capsule, sizes[:, 1], 0.0)
    points -= (np.sign(axis[..., 2]) * half)[..., None] * axis
    # box: the corner reached by stepping each local axis against its world z component
    box_half = np.where(box[:, None], sizes, 0.0)
    points -= np.einsum("tgij,tgj->tgi", xmat, np.sign(xmat[..., 2, :]) * box_half)
    points += radius[:, None] * down
    return points


def foot_points(kinematics: BodyKinematics) -> np.ndarray:
    """(T, G, 3) lowest world points of all foot geoms (left foot's first)."""
    groups = foot_geom_groups(kinematics.model)
    geoms = np.concatenate(list(groups.values()))
    return lowest_points(kinematics.model, geoms, *kinematics.geom_poses(geoms))


def _foot_tracks(kinematics: BodyKinematics, dt: float):
    """Per foot (left, right): the height of its lowest geom point (2, T) and that point's
    velocity (2, T, 3) (central differences of the same geom's point, one-sided at the ends);
    and the lowest points of all foot geoms (T, G, 3)."""
    groups = foot_geom_groups(kinematics.model)
    points = foot_points(kinematics)
    num_frames = len(points)
    velocity = np.gradient(points, dt, axis=0) if num_frames > 1 else np.zeros_like(points)
    frames = np.arange(num_frames)
    heights, velocities, start = [], [], 0
    for ids in groups.values():
        foot = slice(start, start + len(ids))
        lowest = points[:, foot, 2].argmin(axis=1)
        heights.append(points[frames, start + lowest, 2])
        velocities.append(velocity[frames, start + lowest])
        start += len(ids)
    return np.stack(heights), np.stack(velocities), points


def place_on_ground(qpos: np.ndarray, dt: float, model: mujoco.MjModel | None = None
                    ) -> tuple[np.ndarray, dict[str, float]]:
    """Shift (T, 63) qpos vertically so the feet touch z = 0 in contact frames; returns the
    shifted copy and the report of `ground_offset`."""
    if model is None:
        model, _ = v2020.shared_model()
    qpos = np.array(qpos, dtype=np.float64)
    if not len(qpos):
        raise ValueError("place_on_ground needs at least one frame")
    offset, report = ground_offset(body_kinematics(model, qpos), dt)
    qpos[:, 2] += offset
    return qpos, report


def ground_offset(kinematics: BodyKinematics, dt: float) -> tuple[float, dict[str, float]]:
    """The constant vertical offset (m) that puts a clip's feet on z = 0 in contact frames.

    Returns it and a report: ``ground_offset_m`` (to add to root z),
    ``max_penetration_cm`` (deepest foot/toe geom point below z = 0 after placement, any
    frame), ``foot_skate_cm_per_s`` (mean horizontal speed of a foot's lowest point over the
    frames it is in contact), ``contact_fraction`` (frames with a foot in contact). A clip
    whose feet are never slow and low (e.g. held in the air) takes its lowest frames as
    contact.
    """
    heights, velocities, points = _foot_tracks(kinematics, dt)
    slow = np.linalg.norm(velocities, axis=2) < CONTACT_SPEED_M_S
    floor = np.quantile(heights[slow] if slow.any() else heights, FLOOR_QUANTILE)
    contact = slow & (heights < floor + CONTACT_HEIGHT_M)
    if not contact.any():
        contact = heights <= heights.min()
    in_contact = contact.any(axis=0)
    lowest_in_contact = np.where(contact, heights, np.inf).min(axis=0)[in_contact]
    offset = -float(np.quantile(lowest_in_contact, CONTACT_QUANTILE))
    skate = np.linalg.norm(velocities[..., :2], axis=2)[contact].mean()
    report = {
        "ground_offset_m": offset,
        "max_penetration_cm": 100.0 * max(0.0, -float(points[..., 2].min() + offset)),
        "foot_skate_cm_per_s": 100.0 * float(skate),
        "contact_fraction": float(in_contact.mean()),
    }
    return offset, report


def heading(quaternion: np.ndarray) -> np.ndarray:
    """(T,) yaw (rad) of V2020 root quaternions (T, 4) wxyz: the angle of the body's forward
    axis (local z) in the world XY plane, from +x towards +y (the left axis when it is
    vertical)."""
    axes = rotation_matrices(np.asarray(quaternion, dtype=np.float64))  # columns: body axes
    forward, left = axes[..., :2, 2], axes[..., :2, 0]
    use_left = np.linalg.norm(forward, axis=-1) < 1e-6
    direction = np.where(use_left[..., None], np.stack([left[..., 1], -left[..., 0]], -1),
                         forward)
    return np.arctan2(direction[..., 1], direction[..., 0])


def canonicalize(qpos: np.ndarray) -> np.ndarray:
    """(T, 63) copy of a clip moved to start at the origin (XY) facing +x: the first frame's
    heading is removed from the whole clip (a rotation about world z through the first root
    position); heights and hinges unchanged."""
    qpos = np.array(qpos, dtype=np.float64)
    if not len(qpos):
        return qpos
    yaw = float(heading(qpos[0, 3:7]))
    cos, sin = np.cos(-yaw), np.sin(-yaw)
    offset = qpos[:, :2] - qpos[0, :2]
    qpos[:, 0] = cos * offset[:, 0] - sin * offset[:, 1]
    qpos[:, 1] = sin * offset[:, 0] + cos * offset[:, 1]
    turn = quat.about_axis(quat.AXES[2], -yaw)  # about world z, premultiplied
    qpos[:, 3:7] = quat.multiply(turn, qpos[:, 3:7].T).T
    return qpos
