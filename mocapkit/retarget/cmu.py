"""CMU ASF/AMC -> V2020 qpos.

V2020 is the CMU skeleton: its hinges carry the AMC dof names and its rest body frames equal the
standard ASF ``axis`` frames, so a bone whose ASF axis equals V2020's rest frame and whose dofs
compose in V2020's hinge order (ASF ``rx ry rz`` = M = Rz·Ry·Rx = hinges rz, ry, rx) is copied
by name (deg -> rad). Any other bone is re-expressed: its world-aligned local rotation
C_s·M·C_s⁻¹ is written in V2020's rest frame C_v (M' = C_v⁻¹·C_s·M·C_s⁻¹·C_v) and decomposed
onto the body's hinges (3 hinges: intrinsic Z-Y-X Euler angles, exact; 2 or 1: the closest
rotation about those axes), with the quaternion helpers shared with AMASS (`quaternions`).

Root: the AMC root rotation (fixed-axis order of the ASF root ``order``, Y up; body frame
x = left, y = up, z = forward, as V2020's) is turned Y-up -> Z-up by the V2020 rest quaternion
(0.5, 0.5, 0.5, 0.5) (mocap z -> world x, x -> y, y -> z), so a subject walking along mocap +z
walks along world +x and every heading is kept. Root translation: ASF units -> m, scaled by
V2020 leg length / subject leg length (femur + tibia). Then resampled to t_k = k * dt (slerp for
the root rotation, lerp for positions and unwrapped hinges) and clipped to V2020's joint ranges.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import mujoco
import numpy as np
from scipy.spatial.transform import Rotation

from mocapkit.errors import InputError
from mocapkit.kinematics import quaternions as quat
from mocapkit.kinematics import v2020
from mocapkit.kinematics.resample import check_dt, resample_qpos
from mocapkit.sources.base import Retargeted, SourceMotion
from mocapkit.sources.cmu import ROTATION_DOFS, AmcMotion, AsfSkeleton

Y_UP_TO_Z_UP = Rotation.from_quat([0.5, 0.5, 0.5, 0.5])
"""Mocap (Y up) -> world (Z up): the V2020 rest root rotation (x -> y, y -> z, z -> x)."""
AXIS_TOLERANCE_RAD = 1e-4
"""ASF axes within this angle of V2020's rest frame (whose MJCF quaternions carry ~6 digits) are
taken as equal: such bones are copied."""
CLIP_TOLERANCE_RAD = 1e-6
"""Values beyond a joint range by less than this are clipped without being counted."""


@dataclass(frozen=True)
class V2020Bodies:
    """What retargeting needs of the V2020 model: per body with hinges, its rest frame (3, 3)
    in the root frame and its hinges ((axis letter, index into JOINT_NAMES), ...) in model
    order; the leg length (hip to ankle, m) and the joint ranges (56, 2) rad."""

    frames: dict[str, np.ndarray]
    hinges: dict[str, tuple[tuple[str, int], ...]]
    leg_length_m: float
    joint_range: np.ndarray


@functools.lru_cache(maxsize=1)
def v2020_bodies() -> V2020Bodies:
    model, index = v2020.shared_model()
    data = mujoco.MjData(model)
    data.qpos[3] = 1.0  # root at the origin, identity orientation: xmat = rest frame in root
    mujoco.mj_kinematics(model, data)
    hinges: dict[str, list[tuple[str, int]]] = {}
    for j, name in enumerate(v2020.JOINT_NAMES):
        hinges.setdefault(name[:-2], []).append((name[-1], j))
    frames = {}
    for body in hinges:
        body_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, v2020.WALKER_PREFIX + body)
        frames[body] = data.xmat[body_id].reshape(3, 3).copy()

    def body_offset(name: str) -> float:
        body_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, v2020.WALKER_PREFIX + name)
        return float(np.linalg.norm(model.body_pos[body_id]))

    leg = 0.5 * sum(body_offset(f"{side}{part}") for side in "lr" for part in ("tibia", "foot"))
    return V2020Bodies(frames=frames, hinges={k: tuple(v) for k, v in hinges.items()},
                       leg_length_m=leg, joint_range=index.joint_range.copy())


def _quaternion(matrix: np.ndarray) -> np.ndarray:
    """(4,) wxyz of a (3, 3) rotation matrix."""
    return Rotation.from_matrix(matrix).as_quat(scalar_first=True)


def _dof_rotations(angles: np.ndarray, axes: str) -> np.ndarray:
    """(4, N) rotations by ``angles`` (N, k) rad about fixed axes ``axes`` in that order (ASF
    dofs / root order: ``"xyz"`` applies x first, R = Rz·Ry·Rx); identity without axes."""
    if not axes:
        return np.tile(quat.IDENTITY[:, None], (1, len(angles)))
    return quat.from_axis_angles(quat.AXES[["xyz".index(a) for a in axes[::-1]]],
                                 angles[:, ::-1].T)


@dataclass(frozen=True)
class _Reexpressed:
    columns: tuple[int, ...]  # AMC columns of the bone's rotation dofs, in ASF order
    sequence: str  # e.g. "xyz": fixed-axis order of those dofs
    change: np.ndarray  # (4,) C_v⁻¹·C_s
    joints: tuple[int, ...]  # V2020 hinges (indices into JOINT_NAMES), model order
    axes: str  # their axes, e.g. "zyx"


def _hinge_plan(skeleton: AsfSkeleton, motion: AmcMotion, bodies: V2020Bodies):
    """(copy (56,) AMC column per hinge or -1, [bones to re-express])."""
    columns = motion.column_index()
    copy = np.full(v2020.NUM_JOINTS, -1, dtype=np.int64)
    reexpress = []
    for body, hinges in bodies.hinges.items():
        if body not in skeleton.bones:
            continue
        dofs = [d[1] for d in skeleton.bones[body].rotation_dofs if f"{body}.{d}" in columns]
        if not dofs:
            continue
        change = bodies.frames[body].T @ skeleton.axis_matrix(body)
        # |R - I|_F = 2·sqrt(2)·sin(angle / 2) ~ sqrt(2)·angle
        aligned = np.linalg.norm(change - np.eye(3)) < np.sqrt(2) * AXIS_TOLERANCE_RAD
        axes = "".join(axis for axis, _ in hinges)
        same_order = dofs[::-1] == [axis for axis in axes if axis in dofs]
        if aligned and same_order and set(dofs) <= set(axes):
            for axis, joint in hinges:
                if axis in dofs:
                    copy[joint] = columns[f"{body}.r{axis}"]
        else:
            reexpress.append(_Reexpressed(
                columns=tuple(columns[f"{body}.r{d}"] for d in dofs), sequence="".join(dofs),
                change=_quaternion(change), joints=tuple(joint for _, joint in hinges),
                axes=axes))
    return copy, reexpress


def source_qpos(skeleton: AsfSkeleton, motion: AmcMotion) -> tuple[np.ndarray, float]:
    """(N, 63) V2020 qpos at the source frames (not clipped) and the root translation scale
    (V2020 leg length / subject leg length)."""
    bodies = v2020_bodies()
    values = motion.values
    radians = np.deg2rad(values) if motion.degrees else values
    num_frames = len(values)
    columns = motion.column_index()
    qpos = np.zeros((num_frames, v2020.NQ))

    # Root: translation (mocap z, x, y -> world x, y, z) and rotation Y_UP·P·M·P⁻¹ (P: preset).
    scale = bodies.leg_length_m / skeleton.leg_length_m()
    translation = np.tile(skeleton.root_position, (num_frames, 1)).astype(np.float64)
    for axis, name in enumerate(("tx", "ty", "tz")):
        if f"root.{name}" in columns:
            translation[:, axis] += values[:, columns[f"root.{name}"]]
    qpos[:, 0:3] = translation[:, [2, 0, 1]] * (skeleton.length_unit_m * scale)
    root_dofs = [d for d in skeleton.root_order if d in ROTATION_DOFS]
    moved = _dof_rotations(radians[:, [columns[f"root.{d}"] for d in root_dofs]],
                           "".join(d[1] for d in root_dofs))
    preset = _quaternion(skeleton.axis_matrix("root"))
    up = Y_UP_TO_Z_UP.as_quat(scalar_first=True)
    qpos[:, 3:7] = quat.multiply(quat.multiply(quat.multiply(up, preset), moved),
                                 quat.conjugate(preset)).T

    # Hinges: copies, then re-expressed bones M' = C_v⁻¹·C_s·M·C_s⁻¹·C_v.
    copy, reexpress = _hinge_plan(skeleton, motion, bodies)
    copied = copy >= 0
    qpos[:, 7:][:, copied] = radians[:, copy[copied]]
    for bone in reexpress:
        moved = _dof_rotations(radians[:, list(bone.columns)], bone.sequence)
        local = quat.multiply(quat.multiply(bone.change, moved), quat.conjugate(bone.change))
        axes = quat.AXES[["xyz".index(axis) for axis in bone.axes]]
        qpos[:, 7 + np.array(bone.joints)] = quat.hinge_angles(local, axes).T
    return qpos, scale


def clip_to_ranges(qpos: np.ndarray) -> tuple[np.ndarray, float]:
    """Clip (T, 63) hinges to V2020's ranges in place. Returns (T, 56) bool: beyond the range by
    more than `CLIP_TOLERANCE_RAD`, and the largest excess in degrees."""
    low, high = v2020_bodies().joint_range.T
    hinges = qpos[:, 7:]
    excess = np.maximum(low - hinges, hinges - high)
    np.clip(hinges, low, high, out=hinges)
    return excess > CLIP_TOLERANCE_RAD, float(np.degrees(max(excess.max(initial=0.0), 0.0)))


def retarget_cmu(source: SourceMotion, dt: float) -> Retargeted:
    """V2020 qpos (T, 63) at t_k = k * dt of a `load_cmu` clip, hinges clipped to V2020's
    ranges (``clipped_frames``: output frames with a hinge clipped; ``clipped_joints``: hinge
    names clipped at least once); ``report``: ``leg_length_scale`` (root translation factor)
    and ``max_clip_deg`` (largest clipped excess)."""
    dt = check_dt(dt)
    clip = source.data
    if clip.motion.num_frames < 1:
        raise InputError(source.path, "no frames")
    qpos, scale = source_qpos(clip.skeleton, clip.motion)
    qpos = resample_qpos(qpos, source.fps, dt)
    clipped, max_clip_deg = clip_to_ranges(qpos)
    return Retargeted(
        qpos=qpos,
        clipped_frames=int(clipped.any(axis=1).sum()),
        clipped_joints=[v2020.JOINT_NAMES[j] for j in np.flatnonzero(clipped.any(axis=0))],
        report={"leg_length_scale": scale, "max_clip_deg": max_clip_deg},
    )
