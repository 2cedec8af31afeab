"""Kinematic features of V2020 clips, computed with MuJoCo: dm_control's reference feature set.

`motion_arrays(qpos, dt)` returns, for a (T, 63) qpos trajectory, exactly the arrays that
dm_control's `reference_pose.utils.get_features(physics, walker)` returns frame by frame
(time-major, float64), plus ``qpos`` (T, 63) and ``qvel`` (T, 62). Velocities are central
finite differences of qpos through `mujoco.mj_differentiatePos` (one-sided at the two ends), so
no frame is dropped.

Feature       shape    units / frame
------------  -------  --------------------------------------------------------------
position      (T, 3)   m, world: root (free joint) position
quaternion    (T, 4)   wxyz, world: root orientation
joints        (T, 56)  rad: hinge angles, `v2020.JOINT_NAMES` order
center_of_mass(T, 3)   m, world: walker subtree centre of mass
end_effectors (T, 12)  m, root frame: rradius, lradius, rfoot, lfoot relative to the root
appendages    (T, 15)  m, root frame: end effectors + head
body_positions(T, 93)  m, world: 31 tracked bodies x (x, y, z)
body_quaternions (T, 124) wxyz, world: 31 tracked bodies
velocity      (T, 3)   m/s, world: root linear velocity
angular_velocity (T, 3) rad/s, root frame: root angular velocity
joints_velocity (T, 56) rad/s
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np
from scipy.spatial.transform import Rotation

from mocapkit.clip import FeatureSpec
from mocapkit.kinematics import v2020

_PI = float(np.pi)

DM_CONTROL_ARRAYS: tuple[FeatureSpec, ...] = (
    FeatureSpec("position", (3,), "m", "root position, world frame", hist_range=(-10.0, 10.0)),
    FeatureSpec("quaternion", (4,), "wxyz", "root orientation, world frame",
                hist_range=(-1.0, 1.0)),
    FeatureSpec("joints", (56,), "rad", "hinge angles in v2020.JOINT_NAMES order",
                hist_range=(-_PI, _PI)),
    FeatureSpec("center_of_mass", (3,), "m", "walker centre of mass, world frame",
                hist_range=(-10.0, 10.0)),
    FeatureSpec("end_effectors", (12,), "m", "rradius, lradius, rfoot, lfoot in the root frame",
                hist_range=(-2.0, 2.0)),
    FeatureSpec("appendages", (15,), "m", "end effectors and head in the root frame",
                hist_range=(-2.0, 2.0)),
    FeatureSpec("body_positions", (93,), "m", "31 tracked bodies, world frame",
                hist_range=(-10.0, 10.0)),
    FeatureSpec("body_quaternions", (124,), "wxyz", "31 tracked bodies, world frame",
                hist_range=(-1.0, 1.0)),
    FeatureSpec("velocity", (3,), "m/s", "root linear velocity, world frame",
                hist_range=(-10.0, 10.0)),
    FeatureSpec("angular_velocity", (3,), "rad/s", "root angular velocity, root frame",
                hist_range=(-20.0, 20.0)),
    FeatureSpec("joints_velocity", (56,), "rad/s", "hinge velocities", hist_range=(-40.0, 40.0)),
)
"""dm_control's `get_features` set, in the order of its cmu_2020 files."""

VAE_FEATURES_SPEC = FeatureSpec(
    "vae_features", (66,), "m/s|rad/s|m|-|rad",
    "heading-invariant pose (VAE input): root velocity in the heading frame (2), yaw rate (1), "
    "root height (1), heading-free root orientation 6-D (6), hinge angles (56); layout and "
    "inverse in mocapkit.kinematics.vae_features", hist_range=(-10.0, 10.0))
"""`vae_features.vae_features` of a clip, one row per frame."""

MOTION_ARRAYS: tuple[FeatureSpec, ...] = (
    FeatureSpec("qpos", (63,), "m|wxyz|rad",
                "MuJoCo qpos: root position (3), root quaternion (4), 56 hinges",
                hist_range=(-10.0, 10.0)),
    FeatureSpec("qvel", (62,), "m/s|rad/s",
                "MuJoCo qvel: root linear (world), root angular (root frame), 56 hinges",
                hist_range=(-40.0, 40.0)),
) + DM_CONTROL_ARRAYS + (VAE_FEATURES_SPEC,)
"""Every per-frame array of a `motion` clip, in manifest order."""


def finite_difference_qvel(model: mujoco.MjModel, qpos: np.ndarray, dt: float) -> np.ndarray:
    """(T, nv) velocities from (T, nq) positions: central differences through
    `mj_differentiatePos` inside, one-sided at both ends; zeros for a single frame."""
    num_frames = len(qpos)
    qvel = np.zeros((num_frames, model.nv))
    if num_frames < 2:
        return qvel
    qpos = np.ascontiguousarray(qpos, dtype=np.float64)
    diff = mujoco.mj_differentiatePos
    for t in range(1, num_frames - 1):
        diff(model, qvel[t], 2.0 * dt, qpos[t - 1], qpos[t + 1])
    diff(model, qvel[0], dt, qpos[0], qpos[1])
    diff(model, qvel[-1], dt, qpos[-2], qpos[-1])
    return qvel


@dataclass
class BodyKinematics:
    """World poses of every body over a clip, straight from `mj_kinematics`: ``xpos``
    (T, nbody, 3) m, ``xquat`` (T, nbody, 4) wxyz and ``xipos`` (T, nbody, 3) m (centres of
    mass); everything else is derived from them, vectorised."""

    model: mujoco.MjModel
    xpos: np.ndarray
    xquat: np.ndarray
    xipos: np.ndarray

    def xmat(self, bodies) -> np.ndarray:
        """(T, B, 3, 3) rotation matrices (columns = body axes in world) of ``bodies``."""
        return rotation_matrices(self.xquat[:, bodies])

    def subtree_com(self, body: int) -> np.ndarray:
        """(T, 3) centre of mass of ``body``'s subtree: mass-weighted body inertial frames."""
        model = self.model
        subtree = [b for b in range(model.nbody) if _is_in_subtree(model, b, body)]
        mass = model.body_mass[subtree]
        return np.einsum("tbi,b->ti", self.xipos[:, subtree], mass) / mass.sum()

    def geom_poses(self, geoms: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World ``(xpos (T, G, 3), xmat (T, G, 3, 3))`` of ``geoms``."""
        bodies = self.model.geom_bodyid[geoms]
        body_mat = self.xmat(bodies)
        xpos = self.xpos[:, bodies] + np.einsum("tgij,gj->tgi", body_mat,
                                                self.model.geom_pos[geoms])
        return xpos, body_mat @ rotation_matrices(self.model.geom_quat[geoms])

    def shifted(self, dz: float) -> "BodyKinematics":
        """The same poses with the whole clip moved up by ``dz`` metres."""
        xpos, xipos = self.xpos.copy(), self.xipos.copy()
        xpos[..., 2] += dz
        xipos[..., 2] += dz
        return BodyKinematics(self.model, xpos, self.xquat, xipos)


def rotation_matrices(quaternions: np.ndarray) -> np.ndarray:
    """(..., 4) wxyz unit quaternions -> (..., 3, 3) rotation matrices (scipy)."""
    flat = np.asarray(quaternions, dtype=np.float64).reshape(-1, 4)
    matrices = Rotation.from_quat(flat, scalar_first=True).as_matrix()
    return matrices.reshape(quaternions.shape[:-1] + (3, 3))


def _is_in_subtree(model: mujoco.MjModel, body: int, root: int) -> bool:
    while body > root:
        body = model.body_parentid[body]
    return body == root


def body_kinematics(model: mujoco.MjModel, qpos: np.ndarray) -> BodyKinematics:
    """`mj_kinematics` on every frame of (T, nq) qpos: the only per-frame loop (three copies
    per frame; each costs more than the kinematics itself, so nothing else is copied)."""
    data = mujoco.MjData(model)
    num_frames = len(qpos)
    xpos = np.empty((num_frames, model.nbody, 3))
    xquat = np.empty((num_frames, model.nbody, 4))
    xipos = np.empty((num_frames, model.nbody, 3))
    kinematics, data_qpos = mujoco.mj_kinematics, data.qpos
    data_xpos, data_xquat, data_xipos = data.xpos, data.xquat, data.xipos
    for t in range(num_frames):
        data_qpos[:] = qpos[t]
        kinematics(model, data)
        xpos[t] = data_xpos
        xquat[t] = data_xquat
        xipos[t] = data_xipos
    return BodyKinematics(model, xpos, xquat, xipos)


def motion_arrays(qpos: np.ndarray, dt: float, model: mujoco.MjModel | None = None,
                     qvel: np.ndarray | None = None,
                     kinematics: BodyKinematics | None = None) -> dict[str, np.ndarray]:
    """All `MOTION_ARRAYS` of a clip as float64 time-major arrays.

    Args:
      qpos: (T, 63) V2020 positions (root quaternion normalized, wxyz).
      dt: frame step in seconds (for the finite-difference velocities).
      model: a V2020 model (default: the process-wide shared one).
      qvel: (T, 62) velocities to use instead of finite differences.
      kinematics: `body_kinematics(model, qpos)` if already computed.
    """
    qpos = np.ascontiguousarray(qpos, dtype=np.float64)
    if qpos.ndim != 2 or qpos.shape[1] != v2020.NQ:
        raise ValueError(f"qpos must be (T, {v2020.NQ}), got {qpos.shape}")
    if model is None:
        model, index = v2020.shared_model()
    else:
        index = v2020.ModelIndex.of(model)
    if qvel is None:
        qvel = finite_difference_qvel(model, qpos, dt)
    kin = kinematics if kinematics is not None else body_kinematics(model, qpos)
    xpos = kin.xpos
    root_pos = xpos[:, index.root_body]
    root_mat = kin.xmat([index.root_body])[:, 0]  # (T, 3, 3), columns = root axes in world
    frame_body = model.body_parentid[index.root_body]  # the free joint's attachment frame
    # dm_control: (x_body - x_root) @ root_xmat, i.e. positions in the root frame.
    appendages = np.einsum("tbi,tij->tbj", xpos[:, index.appendage_bodies] - root_pos[:, None],
                           root_mat)
    num_frames = len(qpos)
    from mocapkit.kinematics.vae_features import vae_features  # imports torch

    return {
        "qpos": qpos,
        "qvel": qvel,
        "position": qpos[:, 0:3].copy(),
        "quaternion": qpos[:, 3:7].copy(),
        "joints": qpos[:, 7:].copy(),
        "center_of_mass": kin.subtree_com(frame_body),
        "end_effectors": appendages[:, :4].reshape(num_frames, 12),
        "appendages": appendages.reshape(num_frames, 15),
        "body_positions": xpos[:, index.tracked_bodies].reshape(num_frames, 93),
        "body_quaternions": kin.xquat[:, index.tracked_bodies].reshape(num_frames, 124),
        "velocity": qvel[:, 0:3].copy(),
        "angular_velocity": qvel[:, 3:6].copy(),
        "joints_velocity": qvel[:, 6:].copy(),
        "vae_features": vae_features(qpos, dt),
    }
