"""V2020 model layout, dm_control feature equality, finite differences, resampling."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from mocapkit.kinematics import motion_arrays, resample, v2020


def random_qpos(rng, index, num_frames):
    qpos = np.tile(v2020.rest_qpos(), (num_frames, 1))
    low, high = index.joint_range.T
    qpos[:, 7:] = rng.uniform(low, high, (num_frames, 56))
    qpos[:, :3] += rng.normal(size=(num_frames, 3))
    quat = rng.normal(size=(num_frames, 4))
    qpos[:, 3:7] = quat / np.linalg.norm(quat, axis=1, keepdims=True)
    return qpos


def test_layout_matches_dm_control(v2020_model):
    model, index = v2020_model
    _, walker = v2020.build_dm_control_scene()
    assert [j.name for j in walker.mocap_joints] == list(v2020.JOINT_NAMES)
    assert [b.name for b in walker.mocap_tracking_bodies] == list(v2020.TRACKED_BODY_NAMES)
    assert [b.name for b in walker.end_effectors] == list(v2020.END_EFFECTOR_BODY_NAMES)
    assert (model.nq, model.nv, model.nu) == (63, 62, 56)
    assert list(index.joint_qpos_adr) == list(range(7, 63))
    assert model.opt.timestep == v2020.PHYSICS_TIMESTEP


def test_features_equal_dm_control_get_features(rng, v2020_model):
    from dm_control import mjcf
    from dm_control.locomotion.tasks.reference_pose import utils

    model, index = v2020_model
    arena, walker = v2020.build_dm_control_scene()
    physics = mjcf.Physics.from_mjcf_model(arena.mjcf_model)
    qpos = random_qpos(rng, index, 20)
    qvel = rng.normal(size=(20, 62))
    ours = motion_arrays.motion_arrays(qpos, 0.03, qvel=qvel)
    for t in range(len(qpos)):
        utils.set_walker(physics, walker, qpos[t], qvel[t])
        physics.forward()
        reference = utils.get_features(physics, walker)
        for name, value in reference.items():
            np.testing.assert_allclose(ours[name][t], np.ravel(value), rtol=0, atol=1e-9,
                                       err_msg=name)
    assert set(ours) == {spec.name for spec in motion_arrays.MOTION_ARRAYS}


def test_central_differences_recover_constant_velocity(v2020_model):
    model, _ = v2020_model
    dt, num_frames = 0.03, 12
    qvel_true = np.zeros(62)
    qvel_true[0:3] = (0.5, -0.2, 0.1)
    qvel_true[3:6] = (0.0, 0.3, -0.4)  # body-frame angular velocity
    qvel_true[6:] = np.linspace(-1, 1, 56)
    qpos = np.empty((num_frames, 63))
    qpos[0] = v2020.rest_qpos()
    for t in range(1, num_frames):
        qpos[t] = qpos[t - 1]
        mujoco.mj_integratePos(model, qpos[t], qvel_true, dt)
    qvel = motion_arrays.finite_difference_qvel(model, qpos, dt)
    assert qvel.shape == (num_frames, 62)  # no frame dropped
    np.testing.assert_allclose(qvel, np.tile(qvel_true, (num_frames, 1)), atol=1e-9)


def test_output_times_never_skip_integer_frames():
    times = resample.output_times(121, 120.0, 0.03)  # one second at 120 Hz
    assert len(times) == 34 and times[-1] == pytest.approx(0.99)
    values = np.arange(121, dtype=float)[:, None]  # value = source frame index
    np.testing.assert_allclose(resample.lerp(values, 120.0, times)[:, 0], times * 120.0)


def test_slerp_is_continuous_and_exact_at_source_times():
    from scipy.spatial.transform import Rotation

    rotations = Rotation.from_rotvec(np.linspace(0, 1, 10)[:, None] * [0.0, 0.0, 3.0])
    quats = rotations.as_quat()[:, [3, 0, 1, 2]]
    quats[::2] *= -1  # sign flips must not matter
    times = np.arange(10) / 10.0
    out = resample.slerp_wxyz(quats, 10.0, times)
    assert (np.einsum("ti,ti->t", out[1:], out[:-1]) > 0).all()
    np.testing.assert_allclose(np.abs(np.einsum("ti,ti->t", out, quats)), 1.0, atol=1e-12)
    mid = resample.slerp_wxyz(quats, 10.0, np.array([0.05]))
    angle = Rotation.from_quat(mid[:, [1, 2, 3, 0]]).as_rotvec()[0, 2]
    assert angle == pytest.approx(3.0 / 9 * 0.5)


@pytest.mark.parametrize("dt", [0.03, 0.005, 0.1])
def test_check_dt_accepts_physics_multiples(dt):
    assert resample.check_dt(dt) == pytest.approx(dt)


@pytest.mark.parametrize("dt", [1 / 33.333, 0.0, -0.03, 0.0333])
def test_check_dt_rejects_other_values(dt):
    from mocapkit.errors import UsageError

    with pytest.raises(UsageError, match="physics step"):
        resample.check_dt(dt)
