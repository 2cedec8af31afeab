"""The torch forward-kinematics layer against MuJoCo's mj_kinematics, and its rotation helpers."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from mocapkit.kinematics import v2020
from mocapkit.kinematics.torch_fk import (
    V2020ForwardKinematics,
    matrix_to_quaternion,
    matrix_to_rotation_6d,
    quat_angle,
    quat_mul,
    quat_rotate,
    quaternion_to_matrix,
    rotation_6d_to_matrix,
)


def random_poses(index: v2020.ModelIndex, rng: np.random.Generator, n: int) -> np.ndarray:
    """(n, 63) qpos: root anywhere in a 4 m box, any orientation, hinges uniform in range."""
    qpos = np.empty((n, v2020.NQ))
    qpos[:, 0:3] = rng.uniform(-2.0, 2.0, size=(n, 3))
    quat = rng.normal(size=(n, 4))
    qpos[:, 3:7] = quat / np.linalg.norm(quat, axis=1, keepdims=True)
    low, high = index.joint_range.T
    qpos[:, 7:] = rng.uniform(low, high, size=(n, v2020.NUM_JOINTS))
    return qpos


def mujoco_kinematics(model: mujoco.MjModel, qpos: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    data = mujoco.MjData(model)
    xpos = np.empty((len(qpos), model.nbody, 3))
    xquat = np.empty((len(qpos), model.nbody, 4))
    for t, q in enumerate(qpos):
        data.qpos[:] = q
        mujoco.mj_kinematics(model, data)
        xpos[t], xquat[t] = data.xpos, data.xquat
    return xpos, xquat


@pytest.fixture(scope="module")
def fk() -> V2020ForwardKinematics:
    return V2020ForwardKinematics()


@pytest.mark.parametrize("dtype, tol", [(torch.float64, 1e-9), (torch.float32, 1e-5)])
def test_fk_equals_mj_kinematics(fk, v2020_model, rng, dtype, tol):
    model, index = v2020_model
    qpos = random_poses(index, rng, 200)
    xpos, xquat = mujoco_kinematics(model, qpos)
    positions, quats = fk.from_qpos(torch.as_tensor(qpos, dtype=dtype))
    assert positions.dtype == dtype and positions.shape == (200, model.nbody, 3)
    assert np.abs(positions.double().numpy() - xpos).max() < tol  # metres
    angle = quat_angle(quats.double(), torch.from_numpy(xquat))
    assert angle.max().item() < tol  # radians
    assert torch.allclose(quats.norm(dim=-1).double(), torch.ones(1, dtype=torch.float64),
                          atol=10 * tol)


def test_fk_batch_dims_and_unnormalized_root_quaternion(fk, v2020_model, rng):
    _, index = v2020_model
    qpos = torch.from_numpy(random_poses(index, rng, 12))
    flat_pos, flat_quat = fk.from_qpos(qpos)
    scaled = qpos.clone()
    scaled[:, 3:7] *= 3.0  # MuJoCo normalizes the free joint's quaternion; so does the layer
    pos, quat = fk.from_qpos(scaled.reshape(3, 4, 63))
    assert pos.shape == (3, 4, fk.nbody, 3) and quat.shape == (3, 4, fk.nbody, 4)
    torch.testing.assert_close(pos.reshape(12, -1, 3), flat_pos)
    torch.testing.assert_close(quat.reshape(12, -1, 4), flat_quat)


def test_fk_index_buffers_name_the_right_bodies(fk, v2020_model):
    model, _ = v2020_model
    names = [v2020.strip_prefix(model.body(int(b)).name) for b in fk.tracked_bodies]
    assert tuple(names) == v2020.TRACKED_BODY_NAMES
    names = [v2020.strip_prefix(model.body(int(b)).name) for b in fk.appendage_bodies]
    assert tuple(names) == v2020.APPENDAGE_BODY_NAMES
    assert v2020.strip_prefix(model.body(fk.root_body).name) == "root"
    qpos = torch.from_numpy(v2020.rest_qpos())
    pos, quat = fk.from_qpos(qpos)
    sub_pos, sub_quat = fk(qpos[:3], qpos[3:7], qpos[7:], bodies=fk.tracked_bodies)
    torch.testing.assert_close(sub_pos, pos[fk.tracked_bodies])
    torch.testing.assert_close(sub_quat, quat[fk.tracked_bodies])


def test_fk_gradients_match_finite_differences(fk, v2020_model, rng):
    _, index = v2020_model
    qpos = torch.from_numpy(random_poses(index, rng, 2))
    root_pos = qpos[:, :3].clone().requires_grad_()
    root_quat = qpos[:, 3:7].clone().requires_grad_()
    joints = qpos[:, 7:].clone().requires_grad_()
    weights = torch.from_numpy(rng.normal(size=(2, fk.nbody, 7)))
    some = torch.tensor([33, 2, 24, 7])  # a subset, in any order (rthumb, root, lhand, ltoes)

    def scalar(p, q, j):
        pos, quat = fk(p, q, j)
        sub_pos, sub_quat = fk(p, q, j, bodies=some)
        return ((torch.cat((pos, quat), -1) * weights).sum()
                + (torch.cat((sub_pos, sub_quat), -1) * weights[:, :4]).sum())

    assert torch.autograd.gradcheck(scalar, (root_pos, root_quat, joints), eps=1e-6, atol=1e-5)


def test_rotation_conversions_round_trip(rng):
    rotations = Rotation.random(500, random_state=1)
    # Include the near-180-degree rotations where a naive conversion breaks down.
    axes = rng.normal(size=(50, 3))
    axes[:25] = np.eye(3)[rng.integers(0, 3, 25)]
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    flips = Rotation.from_rotvec(axes * (np.pi - 1e-9))
    rotations = Rotation.concatenate([rotations, flips])
    matrices = torch.from_numpy(rotations.as_matrix())
    quats = matrix_to_quaternion(matrices)
    expected = torch.from_numpy(rotations.as_quat(scalar_first=True))
    assert quat_angle(quats, expected).max() < 1e-7
    torch.testing.assert_close(quaternion_to_matrix(quats), matrices)
    torch.testing.assert_close(rotation_6d_to_matrix(matrix_to_rotation_6d(matrices)), matrices)


def test_quaternion_product_and_rotation_agree_with_scipy(rng):
    a, b = Rotation.random(100, random_state=2), Rotation.random(100, random_state=3)
    qa = torch.from_numpy(a.as_quat(scalar_first=True))
    qb = torch.from_numpy(b.as_quat(scalar_first=True))
    product = torch.from_numpy((a * b).as_quat(scalar_first=True))
    assert quat_angle(quat_mul(qa, qb), product).max() < 1e-7
    vectors = rng.normal(size=(100, 3))
    torch.testing.assert_close(quat_rotate(qa, torch.from_numpy(vectors)),
                               torch.from_numpy(a.apply(vectors)))
