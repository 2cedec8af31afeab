"""Per-frame VAE input features of V2020 motion, heading-relative, and their exact inverse.

The paper (App. A / C.1) feeds root XY velocity, root height, the *global* root orientation and
the joint rotations. A global orientation does not generalise across headings on small data (a
clip seen facing north does not reconstruct facing east), so the root is split into its
**heading** (yaw, the twist about world z of a swing-twist split relative to the upright rest
pose) and the **heading-free orientation** (tilt: the root orientation with the yaw removed);
the features hold the heading-free orientation, the yaw *rate* and the XY velocity expressed in
the heading frame. All are invariant to rotating a clip about the vertical axis and to moving it
on the floor; world XY and yaw come back by integrating from a start pose (`integrate_root`),
inside the VAE's forward-kinematics loss exactly as here.

Layout (``NUM_VAE_FEATURES`` = 66 per frame, float; ``FEATURE_SLICES`` / ``FEATURE_NAMES``):

  index   name                     units   meaning
  0:2     root_velocity_heading    m/s     (p[t+1] - p[t])_xy / dt rotated by -yaw[t]: x forward
                                           (along the heading), y to the left
  2       yaw_rate                 rad/s   wrap(yaw[t+1] - yaw[t]) / dt
  3       root_height              m       root z (world)
  4:10    root_orientation_6d      -       heading-free root rotation Rz(-yaw[t]) R[t]: its first
                                           column then its second (Zhou et al. 6-D)
  10:66   joints                   rad     the 56 hinge angles, `v2020.JOINT_NAMES` order

Velocities are forward differences; the last frame repeats the previous one (a single frame has
zeros). Yaw: with q_rest = (0.5, 0.5, 0.5, 0.5) the upright pose facing +x, q q_rest^-1 =
qz(yaw) s with s a rotation about a horizontal axis; yaw = 2 atan2(z, w) of q q_rest^-1. It is
defined for every pose but a 180-degree swing (upside down); the inverse is exact regardless.

Inverse: given the start XY (m) and yaw (rad) of the first frame, yaw[t] = yaw0 + dt sum_{k<t}
yaw_rate[k] and xy[t] = xy0 + dt sum_{k<t} Rz(yaw[k]) v[k]; root rotation Rz(yaw[t]) T[t] with
T from the 6-D part (Gram-Schmidt). ``vae_features_to_qpos(vae_features(qpos, dt), dt, xy0, yaw0)``
equals qpos (root quaternion up to sign).
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

from mocapkit.kinematics import v2020
from mocapkit.kinematics.torch_fk import (
    matrix_to_quaternion,
    matrix_to_rotation_6d,
    quat_conj,
    quat_mul,
    quat_yaw,
    quat_z,
    quaternion_to_matrix,
    rotation_6d_to_matrix,
)
from mocapkit.normalization import VAE_FEATURE_STD_FLOOR, floored_std

FEATURE_SLICES: dict[str, slice] = {
    "root_velocity_heading": slice(0, 2),
    "yaw_rate": slice(2, 3),
    "root_height": slice(3, 4),
    "root_orientation_6d": slice(4, 10),
    "joints": slice(10, 10 + v2020.NUM_JOINTS),
}
NUM_VAE_FEATURES = 10 + v2020.NUM_JOINTS
FEATURE_NAMES: tuple[str, ...] = (
    ("root_velocity_forward", "root_velocity_left", "yaw_rate", "root_height")
    + tuple(f"root_orientation_6d_{i}" for i in range(6)) + v2020.JOINT_NAMES
)
"""One name per feature dimension (66)."""

REST_QUAT = (0.5, 0.5, 0.5, 0.5)
"""Root orientation of the upright V2020 pose facing +x (wxyz); yaw is measured from it."""


def _heading_split(root_quat: Tensor) -> tuple[Tensor, Tensor]:
    """(..., 4) root quaternions -> yaw (...,) rad and heading-free quaternions (..., 4)."""
    root_quat = torch.nn.functional.normalize(root_quat, dim=-1)
    rest = root_quat.new_tensor(REST_QUAT)
    yaw = quat_yaw(quat_mul(root_quat, quat_conj(rest)))
    return yaw, quat_mul(quat_z(-yaw), root_quat)


def _forward_difference(x: Tensor) -> Tensor:
    """(T, ...) -> (T, ...): x[t+1] - x[t], last row repeated; zeros for T = 1."""
    if len(x) < 2:
        return torch.zeros_like(x)
    diff = x[1:] - x[:-1]
    return torch.cat((diff, diff[-1:]))


def _rotate_xy(xy: Tensor, angle: Tensor) -> Tensor:
    """(..., 2) vectors rotated by (...,) radians about z."""
    c, s = torch.cos(angle), torch.sin(angle)
    x, y = xy[..., 0], xy[..., 1]
    return torch.stack((c * x - s * y, s * x + c * y), dim=-1)


def vae_features(qpos: np.ndarray, dt: float) -> np.ndarray:
    """(T, 66) float64 VAE features (layout above) from (T, 63) V2020 qpos at step dt (s)."""
    qpos = np.ascontiguousarray(qpos, dtype=np.float64)  # torch takes no negative strides
    if qpos.ndim != 2 or qpos.shape[1] != v2020.NQ:
        raise ValueError(f"qpos must be (T, {v2020.NQ}), got {qpos.shape}")
    q = torch.from_numpy(qpos)
    yaw, heading_free = _heading_split(q[:, 3:7])
    step_xy = _forward_difference(q[:, 0:2])
    velocity = _rotate_xy(step_xy, -yaw) / dt
    yaw_step = _forward_difference(yaw)
    yaw_rate = torch.remainder(yaw_step + torch.pi, 2 * torch.pi) - torch.pi
    orientation = matrix_to_rotation_6d(quaternion_to_matrix(heading_free))
    features = torch.cat((velocity, yaw_rate[:, None] / dt, q[:, 2:3], orientation, q[:, 7:]),
                         dim=1)
    return features.numpy()


def integrate_root(features: Tensor, dt: float, start_xy: Tensor | None = None,
                   start_yaw: Tensor | None = None, mask: Tensor | None = None
                   ) -> tuple[Tensor, Tensor, Tensor]:
    """Differentiable inverse of `vae_features` in torch.

    Args:
      features: (..., T, 66) un-normalized features.
      dt: frame step (s).
      start_xy: (..., 2) m, world XY of frame 0 (default 0).
      start_yaw: (...,) rad, yaw of frame 0 (default 0).
      mask: (..., T) bool, True on valid frames; velocities of invalid (padded) frames are
        treated as zero, so valid frames do not depend on what the padding holds.
    Returns:
      root_pos (..., T, 3) m, root_quat (..., T, 4) wxyz, joints (..., T, 56) rad.
    """
    velocity = features[..., FEATURE_SLICES["root_velocity_heading"]]
    yaw_rate = features[..., FEATURE_SLICES["yaw_rate"]][..., 0]
    if mask is not None:
        velocity = velocity * mask[..., None]
        yaw_rate = yaw_rate * mask
    yaw = _exclusive_cumsum(yaw_rate * dt, dim=-1)
    if start_yaw is not None:
        yaw = yaw + start_yaw[..., None]
    xy = _exclusive_cumsum(_rotate_xy(velocity * dt, yaw), dim=-2)
    if start_xy is not None:
        xy = xy + start_xy[..., None, :]
    heading_free = matrix_to_quaternion(
        rotation_6d_to_matrix(features[..., FEATURE_SLICES["root_orientation_6d"]]))
    root_quat = quat_mul(quat_z(yaw), heading_free)
    root_pos = torch.cat((xy, features[..., FEATURE_SLICES["root_height"]]), dim=-1)
    return root_pos, root_quat, features[..., FEATURE_SLICES["joints"]]


def _exclusive_cumsum(x: Tensor, dim: int) -> Tensor:
    """sum_{k<t} x[k] along ``dim``."""
    return torch.cumsum(x, dim=dim) - x


def vae_features_to_qpos(features: np.ndarray, dt: float, start_xy=(0.0, 0.0),
                     start_yaw: float = 0.0) -> np.ndarray:
    """(T, 66) features -> (T, 63) float64 qpos, integrating from the given start XY (m) and
    yaw (rad); the root quaternion has w >= 0 where the yaw allows (qz(yaw) times w >= 0)."""
    f = torch.as_tensor(np.ascontiguousarray(features, dtype=np.float64))
    pos, quat, joints = integrate_root(f, dt, torch.tensor(start_xy, dtype=torch.float64),
                                       torch.tensor(float(start_yaw), dtype=torch.float64))
    return torch.cat((pos, quat, joints), dim=-1).numpy()


def start_pose(qpos: np.ndarray) -> tuple[np.ndarray, float]:
    """World XY (2,) m and yaw (rad) of the first frame of (T, 63) qpos: the integration start
    that makes `vae_features_to_qpos` reproduce the clip in place."""
    q = torch.as_tensor(np.asarray(qpos[0], dtype=np.float64))
    yaw, _ = _heading_split(q[3:7])
    return q[0:2].numpy().copy(), float(yaw)


def feature_statistics(features: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-dimension mean and standard deviation (floored at `VAE_FEATURE_STD_FLOOR`) of (N, 66)
    features; the normalization is (features - mean) / std."""
    features = np.asarray(features, dtype=np.float64)
    return features.mean(0), floored_std(features.std(0), VAE_FEATURE_STD_FLOOR)
