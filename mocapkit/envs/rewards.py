"""CoMic's tracking reward and dm_control's termination error, batched over N humanoids.

Equal to dm_control's `reference_pose.rewards.comic_reward_fn` and
`ReferencePosesTask._compute_termination_error` (tested against them to 1e-6):

  tracking error e = 0.5 * mean |body positions - ref| (31 x 3 values, m)
                     + 0.5 * mean |joints - ref| (56 values, rad)
  appendages        = 0.5 * 0.15 * exp(-40 * sum (appendages - ref)^2)      (root frame, m)
  body_quaternions  = 0.5 * 0.65 * exp(-2 * sum_b d(q_b, ref_b)^2),  d = bounded angle / 2
  center_of_mass    = 0.5 * 0.1 * exp(-10 * sum (com - ref)^2)
  joints_velocity   = 0.5 * 1.0 * exp(-0.1 * sum (joint velocities - ref)^2)
  termination       = 0.5 * (1 - e / threshold)

The reward is the sum of the five terms (dm_control's ``reward``); the terms are its
``last_reward_channels``, in `REWARD_TERMS` order (sorted by name, as dm_control sorts them).
"""

from __future__ import annotations

import numpy as np

REWARD_TERMS: tuple[str, ...] = (
    "appendages", "body_quaternions", "center_of_mass", "joints_velocity", "termination",
)


def bounded_quat_dist(source: np.ndarray, target: np.ndarray) -> np.ndarray:
    """(...,) half the rotation angle between unit-normalized quaternions (..., 4), in [0, pi/2];
    dm_control's `bounded_quat_dist` (sign-invariant)."""
    source = source / np.linalg.norm(source, axis=-1, keepdims=True)
    target = target / np.linalg.norm(target, axis=-1, keepdims=True)
    cosine = 2.0 * np.einsum("...i,...i->...", source, target) ** 2 - 1.0
    return 0.5 * np.arccos(np.minimum(1.0, cosine))


def tracking_error(joints: np.ndarray, reference_joints: np.ndarray,
                   body_positions: np.ndarray, reference_body_positions: np.ndarray) -> np.ndarray:
    """(N,) dm_control's termination error from joints (N, 56) rad and body positions (N, 93) m."""
    joint_error = np.mean(np.abs(reference_joints - joints), axis=-1)
    body_error = np.mean(np.abs(reference_body_positions - body_positions), axis=-1)
    return 0.5 * body_error + 0.5 * joint_error


def comic_reward_terms(walker: dict[str, np.ndarray], reference: dict[str, np.ndarray],
                       error: np.ndarray, threshold: float) -> np.ndarray:
    """(N, 5) reward terms in `REWARD_TERMS` order, each already weighted (sum = reward).

    ``walker`` and ``reference`` hold (N, dim) float64 ``appendages`` (15), ``body_quaternions``
    (124), ``center_of_mass`` (3) and ``joints_velocity`` (56); ``error`` (N,) from
    `tracking_error`.
    """
    def squared_distance(name: str) -> np.ndarray:
        return np.sum((walker[name] - reference[name]) ** 2, axis=-1)

    num_envs = len(error)
    quaternion_distance = bounded_quat_dist(walker["body_quaternions"].reshape(num_envs, -1, 4),
                                            reference["body_quaternions"].reshape(num_envs, -1, 4))
    terms = np.empty((num_envs, len(REWARD_TERMS)))
    terms[:, 0] = 0.15 * np.exp(-40.0 * squared_distance("appendages"))
    terms[:, 1] = 0.65 * np.exp(-2.0 * np.sum(quaternion_distance ** 2, axis=-1))
    terms[:, 2] = 0.1 * np.exp(-10.0 * squared_distance("center_of_mass"))
    terms[:, 3] = 1.0 * np.exp(-0.1 * squared_distance("joints_velocity"))
    terms[:, 4] = 1.0 - error / threshold
    return 0.5 * terms
