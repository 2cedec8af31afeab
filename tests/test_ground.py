"""Ground placement, foot contact and canonicalisation on synthetic V2020 clips and a small
MuJoCo scene (no source format involved)."""

from __future__ import annotations

import itertools

import mujoco
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from mocapkit.kinematics import ground, motion_arrays, v2020

DT = 0.03


def standing(num_frames: int, height: float = v2020.UPRIGHT_ROOT_HEIGHT) -> np.ndarray:
    qpos = np.tile(v2020.rest_qpos(height), (num_frames, 1))
    qpos[:, 7 + v2020.JOINT_NAMES.index("ltibiarx")] = 0.05
    qpos[:, 7 + v2020.JOINT_NAMES.index("rtibiarx")] = 0.05
    return qpos


def lowest_foot_heights(qpos: np.ndarray) -> np.ndarray:
    """(T,) lowest point of all foot and toe geoms."""
    model, _ = v2020.shared_model()
    return ground.foot_points(motion_arrays.body_kinematics(model, qpos))[..., 2].min(1)


def test_lowest_points_of_spheres_capsules_and_boxes():
    model = mujoco.MjModel.from_xml_string("""
    <mujoco><worldbody>
      <geom name="ball" type="sphere" size="0.1" pos="0 0 1"/>
      <geom name="stick" type="capsule" size="0.05 0.3" pos="1 0 1" euler="40 25 0"/>
      <geom name="brick" type="box" size="0.1 0.2 0.3" pos="2 0 1" euler="20 -35 50"/>
    </worldbody></mujoco>""")
    data = mujoco.MjData(model)
    mujoco.mj_kinematics(model, data)
    geoms = np.arange(3)
    xpos = data.geom_xpos[None].copy()
    xmat = data.geom_xmat.reshape(1, 3, 3, 3).copy()
    points = ground.lowest_points(model, geoms, xpos, xmat)[0]
    np.testing.assert_allclose(points[0], [0, 0, 0.9], atol=1e-12)
    axis = xmat[0, 1, :, 2]
    ends = xpos[0, 1] + np.outer([-0.3, 0.3], axis)
    lower_end = ends[np.argmin(ends[:, 2])]
    np.testing.assert_allclose(points[1], lower_end - [0, 0, 0.05], atol=1e-12)
    corners = [xpos[0, 2] + xmat[0, 2] @ (np.array(signs) * [0.1, 0.2, 0.3])
               for signs in itertools.product((-1, 1), repeat=3)]
    np.testing.assert_allclose(points[2], min(corners, key=lambda c: c[2]), atol=1e-12)


def test_standing_clip_is_put_on_the_floor():
    qpos = standing(40, height=1.5)
    placed, report = ground.place_on_ground(qpos, DT)
    assert lowest_foot_heights(placed).min() == pytest.approx(0.0, abs=1e-9)
    assert report["ground_offset_m"] == pytest.approx(placed[0, 2] - 1.5)
    assert report["max_penetration_cm"] == pytest.approx(0.0, abs=1e-7)
    assert report["foot_skate_cm_per_s"] == pytest.approx(0.0, abs=1e-7)
    assert report["contact_fraction"] == 1.0
    np.testing.assert_array_equal(placed[:, 3:], qpos[:, 3:])  # only the height moves
    np.testing.assert_array_equal(placed[:, :2], qpos[:, :2])


def test_jump_apex_is_not_contact():
    """Stand 1 s, jump 0.5 m high (ballistic, 0.64 s), stand 1 s; the apex is as slow as the
    stance but 0.5 m up, so only the standing frames are contact; a glitch frame 10 cm down
    does not lift the clip."""
    stand = int(1.0 / DT)
    flight_time = 2 * np.sqrt(2 * 0.5 / 9.81)
    t = np.arange(int(flight_time / DT) + 1) * DT
    flight = np.maximum(0.5 - 0.5 * 9.81 * (t - flight_time / 2) ** 2, 0.0)
    lift = np.concatenate([np.zeros(stand), flight, np.zeros(stand)])
    qpos = standing(len(lift), height=1.3)
    qpos[:, 2] += lift
    qpos[5, 2] -= 0.10  # one glitch frame
    placed, report = ground.place_on_ground(qpos, DT)
    heights = lowest_foot_heights(placed)
    standing_frames = np.flatnonzero(lift == 0)
    standing_frames = standing_frames[standing_frames != 5]
    np.testing.assert_allclose(heights[standing_frames], 0.0, atol=1e-9)
    apex = np.argmax(lift)
    assert heights[apex] == pytest.approx(0.5, abs=0.01)
    airborne = np.mean(lift > 0.05)
    assert report["contact_fraction"] <= 1.0 - airborne + 1e-9
    assert report["max_penetration_cm"] == pytest.approx(10.0, abs=1e-6)  # the glitch, reported


def test_foot_skate_is_the_sliding_speed():
    qpos = standing(30)
    qpos[:, 0] += 0.2 * np.arange(30) * DT  # the whole body glides at 0.2 m/s, feet down
    _, report = ground.place_on_ground(qpos, DT)
    assert report["contact_fraction"] == 1.0
    assert report["foot_skate_cm_per_s"] == pytest.approx(20.0, rel=1e-6)
    fast = standing(30)
    fast[:, 0] += 2.0 * np.arange(30) * DT  # 2 m/s: never slow enough for contact, so the
    placed, report = ground.place_on_ground(fast, DT)  # lowest frames stand in for it
    assert lowest_foot_heights(placed).min() == pytest.approx(0.0, abs=1e-9)
    assert report["foot_skate_cm_per_s"] == pytest.approx(200.0, rel=1e-6)


def test_heading_and_canonicalize():
    rng = np.random.default_rng(5)
    num_frames = 20
    qpos = standing(num_frames)
    yaw = 1.1 + 0.05 * np.arange(num_frames)
    rest = Rotation.from_quat(v2020.rest_qpos()[3:7], scalar_first=True)
    qpos[:, 3:7] = (Rotation.from_euler("z", yaw[:, None]) * rest).as_quat(scalar_first=True)
    qpos[:, :2] = [3.0, -2.0] + np.cumsum(rng.normal(0, 0.02, (num_frames, 2)), axis=0)
    qpos[:, 7:] += rng.normal(0, 0.05, (num_frames, 56))
    np.testing.assert_allclose(ground.heading(qpos[:, 3:7]), yaw, atol=1e-12)
    out = ground.canonicalize(qpos)
    np.testing.assert_allclose(out[0, :2], 0.0, atol=1e-12)
    np.testing.assert_allclose(ground.heading(out[:, 3:7]), yaw - yaw[0], atol=1e-12)
    np.testing.assert_array_equal(out[:, 2], qpos[:, 2])
    np.testing.assert_array_equal(out[:, 7:], qpos[:, 7:])
    # the whole clip moved rigidly: every body is turned by -yaw[0] about the first root
    before = motion_arrays.motion_arrays(qpos, DT)["body_positions"].reshape(num_frames, -1, 3)
    after = motion_arrays.motion_arrays(out, DT)["body_positions"].reshape(num_frames, -1, 3)
    turn = Rotation.from_euler("z", -yaw[0])
    expected = turn.apply((before - [*qpos[0, :2], 0.0]).reshape(-1, 3)).reshape(before.shape)
    np.testing.assert_allclose(after, expected, atol=1e-9)
    assert ground.heading(v2020.rest_qpos()[3:7]) == pytest.approx(0.0)
