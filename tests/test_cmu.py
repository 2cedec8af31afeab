"""CMU ASF/AMC reading and CMU -> V2020 retargeting, on the bundled excerpt of the real clip
(and the full clip from ../shared/data when present) and on synthetic files written here."""

from __future__ import annotations

import gzip
import re
import warnings
from pathlib import Path

import h5py
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from mocapkit.errors import InputError
from mocapkit.kinematics import ground, motion_arrays, v2020
from mocapkit.retarget.cmu import Y_UP_TO_Z_UP, retarget_cmu
from mocapkit.sources import cmu
from mocapkit.sources.base import CMU_CITATION, CMU_LICENSE

from conftest import shared_file

BUNDLED_AMC, BUNDLED_ASF = cmu.bundled_clip()
UNIT_M = 0.0254 / 0.45


def bone_rotations(skeleton, motion) -> dict[str, Rotation]:
    """Per bone (and ``"root"``), its world-aligned rotation W (N frames) in the ASF's global
    frame: W(root) = C·M·C⁻¹ of the root channels, W(b) = W(parent)·C_b·M_b·C_b⁻¹."""
    index = motion.column_index()
    num_frames = motion.num_frames

    def local(bone: str) -> Rotation:
        dofs = [d for d in skeleton.channels(bone)
                if d in cmu.ROTATION_DOFS and f"{bone}.{d}" in index]
        if not dofs:
            return Rotation.identity(num_frames)
        angles = motion.values[:, [index[f"{bone}.{d}"] for d in dofs]]
        moved = Rotation.from_euler("".join(d[1] for d in dofs), angles, degrees=motion.degrees)
        axis = Rotation.from_matrix(skeleton.axis_matrix(bone))
        return axis * moved * axis.inv()

    world = {"root": local("root")}
    for bone in skeleton.topological_order():
        world[bone] = world[skeleton.bones[bone].parent] * local(bone)
    return world


def bone_end_positions(skeleton, motion) -> dict[str, np.ndarray]:
    """The ASF's own forward kinematics, the oracle of the limb-direction tests: per bone the
    (N, 3) world position of its end point, metres, in the ASF's global frame (Y up);
    ``"root"``: the root position. A bone starts where its parent ends; its end is start +
    W(b)·direction·length."""
    index = motion.column_index()
    translation = np.zeros((motion.num_frames, 3))
    for axis, name in enumerate(("tx", "ty", "tz")):
        if f"root.{name}" in index:
            translation[:, axis] = motion.values[:, index[f"root.{name}"]]
    rotations = bone_rotations(skeleton, motion)
    unit = skeleton.length_unit_m
    ends = {"root": (translation + skeleton.root_position) * unit}
    for bone in skeleton.topological_order():
        info = skeleton.bones[bone]
        ends[bone] = ends[info.parent] + rotations[bone].apply(
            info.direction * info.length * unit)
    return ends


@pytest.fixture(scope="module")
def skeleton() -> cmu.AsfSkeleton:
    return cmu.read_asf(BUNDLED_ASF)


@pytest.fixture(scope="module")
def bundled() -> cmu.SourceMotion:
    return cmu.load_cmu(BUNDLED_AMC)


def asf_text() -> str:
    return gzip.decompress(BUNDLED_ASF.read_bytes()).decode()


def with_bone_axis(text: str, bone: str, axis: np.ndarray) -> str:
    """ASF text with ``bone``'s axis line replaced (x, y, z degrees, order XYZ)."""
    pattern = re.compile(rf"(name {bone}\s.*?axis )[^\n]*", re.S)
    return pattern.sub(lambda m: m.group(1) + " ".join(f"{a:.12g}" for a in axis) + " XYZ",
                       text, count=1)


def write_amc(path: Path, skeleton: cmu.AsfSkeleton, frames: list[dict[str, list[float]]],
              newline: str = "\n", header: str = ":FULLY-SPECIFIED\n:DEGREES\n",
              sparse: tuple[int, ...] = ()) -> Path:
    """An AMC: per frame the root and every bone with dofs (zeros unless ``frames[i]`` names
    it), except that the frames listed in ``sparse`` hold only the bones they name."""
    order = ["root"] + [b for b in skeleton.bones if skeleton.bones[b].dofs]
    lines = header.splitlines()
    for number, frame in enumerate(frames, 1):
        lines.append(str(number))
        for bone in order:
            if bone not in frame and number - 1 in sparse:
                continue
            values = frame.get(bone, [0.0] * len(skeleton.channels(bone)))
            lines.append(" ".join([bone] + [f"{v:.6g}" for v in values]))
    path.write_text(newline.join(lines) + newline, newline="")
    return path


def standing_frames(count: int, **bones: list[float]) -> list[dict[str, list[float]]]:
    """``count`` frames of a subject standing at the origin (root height 17 units), knees bent
    5 deg (V2020's knees stop at +0.57 deg)."""
    frame = {"root": [0.0, 17.0, 0.0, 0.0, 0.0, 0.0], "ltibia": [5.0], "rtibia": [5.0], **bones}
    return [dict(frame) for _ in range(count)]


# --------------------------------------------------------------------------- reading


def test_read_asf_bundled_skeleton(skeleton):
    assert skeleton.length_unit_m == pytest.approx(UNIT_M)
    assert skeleton.degrees and skeleton.root_order == ("tx", "ty", "tz", "rx", "ry", "rz")
    assert len(skeleton.bones) == 30
    humerus = skeleton.bones["lhumerus"]
    np.testing.assert_array_equal(humerus.axis, [180, -30, -90])
    assert humerus.dofs == ("rx", "ry", "rz") and humerus.limits[0] == (-60.0, 90.0)
    assert humerus.parent == "lclavicle" and humerus.children == ("lradius",)
    assert skeleton.bones["lwrist"].limits == ((-180.0, 0.0),)
    assert skeleton.children["root"] == ("lhipjoint", "rhipjoint", "lowerback")
    order = skeleton.topological_order()
    assert all(order.index(b.parent) < order.index(b.name) for b in skeleton.bones.values()
               if b.parent != "root")
    legs = 7.1578 + 7.49137 + 7.43386 + 7.50908
    assert skeleton.leg_length_m() == pytest.approx(0.5 * legs * UNIT_M)
    # C = Rz·Ry·Rx of the axis angles
    expected = Rotation.from_euler("ZYX", [-90, -30, 180], degrees=True).as_matrix()
    np.testing.assert_allclose(skeleton.axis_matrix("lhumerus"), expected, atol=1e-12)


def test_bundled_excerpt_is_a_byte_exact_crop():
    amc_gz, asf_gz = BUNDLED_AMC.read_bytes(), BUNDLED_ASF.read_bytes()
    assert len(amc_gz) + len(asf_gz) < 400_000
    for blob in (amc_gz, asf_gz):
        assert blob[4:8] == b"\0\0\0\0"  # gzip mtime 0: reproducible bytes
    amc = gzip.decompress(amc_gz)
    assert amc.endswith(b"\n") and re.findall(rb"(?m)^(\d+)$", amc)[-1] == b"1200"
    assert (BUNDLED_AMC.parent / "ATTRIBUTION.md").is_file()
    full_amc = shared_file("cmu", "01_01.amc").read_bytes()
    assert amc == full_amc[:full_amc.index(b"\n1201\n") + 1]
    assert gzip.decompress(asf_gz) == shared_file("cmu", "01.asf").read_bytes()


def test_amc_fast_and_line_paths_agree(tmp_path, skeleton):
    motion = cmu.read_amc(BUNDLED_AMC, skeleton)
    assert motion.values.shape == (1200, 62) and motion.degrees
    assert motion.columns[:4] == ("root.tx", "root.ty", "root.tz", "root.rx")
    np.testing.assert_array_equal(motion.values[0, :6],
                                  [9.37216, 17.8693, -17.3198, -2.01677, -7.59696, -3.23164])
    np.testing.assert_array_equal(motion.channel("lradius")[0], [136.231])
    np.testing.assert_array_equal(motion.frame_numbers, np.arange(1, 1201))
    text = gzip.decompress(BUNDLED_AMC.read_bytes())
    frame = text.index(b"\n700\n")
    right = text.index(b"\nrfemur ", frame) + 1
    left = text.index(b"\nlfemur ", frame) + 1
    right_end, left_end = text.index(b"\n", right) + 1, text.index(b"\n", left) + 1
    swapped = (text[:right] + text[left:left_end] + text[right_end:left]  # same name length
               + text[right:right_end] + text[left_end:])                  # and dof count
    variants = {
        "swapped.amc": swapped,
        "crlf.amc": text.replace(b"\n", b"\r\n"),
        "comment.amc": text.replace(b"\n600\n", b"\n# a comment between frames\n\n600\n"),
        "tabs.amc.gz": gzip.compress(text.replace(b"ltoes ", b"ltoes\t"), mtime=0),
    }
    for name, blob in variants.items():
        (tmp_path / name).write_bytes(blob)
        other = cmu.read_amc(tmp_path / name, skeleton)
        np.testing.assert_array_equal(other.values, motion.values, err_msg=name)
        assert other.columns == motion.columns


def test_synthetic_amc_header_comments_and_absent_bones(tmp_path, skeleton):
    frames = standing_frames(3, ltibia=[30.0])
    frames[1] = {"root": [1.0, 17.0, 0.0, 0.0, 0.0, 0.0]}  # only the root
    frames[2]["ltibia"] = [50.0]
    path = write_amc(tmp_path / "x.amc", skeleton, frames, newline="\r\n", sparse=(1,),
                     header="# generated\n#!OML:ASF x.asf\n:FULLY-SPECIFIED\n:DEGREES\n")
    motion = cmu.read_amc(path, skeleton)
    tibia = motion.channel("ltibia")[:, 0]
    np.testing.assert_array_equal(tibia, [30.0, 30.0, 50.0])  # frame 2 keeps frame 1's value
    np.testing.assert_array_equal(motion.channel("root")[:, 0], [0.0, 1.0, 0.0])
    bones_with_dofs = sum(1 for b in skeleton.bones.values() if b.dofs)
    assert motion.filled == bones_with_dofs


TINY_ASF = """# a two-bone skeleton in radians, root rotations in another order
:version 1.10
:name tiny
:units
  mass 1.0
  length 1.0
  angle rad
:root
   order TX TY TZ RZ RY RX
   axis XYZ
   position 0 0 0
   orientation 0 0 0
:bonedata
  begin
     id 1
     name a
     direction 0 2 0
     length 2
     axis 0 0 0 XYZ
    dof rx
    limits (-3.0 3.0)
  end
  begin
     id 2
     name b
     direction 1 0 0
     length 1
     axis 0 0 0 XYZ
    dof ry rz
    limits (-3.0 3.0)
           (-1 1)
  end
:hierarchy
  begin
    root a
    a b
  end
"""


def test_tiny_skeleton_in_radians_with_short_lines(tmp_path):
    (tmp_path / "tiny.asf").write_text(TINY_ASF)
    skeleton = cmu.read_asf(tmp_path / "tiny.asf")
    assert not skeleton.degrees and skeleton.length_unit_m == pytest.approx(0.0254)
    assert skeleton.root_order == ("tx", "ty", "tz", "rz", "ry", "rx")
    np.testing.assert_allclose(skeleton.bones["a"].direction, [0, 1, 0])  # normalized
    rng = np.random.default_rng(1)
    values = np.round(rng.uniform(-1, 1, (5, 9)), 3)
    values[0, 6] = 0.5  # "a 0.5" is shorter than the 8-byte words that check names
    lines = [":FULLY-SPECIFIED"]
    for k, row in enumerate(values, 1):
        lines += [str(k), "root " + " ".join(map(str, row[:6])), f"a {row[6]}",
                  f"b {row[7]} {row[8]}"]
    (tmp_path / "tiny.amc").write_text("\n".join(lines) + "\n")
    motion = cmu.read_amc(tmp_path / "tiny.amc", skeleton)
    assert not motion.degrees
    np.testing.assert_array_equal(motion.values, values)
    data = (tmp_path / "tiny.amc").read_bytes()
    layout = [("root", skeleton.root_order), ("a", ("rx",)), ("b", ("ry", "rz"))]
    assert cmu._parse_regular(data, data.index(b"\n1\n") + 1, len(data) - 1, layout)
    # forward kinematics: root R = Rx·Ry·Rz (order RZ RY RX), then a (rx), then b (ry, rz)
    ends = bone_end_positions(skeleton, motion)
    root = Rotation.from_euler("zyx", values[:, [3, 4, 5]])
    a = root * Rotation.from_euler("x", values[:, 6:7])
    b = a * Rotation.from_euler("yz", values[:, 7:9])
    inch = 0.0254
    np.testing.assert_allclose(ends["root"], values[:, :3] * inch, atol=1e-12)
    np.testing.assert_allclose(ends["a"], ends["root"] + a.apply([0, 2 * inch, 0]), atol=1e-12)
    np.testing.assert_allclose(ends["b"], ends["a"] + b.apply([inch, 0, 0]), atol=1e-12)


def test_missing_skeleton_names_the_expected_path_and_flag(tmp_path):
    amc = tmp_path / "07_03.amc.gz"
    amc.write_bytes(BUNDLED_AMC.read_bytes())
    with pytest.raises(InputError) as err:
        cmu.load_cmu(amc)
    message = str(err.value)
    assert str(amc) in message and str(tmp_path / "07.asf") in message and "--asf" in message
    source = cmu.load_cmu(amc, asf=BUNDLED_ASF)  # --asf names it
    assert source.clip_id == "CMU_007_03" and source.skeleton_path == BUNDLED_ASF
    with pytest.raises(InputError, match="--asf"):
        cmu.load_cmu(amc, asf=tmp_path / "nope.asf")


def test_load_cmu_ids_and_provenance(tmp_path, bundled):
    assert (bundled.clip_id, bundled.format, bundled.fps, bundled.num_frames) == (
        "CMU_001_01", "cmu_amc", 120.0, 1200)
    assert bundled.license == CMU_LICENSE and bundled.citation == CMU_CITATION
    assert bundled.skeleton_path == BUNDLED_ASF
    assert isinstance(bundled.data.skeleton, cmu.AsfSkeleton)
    other = tmp_path / "jump_take2.amc"
    other.write_bytes(gzip.decompress(BUNDLED_AMC.read_bytes()))
    (tmp_path / "jump_take2.asf").write_bytes(gzip.decompress(BUNDLED_ASF.read_bytes()))
    assert cmu.load_cmu(other, fps=60.0).clip_id == "jump_take2"
    assert cmu.load_cmu(other, fps=60.0).fps == 60.0


@pytest.mark.parametrize("cut, problem", [
    ("line", "truncated"),        # the file ends after a complete line inside the last frame
    ("value", "values, expected"),  # ... or inside a line
])
def test_truncated_amc_is_an_input_error(tmp_path, skeleton, cut, problem):
    text = gzip.decompress(BUNDLED_AMC.read_bytes())
    last = text.rindex(b"\nlfoot ")
    cropped = text[:last + 1] if cut == "line" else text[:text.index(b" ", last + 8)]
    path = tmp_path / "01_01.amc"
    path.write_bytes(cropped)
    with pytest.raises(InputError, match=problem) as err:
        cmu.read_amc(path, skeleton)
    assert str(path) in str(err.value)


@pytest.mark.parametrize("value, problem", [("abc", "non-numeric"), ("nan", "non-finite"),
                                            ("inf", "non-finite")])
def test_bad_values_are_input_errors(tmp_path, skeleton, value, problem):
    text = gzip.decompress(BUNDLED_AMC.read_bytes()).decode()
    text = text.replace("\nrradius 21.1829\n", f"\nrradius {value}\n", 1)
    path = tmp_path / "bad.amc"
    path.write_text(text)
    with pytest.raises(InputError, match=problem) as err:
        cmu.read_amc(path, skeleton)
    assert str(path) in str(err.value)


def test_unknown_bone_and_bad_skeleton(tmp_path, skeleton):
    path = write_amc(tmp_path / "x.amc", skeleton, standing_frames(2))
    path.write_text(path.read_text().replace("rtoes", "rtail", 1))
    with pytest.raises(InputError, match="rtail.*not in the skeleton"):
        cmu.read_amc(path, skeleton)
    broken = tmp_path / "broken.asf"
    broken.write_text(asf_text().replace(":hierarchy", ":nothing"))
    with pytest.raises(InputError, match="hierarchy"):
        cmu.read_asf(broken)
    (tmp_path / "empty.amc").write_text(":FULLY-SPECIFIED\n:DEGREES\n")
    with pytest.raises(InputError, match="no frames"):
        cmu.read_amc(tmp_path / "empty.amc", skeleton)


# ------------------------------------------------------------------------- retargeting


def test_hinge_values_survive_exactly(bundled):
    """dt = 0.025 s = 3 source frames: output frame k is source frame 3k."""
    retargeted = retarget_cmu(bundled, 0.025)
    motion = bundled.data.motion
    index = motion.column_index()
    source_frames = np.arange(len(retargeted.qpos)) * 3
    assert source_frames[-1] <= motion.num_frames - 1 < source_frames[-1] + 3
    low, high = v2020.shared_model()[1].joint_range.T
    copied = 0
    for j, name in enumerate(v2020.JOINT_NAMES):
        expected = np.deg2rad(motion.values[source_frames, index[f"{name[:-2]}.{name[-2:]}"]])
        inside = (expected >= low[j]) & (expected <= high[j])
        np.testing.assert_allclose(retargeted.qpos[inside, 7 + j], expected[inside],
                                   rtol=0, atol=1e-12, err_msg=name)
        np.testing.assert_allclose(retargeted.qpos[~inside, 7 + j],
                                   np.clip(expected[~inside], low[j], high[j]), atol=1e-12)
        copied += inside.sum()
    assert copied > 0.9 * 56 * len(source_frames)


@pytest.mark.parametrize("yaw", [0.0, 35.0, -120.0, 180.0])
def test_y_up_to_z_up_keeps_heading(tmp_path, skeleton, yaw):
    """A mocap yaw about +Y of `yaw` is a world heading of `yaw` about +Z; mocap +z walks to
    world +x; the body stays upright (its local y is world z)."""
    frames = [{"root": [0.0, 17.0, 10.0 * k, 0.0, yaw, 0.0]} for k in range(13)]
    path = write_amc(tmp_path / "walk.amc", skeleton, frames)
    source = cmu.load_cmu(path, asf=BUNDLED_ASF)
    qpos = retarget_cmu(source, 0.025).qpos
    error = np.angle(np.exp(1j * (ground.heading(qpos[:, 3:7]) - np.deg2rad(yaw))))
    np.testing.assert_allclose(error, 0.0, atol=1e-9)
    up = Rotation.from_quat(qpos[:, 3:7], scalar_first=True).apply([0.0, 1.0, 0.0])
    np.testing.assert_allclose(up, np.tile([0.0, 0.0, 1.0], (len(qpos), 1)), atol=1e-12)
    scale = retarget_cmu(source, 0.025).report["leg_length_scale"]
    step = np.diff(qpos[:, :3], axis=0)  # 3 source frames of 10 units along mocap z each
    np.testing.assert_allclose(step, np.tile([30 * UNIT_M * scale, 0, 0], (len(step), 1)),
                               atol=1e-12)


LIMBS = {  # V2020 body -> child body, and the ASF bone whose end is the same joint
    "femur": ("femur", "tibia", "hipjoint", "femur"),
    "tibia": ("tibia", "foot", "femur", "tibia"),
    "humerus": ("humerus", "radius", "clavicle", "humerus"),
    "radius": ("radius", "wrist", "humerus", "radius"),
}


def limb_angles(source: cmu.SourceMotion, clip_asf_angles: bool) -> dict[str, np.ndarray]:
    """Per limb and side (e.g. ``"lfemur"``), the angle (deg) per output frame between the V2020
    limb direction and the ASF forward kinematics of the same source frames (dt = 0.025 s);
    ``clip_asf_angles``: feed the ASF the V2020-clipped angles (isolates axis/sign errors)."""
    dt = 0.025
    retargeted = retarget_cmu(source, dt)
    skeleton, motion = source.data.skeleton, source.data.motion
    frames = np.arange(len(retargeted.qpos)) * 3
    values = motion.values[frames].copy()
    if clip_asf_angles:
        index = motion.column_index()
        for j, name in enumerate(v2020.JOINT_NAMES):
            values[:, index[f"{name[:-2]}.{name[-2:]}"]] = np.degrees(retargeted.qpos[:, 7 + j])
    sampled = cmu.AmcMotion(motion.path, values, motion.columns, motion.frame_numbers[frames])
    ends = {k: Y_UP_TO_Z_UP.apply(v) for k, v in bone_end_positions(skeleton, sampled).items()}
    bodies = motion_arrays.motion_arrays(retargeted.qpos, dt)["body_positions"]
    bodies = bodies.reshape(len(frames), -1, 3)
    position = {name: bodies[:, i] for i, name in enumerate(v2020.TRACKED_BODY_NAMES)}
    angles = {}
    for limb, (body, child, bone_from, bone_to) in LIMBS.items():
        for side in "lr":
            ours = position[side + child] - position[side + body]
            asf = ends[side + bone_to] - ends[side + bone_from]
            cosine = np.einsum("ti,ti->t", ours, asf) / (
                np.linalg.norm(ours, axis=1) * np.linalg.norm(asf, axis=1))
            angles[side + limb] = np.degrees(np.arccos(np.clip(cosine, -1.0, 1.0)))
    return angles


@pytest.mark.parametrize("which", ["bundled", "full"])
def test_limb_directions_follow_the_asf_skeleton(bundled, which):
    source = bundled if which == "bundled" else cmu.load_cmu(shared_file("cmu", "01_01.amc"))
    for limb, angle in limb_angles(source, clip_asf_angles=True).items():
        assert np.median(angle) < 0.01 and angle.max() < 0.1, limb
    raw = limb_angles(source, clip_asf_angles=False)
    # Unclipped angles: legs and left arm agree; V2020's rhumerusrz lower limit (-63 deg) holds
    # the subject's hanging right arm (rz about -70 deg) out from the body.
    for limb in ("lfemur", "rfemur", "ltibia", "rtibia", "lhumerus", "lradius"):
        assert np.median(raw[limb]) < 1.0, limb


def test_reexpressed_bones_keep_the_asf_pose(tmp_path, skeleton):
    """Bones that cannot be copied retarget to the pose of the ASF itself: a femur whose axis
    is not V2020's frame (3 hinges), a femur whose dofs compose in another order, a foot (2
    hinges) and a wrist (1 hinge) whose axes are V2020's turned 180 deg about x, so that their
    ry / rz run the other way."""
    def turned(bone: str) -> np.ndarray:
        frame = Rotation.from_matrix(skeleton.axis_matrix(bone))
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # gimbal lock (ay = 90): any valid triple will do
            return (frame * Rotation.from_euler("x", 180, degrees=True)).as_euler(
                "xyz", degrees=True)

    text = with_bone_axis(asf_text(), "lfemur", np.array([25.0, -40.0, 35.0]))
    text = with_bone_axis(text, "lfoot", turned("lfoot"))
    text = with_bone_axis(text, "lwrist", turned("lwrist"))
    text = re.sub(r"(name rfemur\s.*?dof) rx ry rz", r"\1 rz ry rx", text, count=1, flags=re.S)
    asf = tmp_path / "09.asf"
    asf.write_text(text)
    changed = cmu.read_asf(asf)
    assert changed.bones["rfemur"].dofs == ("rz", "ry", "rx")
    rng = np.random.default_rng(3)
    frames = [{"root": [0.0, 17.0, 0.0, 0.0, 0.0, 0.0], "ltibia": [40.0], "rtibia": [30.0],
               "lfemur": list(rng.uniform(-15, 15, 3)), "rfemur": list(rng.uniform(-15, 15, 3)),
               "lfoot": [10.0 + k, 5.0 + 2 * k], "lwrist": [-40.0 - 5 * k]} for k in range(4)]
    source = cmu.load_cmu(write_amc(tmp_path / "09_01.amc", changed, frames), fps=200.0)
    qpos = retarget_cmu(source, 0.005).qpos  # output frames = source frames

    def hinge(name: str) -> np.ndarray:
        return np.degrees(qpos[:, 7 + v2020.JOINT_NAMES.index(name)])

    # R_x(180)·R_y(a)·R_x(180)⁻¹ = R_y(-a); R_x(180)·R_z(b)·R_x(a)·R_x(180)⁻¹ = R_z(-b)·R_x(a)
    # (to 1e-4 deg: V2020's MJCF frames carry 6 digits)
    np.testing.assert_allclose(hinge("lwristry"), [40.0, 45.0, 50.0, 55.0], atol=1e-4)
    np.testing.assert_allclose(hinge("lfootrx"), [10.0, 11.0, 12.0, 13.0], atol=1e-4)
    np.testing.assert_allclose(hinge("lfootrz"), [-5.0, -7.0, -9.0, -11.0], atol=1e-4)
    for side in "lr":
        femur = np.stack([hinge(f"{side}femur{a}") for a in ("rx", "ry", "rz")], axis=1)
        assert np.abs(femur - source.data.motion.channel(f"{side}femur")).max() > 1.0
    ends = {k: Y_UP_TO_Z_UP.apply(v) for k, v in bone_end_positions(
        changed, source.data.motion).items()}
    bodies = motion_arrays.motion_arrays(qpos, 0.005)["body_positions"].reshape(4, -1, 3)
    at = {name: bodies[:, i] for i, name in enumerate(v2020.TRACKED_BODY_NAMES)}
    for side in "lr":
        for (body, child), (start, end) in [(("femur", "tibia"), ("hipjoint", "femur")),
                                            (("tibia", "foot"), ("femur", "tibia"))]:
            ours = at[side + child] - at[side + body]
            theirs = ends[side + end] - ends[side + start]
            np.testing.assert_allclose(
                ours / np.linalg.norm(ours, axis=1, keepdims=True),
                theirs / np.linalg.norm(theirs, axis=1, keepdims=True), atol=1e-5)


def test_clipping_is_counted(tmp_path, skeleton):
    frames = standing_frames(25, ltibia=[10.0])
    for k in range(6, 13):
        frames[k]["ltibia"] = [-20.0]  # V2020's knee stops at +0.57 deg
    source = cmu.load_cmu(write_amc(tmp_path / "03_02.amc", skeleton, frames), asf=BUNDLED_ASF)
    retargeted = retarget_cmu(source, 0.025)  # output frames = source frames 0, 3, ..., 24
    knee = retargeted.qpos[:, 7 + v2020.JOINT_NAMES.index("ltibiarx")]
    low = v2020.shared_model()[1].joint_range[v2020.JOINT_NAMES.index("ltibiarx"), 0]
    assert retargeted.clipped_joints == ["ltibiarx"]
    assert retargeted.clipped_frames == 3  # source frames 6, 9, 12
    np.testing.assert_allclose(knee[[2, 3, 4]], low)
    np.testing.assert_allclose(knee[[0, 1, 5, 6, 7, 8]], np.deg2rad(10.0))
    assert retargeted.report["max_clip_deg"] == pytest.approx(20.0 + np.degrees(low))


def test_root_translation_scaled_by_leg_length(bundled, skeleton):
    retargeted = retarget_cmu(bundled, 0.025)
    scale = retargeted.report["leg_length_scale"]
    v2020_leg = 1.2 * (0.404945 + 0.415693)  # knee + ankle offsets of the MJCF, scaled 1.2x
    assert scale == pytest.approx(v2020_leg / skeleton.leg_length_m(), rel=1e-6)
    root = bundled.data.motion.channel("root")[::3][:len(retargeted.qpos), :3]
    np.testing.assert_allclose(retargeted.qpos[:, :3], root[:, [2, 0, 1]] * UNIT_M * scale,
                               atol=1e-12)


def test_feet_on_the_ground_real_clip(bundled):
    qpos, report = ground.place_on_ground(retarget_cmu(bundled, 0.03).qpos, 0.03)
    assert report["max_penetration_cm"] < 3.0
    assert 0.5 < report["contact_fraction"] < 1.0  # forward jumps: airborne phases
    assert report["foot_skate_cm_per_s"] < 10.0
    model, _ = v2020.shared_model()
    lowest = ground.foot_points(motion_arrays.body_kinematics(model, qpos))[..., 2].min(axis=1)
    assert abs(np.quantile(lowest, 0.05)) < 0.01  # standing: the lowest point at z = 0
    assert 0.0 < np.quantile(lowest, 0.25) < 0.03
    assert lowest.max() > 0.1  # and well above it in the jumps


def test_dm_control_tracking_accepts_a_converted_clip(tmp_path, bundled):
    from mocapkit.envs.dm_control_tracking import dm_control_tracking_env
    from mocapkit.shards.dm_control_h5 import write_clip_group

    dt = 0.03
    qpos, _ = ground.place_on_ground(retarget_cmu(bundled, dt).qpos, dt)
    path = tmp_path / "clips.h5"
    with h5py.File(path, "w") as handle:
        write_clip_group(handle, bundled.clip_id, dt, motion_arrays.motion_arrays(qpos, dt))
    env = dm_control_tracking_env(path, [bundled.clip_id], ref_steps=(1, 2))
    for _ in range(3):  # random start frames; reset raises if the initial error exceeds 1e-2
        env.reset()
    timestep = env.step(np.zeros(env.action_spec().shape))
    assert np.isfinite(timestep.reward)
