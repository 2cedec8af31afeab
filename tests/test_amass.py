"""AMASS reading and SMPL -> V2020 retargeting: quaternion maths against scipy, SMPL and V2020
kinematics against references and MuJoCo, zero pose, knee flexion, heading, release formats,
clip ids, bad files, and real optical markers."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation, Slerp

from mocapkit.errors import InputError, UsageError
from mocapkit.kinematics import quaternions as quat
from mocapkit.kinematics import v2020
from mocapkit.kinematics.motion_arrays import motion_arrays
from mocapkit.kinematics.resample import lerp, output_times
from mocapkit.retarget import smpl
from mocapkit.retarget.amass import aligned_rest_hinges, leg_scale, retarget_amass
from mocapkit.sources.amass import amass_clip_id, is_shape_file, load_amass
from mocapkit.sources.base import AMASS_LICENSE
from mocapkit.sources.synthetic import (
    Y_UP_TO_Z_UP,
    smooth_random_motion,
    write_smplh,
    write_smplx,
    zero_pose,
)

from conftest import shared_file

DT = 0.03
BODY = {name: i for i, name in enumerate(v2020.TRACKED_BODY_NAMES)}
JOINT = {name: i for i, name in enumerate(v2020.JOINT_NAMES)}


def wxyz(rotation: Rotation) -> np.ndarray:
    """scipy Rotation -> component-first wxyz (4, N)."""
    return np.moveaxis(rotation.as_quat()[..., [3, 0, 1, 2]], -1, 0)


def same_rotation(a: np.ndarray, b: np.ndarray, atol: float = 1e-9) -> bool:
    return bool(np.all(np.abs(np.einsum("i...,i...->...", a, b)) > 1 - atol))


def angle_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    a = a / np.linalg.norm(a, axis=-1, keepdims=True)
    b = b / np.linalg.norm(b, axis=-1, keepdims=True)
    return np.degrees(np.arccos(np.clip(np.sum(a * b, axis=-1), -1.0, 1.0)))


def convert(tmp_path: Path, motion, name: str = "clip_poses.npz", fps: float = 120.0, **kwargs):
    source = load_amass(write_smplh(tmp_path / name, motion, fps, **kwargs))
    return source, retarget_amass(source, DT)


def bodies(qpos: np.ndarray) -> dict[str, np.ndarray]:
    """Tracked body world positions (T, 3) from MuJoCo."""
    positions = motion_arrays(qpos, DT)["body_positions"].reshape(len(qpos), 31, 3)
    return {name: positions[:, i] for name, i in BODY.items()}


# --- quaternion maths against scipy -------------------------------------------------------------

def test_quaternion_products_rotations_and_rotvecs_match_scipy(rng):
    a, b = Rotation.random(50, rng=rng), Rotation.random(50, rng=rng)
    assert same_rotation(quat.multiply(wxyz(a), wxyz(b)), wxyz(a * b))
    assert same_rotation(quat.conjugate(wxyz(a)), wxyz(a.inv()))
    vectors = rng.normal(size=(50, 3))
    np.testing.assert_allclose(quat.rotate(wxyz(a), vectors.T).T, a.apply(vectors), atol=1e-12)
    rotvecs = rng.normal(size=(50, 3)) * np.array([[0.1], [1.0], [1.7], [1e-9], [0.0]] * 10)
    ours = quat.from_rotvec(rotvecs.T)
    assert same_rotation(ours, wxyz(Rotation.from_rotvec(rotvecs)), atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(ours, axis=0), 1.0, atol=1e-12)
    left, right = wxyz(a[0]), wxyz(b[0])
    q = wxyz(Rotation.random(7, rng=rng))
    np.testing.assert_allclose(quat.linear_map(left=left, right=right) @ q,
                               quat.multiply(quat.multiply(left[:, None], q), right[:, None]),
                               atol=1e-12)


def test_euler_and_axis_composition_match_scipy(rng):
    rotations = Rotation.random(200, rng=rng)
    angles = quat.euler_zyx(wxyz(rotations))
    np.testing.assert_allclose(angles.T, rotations.as_euler("ZYX"), atol=1e-9)
    composed = quat.from_axis_angles(np.array([[0, 0, 1], [0, 1, 0], [1, 0, 0]], float), angles)
    assert same_rotation(composed, wxyz(rotations))
    two = rng.uniform(-3, 3, (2, 40))
    assert same_rotation(quat.from_axis_angles(np.eye(3)[[2, 0]], two),
                         wxyz(Rotation.from_euler("ZX", two.T)))


def test_slerp_matches_scipy(rng):
    keys = Rotation.random(6, rng=rng)
    times = np.linspace(0, 5, 37)
    reference = Slerp(np.arange(6), keys)(times)
    left = np.minimum(np.floor(times).astype(int), 4)
    ours = quat.slerp(wxyz(keys[left]), wxyz(keys[left + 1]), times - left)
    assert same_rotation(ours, wxyz(reference), atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(ours, axis=0), 1.0, atol=1e-12)
    same = wxyz(keys[:1])  # zero angle between the ends, and the q / -q case
    np.testing.assert_allclose(quat.slerp(same, same, np.array([0.3])), same, atol=1e-12)
    assert same_rotation(quat.slerp(same, -same, np.array([0.7])), same)


def test_one_and_two_axis_projections_are_the_closest(rng):
    targets = wxyz(Rotation.random(30, rng=rng))
    axis, zx = np.array([0.0, 1.0, 0.0]), np.eye(3)[[2, 0]]

    def closeness(rotations):  # |<q, r>| = cos(half the angle between them)
        return np.abs(np.einsum("it,it->t", targets, rotations))

    best = quat.twist_angle(targets, axis)
    pair = quat.closest_two_axis(targets, zx[0], zx[1])
    for shift in (-1e-3, 1e-3):
        assert np.all(closeness(quat.about_axis(axis, best))
                      >= closeness(quat.about_axis(axis, best + shift)) - 1e-12)
        for k in range(2):
            moved = pair.copy()
            moved[k] += shift
            assert np.all(closeness(quat.from_axis_angles(zx, pair))
                          >= closeness(quat.from_axis_angles(zx, moved)) - 1e-12)
    exact = quat.from_axis_angles(zx, np.array([[0.4], [-1.1]]))
    np.testing.assert_allclose(quat.closest_two_axis(exact, zx[0], zx[1]), [[0.4], [-1.1]],
                               atol=1e-12)


# --- skeletons ----------------------------------------------------------------------------------

def test_smpl_forward_kinematics_matches_a_scipy_reference(rng):
    local = Rotation.random(22 * 5, rng=rng)
    pelvis = rng.normal(size=(5, 3))
    orientations = smpl.global_orientations(wxyz(local).reshape(4, 5, 22).transpose(0, 2, 1))
    positions = smpl.joint_positions(orientations, pelvis.T)
    local = [local[j::22] for j in range(22)]
    world, where = [local[0]], [pelvis]
    for j in range(1, 22):
        parent = smpl.PARENTS[j]
        world.append(world[parent] * local[j])
        where.append(where[parent] + world[parent].apply(smpl.MEAN_SHAPE_OFFSETS[j]))
    for j in range(22):
        assert same_rotation(orientations[:, j], wxyz(world[j]))
        np.testing.assert_allclose(positions[:, j].T, where[j], atol=1e-12)
    np.testing.assert_allclose(smpl.zero_pose_positions()[smpl.joint_index("L_knee")],
                               smpl.MEAN_SHAPE_OFFSETS[[1, 4]].sum(axis=0))
    assert smpl.LEG_LENGTH == pytest.approx(0.7815, abs=1e-3)
    assert leg_scale() == pytest.approx(0.9847 / smpl.LEG_LENGTH, abs=1e-3)


def test_aligned_rest_pose_is_what_the_zero_pose_maps_to(tmp_path):
    source, result = convert(tmp_path, zero_pose(5))
    rest = aligned_rest_hinges()
    np.testing.assert_allclose(result.qpos[:, 7:], np.tile(rest, (len(result.qpos), 1)), atol=1e-9)
    moved = {v2020.JOINT_NAMES[j] for j in np.flatnonzero(np.abs(rest) > 1e-9)}
    allowed = {f"{s}{dof}" for s in "lr" for dof in (
        "femurrz", "femurry", "femurrx", "tibiarx", "footrz", "footrx", "humerusrz", "humerusry",
        "humerusrx", "radiusrx", "wristry")}
    assert moved <= allowed
    degrees = np.degrees(rest)
    assert degrees[JOINT["lfemurrz"]] == pytest.approx(-14.8, abs=0.5)  # 20 deg splay -> SMPL's 5.2
    assert degrees[JOINT["rfemurrz"]] == pytest.approx(14.3, abs=0.5)
    assert degrees[JOINT["lhumerusry"]] == pytest.approx(-29.7, abs=0.5)  # humerus twist undone
    assert degrees[JOINT["lwristry"]] == pytest.approx(29.7, abs=0.5)  # hand kept palm-down
    assert result.clipped_frames == 0 and result.clipped_joints == []
    assert source.license == AMASS_LICENSE


def test_zero_pose_limbs_follow_smpl_not_the_v2020_rest_pose(tmp_path):
    _, result = convert(tmp_path, zero_pose(3))
    where = bodies(result.qpos)
    # World = body-model frame turned Y-up -> Z-up: x (left) -> x, y (up) -> z, z (forward) -> -y.
    turn = Rotation.from_rotvec(Y_UP_TO_Z_UP)
    zero = turn.apply(smpl.zero_pose_positions())
    j = smpl.joint_index
    for side, s in (("l", "L"), ("r", "R")):
        thigh = angle_deg(where[f"{side}tibia"] - where[f"{side}femur"],
                          zero[j(f"{s}_knee")] - zero[j(f"{s}_hip")])
        upper_arm = angle_deg(where[f"{side}radius"] - where[f"{side}humerus"],
                              zero[j(f"{s}_elbow")] - zero[j(f"{s}_shoulder")])
        assert np.all(thigh < 2.0) and np.all(upper_arm < 2.0)
        rest_qpos = v2020.rest_qpos()
        rest_qpos[3:7] = wxyz(turn)
        v2020_rest = bodies(rest_qpos[None])  # V2020's own rest pose, with SMPL's heading
        assert angle_deg(v2020_rest[f"{side}tibia"] - v2020_rest[f"{side}femur"],
                         zero[j(f"{s}_knee")] - zero[j(f"{s}_hip")])[0] > 14.0
        # One-hinge knees/elbows: the bend within the hinge plane matches (< 2 deg); the SMPL
        # mean shape's sideways kinks (shanks 7.1 / 8.0 deg, forearms 4.9 / 4.7 deg out of the
        # thigh / upper-arm hinge plane) cannot be reproduced.
        shank = where[f"{side}foot"] - where[f"{side}tibia"]
        smpl_shank = zero[j(f"{s}_ankle")] - zero[j(f"{s}_knee")]
        assert np.all(angle_deg(shank[:, 1:], smpl_shank[1:]) < 2.0)  # sagittal plane (y, z)
        assert np.all(angle_deg(shank, smpl_shank) < 8.5)
        forearm = where[f"{side}wrist"] - where[f"{side}radius"]
        smpl_forearm = zero[j(f"{s}_wrist")] - zero[j(f"{s}_elbow")]
        assert np.all(angle_deg(forearm[:, :2], smpl_forearm[:2]) < 2.0)  # horizontal plane (x, y)
        assert np.all(angle_deg(forearm, smpl_forearm) < 6.0)
    # Trunk upright, facing SMPL's heading (world -y): root and spine body frames are the turn.
    features = motion_arrays(result.qpos, DT)
    quats = features["body_quaternions"].reshape(-1, 31, 4)
    for name in ("lowerback", "upperback", "thorax", "lowerneck", "upperneck", "head"):
        assert same_rotation(quats[:, BODY[name]].T, wxyz(turn)[:, None])
    assert same_rotation(result.qpos[:, 3:7].T, wxyz(turn)[:, None])


def test_feet_of_the_aligned_pose_are_flat(v2020_model):
    import mujoco

    model, index = v2020_model
    data = mujoco.MjData(model)
    data.qpos[:] = v2020.rest_qpos()
    data.qpos[7:] = aligned_rest_hinges()
    mujoco.mj_kinematics(model, data)
    for geom in index.foot_geoms:
        if model.geom_type[geom] == mujoco.mjtGeom.mjGEOM_CAPSULE:
            half = data.geom_xmat[geom].reshape(3, 3)[:, 2] * model.geom_size[geom, 1]
            assert abs(half[2]) < 0.005  # heel and toe ends level within 1 cm


def test_v2020_body_kinematics_agree_with_mujoco(tmp_path):
    """The retargeter's own V2020 forward kinematics (keypoint error) equals MuJoCo's."""
    from mocapkit.retarget import amass as retarget

    source, result = convert(tmp_path, smooth_random_motion(240, seed=3))
    chain = retarget._chain()
    qpos = result.qpos
    orientations = {0: qpos[:, 3:7].T}
    for b, body in enumerate(chain.bodies[1:], start=1):
        turned = (quat.from_axis_angles(body.axes, qpos[:, 7 + body.hinges].T)
                  if len(body.hinges) else quat.IDENTITY[:, None])
        orientations[b] = quat.multiply(orientations[body.parent], body.rest_map @ turned)
    names = list(v2020.TRACKED_BODY_NAMES)
    ours = retarget._positions(chain.bodies, qpos[:, :3].T, orientations,
                               [chain.index[n] for n in names])
    features = motion_arrays(qpos, DT)
    np.testing.assert_allclose(ours.transpose(2, 1, 0).reshape(len(qpos), 93),
                               features["body_positions"], atol=1e-9)
    reference = features["body_quaternions"].reshape(len(qpos), 31, 4)
    for k, name in enumerate(names):
        assert same_rotation(orientations[chain.index[name]], reference[:, k].T)


# --- motion -------------------------------------------------------------------------------------

def test_pure_knee_flexion_moves_only_the_knee_hinges(tmp_path):
    _, rest = convert(tmp_path, zero_pose(2), "rest_poses.npz")
    # Flexion about the knee's hinge axis as the aligned pose places it (in the SMPL frame):
    # exactly the tibia hinges move.
    turn = Rotation.from_rotvec(Y_UP_TO_Z_UP)
    tibia_quats = motion_arrays(rest.qpos, DT)["body_quaternions"].reshape(-1, 31, 4)[0]
    motion = zero_pose(2)
    for side, joint in (("l", 3), ("r", 4)):
        tibia = Rotation.from_quat(tibia_quats[BODY[f"{side}tibia"], [1, 2, 3, 0]])
        axis = (turn.inv() * tibia).apply([1.0, 0.0, 0.0])
        motion.body_pose[:, joint] = np.radians(40.0) * axis
    _, bent = convert(tmp_path, motion, "bent_poses.npz")
    change = np.degrees(bent.qpos[0, 7:] - rest.qpos[0, 7:])
    knees = [JOINT["ltibiarx"], JOINT["rtibiarx"]]
    np.testing.assert_allclose(change[knees], 40.0, atol=1e-6)
    np.testing.assert_allclose(np.delete(change, knees), 0.0, atol=1e-6)
    np.testing.assert_allclose(bent.qpos[:, :7], rest.qpos[:, :7], atol=1e-12)
    # About SMPL's own knee x axis (5.2 deg from V2020's hinge, which is perpendicular to the
    # thigh): the knee takes the flexion, and only the foot's toe-in/out turns a little to keep
    # SMPL's foot orientation in the world.
    motion.body_pose[:, 3:5] = [np.radians(40.0), 0.0, 0.0]
    _, bent = convert(tmp_path, motion, "bent_x_poses.npz")
    change = np.degrees(bent.qpos[0, 7:] - rest.qpos[0, 7:])
    np.testing.assert_allclose(change[knees], 40.0, atol=0.5)
    feet = [JOINT[n] for n in ("lfootrz", "lfootrx", "rfootrz", "rfootrx")]
    assert np.all(np.abs(change[feet]) < 4.0)
    np.testing.assert_allclose(np.delete(change, knees + feet), 0.0, atol=1e-6)


def test_root_yaw_turns_the_v2020_root_by_the_same_yaw(tmp_path):
    motion = zero_pose(3)
    _, straight = convert(tmp_path, motion, "a_poses.npz")
    yaw = np.radians(70.0)
    turned = dataclasses.replace(motion, root_orient=np.tile(
        (Rotation.from_euler("z", yaw) * Rotation.from_rotvec(Y_UP_TO_Z_UP)).as_rotvec(), (3, 1)))
    _, rotated = convert(tmp_path, turned, "b_poses.npz")

    def heading(qpos):  # world yaw of the V2020 body's forward (+z) axis
        forward = Rotation.from_quat(qpos[:, [4, 5, 6, 3]]).apply([0.0, 0.0, 1.0])
        return np.arctan2(forward[:, 1], forward[:, 0])

    assert heading(straight.qpos) == pytest.approx(-np.pi / 2, abs=1e-9)  # AMASS zero pose faces -y
    np.testing.assert_allclose(heading(rotated.qpos) - heading(straight.qpos), yaw, atol=1e-9)
    np.testing.assert_allclose(rotated.qpos[:, 7:], straight.qpos[:, 7:], atol=1e-9)


def test_root_translation_is_scaled_about_the_hip_centre(tmp_path):
    motion = smooth_random_motion(240, seed=1)
    source, result = convert(tmp_path, motion)
    times = output_times(source.num_frames, source.fps, DT)
    trans = lerp(motion.trans, source.fps, times)
    root = Rotation.from_quat(result.qpos[:, [4, 5, 6, 3]])
    where = bodies(result.qpos)
    v2020_hips = 0.5 * (where["lfemur"] + where["rfemur"])
    smpl_hips = trans + smpl.PELVIS_J0 + root.apply(smpl.HIP_CENTRE)  # pelvis = trans + J0
    np.testing.assert_allclose(v2020_hips, leg_scale() * smpl_hips, atol=1e-9)


def test_resampling_hits_source_frames_exactly_and_slerps_between(tmp_path):
    from mocapkit.retarget.amass import _resampled_local_rotations

    motion = smooth_random_motion(31, fps=100.0, seed=2)
    source = load_amass(write_smplh(tmp_path / "m_poses.npz", motion, fps=100.0))
    times = output_times(31, 100.0, DT)
    assert len(times) == 11  # 0, 0.03, ..., 0.30 s: every third source frame
    local, trans = _resampled_local_rotations(source.data, 100.0, times)
    exact = Rotation.from_rotvec(motion.body_pose[::3, 5])
    assert same_rotation(local[:, 6], wxyz(exact))
    np.testing.assert_allclose(trans.T, motion.trans[::3], atol=1e-12)
    between = np.array([0.005, 0.125])
    local, _ = _resampled_local_rotations(source.data, 100.0, between)
    reference = Slerp(np.arange(31) / 100.0, Rotation.from_rotvec(motion.root_orient))(between)
    assert same_rotation(local[:, 0], wxyz(reference), atol=1e-12)


def test_clipping_is_counted(tmp_path):
    motion = zero_pose(4)
    motion.body_pose[2:, 3] = [np.radians(-30.0), 0.0, 0.0]  # left knee hyperextended, 2 frames
    source, result = convert(tmp_path, motion, fps=30.0)
    assert len(result.qpos) == 4
    assert result.clipped_joints == ["ltibiarx"]
    assert result.clipped_frames == 2
    knee_low = v2020.shared_model()[1].joint_range[JOINT["ltibiarx"], 0]  # 0.57 deg
    np.testing.assert_allclose(result.qpos[2:, 7 + JOINT["ltibiarx"]], knee_low)
    expected = 30.0 - 5.6 + np.degrees(knee_low)  # the aligned knee bends 5.6 deg
    assert result.report["max_clip_deg"] == pytest.approx(expected, abs=0.5)
    assert result.report["clipped_fraction"] == pytest.approx(2 / (4 * 56))


def test_clipping_goes_to_the_nearer_end_on_the_circle():
    from mocapkit.retarget.amass import _clip

    ranges = np.radians([[-160.0, 20.0]])
    angles = np.radians([[179.0, -179.0, 30.0, 100.0, -170.0, 0.0]])
    np.testing.assert_allclose(np.degrees(_clip(angles, ranges)), [[-160, -160, 20, 20, -160, 0]])


def test_dt_must_be_a_multiple_of_the_physics_step(tmp_path):
    source = load_amass(write_smplh(tmp_path / "a_poses.npz", zero_pose(3)))
    with pytest.raises(UsageError):
        retarget_amass(source, 0.033)
    one_frame = load_amass(write_smplh(tmp_path / "b_poses.npz", zero_pose(1)))
    assert len(retarget_amass(one_frame, DT).qpos) == 1


# --- release formats and ids --------------------------------------------------------------------

def test_smplh_and_smplx_releases_of_one_motion_give_the_same_qpos(tmp_path):
    motion = smooth_random_motion(120, seed=4)
    smplh = load_amass(write_smplh(tmp_path / "CMU/01/01_01_poses.npz", motion, gender=b"female"))
    smplx = load_amass(write_smplx(tmp_path / "CMU/01/01_01_stageii.npz", motion, gender="female"))
    poses_only = load_amass(write_smplx(tmp_path / "x/01_01_stageii.npz", motion, split_keys=False,
                                        gender=np.str_("female")))
    assert (smplh.format, smplx.format, poses_only.format) == \
        ("amass_smplh", "amass_smplx", "amass_smplx")
    assert smplh.clip_id == smplx.clip_id == "CMU_001_01"
    assert smplh.data.gender == smplx.data.gender == poses_only.data.gender == "female"
    assert smplh.fps == smplx.fps == 120.0 and smplh.num_frames == 120
    reference = retarget_amass(smplh, DT).qpos
    for other in (smplx, poses_only):
        np.testing.assert_allclose(retarget_amass(other, DT).qpos, reference, rtol=0, atol=1e-12)


def test_clip_ids(tmp_path):
    amass = tmp_path / "AMASS"
    assert amass_clip_id(amass / "CMU/01/01_01_poses.npz", amass) == "CMU_001_01"
    assert amass_clip_id(amass / "CMU/102/102_3_stageii.npz") == "CMU_102_03"
    for root in (amass, amass / "KIT", amass / "KIT/3", None):
        assert amass_clip_id(amass / "KIT/3/walk_01_poses.npz", root) == "KIT_3_walk_01"
    assert amass_clip_id(amass / "ACCAD/Female1Walking_c3d/B3 - walk1_poses.npz") == \
        "ACCAD_Female1Walking_c3d_B3 - walk1"
    assert amass_clip_id(amass / "MyLab/s1/take2_stageii.npz", amass) == "MyLab_s1_take2"
    assert amass_clip_id(tmp_path / "lone/jump_poses.npz", tmp_path / "lone") == "jump"
    assert amass_clip_id(Path("jump_poses.npz")) == "jump"
    assert amass_clip_id(amass / "CMU/01/weird_name_poses.npz") == "CMU_01_weird_name"
    assert is_shape_file(amass / "CMU/01/shape.npz")
    assert is_shape_file(amass / "KIT/3/female_stagei.npz")
    assert not is_shape_file(amass / "KIT/3/walk_01_poses.npz")
    source = load_amass(write_smplh(amass / "KIT/3/walk_01_poses.npz", zero_pose(2)), amass / "KIT")
    assert source.clip_id == "KIT_3_walk_01"


def _valid(tmp_path: Path) -> Path:
    return write_smplh(tmp_path / "good_poses.npz", zero_pose(6))


def _write_npy(path: Path) -> None:
    with open(path, "wb") as handle:
        np.save(handle, np.zeros((3, 156)))


def _corrupt_compressed(path: Path) -> None:
    data = bytearray(write_smplh(path, smooth_random_motion(50), compressed=True).read_bytes())
    data[len(data) // 3: len(data) // 3 + 64] = bytes(64)  # inside the deflated poses member
    path.write_bytes(bytes(data))


BAD_FILES = {
    "corrupted compressed member": _corrupt_compressed,
    "text file": lambda p: p.write_text("not an archive\n"),
    "npy file": _write_npy,
    "truncated": lambda p: p.write_bytes(_valid(p.parent).read_bytes()[:700]),
    "missing poses": lambda p: write_smplh(p, zero_pose(4), poses=None),
    "missing trans": lambda p: write_smplh(p, zero_pose(4), trans=None),
    "missing frame rate": lambda p: write_smplh(p, zero_pose(4), mocap_framerate=None),
    "SMPL poses (72)": lambda p: write_smplh(p, zero_pose(4), poses=np.zeros((4, 72))),
    "1-d poses": lambda p: write_smplh(p, zero_pose(4), poses=np.zeros(156)),
    "trans shape": lambda p: write_smplh(p, zero_pose(4), trans=np.zeros((4, 2))),
    "frame mismatch": lambda p: write_smplh(p, zero_pose(4), trans=np.zeros((5, 3))),
    "NaN poses": lambda p: write_smplh(p, zero_pose(4), poses=np.where(np.arange(156) == 10, np.nan,
                                                                       np.zeros((4, 156)))),
    "Inf trans": lambda p: write_smplh(p, zero_pose(4), trans=np.full((4, 3), np.inf)),
    "zero frames": lambda p: write_smplh(p, zero_pose(4), poses=np.zeros((0, 156)),
                                         trans=np.zeros((0, 3))),
    "zero fps": lambda p: write_smplh(p, zero_pose(4), mocap_framerate=np.array(0.0)),
    "negative fps": lambda p: write_smplh(p, zero_pose(4), mocap_framerate=np.array(-120.0)),
    "NaN fps": lambda p: write_smplh(p, zero_pose(4), mocap_framerate=np.array(np.nan)),
    "text poses": lambda p: write_smplh(p, zero_pose(4), poses=np.full((4, 156), "x")),
    "pickled poses": lambda p: write_smplh(p, zero_pose(4),
                                           poses=np.array([{"a": 1}], dtype=object)),
    "SMPL-X body shape": lambda p: write_smplx(p, zero_pose(4), pose_body=np.zeros((4, 60))),
    "SMPL-X frame mismatch": lambda p: write_smplx(p, zero_pose(4), root_orient=np.zeros((3, 3))),
}


@pytest.mark.parametrize("case", sorted(BAD_FILES))
def test_bad_files_raise_input_error_naming_the_file(tmp_path, case):
    path = tmp_path / "bad" / "bad_poses.npz"
    path.parent.mkdir()
    BAD_FILES[case](path)
    with pytest.raises(InputError) as error:
        load_amass(path)
    assert error.value.path == str(path)
    assert str(error.value).startswith(str(path)) and "\n" not in str(error.value)


def test_metadata_we_do_not_use_never_rejects_a_file(tmp_path):
    pickled = np.array({"gender": "female"}, dtype=object)
    for name, kwargs in (("a_poses.npz", dict(gender=np.array(3))),
                         ("b_poses.npz", dict(gender=pickled)),
                         ("c_poses.npz", dict(gender=None, betas=None))):
        source = load_amass(write_smplh(tmp_path / name, zero_pose(2), **kwargs))
        assert source.data.gender is None and source.num_frames == 2
    assert load_amass(write_smplh(tmp_path / "d_poses.npz", zero_pose(2))).data.betas.shape == (16,)


def test_missing_file_raises_input_error(tmp_path):
    with pytest.raises(InputError, match="missing_poses.npz"):
        load_amass(tmp_path / "missing_poses.npz")


# --- real data ----------------------------------------------------------------------------------

def _markers(path: Path, source, names: tuple[str, ...]) -> np.ndarray:
    with np.load(path) as archive:
        labels = [label.decode() for label in archive["marker_labels"]]
        data = archive["marker_data"]
    times = output_times(source.num_frames, source.fps, DT)
    resampled = lerp(data, source.fps, times)  # NaN where either neighbour is occluded
    return np.mean([resampled[:, labels.index(name)] for name in names], axis=0)


def test_real_limb_directions_follow_the_optical_markers(record_property):
    path = shared_file("amass", "dmpl_sample.npz")
    source = load_amass(path)
    result = retarget_amass(source, DT)
    where = bodies(result.qpos)
    # This file has no RIWR; RFRM2IN sits on the inner right wrist (5 cm from SMPL's wrist
    # joint, as LIWR on the left).
    limbs = {
        "left shank": (where["lfoot"] - where["ltibia"], _markers(path, source, ("LANK",))
                       - _markers(path, source, ("LKNE", "LKNI"))),
        "right shank": (where["rfoot"] - where["rtibia"], _markers(path, source, ("RANK",))
                        - _markers(path, source, ("RKNE", "RKNI"))),
        "left forearm": (where["lwrist"] - where["lradius"],
                         _markers(path, source, ("LIWR", "LOWR"))
                         - _markers(path, source, ("LELB", "LELBIN"))),
        "right forearm": (where["rwrist"] - where["rradius"],
                          _markers(path, source, ("RFRM2IN", "ROWR"))
                          - _markers(path, source, ("RELB", "RELBIN"))),
    }
    for limb, (v2020_direction, marker_direction) in limbs.items():
        angles = angle_deg(v2020_direction, marker_direction)
        median = float(np.median(angles[np.isfinite(angles)]))
        record_property(f"{limb} median deg", round(median, 2))
        print(f"{limb}: median {median:.1f} deg over {np.isfinite(angles).sum()} frames")
        assert median <= 15.0, limb
    for side in "LR":  # foot heading: V2020 ankle -> toes against the heel -> toe markers
        v, m = where[f"{side.lower()}toes"] - where[f"{side.lower()}foot"], \
            _markers(path, source, (f"{side}TOE",)) - _markers(path, source, (f"{side}HEE",))
        yaw = np.degrees(np.arctan2(v[:, 1], v[:, 0]) - np.arctan2(m[:, 1], m[:, 0]))
        yaw = (yaw + 180.0) % 360.0 - 180.0
        record_property(f"{side} foot yaw median deg", round(float(np.nanmedian(yaw)), 2))
        assert abs(np.nanmedian(yaw)) < 5.0
    assert result.report["keypoint_error_cm"] < 15.0


def test_real_pelvis_is_trans_plus_unrotated_j0():
    path = shared_file("amass", "dmpl_sample.npz")
    source = load_amass(path)
    with np.load(path) as archive:
        labels = [label.decode() for label in archive["marker_labels"]]
        markers = archive["marker_data"]
    pelvis_markers = np.mean([markers[:, labels.index(name)]
                              for name in ("LASI", "RASI", "LPSI", "RPSI")], axis=0)
    pelvis = source.data.trans + smpl.PELVIS_J0
    root = Rotation.from_rotvec(source.data.root_orient)
    rotated = source.data.trans + root.apply(smpl.PELVIS_J0)
    distance = np.linalg.norm(pelvis - pelvis_markers, axis=1)
    assert np.nanmax(distance) < 0.10  # the pelvis joint sits ~8 cm below the ASIS/PSIS centroid
    assert np.nanmin(np.linalg.norm(rotated - pelvis_markers, axis=1)) > 0.25
