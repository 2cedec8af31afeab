"""A balance curriculum for training (off unless asked for): a wrench on the root, at its
centre of mass, that pulls the humanoid toward the reference root's position and orientation
like a soft spring (about 1 Hz for the whole body's mass), scaled by a factor the trainer
anneals to 0. The wrench is held over a control step (6 physics steps), so the damping is
kept small against the root body's own mass (9 kg) and inertia (0.12 kg m^2): a stiffer
damper held for 0.03 s makes the simulation diverge.

It lets RL meet the later frames of a clip before the policy can keep its balance alone;
evaluations never use it, so a policy is measured only once it stands without it.

    force  = s (KP (p_ref - p) + KD (v_ref - v))       N, world frame
    torque = s (KP_ROT rotvec(R_ref R^T) - KD_ROT w)   N m, world frame
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from mocapkit.envs.physics import PhysicsState

MASS = 70.0  # kg, V2020's total mass
INERTIA = 6.0  # kg m^2, roughly the whole body's about its centre of mass
OMEGA = 2.0 * np.pi  # rad/s: a 1 Hz spring
KP, KP_ROT = MASS * OMEGA ** 2, INERTIA * OMEGA ** 2  # N/m, N m/rad
KD, KD_ROT = 100.0, 1.0  # N s/m, N m s/rad: damping rates of 11/s and 9/s on the root body


def root_assist_wrench(state: PhysicsState, reference_position: np.ndarray,
                       reference_quaternion: np.ndarray, reference_velocity: np.ndarray,
                       scale: float) -> np.ndarray:
    """(N, 6) force and torque (world frame) for MuJoCo's ``xfrc_applied`` of the root, toward
    reference root positions (N, 3) m, wxyz quaternions (N, 4) and velocities (N, 3) m/s."""
    position, velocity = state.qpos[:, 0:3], state.qvel[:, 0:3]
    angular = np.einsum("nij,nj->ni", state.root_xmat, state.qvel[:, 3:6])  # body -> world
    force = KP * (reference_position - position) + KD * (reference_velocity - velocity)
    current = Rotation.from_quat(state.qpos[:, [4, 5, 6, 3]])
    target = Rotation.from_quat(np.asarray(reference_quaternion)[:, [1, 2, 3, 0]])
    torque = KP_ROT * (target * current.inv()).as_rotvec() - KD_ROT * angular
    return scale * np.concatenate([force, torque], axis=-1)
