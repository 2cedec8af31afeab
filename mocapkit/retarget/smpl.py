"""The mean-shape SMPL body skeleton (22 body joints) and its vectorised forward kinematics.

Only published joint offsets are used (design.md section 3: mean-shape child - parent offsets
as in the BSD-licensed PHC assets); no licensed SMPL model file is needed, read or shipped. The
body joints of SMPL+H and SMPL-X are the same 22 joints in the same order, so AMASS releases of
both models drive this skeleton. Body shape (``betas``) is ignored: every clip is replayed on the
mean shape.

Frames: the body-model frame is x = left, y = up, z = forward; at the zero pose every joint
frame equals it. A joint's local rotation turns the bones below it, in its parent's frame.
The pelvis joint sits at J0 = ``PELVIS_J0`` in the body-model frame and the root rotation
turns the body about it, so pelvis_world = trans + J0 (J0 is *not* rotated by the root
orientation; the real AMASS sample's pelvis markers confirm it, see tests/test_amass.py).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mocapkit.kinematics import quaternions as quat

JOINT_NAMES: tuple[str, ...] = (
    "pelvis", "L_hip", "R_hip", "spine1", "L_knee", "R_knee", "spine2", "L_ankle", "R_ankle",
    "spine3", "L_foot", "R_foot", "neck", "L_collar", "R_collar", "head", "L_shoulder",
    "R_shoulder", "L_elbow", "R_elbow", "L_wrist", "R_wrist",
)
"""The 22 body joints, in AMASS pose order (poses[:, 3*j:3*j+3] is joint j's axis-angle)."""
NUM_JOINTS = len(JOINT_NAMES)
PARENTS = np.array([-1, 0, 0, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 9, 9, 12, 13, 14, 16, 17, 18, 19])
"""Parent joint index of each joint (-1 for the pelvis)."""

MEAN_SHAPE_OFFSETS = np.array([
    [0.0, 0.0, 0.0],
    [0.0695, -0.0914, -0.0068], [-0.0677, -0.0905, -0.0043], [-0.0025, 0.1090, -0.0267],
    [0.0343, -0.3752, -0.0045], [-0.0383, -0.3826, -0.0089], [0.0055, 0.1352, 0.0011],
    [-0.0136, -0.3980, -0.0437], [0.0158, -0.3984, -0.0423], [0.0015, 0.0529, 0.0254],
    [0.0264, -0.0558, 0.1193], [-0.0254, -0.0481, 0.1233], [-0.0028, 0.2139, -0.0429],
    [0.0788, 0.1217, -0.0341], [-0.0818, 0.1188, -0.0386], [0.0052, 0.0650, 0.0513],
    [0.0910, 0.0305, -0.0089], [-0.0960, 0.0326, -0.0091], [0.2596, -0.0128, -0.0275],
    [-0.2537, -0.0133, -0.0214], [0.2492, 0.0090, -0.0012], [-0.2553, 0.0078, -0.0056],
])
"""(22, 3) m, body-model frame: each joint's offset from its parent at the zero pose."""

PELVIS_J0 = np.array([-0.0018, -0.2233, 0.0282])
"""Mean-shape pelvis joint position J0 (m, body-model frame): pelvis_world = trans + J0."""


def joint_index(name: str) -> int:
    """Index of a joint in `JOINT_NAMES`."""
    return JOINT_NAMES.index(name)


@dataclass(frozen=True, eq=False)
class Skeleton:
    """A source skeleton in SMPL's 22-joint layout (`JOINT_NAMES`, `PARENTS`), which the
    orientation-matching retargeter (`retarget.amass`) drives V2020 from.

    ``offsets`` (22, 3) m, body-model frame (x = left, y = up, z = forward; every joint frame
    equals it at the zero pose): each joint's offset from its parent at the zero pose.
    ``pelvis_j0`` (3,) m: the pelvis joint in the body-model frame (pelvis_world = trans + J0,
    not rotated by the root). ``elbow_axis`` (3,) unit: the elbow flexion axis at the zero pose
    (SMPL's T-pose: vertical y; an arms-down skeleton: lateral x).
    """

    name: str
    offsets: np.ndarray
    pelvis_j0: np.ndarray
    elbow_axis: np.ndarray

    @property
    def leg_length(self) -> float:
        """Hip->knee + knee->ankle length (m), mean of both legs."""
        return float(np.mean([np.linalg.norm(self.offsets[joint_index(f"{side}_knee")])
                              + np.linalg.norm(self.offsets[joint_index(f"{side}_ankle")])
                              for side in "LR"]))

    @property
    def hip_centre(self) -> np.ndarray:
        """Midpoint of the hip joints in the pelvis frame (m)."""
        return 0.5 * (self.offsets[joint_index("L_hip")] + self.offsets[joint_index("R_hip")])

    def zero_pose_positions(self) -> np.ndarray:
        """(22, 3) joint positions (m) of the zero pose, pelvis at the origin, body-model
        frame."""
        positions = np.zeros((NUM_JOINTS, 3))
        for joint in range(1, NUM_JOINTS):
            positions[joint] = positions[PARENTS[joint]] + self.offsets[joint]
        return positions

    def joint_positions(self, orientations: np.ndarray, pelvis_positions: np.ndarray
                        ) -> np.ndarray:
        """World joint positions (3, 22, T) m from world orientations (4, 22, T) and pelvis
        positions (3, T)."""
        positions = np.empty((3,) + orientations.shape[1:])
        positions[:, 0] = pelvis_positions
        for joint in range(1, NUM_JOINTS):
            parent = PARENTS[joint]
            positions[:, joint] = positions[:, parent] + quat.rotate(orientations[:, parent],
                                                                     self.offsets[joint])
        return positions


MEAN_SHAPE = Skeleton("smpl_mean_shape", MEAN_SHAPE_OFFSETS, PELVIS_J0, quat.AXES[1])
"""The mean-shape SMPL skeleton that AMASS clips are replayed on."""
LEG_LENGTH = MEAN_SHAPE.leg_length
"""Mean-shape hip->knee + knee->ankle length (m), mean of both legs (~0.78)."""
HIP_CENTRE = MEAN_SHAPE.hip_centre
"""Midpoint of the mean-shape hip joints in the pelvis frame (m)."""


def zero_pose_positions() -> np.ndarray:
    """(22, 3) joint positions (m) of the mean-shape zero pose (`Skeleton.zero_pose_positions`)."""
    return MEAN_SHAPE.zero_pose_positions()


def global_orientations(local_rotations: np.ndarray) -> np.ndarray:
    """World joint orientations (4, 22, T) from local rotations (4, 22, T) (component-first
    wxyz quaternions, `quaternions`; joint 0's local rotation is the root orientation)."""
    orientations = np.empty_like(local_rotations)
    orientations[:, 0] = local_rotations[:, 0]
    for joint in range(1, NUM_JOINTS):
        orientations[:, joint] = quat.multiply(orientations[:, PARENTS[joint]],
                                               local_rotations[:, joint])
    return orientations


def joint_positions(orientations: np.ndarray, pelvis_positions: np.ndarray) -> np.ndarray:
    """World joint positions (3, 22, T) m of the mean-shape skeleton (`Skeleton.joint_positions`;
    pelvis positions: trans + J0 for AMASS)."""
    return MEAN_SHAPE.joint_positions(orientations, pelvis_positions)
