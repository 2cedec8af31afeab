"""CMU Graphics Lab motion capture: Acclaim ASF skeletons and AMC motions.

ASF (`read_asf`): ``:units`` (``length L``: one unit = 0.0254 / L m; ``angle deg|rad``),
``:root`` (channel ``order``, ``axis``, ``position``, ``orientation``), ``:bonedata`` (per bone
``direction``, ``length``, ``axis ax ay az ORDER``, ``dof``, ``limits``) and ``:hierarchy``.
Rotations follow the Acclaim convention: an ``axis``/``order`` sequence like ``XYZ`` rotates
about fixed axes X, then Y, then Z, so C = Rz·Ry·Rx (column vectors); a bone's dofs, in the
order listed, compose the same way into M; the bone rotates by C·M·C⁻¹ relative to its parent
(in the ASF's global, Y-up axes).

AMC (`read_amc`): header lines (``:FULLY-SPECIFIED``, ``:DEGREES`` / ``:RADIANS``, ``#``
comments), then frames: a frame number line and one ``bone v1 v2 ...`` line per bone with the
bone's dofs in ASF order (root: its ``order`` channels). LF or CRLF line endings, gzip
(``.amc.gz``) detected from the content. Regular files (every frame lists the same bones in the
same order, as all CMU files do) are tokenised in C: bone names are checked at every line start
against the first frame's layout, blanked, and all numbers parsed with one numpy call; anything
else (comments between frames, bones missing from some frames, reordered bones) takes a line by
line path that gives a bone absent from a frame its previous value.
"""

from __future__ import annotations

import gzip
import io
import re
import warnings
import zlib
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import numpy as np

from mocapkit.errors import InputError, UsageError
from mocapkit.sources import ids
from mocapkit.sources.base import CMU_CITATION, CMU_LICENSE, SourceMotion

INCH_M = 0.0254
DEFAULT_FPS = 120.0
ROTATION_DOFS = ("rx", "ry", "rz")
_KNOWN_DOFS = ROTATION_DOFS + ("tx", "ty", "tz", "l")
_FRAME_LINE = re.compile(rb"^[ \t]*(\d+)[ \t]*\r?$", re.MULTILINE)
_TRIAL_NAME = re.compile(r"^(\d+)_(\d+)$")


# --------------------------------------------------------------------------------------- ASF


def axis_matrix(angles: np.ndarray, order: str, degrees: bool) -> np.ndarray:
    """(3, 3) rotation by ``angles`` given as (x, y, z) values, applied about fixed axes in
    ``order`` (e.g. ``"XYZ"``: X first, so R = Rz·Ry·Rx)."""
    radians = np.deg2rad(angles) if degrees else np.asarray(angles, dtype=np.float64)
    matrix = np.eye(3)
    for axis in order.upper():
        i = "XYZ".index(axis)
        j, k = (i + 1) % 3, (i + 2) % 3
        cos, sin = np.cos(radians[i]), np.sin(radians[i])
        turn = np.eye(3)
        turn[j, j] = turn[k, k] = cos
        turn[k, j], turn[j, k] = sin, -sin
        matrix = turn @ matrix
    return matrix


@dataclass(frozen=True)
class AsfBone:
    """One ASF bone. ``direction`` (3,) unit vector and ``length`` (ASF units) in the ASF's
    global rest frame (Y up); ``axis`` (3,) x, y, z angles of the bone frame C in the skeleton's
    angle unit, applied in ``axis_order``; ``dofs`` e.g. ``("rx", "ry", "rz")`` in AMC channel
    order; ``limits`` one (low, high) per dof."""

    name: str
    direction: np.ndarray
    length: float
    axis: np.ndarray
    axis_order: str
    dofs: tuple[str, ...]
    limits: tuple[tuple[float, float], ...]
    parent: str
    children: tuple[str, ...]

    @property
    def rotation_dofs(self) -> tuple[str, ...]:
        return tuple(d for d in self.dofs if d in ROTATION_DOFS)


@dataclass(frozen=True)
class AsfSkeleton:
    """An Acclaim skeleton. ``length_unit_m``: metres per ASF length unit; ``degrees``: whether
    angles (axes, limits, AMC values unless the AMC says otherwise) are degrees; ``root_order``
    the root's AMC channels (e.g. ``("tx", "ty", "tz", "rx", "ry", "rz")``); ``root_axis`` the
    order of ``root_orientation``; ``bones`` in file order; ``children`` the hierarchy
    (``"root"`` included)."""

    path: Path
    name: str
    length_unit_m: float
    mass: float
    degrees: bool
    root_order: tuple[str, ...]
    root_axis: str
    root_position: np.ndarray
    root_orientation: np.ndarray
    bones: dict[str, AsfBone]
    children: dict[str, tuple[str, ...]]

    def channels(self, bone: str) -> tuple[str, ...]:
        """AMC channel names of ``bone`` (the root's ``order``, or the bone's dofs)."""
        return self.root_order if bone == "root" else self.bones[bone].dofs

    def axis_matrix(self, bone: str) -> np.ndarray:
        """(3, 3) C of ``bone`` (columns: the bone frame's axes in ASF global coordinates)."""
        if bone == "root":
            return axis_matrix(self.root_orientation, self.root_axis, self.degrees)
        info = self.bones[bone]
        return axis_matrix(info.axis, info.axis_order, self.degrees)

    def topological_order(self) -> list[str]:
        """Bone names, every parent before its children (root excluded)."""
        order, stack = [], list(reversed(self.children.get("root", ())))
        while stack:
            name = stack.pop()
            order.append(name)
            stack.extend(reversed(self.children.get(name, ())))
        return order

    def leg_length_m(self) -> float:
        """Mean femur + tibia length of both legs in metres (hip to ankle)."""
        try:
            total = sum(self.bones[n].length for n in ("lfemur", "ltibia", "rfemur", "rtibia"))
        except KeyError as err:
            raise InputError(self.path, f"skeleton has no bone {err.args[0]!r}: cannot scale "
                             "it to the V2020 legs") from None
        return 0.5 * total * self.length_unit_m


def _read_bytes(path: Path) -> bytes:
    """Bytes of a plain or gzipped file (gzip told by its magic bytes)."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as err:
        raise InputError(path, f"cannot read: {err.strerror or err}") from None
    if data[:2] == b"\x1f\x8b":
        try:
            data = gzip.decompress(data)
        except (OSError, EOFError, zlib.error) as err:
            raise InputError(path, f"corrupt gzip data: {err}") from None
    return data


def _floats(path: Path, tokens: list[str], count: int | None, what: str) -> np.ndarray:
    try:
        values = np.array([float(t.strip("()")) for t in tokens], dtype=np.float64)
    except ValueError:
        raise InputError(path, f"{what}: expected numbers, got {' '.join(tokens)!r}") from None
    if count is not None and len(values) != count:
        raise InputError(path, f"{what}: expected {count} numbers, got {len(values)}")
    return values


def read_asf(path: str | Path) -> AsfSkeleton:
    """Parse an ASF skeleton (plain or gzipped). Bad input raises `InputError`."""
    path = Path(path)
    text = _read_bytes(path).decode("latin-1")
    lines = [line.split("#", 1)[0].strip() for line in text.splitlines()]
    lines = [line for line in lines if line]
    units = {"length": 1.0, "mass": 1.0, "angle": "deg"}
    root = {"order": ("tx", "ty", "tz", "rx", "ry", "rz"), "axis": "XYZ",
            "position": np.zeros(3), "orientation": np.zeros(3)}
    bone_fields: list[dict] = []
    hierarchy: dict[str, tuple[str, ...]] = {}
    name = path.stem
    section = None
    current: dict | None = None
    last_key = None
    for line in lines:
        tokens = line.split()
        key = tokens[0].lower()
        if line.startswith(":"):
            section = key[1:]
            if section == "name" and len(tokens) > 1:
                name = tokens[1]
            continue
        if section == "units" and len(tokens) >= 2:
            units[key] = tokens[1]
        elif section == "root":
            if key == "order":
                root["order"] = tuple(t.lower() for t in tokens[1:])
            elif key == "axis":
                root["axis"] = tokens[1].upper() if len(tokens) > 1 else "XYZ"
            elif key in ("position", "orientation"):
                root[key] = _floats(path, tokens[1:4], 3, f"root {key}")
        elif section == "bonedata":
            if key == "begin":
                current, last_key = {"dofs": (), "limits": []}, None
                bone_fields.append(current)
            elif key == "end":
                current = None
            elif current is None:
                raise InputError(path, f"bonedata line outside begin/end: {line!r}")
            elif key in ("name", "id"):
                current[key] = tokens[1] if len(tokens) > 1 else ""
            elif key == "direction":
                current["direction"] = _floats(path, tokens[1:], 3, f"bone direction {line!r}")
            elif key == "length":
                current["length"] = float(_floats(path, tokens[1:], 1, "bone length")[0])
            elif key == "axis":
                current["axis"] = _floats(path, tokens[1:4], 3, f"bone axis {line!r}")
                current["axis_order"] = tokens[4].upper() if len(tokens) > 4 else "XYZ"
            elif key == "dof":
                current["dofs"] = tuple(t.lower() for t in tokens[1:])
            elif key == "limits" or (last_key == "limits" and line.startswith("(")):
                low, high = _floats(path, tokens[1:] if key == "limits" else tokens, 2,
                                    f"limits {line!r}")
                current["limits"].append((float(low), float(high)))
                key = "limits"
            last_key = key
        elif section == "hierarchy" and key not in ("begin", "end"):
            hierarchy[tokens[0]] = tuple(tokens[1:])
    if not bone_fields:
        raise InputError(path, "no :bonedata bones: not an ASF skeleton")
    try:
        length_unit_m = INCH_M / float(units["length"])
        mass = float(units["mass"])
    except (ValueError, ZeroDivisionError):
        raise InputError(path, f"bad :units {units}") from None
    angle = str(units["angle"]).lower()
    if angle not in ("deg", "rad"):
        raise InputError(path, f"unknown angle unit {angle!r} (deg or rad)")
    if not hierarchy:
        raise InputError(path, "no :hierarchy section")
    parents = {child: parent for parent, kids in hierarchy.items() for child in kids}
    bones: dict[str, AsfBone] = {}
    for fields in bone_fields:
        bone = fields.get("name")
        missing = [k for k in ("name", "direction", "length", "axis") if k not in fields]
        if missing:
            raise InputError(path, f"bone {bone or fields.get('id', '?')!r} lacks {missing}")
        unknown = set(fields["dofs"]) - set(_KNOWN_DOFS)
        if unknown:
            raise InputError(path, f"bone {bone!r}: unknown dof {sorted(unknown)}")
        if bone not in parents:
            raise InputError(path, f"bone {bone!r} is not in the :hierarchy")
        direction = fields["direction"]
        norm = np.linalg.norm(direction)
        bones[bone] = AsfBone(
            name=bone, direction=direction / norm if norm > 0 else direction,
            length=fields["length"], axis=fields["axis"], axis_order=fields["axis_order"],
            dofs=fields["dofs"], limits=tuple(fields["limits"]), parent=parents[bone],
            children=hierarchy.get(bone, ()))
    undefined = sorted((set(parents) | set(hierarchy)) - set(bones) - {"root"})
    if undefined:
        raise InputError(path, f":hierarchy names undefined bones {undefined}")
    return AsfSkeleton(
        path=path, name=name, length_unit_m=length_unit_m, mass=mass, degrees=angle == "deg",
        root_order=root["order"], root_axis=root["axis"], root_position=root["position"],
        root_orientation=root["orientation"], bones=bones, children=hierarchy)


# --------------------------------------------------------------------------------------- AMC


@dataclass
class AmcMotion:
    """AMC channels: ``values`` (N, C) float64 in file units (angles in degrees when
    ``degrees``, root translation in ASF length units); ``columns`` (C,) names ``bone.dof``
    (e.g. ``"root.tx"``, ``"lfemur.rx"``) in the order of the first frame's lines;
    ``frame_numbers`` (N,) as written; ``filled`` how many bone lines were absent from a frame
    and filled with the bone's previous (or first) value."""

    path: Path
    values: np.ndarray
    columns: tuple[str, ...]
    frame_numbers: np.ndarray
    degrees: bool = True
    filled: int = 0

    @property
    def num_frames(self) -> int:
        return len(self.values)

    def column_index(self) -> dict[str, int]:
        return {name: i for i, name in enumerate(self.columns)}

    def channel(self, bone: str) -> np.ndarray:
        """(N, k) values of one bone's channels (a view)."""
        index = [i for i, name in enumerate(self.columns) if name.split(".", 1)[0] == bone]
        if not index:
            return self.values[:, :0]
        return self.values[:, index[0]:index[-1] + 1]


def read_amc(path: str | Path, skeleton: AsfSkeleton) -> AmcMotion:
    """Parse an AMC motion (plain or gzipped) against its skeleton.

    Raises `InputError` naming the file for: no frames, a bone not in the skeleton, a line with
    the wrong number of values, non-numeric or non-finite values, a truncated last frame.
    """
    path = Path(path)
    data = _read_bytes(path)
    first = _FRAME_LINE.search(data)
    if first is None:
        raise InputError(path, "no frames (no frame-number line)")
    header = data[:first.start()].decode("latin-1")
    degrees = skeleton.degrees
    for line in header.splitlines():
        flag = line.strip().upper()
        if flag == ":DEGREES":
            degrees = True
        elif flag == ":RADIANS":
            degrees = False
    end = len(data)
    while data[end - 1] in b" \t\r\n":
        end -= 1
    layout = _first_frame_layout(path, data, first.start(), skeleton)
    parsed = _parse_regular(data, first.start(), end, layout)
    if parsed is None:
        parsed = _parse_irregular(path, data[first.start():end], skeleton, layout,
                                  first_line=header.count("\n") + 1)
    frame_numbers, values, filled = parsed
    columns = _column_names(layout)
    if not np.isfinite(values).all():
        frame, column = np.argwhere(~np.isfinite(values))[0]
        raise InputError(path, f"non-finite value at frame {frame_numbers[frame]} "
                               f"({columns[column]})")
    return AmcMotion(path=path, values=values, columns=columns,
                     frame_numbers=frame_numbers, degrees=degrees, filled=filled)


Layout = list[tuple[str, tuple[str, ...]]]
"""[(bone, its channel names)] in the order of the first frame's lines."""


def _column_names(layout: Layout) -> tuple[str, ...]:
    return tuple(f"{bone}.{dof}" for bone, dofs in layout for dof in dofs)


def _first_frame_layout(path: Path, data: bytes, start: int, skeleton: AsfSkeleton) -> Layout:
    """The bone lines of the first frame (its number line at ``start``), checked against the
    skeleton."""
    layout: Layout = []
    lines_start = data.find(b"\n", start) + 1
    if not lines_start:
        raise InputError(path, "no bone lines after the first frame number")
    second = _FRAME_LINE.search(data, lines_start)
    for raw in data[lines_start:second.start() if second else len(data)].split(b"\n"):
        line = raw.strip()
        if not line or line.startswith(b"#"):
            continue
        tokens = line.decode("latin-1").split()
        bone = tokens[0]
        if bone != "root" and bone not in skeleton.bones:
            raise InputError(path, f"bone {bone!r} of the first frame is not in the skeleton "
                                   f"{skeleton.path.name}")
        if any(bone == seen for seen, _ in layout):
            break
        dofs = skeleton.channels(bone)
        if len(tokens) - 1 != len(dofs):
            raise InputError(path, f"first frame, bone {bone!r}: {len(tokens) - 1} values, the "
                                   f"skeleton has {len(dofs)} dofs {dofs}")
        layout.append((bone, dofs))
    if not any(bone == "root" for bone, _ in layout):
        raise InputError(path, "the first frame has no root line")
    return layout


_SPACES = np.uint64(0x2020202020202020)


def _parse_regular(data: bytes, start: int, end: int, layout: Layout):
    """Fast path over ``data[start:end]``: every frame = a number line + the first frame's bone
    lines in the same order. Bone names are checked at every line start (8 bytes at a time)
    and blanked, newlines kept only between frames, and all numbers parsed by one `np.loadtxt`
    call (frames as rows). Returns (frame_numbers, values, 0), or None when the file is not
    that regular."""
    names = [bone.encode() for bone, _ in layout]
    if any(len(name) > 16 or re.search(rb"[^A-Za-z_]", name) for name in names):
        return None
    lines_per_frame = len(layout) + 1
    size = end - start
    buffer = np.frombuffer(data, dtype=np.uint8, count=size, offset=start)
    newlines = np.flatnonzero(buffer == 10)
    if (len(newlines) + 1) % lines_per_frame:
        return None
    num_frames = (len(newlines) + 1) // lines_per_frame
    line_starts = np.empty(len(newlines) + 1, dtype=np.int64)
    line_starts[0] = 0
    line_starts[1:] = newlines + 1
    bone_starts = line_starts.reshape(num_frames, lines_per_frame)[:, 1:]
    line_lengths = np.diff(line_starts, append=size + 1).reshape(num_frames, -1)[:, 1:]
    text = np.zeros(size + 16, dtype=np.uint8)
    text[:size] = buffer
    words = np.ndarray((size + 9,), dtype="<u8", buffer=text.data, strides=(1,))
    lengths = np.array([len(name) for name in names])
    for offset in (0, 8):
        columns = np.flatnonzero(lengths > offset)
        if not len(columns):
            continue
        parts = [names[c][offset:offset + 8] for c in columns]
        expect = np.array([int.from_bytes(p.ljust(8, b"\0"), "little") for p in parts],
                          dtype="<u8")
        mask = np.array([(1 << (8 * len(p))) - 1 for p in parts], dtype="<u8")
        positions = bone_starts[:, columns] + offset
        found = words[positions]
        if not ((found & mask) == expect).all():
            return None
        # Names -> spaces. A buffered fancy update is safe when no two 8-byte words overlap
        # (bone lines of 8 bytes or more); else the unbuffered, order-free `ufunc.at`.
        if (line_lengths[:, columns] >= 8).all():
            words[positions] = (found & ~mask) | (_SPACES & mask)
        else:
            np.bitwise_and.at(words, positions, ~mask)
            np.bitwise_or.at(words, positions, _SPACES & mask)
    after = text[bone_starts + lengths]
    if not ((after == 32) | (after == 9)).all():
        return None
    text[newlines] = 32
    text[newlines[lines_per_frame - 1::lines_per_frame]] = 10
    text[newlines[buffer[newlines - 1] == 13] - 1] = 32  # CR of CRLF (a line is never empty)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            numbers = np.loadtxt(io.BytesIO(text[:size]), dtype=np.float64, ndmin=2,
                                 comments=None)
    except (ValueError, Warning):
        return None
    if numbers.shape != (num_frames, 1 + sum(len(dofs) for _, dofs in layout)):
        return None
    frame_numbers = numbers[:, 0]
    if not np.array_equal(frame_numbers, frame_numbers[0] + np.arange(num_frames)):
        return None
    return frame_numbers.astype(np.int64), np.ascontiguousarray(numbers[:, 1:]), 0


def _parse_irregular(path: Path, body: bytes, skeleton: AsfSkeleton, layout: Layout,
                     first_line: int):
    """Line by line: comments, blank lines, bones in any order or absent from some frames.
    A bone absent from a frame keeps its previous value (every bone of the layout is in the
    first frame); a last frame that lacks bones the frame before it had is a truncated file."""
    offsets, start = {}, 0
    for bone, dofs in layout:
        offsets[bone] = (start, len(dofs))
        start += len(dofs)
    frame_numbers: list[int] = []
    rows: list[np.ndarray] = []
    present: list[np.ndarray] = []
    lines = body.decode("latin-1").splitlines()
    for lineno, raw in enumerate(lines, first_line):
        line = raw.strip()
        if not line or line.startswith(("#", ":")):
            continue
        if line.isdigit():
            frame_numbers.append(int(line))
            rows.append(np.zeros(start))
            present.append(np.zeros(start, dtype=bool))
            continue
        tokens = line.split()
        bone = tokens[0]
        if bone not in offsets:
            where = ("is not in the first frame" if bone == "root" or bone in skeleton.bones
                     else f"is not in the skeleton {skeleton.path.name}")
            raise InputError(path, f"line {lineno}: bone {bone!r} {where}")
        offset, count = offsets[bone]
        if len(tokens) - 1 != count:
            hint = " (truncated file?)" if lineno == first_line + len(lines) - 1 else ""
            raise InputError(path, f"line {lineno}: bone {bone!r} has {len(tokens) - 1} "
                                   f"values, expected {count}{hint}")
        try:
            rows[-1][offset:offset + count] = [float(t) for t in tokens[1:]]
        except ValueError:
            raise InputError(path, f"line {lineno}: non-numeric value in {line!r}") from None
        present[-1][offset:offset + count] = True
    values, mask = np.array(rows), np.array(present)
    lost = ~mask[-1] & (mask[-2] if len(mask) > 1 else True)
    if lost.any():
        missing = [bone for bone, (offset, _) in offsets.items() if lost[offset]]
        raise InputError(path, f"truncated: the last frame ({frame_numbers[-1]}) lacks "
                               f"{missing}")
    filled = 0
    if not mask.all():  # forward fill per column
        frame_index = np.where(mask, np.arange(len(values))[:, None], 0)
        np.maximum.accumulate(frame_index, axis=0, out=frame_index)
        values = np.take_along_axis(values, frame_index, axis=0)
        filled = int(sum((~mask[:, offset]).sum() for offset, _ in offsets.values()))
    return np.array(frame_numbers, dtype=np.int64), values, filled


# ------------------------------------------------------------------------------- clip level


@dataclass
class CmuClip:
    """`SourceMotion.data` of an AMC clip: its skeleton and motion."""

    skeleton: AsfSkeleton
    motion: AmcMotion


def _amc_stem(path: Path) -> str:
    name = path.name
    for suffix in (".gz", ".amc"):
        if name.lower().endswith(suffix):
            name = name[: -len(suffix)]
    return name


def find_skeleton(path: str | Path, asf: str | Path | None = None) -> Path:
    """The ASF of an AMC: ``asf`` if given, else ``<subject>.asf`` (or ``.asf.gz``) beside a
    ``<subject>_<trial>.amc``, else ``<stem>.asf``. Missing: `InputError` naming the path."""
    path = Path(path)
    if asf is not None:
        asf = Path(asf)
        if not asf.is_file():
            raise InputError(asf, "skeleton (--asf) not found")
        return asf
    stem = _amc_stem(path)
    match = _TRIAL_NAME.match(stem)
    base = match.group(1) if match else stem
    candidates = [path.parent / f"{base}.asf", path.parent / f"{base}.asf.gz"]
    for candidate in candidates:
        if candidate.is_file():
            return candidate
    raise InputError(path, f"no skeleton: expected {candidates[0]} (or .asf.gz); pass "
                           "--asf PATH to name it")


def load_cmu(path: Path, asf: Path | None = None, fps: float = DEFAULT_FPS) -> SourceMotion:
    """Read an AMC clip and its ASF skeleton (`find_skeleton`) into a `SourceMotion`
    (format ``"cmu_amc"``, clip id ``CMU_<s:03d>_<t:02d>`` for ``<s>_<t>.amc[.gz]``, else the
    stem; ``data`` a `CmuClip`)."""
    if not fps > 0:
        raise UsageError(f"--source-fps must be positive, got {fps}")
    path = Path(path)
    skeleton_path = find_skeleton(path, asf)
    skeleton = read_asf(skeleton_path)
    motion = read_amc(path, skeleton)
    return SourceMotion(
        clip_id=ids.amc_clip_id(path), format="cmu_amc", path=path, fps=float(fps),
        num_frames=motion.num_frames, data=CmuClip(skeleton, motion),
        skeleton_path=skeleton_path, license=CMU_LICENSE, citation=CMU_CITATION)


def bundled_clip() -> tuple[Path, Path]:
    """(amc, asf) paths of the bundled excerpt: CMU subject 01 trial 01, first 1,200 frames
    (10 s at 120 Hz), gzipped; see ``mocapkit/assets/cmu/ATTRIBUTION.md``."""
    folder = resources.files("mocapkit") / "assets" / "cmu"
    return Path(str(folder / "01_01.amc.gz")), Path(str(folder / "01.asf.gz"))
