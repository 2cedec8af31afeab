"""DeepMimic motion files (JSON ``.txt``) and the DeepMimic humanoid's skeleton.

A file is ``{"Loop": "wrap" | "none", "Frames": [[...44 numbers...], ...]}``. Row layout (as
pybullet's DeepMimic pose interpolator reads it): ``[0]`` the time to the next frame (s; the
last row's is 0 in most files, and a cycle then ends on a copy of its first pose), ``[1:4]``
root position (m, Y up), ``[4:8]`` root rotation (w, x, y, z), then chest ``[8:12]``, neck
``[12:16]``, right hip ``[16:20]``, right knee ``[20]`` (angle about the joint's z axis, rad),
right ankle ``[21:25]``, right shoulder ``[25:29]``, right elbow ``[29]``, left hip ``[30:34]``,
left knee ``[34]``, left ankle ``[35:39]``, left shoulder ``[39:43]``, left elbow ``[43]``
(spherical joints: local quaternions w, x, y, z).

Frames (`humanoid.urdf`): every link frame equals the root's at the zero pose, which stands with
legs and arms straight down; body axes x = forward, y = up, z = right. The URDF's offsets are in
the files' units x 4 (pybullet loads it with ``globalScaling`` 0.25); `JOINT_OFFSETS` holds them
in metres.

``"Loop": "wrap"`` clips are cycles. `tile_cycles` repeats one to a given length: each cycle
starts from the previous one's end root position and heading (turned by the cycle's yaw change,
so turning clips turn), and the pose mismatch at each seam (tens of degrees in some joints) is
blended away over `SEAM_BLEND_SECONDS` on both sides.

Clip ids: ``DM_<stem>``, ``DM_walker_<stem>`` for files in a folder named ``walker``.
DeepMimic (Peng et al. 2018) motion data, via pybullet (zlib licence).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, replace
from importlib import resources
from pathlib import Path

import numpy as np

from mocapkit.errors import InputError
from mocapkit.kinematics import quaternions as quat
from mocapkit.sources.base import SourceMotion

DEEPMIMIC_LICENSE = "DeepMimic motion data (pybullet_data): zlib licence"
DEEPMIMIC_CITATION = ("DeepMimic (Peng et al., DeepMimic: Example-Guided Deep Reinforcement "
                      "Learning of Physics-Based Character Skills, SIGGRAPH 2018) motion data, "
                      "via pybullet")

ROW_LENGTH = 44
JOINT_NAMES: tuple[str, ...] = (
    "chest", "neck", "right_hip", "right_knee", "right_ankle", "right_shoulder", "right_elbow",
    "left_hip", "left_knee", "left_ankle", "left_shoulder", "left_elbow",
)
"""The non-root joints in row order; knees and elbows are revolute about their z axis."""
REVOLUTE_JOINTS = ("right_knee", "right_elbow", "left_knee", "left_elbow")
PARENTS: dict[str, str] = {
    "chest": "root", "neck": "chest", "right_hip": "root", "right_knee": "right_hip",
    "right_ankle": "right_knee", "right_shoulder": "chest", "right_elbow": "right_shoulder",
    "right_wrist": "right_elbow", "left_hip": "root", "left_knee": "left_hip",
    "left_ankle": "left_knee", "left_shoulder": "chest", "left_elbow": "left_shoulder",
    "left_wrist": "left_elbow",
}
"""Parent of every joint of `humanoid.urdf` below the root (wrists are fixed joints)."""
URDF_SCALE = 0.25
"""Metres per URDF unit (pybullet's ``globalScaling`` for the motion files)."""
JOINT_OFFSETS: dict[str, np.ndarray] = {name: URDF_SCALE * np.array(offset) for name, offset in {
    "chest": (0.0, 0.944604, 0.0), "neck": (0.0, 0.895576, 0.0),
    "right_hip": (0.0, 0.0, 0.339548), "right_knee": (0.0, -1.686184, 0.0),
    "right_ankle": (0.0, -1.639480, 0.0), "right_shoulder": (-0.0962, 0.974, 0.73244),
    "right_elbow": (0.0, -1.099152, 0.0), "right_wrist": (0.0, -1.035788, 0.0),
    "left_hip": (0.0, 0.0, -0.339548), "left_knee": (0.0, -1.686184, 0.0),
    "left_ankle": (0.0, -1.639480, 0.0), "left_shoulder": (-0.0962, 0.974, -0.73244),
    "left_elbow": (0.0, -1.099152, 0.0), "left_wrist": (0.0, -1.035788, 0.0),
}.items()}
"""Joint origins in the parent link's frame (m), from `humanoid.urdf` (its units x 0.25)."""
SEAM_BLEND_SECONDS = 0.2
"""Seconds on each side of a cycle seam over which its pose mismatch is blended away."""
DEFAULT_LOOP_SECONDS = 20.0


@dataclass(frozen=True)
class DeepMimicMotion:
    """A DeepMimic clip (``SourceMotion.data``), DeepMimic world frame (Y up).

    ``times`` (N,) s, increasing from 0; ``root_position`` (N, 3) m; ``root_rotation`` (N, 4)
    wxyz; ``joint_rotations`` (N, 12, 4) wxyz local rotations in `JOINT_NAMES` order (knees and
    elbows as rotations about z); ``loop``: a cycle (``"wrap"``); ``end_duration``: the last
    row's time to the next frame (0 when the file ends on its cycle's end pose).
    """

    times: np.ndarray
    root_position: np.ndarray
    root_rotation: np.ndarray
    joint_rotations: np.ndarray
    loop: bool
    end_duration: float

    @property
    def num_frames(self) -> int:
        return len(self.times)


def clip_id(path: Path) -> str:
    """``DM_<stem>``, or ``DM_walker_<stem>`` for a file in a folder named ``walker``."""
    path = Path(path)
    prefix = "DM_walker_" if path.parent.name == "walker" else "DM_"
    return prefix + path.stem


def is_deepmimic_file(path: Path) -> bool:
    """True when ``path`` is a ``.txt`` file that parses as a JSON object with ``"Frames"``."""
    path = Path(path)
    if path.suffix.lower() != ".txt":
        return False
    try:
        with open(path, "rb") as handle:
            if handle.read(64).lstrip()[:1] != b"{":
                return False
        document = json.loads(path.read_text())
    except (OSError, ValueError):
        return False
    return isinstance(document, dict) and "Frames" in document


def load_deepmimic(path: str | Path) -> SourceMotion:
    """Read a DeepMimic motion file. Raises `InputError` (one line naming the file) for anything
    that is not one: not JSON, no ``Frames``, rows of the wrong length, non-numeric or non-finite
    values, fewer than 2 frames, negative or zero frame durations, an unknown ``Loop``."""
    path = Path(path)
    try:
        document = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError) as err:
        raise InputError(path, f"cannot read: {err}") from None
    except ValueError as err:
        raise InputError(path, f"not a DeepMimic motion file (invalid JSON: {err})") from None
    if not isinstance(document, dict) or "Frames" not in document:
        raise InputError(path, "not a DeepMimic motion file (no \"Frames\" key)")
    loop = document.get("Loop", "none")
    if loop not in ("wrap", "none"):
        raise InputError(path, f"\"Loop\" must be \"wrap\" or \"none\", not {loop!r}")
    rows = document["Frames"]
    if not isinstance(rows, list) or len(rows) < 2:
        raise InputError(path, "\"Frames\" must be a list of at least 2 frames")
    bad = next((k for k, row in enumerate(rows)
                if not isinstance(row, list) or len(row) != ROW_LENGTH), None)
    if bad is not None:
        raise InputError(path, f"frame {bad}: expected a row of {ROW_LENGTH} numbers")
    try:
        frames = np.array(rows, dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError(path, "\"Frames\" holds values that are not numbers") from None
    if not np.isfinite(frames).all():
        frame = int(np.argwhere(~np.isfinite(frames))[0, 0])
        raise InputError(path, f"non-finite value at frame {frame}")
    durations = frames[:, 0]
    if (durations[:-1] <= 0).any() or durations[-1] < 0:
        raise InputError(path, "frame durations (column 0) must be positive (the last may be 0)")
    motion = DeepMimicMotion(
        times=np.concatenate([[0.0], np.cumsum(durations[:-1])]),
        root_position=frames[:, 1:4], root_rotation=_unit(frames[:, 4:8], path),
        joint_rotations=_joint_rotations(frames, path), loop=loop == "wrap",
        end_duration=float(durations[-1]))
    return SourceMotion(clip_id=clip_id(path), format="deepmimic", path=path,
                        fps=float(1.0 / np.median(durations[:-1])), num_frames=len(frames),
                        data=motion, license=DEEPMIMIC_LICENSE, citation=DEEPMIMIC_CITATION)


def _unit(quaternions: np.ndarray, path: Path) -> np.ndarray:
    norms = np.linalg.norm(quaternions, axis=-1, keepdims=True)
    if (norms < 1e-6).any():
        raise InputError(path, "a rotation quaternion has zero length")
    return quaternions / norms


def _joint_rotations(frames: np.ndarray, path: Path) -> np.ndarray:
    """(N, 12, 4) wxyz local rotations from the rows (revolute angles -> rotations about z)."""
    rotations, column = [], 8
    for name in JOINT_NAMES:
        if name in REVOLUTE_JOINTS:
            rotations.append(quat.about_axis(quat.AXES[2], frames[:, column]).T)
            column += 1
        else:
            rotations.append(_unit(frames[:, column:column + 4], path))
            column += 4
    return np.stack(rotations, axis=1)


def _yaw(rotations: np.ndarray) -> np.ndarray:
    """(...) heading (rad) about +y of root rotations (4, ...): the forward axis (x) in the
    horizontal x-z plane, 0 facing +x."""
    forward = quat.rotate(rotations, quat.AXES[0])
    return np.arctan2(-forward[2], forward[0])


def _power(rotations: np.ndarray, exponent: np.ndarray) -> np.ndarray:
    """Rotations (4, ...) raised to ``exponent`` (the same axis, the angle scaled), broadcast
    together."""
    exponent = np.asarray(exponent, dtype=np.float64)
    shape = (4,) + np.broadcast_shapes(rotations.shape[1:], exponent.shape)
    rotations = np.broadcast_to(rotations, shape)
    identity = np.broadcast_to(quat.IDENTITY.reshape((4,) + (1,) * (len(shape) - 1)), shape)
    return quat.slerp(identity, rotations, np.broadcast_to(exponent, shape[1:]))


def _extrapolated(rotations: np.ndarray, times: np.ndarray, frame: int,
                  offsets: np.ndarray) -> np.ndarray:
    """Rotations (4, T, ...) continuing (4, N, ...) ``rotations`` from ``frame`` (0 or -1) by
    ``offsets`` (T,) s, at the rate of its step to the neighbouring frame."""
    neighbour = 1 if frame == 0 else -2
    step = quat.multiply(rotations[:, frame], quat.conjugate(rotations[:, neighbour]))
    exponent = offsets / (times[frame] - times[neighbour])
    exponent = exponent.reshape(exponent.shape + (1,) * (rotations.ndim - 2))
    return quat.multiply(_power(step[:, None], exponent), rotations[:, frame][:, None])


def _crossfade(actual: np.ndarray, other: np.ndarray, weight: np.ndarray) -> np.ndarray:
    """slerp(actual, other, weight) for rotations (4, T, ...) and weights (T,)."""
    weight = weight.reshape(weight.shape + (1,) * (actual.ndim - 2))
    return quat.slerp(actual, other, np.broadcast_to(weight, actual.shape[1:]))


def tile_cycles(motion: DeepMimicMotion, seconds: float,
                blend_seconds: float = SEAM_BLEND_SECONDS) -> DeepMimicMotion:
    """A cycle (``loop``) repeated to at least ``seconds`` s and cut at the first frame at or
    after ``seconds``; other clips as they are.

    Cycle k+1 starts where cycle k ends: its root path is turned by the accumulated yaw change
    and moved to the previous end position (height kept); the end is the last frame, or, when
    the last row's duration is not 0 (the last frame leads back to the first), the root
    extrapolated by that duration. Around each seam the two cycles are cross-faded over
    ``blend_seconds`` on each side: each side is continued across the seam at its own rate
    (joints, root tilt and height) and mixed with a raised-cosine weight that reaches 1/2 at the
    seam with zero slope, so poses and velocities stay continuous."""
    if not motion.loop:
        return motion
    times = motion.times
    position = motion.root_position
    root = motion.root_rotation.T  # (4, N)
    joints = motion.joint_rotations.transpose(2, 0, 1)  # (4, N, 12)
    period = times[-1] + motion.end_duration
    count = len(times) if motion.end_duration > 0 else len(times) - 1  # frames of one cycle
    cycles = max(1, int(np.ceil(seconds / period - 1e-9)))
    if cycles == 1:
        return motion
    velocity = (position[-1] - position[-2]) / (times[-1] - times[-2])
    end_position = position[-1] + velocity * motion.end_duration
    end_root = _extrapolated(root, times, -1, np.array([motion.end_duration]))[:, 0]
    turn = float(_yaw(end_root) - _yaw(root[:, 0]))
    turn_quat = quat.about_axis(quat.AXES[1], turn)

    blend_seconds = min(blend_seconds, period / 4)
    local_times = times[:count]
    smooth = lambda x: 0.5 * (1.0 - np.cos(np.pi * np.clip(x, 0.0, 1.0)))  # noqa: E731
    # Tail: mix in the next cycle's start continued backwards (weight -> 1/2 at the seam);
    # head: mix in the previous cycle's end continued forwards (weight 1/2 at the seam).
    tail = 0.5 * smooth(1.0 - (period - local_times) / blend_seconds)
    head = 0.5 * smooth(1.0 - local_times / blend_seconds)
    next_offsets = local_times - period  # s from the next cycle's first frame (negative)
    previous_offsets = local_times + period - times[-1]  # s after the previous cycle's last frame
    heights = position[:count, 1]
    next_heights = position[0, 1] + next_offsets * (position[1, 1] - position[0, 1]) / times[1]
    previous_heights = end_position[1] + (previous_offsets - motion.end_duration) * velocity[1]
    joint_versions = {
        "next": _extrapolated(joints, times, 0, next_offsets),
        "previous": _extrapolated(joints, times, -1, previous_offsets),
    }
    root_versions = {  # in this cycle's frame: the next cycle is turned by +turn
        "next": quat.multiply(turn_quat, _extrapolated(root, times, 0, next_offsets)),
        "previous": quat.multiply(quat.conjugate(turn_quat),
                                  _extrapolated(root, times, -1, previous_offsets)),
    }

    parts = []
    origin = np.zeros(3)
    for k in range(cycles):
        cycle_joints, cycle_root = joints[:, :count], root[:, :count]
        cycle_heights = heights.copy()
        for side, weight, used in (("next", tail, k < cycles - 1), ("previous", head, k > 0)):
            if used:
                cycle_joints = _crossfade(cycle_joints, joint_versions[side], weight)
                cycle_root = _crossfade(cycle_root, root_versions[side], weight)
                other = next_heights if side == "next" else previous_heights
                cycle_heights = cycle_heights + weight * (other - heights)
        yaw = quat.about_axis(quat.AXES[1], k * turn)
        cycle_position = np.empty((count, 3))
        horizontal = origin + quat.rotate(yaw, (position[:count] - position[0]).T).T
        cycle_position[:, [0, 2]] = position[0, [0, 2]] + horizontal[:, [0, 2]]
        cycle_position[:, 1] = cycle_heights
        parts.append((k * period + local_times, cycle_position,
                      quat.multiply(yaw, cycle_root), cycle_joints))
        origin = origin + quat.rotate(yaw, end_position - position[0])
    tiled_times = np.concatenate([p[0] for p in parts])
    keep = np.arange(len(tiled_times)) <= np.searchsorted(tiled_times, seconds - 1e-9)
    return replace(
        motion, times=tiled_times[keep],
        root_position=np.concatenate([p[1] for p in parts])[keep],
        root_rotation=np.concatenate([p[2] for p in parts], axis=1).T[keep],
        joint_rotations=np.concatenate([p[3] for p in parts], axis=1).transpose(1, 2, 0)[keep],
        loop=False, end_duration=0.0)


def joint_positions(motion: DeepMimicMotion) -> dict[str, np.ndarray]:
    """World positions (N, 3) m of the root and every `PARENTS` joint, by the skeleton's own
    forward kinematics (DeepMimic world, Y up)."""
    orientations = {"root": motion.root_rotation.T}
    positions = {"root": motion.root_position}
    rotations = dict(zip(JOINT_NAMES, motion.joint_rotations.transpose(1, 2, 0)))
    for name, parent in PARENTS.items():  # parents come first
        positions[name] = positions[parent] + quat.rotate(orientations[parent],
                                                          JOINT_OFFSETS[name]).T
        local = rotations.get(name)
        orientations[name] = (orientations[parent] if local is None
                              else quat.multiply(orientations[parent], local))
    return positions


def bundled_clip() -> Path:
    """Path of the bundled ``humanoid3d_walk.txt`` (see ``mocapkit/assets/deepmimic/
    ATTRIBUTION.md``)."""
    return Path(str(resources.files("mocapkit") / "assets" / "deepmimic" / "humanoid3d_walk.txt"))


def bundled_urdf() -> Path:
    """Path of the bundled DeepMimic humanoid ``humanoid.urdf``."""
    return Path(str(resources.files("mocapkit") / "assets" / "deepmimic" / "humanoid.urdf"))
