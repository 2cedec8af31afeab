"""DeepMimic humanoid -> V2020 hinge angles, the way AMASS poses are retargeted.

The DeepMimic humanoid is re-expressed as a skeleton in SMPL's 22-joint layout
(`DEEPMIMIC_SKELETON`) and driven through the same orientation-matching solver
(`retarget.amass.retarget_local_rotations`):

- Frames: DeepMimic's body axes (x forward, y up, z right) become SMPL's (x left, y up,
  z forward) by a turn of -90 deg about y (`BODY_TO_SMPL`); its Y-up world becomes the Z-up
  world by +90 deg about x (`WORLD_TO_Z_UP`; +x stays +x, so a clip walking along +x still
  does). A local rotation q becomes C q C^-1, the root orientation W Q C^-1.
- Joints: spherical hips, ankles, shoulders and neck drive the same SMPL joints; knees and
  elbows (hinges about their z axis) drive SMPL's knees and elbows; the single chest joint is
  spread evenly over spine1/2/3 (V2020's lowerback, upperback and thorax each take a third of
  it, so the thorax ends at the chest's orientation). Offsets come from `humanoid.urdf` (its
  units x 0.25). The skeleton stands with its arms down, so the aligned rest pose aims V2020's
  arms down with the elbow hinge lateral (`Skeleton.elbow_axis` = x).
- No source: V2020's toes, wrist twist, hands, fingers, thumbs, clavicles and head get the
  aligned rest pose (toes, clavicles and head at 0, the hand in line with the forearm, palm
  towards the thigh).
- Time: cycles are tiled first (`sources.deepmimic.tile_cycles`), then every rotation is
  slerped and the root position interpolated at t_k = k * dt from the file's own frame times
  (1/60 to 1/16 s). Placing on the ground is the pipeline's (`kinematics.ground`).
"""

from __future__ import annotations

import numpy as np

from mocapkit.kinematics import quaternions as quat
from mocapkit.kinematics.resample import check_dt
from mocapkit.retarget import smpl
from mocapkit.retarget.amass import retarget_local_rotations
from mocapkit.sources import deepmimic
from mocapkit.sources.base import Retargeted, SourceMotion

BODY_TO_SMPL = quat.about_axis(quat.AXES[1], -np.pi / 2)
"""C: DeepMimic body axes (x forward, y up, z right) -> SMPL's (x left, y up, z forward)."""
WORLD_TO_Z_UP = quat.about_axis(quat.AXES[0], np.pi / 2)
"""W: DeepMimic's Y-up world -> the Z-up world (x kept, y -> z, z -> -y)."""

SMPL_DRIVERS: dict[str, str] = {
    "L_hip": "left_hip", "R_hip": "right_hip", "L_knee": "left_knee", "R_knee": "right_knee",
    "L_ankle": "left_ankle", "R_ankle": "right_ankle", "neck": "neck",
    "L_shoulder": "left_shoulder", "R_shoulder": "right_shoulder",
    "L_elbow": "left_elbow", "R_elbow": "right_elbow",
}
"""SMPL joint -> the DeepMimic joint whose local rotation it takes (spine: the chest, spread)."""
SPINE = ("spine1", "spine2", "spine3")


def _to_smpl_frame(vector: np.ndarray) -> np.ndarray:
    return quat.rotate(BODY_TO_SMPL, np.asarray(vector, dtype=np.float64))


def _skeleton() -> smpl.Skeleton:
    """The DeepMimic humanoid in SMPL's layout: hips, knees, ankles, neck, elbows and wrists at
    the URDF's offsets; spine1 at the chest joint with spine2/3 on it; collars at the shoulder
    joints (shoulders on them); the toe base and head at the foot's and head's geometry."""
    offsets = np.zeros((smpl.NUM_JOINTS, 3))
    urdf = deepmimic.JOINT_OFFSETS
    for side, name in (("L", "left"), ("R", "right")):
        for joint, source in (("hip", "hip"), ("knee", "knee"), ("ankle", "ankle"),
                              ("collar", "shoulder"), ("elbow", "elbow"), ("wrist", "wrist")):
            offsets[smpl.joint_index(f"{side}_{joint}")] = _to_smpl_frame(urdf[f"{name}_{source}"])
        # the foot box's centre, 0.045 m ahead of the ankle (not used by the solver)
        offsets[smpl.joint_index(f"{side}_foot")] = _to_smpl_frame(
            deepmimic.URDF_SCALE * np.array([0.18, -0.09, 0.0]))
    offsets[smpl.joint_index("spine1")] = _to_smpl_frame(urdf["chest"])
    offsets[smpl.joint_index("neck")] = _to_smpl_frame(urdf["neck"])
    offsets[smpl.joint_index("head")] = _to_smpl_frame(deepmimic.URDF_SCALE * np.array([0, 0.7, 0]))
    return smpl.Skeleton("deepmimic_humanoid", offsets, pelvis_j0=np.zeros(3),
                         elbow_axis=quat.AXES[0])


DEEPMIMIC_SKELETON = _skeleton()


def smpl_local_rotations(motion: deepmimic.DeepMimicMotion) -> tuple[np.ndarray, np.ndarray]:
    """(4, 22, N) wxyz SMPL-layout local rotations (joint 0: root orientation, Z-up world) and
    (3, N) pelvis positions (m, Z-up world) of a DeepMimic motion at its own frames."""
    num_frames = motion.num_frames
    local = np.zeros((4, smpl.NUM_JOINTS, num_frames))
    local[0] = 1.0
    rotations = dict(zip(deepmimic.JOINT_NAMES, motion.joint_rotations.transpose(1, 2, 0)))
    conjugate_c = quat.conjugate(BODY_TO_SMPL)

    def in_smpl_frame(rotation: np.ndarray) -> np.ndarray:
        return quat.multiply(quat.multiply(BODY_TO_SMPL, rotation), conjugate_c)

    local[:, 0] = quat.multiply(quat.multiply(WORLD_TO_Z_UP, motion.root_rotation.T), conjugate_c)
    for joint, source in SMPL_DRIVERS.items():
        local[:, smpl.joint_index(joint)] = in_smpl_frame(rotations[source])
    chest_third = quat.slerp(quat.IDENTITY[:, None], in_smpl_frame(rotations["chest"]), 1.0 / 3)
    for joint in SPINE:
        local[:, smpl.joint_index(joint)] = chest_third
    pelvis = quat.rotate(WORLD_TO_Z_UP, motion.root_position.T)
    return local, pelvis


def resample(local: np.ndarray, pelvis: np.ndarray, source_times: np.ndarray, dt: float,
             end: float = np.inf) -> tuple[np.ndarray, np.ndarray]:
    """Rotations (4, J, N) slerped and positions (3, N) interpolated from ``source_times`` (N,)
    s to t_k = k * dt up to the last source time or ``end`` s; returns (4, J, T), (3, T)."""
    last = min(source_times[-1], end)
    times = np.arange(int(np.floor(last / dt + 1e-9)) + 1) * dt
    position = np.interp(times, source_times, np.arange(len(source_times), dtype=np.float64))
    left = np.minimum(np.floor(position + 1e-9).astype(np.int64), len(source_times) - 2)
    fraction = np.clip(position - left, 0.0, 1.0)
    rotations = quat.slerp(local[:, :, left], local[:, :, left + 1], fraction)
    rotations /= np.linalg.norm(rotations, axis=0, keepdims=True)
    positions = np.stack([np.interp(times, source_times, axis) for axis in pelvis])
    return rotations, positions


def retarget_deepmimic(source: SourceMotion, dt: float,
                       loop_seconds: float = deepmimic.DEFAULT_LOOP_SECONDS) -> Retargeted:
    """V2020 qpos (T, 63) at t_k = k * dt of a DeepMimic clip (`load_deepmimic`), cycles tiled to
    ``loop_seconds``, hinges clipped to the V2020 ranges, not yet placed on the ground. The
    report is `retarget_local_rotations`' plus ``cycles`` (1 for clips that are not cycles)."""
    dt = check_dt(dt)
    motion: deepmimic.DeepMimicMotion = source.data
    tiled = deepmimic.tile_cycles(motion, loop_seconds)
    local, pelvis = smpl_local_rotations(tiled)
    local, pelvis = resample(local, pelvis, tiled.times, dt,
                             end=loop_seconds if motion.loop else np.inf)
    retargeted = retarget_local_rotations(local, pelvis, DEEPMIMIC_SKELETON)
    period = motion.times[-1] + motion.end_duration
    retargeted.report["cycles"] = float(np.ceil(tiled.times[-1] / period - 1e-9)) if motion.loop \
        else 1.0
    return retargeted
