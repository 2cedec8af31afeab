"""DeepMimic motion files as a source: the reader, the retargeting to V2020 against the source
skeleton's own forward kinematics, the feet on the ground, cycles tiled without seams, and the
converted dataset in dm_control's loader. The bundled walk (mocapkit/assets/deepmimic) runs
everywhere; the other files come from ../shared/data."""

from __future__ import annotations

import json
import os
import xml.etree.ElementTree as ElementTree

import mujoco
import numpy as np
import pytest

from mocapkit.errors import InputError
from mocapkit.kinematics import ground, motion_arrays, v2020
from mocapkit.kinematics import quaternions as quat
from mocapkit.pipelines.convert import ConvertConfig, discover, run_convert
from mocapkit.retarget.deepmimic import WORLD_TO_Z_UP, retarget_deepmimic
from mocapkit.sources import deepmimic

from conftest import shared_file

DT = 0.03
LIMBS = (  # (V2020 body, V2020 child body, DeepMimic joint, DeepMimic child joint)
    ("lfemur", "ltibia", "left_hip", "left_knee"), ("ltibia", "lfoot", "left_knee", "left_ankle"),
    ("rfemur", "rtibia", "right_hip", "right_knee"),
    ("rtibia", "rfoot", "right_knee", "right_ankle"),
    ("lhumerus", "lradius", "left_shoulder", "left_elbow"),
    ("lradius", "lwrist", "left_elbow", "left_wrist"),
    ("rhumerus", "rradius", "right_shoulder", "right_elbow"),
    ("rradius", "rwrist", "right_elbow", "right_wrist"),
    ("thorax", "lowerneck", "chest", "neck"),  # the thorax ends at the chest orientation
)
RIGHT_ARM = ("rhumerus", "rradius")


def _retargeted(path, seconds=20.0):
    source = deepmimic.load_deepmimic(path)
    qpos, _ = ground.place_on_ground(retarget_deepmimic(source, DT, seconds).qpos, DT)
    return source, qpos


def _limb_errors_deg(path) -> dict[str, np.ndarray]:
    """Per limb: the angle (deg) between its V2020 direction and the source skeleton's, at the
    output frames (the source FK interpolated to them)."""
    source, qpos = _retargeted(path)
    tiled = deepmimic.tile_cycles(source.data, 20.0)
    positions = deepmimic.joint_positions(tiled)
    model, _ = v2020.shared_model()
    xpos = motion_arrays.body_kinematics(model, qpos).xpos
    times = np.arange(len(qpos)) * DT

    def body(name: str) -> np.ndarray:
        return xpos[:, mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "walker/" + name)]

    def joint(name: str) -> np.ndarray:
        z_up = quat.rotate(WORLD_TO_Z_UP, positions[name].T)
        return np.stack([np.interp(times, tiled.times, axis) for axis in z_up], axis=1)

    errors = {}
    for parent, child, source_parent, source_child in LIMBS:
        ours, theirs = body(child) - body(parent), joint(source_child) - joint(source_parent)
        cosine = np.einsum("ti,ti->t", ours, theirs) / (
            np.linalg.norm(ours, axis=1) * np.linalg.norm(theirs, axis=1))
        errors[parent] = np.degrees(np.arccos(np.clip(cosine, -1.0, 1.0)))
    return errors


def test_joint_offsets_are_the_urdf_ones():
    text = deepmimic.bundled_urdf().read_bytes().rstrip(b"\0")  # pybullet's copy ends on a NUL
    root = ElementTree.fromstring(text)
    joints = {j.get("name"): j for j in root.iter("joint")}
    assert set(deepmimic.JOINT_OFFSETS) <= set(joints)
    for name, offset in deepmimic.JOINT_OFFSETS.items():
        xyz = np.array(joints[name].find("origin").get("xyz").split(), dtype=float)
        np.testing.assert_allclose(offset, 0.25 * xyz, atol=1e-9, err_msg=name)
        assert joints[name].find("parent").get("link") == deepmimic.PARENTS[name]


def test_reader_parses_the_row_layout_and_clip_ids(tmp_path):
    source = deepmimic.load_deepmimic(deepmimic.bundled_clip())
    motion = source.data
    rows = np.array(json.loads(deepmimic.bundled_clip().read_text())["Frames"])
    assert source.clip_id == "DM_humanoid3d_walk" and source.format == "deepmimic"
    assert motion.loop and motion.num_frames == 39 and motion.end_duration == 0.0
    assert motion.times[-1] == pytest.approx(rows[:-1, 0].sum())
    np.testing.assert_allclose(motion.root_position, rows[:, 1:4])
    np.testing.assert_allclose(motion.joint_rotations[:, 2], rows[:, 16:20], atol=1e-5)  # hip
    knee = motion.joint_rotations[:, 3]  # right knee: about z by row[20]
    np.testing.assert_allclose(2 * np.arctan2(knee[:, 3], knee[:, 0]), rows[:, 20], atol=1e-9)
    walker = tmp_path / "walker"
    walker.mkdir()
    assert deepmimic.clip_id(walker / "turn_left0.txt") == "DM_walker_turn_left0"


def test_limb_directions_follow_the_source_skeleton():
    """Median <= 8 deg per limb, except V2020's right upper arm: its rz hinge stops at -63 deg
    (the left's range, [-63, 90] deg, on both sides), 27 deg short of a hanging arm, where CMU
    data sits too (the forearm follows the upper arm)."""
    for path in (deepmimic.bundled_clip(), shared_file("deepmimic", "humanoid3d_kick.txt"),
                 shared_file("deepmimic", "walker", "turn_left0.txt")):
        for limb, errors in _limb_errors_deg(path).items():
            limit = 30.0 if limb in RIGHT_ARM else 8.0
            assert np.median(errors) <= limit, (path.name, limb, np.median(errors))
            if limb not in RIGHT_ARM:
                assert np.percentile(errors, 90) <= 15.0, (path.name, limb)


def test_feet_stand_on_the_ground():
    model, _ = v2020.shared_model()
    for path in (deepmimic.bundled_clip(), shared_file("deepmimic", "walker", "0walk_forward.txt")):
        _, qpos = _retargeted(path)
        heights, velocities, _ = ground._foot_tracks(motion_arrays.body_kinematics(model, qpos),
                                                     DT)
        stance = np.linalg.norm(velocities, axis=-1) < 0.2  # (2, T): a foot at rest
        assert stance.mean() > 0.2
        assert 0.0 <= np.median(heights[stance]) <= 0.02, path.name  # neither floating ...
        assert heights.min() >= -0.01, path.name  # ... nor sunk


@pytest.mark.parametrize("name", ["humanoid3d_walk", "walker/0walk_forward", "walker/turn_left0",
                                  "humanoid3d_jump"])
def test_cycles_tile_without_seams(name):
    path = (deepmimic.bundled_clip() if name == "humanoid3d_walk"
            else shared_file("deepmimic", *f"{name}.txt".split("/")))
    source, qpos = _retargeted(path)
    motion = source.data
    period = motion.times[-1] + motion.end_duration
    assert len(qpos) == int(20.0 / DT + 1e-9) + 1  # 0 to 20 s
    seam_frames = np.floor(np.arange(1, 20.0 / period) * period / DT).astype(int)
    seam_steps = np.unique(np.concatenate([seam_frames - 1, seam_frames]))
    seam_steps = seam_steps[(seam_steps >= 0) & (seam_steps < len(qpos) - 2)]
    interior = np.setdiff1d(np.arange(len(qpos) - 2), seam_steps)
    # joint velocities: the change across a seam stays within the clip's own changes
    joint_change = np.abs(np.diff(np.diff(qpos[:, 7:], axis=0), axis=0)).max(axis=1)
    assert joint_change[seam_steps].max() <= joint_change[interior].max()
    # the root path: no step across a seam beyond the clip's own largest step
    root_step = np.linalg.norm(np.diff(qpos[:, :3], axis=0), axis=1)
    assert root_step[seam_steps].max() <= 1.05 * root_step[interior].max()


def test_turning_cycles_turn():
    path = shared_file("deepmimic", "walker", "turn_left0.txt")
    _, qpos = _retargeted(path)
    yaw = np.unwrap(ground.heading(qpos[:, 3:7]))
    assert np.degrees(yaw[-1] - yaw[0]) > 360.0  # left, around at least once in 20 s
    _, short = _retargeted(path, seconds=5.0)
    assert len(short) == int(5.0 / DT + 1e-9) + 1


def test_bad_files_are_one_line_errors(tmp_path):
    not_json = tmp_path / "notes.txt"
    not_json.write_text("just some notes\n")
    assert not deepmimic.is_deepmimic_file(not_json)
    short_row = tmp_path / "short.txt"
    short_row.write_text(json.dumps({"Loop": "wrap",
                                     "Frames": [[0.03] + [0.0] * 43, [0.0] * 10]}))
    bad_loop = tmp_path / "loop.txt"
    bad_loop.write_text(json.dumps({"Loop": "pingpong", "Frames": [[0.03] + [1.0] * 43] * 2}))
    for path, problem in ((short_row, "frame 1: expected a row of 44 numbers"),
                          (bad_loop, "\"Loop\" must be")):
        with pytest.raises(InputError) as err:
            deepmimic.load_deepmimic(path)
        assert str(err.value).startswith(str(path)) and problem in str(err.value)
        assert "\n" not in str(err.value)
    found, rejected = discover([tmp_path])
    assert sorted(f.path.name for f in found) == ["loop.txt", "short.txt"]  # notes.txt ignored
    _, rejected = discover([not_json])
    assert len(rejected) == 1 and "not a motion file" in rejected[0].reason
    result = run_convert(ConvertConfig(sources=[str(short_row), str(deepmimic.bundled_clip())],
                                       out=str(tmp_path / "out"), formats=("h5",)))
    assert result.converted == ["DM_humanoid3d_walk"]
    assert [r.source for r in result.rejected] == ["short.txt"]
    assert "frame 1: expected a row of 44 numbers" in result.rejected[0].reason


def test_dm_control_loads_and_tracks_the_converted_walk(tmp_path):
    from dm_control.locomotion.mocap import loader

    from mocapkit.envs.dm_control_tracking import dm_control_tracking_env

    out = tmp_path / "dm"
    result = run_convert(ConvertConfig(sources=[str(deepmimic.bundled_clip())], out=str(out),
                                       formats=("h5",), loop_seconds=6.0))
    assert result.converted == ["DM_humanoid3d_walk"] and not result.rejected
    os.chdir(out)
    trajectory = loader.HDF5TrajectoryLoader("dataset.h5").get_trajectory("DM_humanoid3d_walk")
    assert trajectory.num_steps == 201 and trajectory.dt == pytest.approx(DT)
    env = dm_control_tracking_env("dataset.h5", ["DM_humanoid3d_walk"])
    env.reset()  # raises when the stored bodies do not match V2020's kinematics (1e-2)
    assert 0.0 < env.step(np.zeros(56)).reward <= 1.0
