"""Train/validation split of a dataset's frames: the ``--val-clips SPEC`` option.

SPEC is a comma-separated list of ``ID`` (the whole clip) or ``ID:START-END`` (output frames
START <= t < END of the clip, 0-based, END exclusive). Without a SPEC the split is a
deterministic 10 % of the frames: whole clips when there are >= 10 clips (clips taken in the
order of the sha256 of their ids until 10 % of all frames are reached; never all of them),
otherwise the last 10 % (rounded up) of every clip that has at least 2 frames.
The result lists, per clip, the half-open frame ranges of each side; the two sides partition
every clip's frames.
"""

from __future__ import annotations

import hashlib
import math
import re
from dataclasses import dataclass, field
from typing import Sequence

from mocapkit.errors import UsageError

DEFAULT_VAL_FRACTION = 0.1
MIN_CLIPS_FOR_CLIP_SPLIT = 10
_RANGE = re.compile(r"^(\d+)-(\d+)$")


@dataclass
class Split:
    """Frame ranges per clip id: ``train[id]`` and ``val[id]`` are lists of (start, stop)."""

    train: dict[str, list[tuple[int, int]]] = field(default_factory=dict)
    val: dict[str, list[tuple[int, int]]] = field(default_factory=dict)

    def num_frames(self, side: str) -> int:
        return sum(stop - start for ranges in getattr(self, side).values()
                   for start, stop in ranges)


def parse_val_clips(spec: str) -> list[tuple[str, int | None, int | None]]:
    """``"A,B:10-50"`` -> ``[("A", None, None), ("B", 10, 50)]``; bad syntax is a UsageError."""
    items = []
    for part in (p.strip() for p in spec.split(",")):
        if not part:
            raise UsageError(f"--val-clips {spec!r}: empty entry")
        clip_id, sep, frames = part.rpartition(":")
        match = _RANGE.match(frames) if sep else None
        if sep and not match:
            raise UsageError(f"--val-clips {part!r}: expected ID or ID:START-END")
        if not match:
            items.append((part, None, None))
            continue
        start, stop = int(match.group(1)), int(match.group(2))
        if start >= stop:
            raise UsageError(f"--val-clips {part!r}: START must be < END")
        items.append((clip_id, start, stop))
    return items


def split_frames(clips: Sequence[tuple[str, int]], spec: str | None = None,
                 val_fraction: float = DEFAULT_VAL_FRACTION) -> Split:
    """Split ``[(clip_id, num_frames), ...]`` by SPEC (or the default rule)."""
    lengths = dict(clips)
    if len(lengths) != len(clips):
        raise UsageError("duplicate clip ids")
    if sum(lengths.values()) == 0:
        raise UsageError("the dataset holds no clips (or only empty ones): nothing to train on")
    val: dict[str, list[tuple[int, int]]] = {}
    if spec:
        for clip_id, start, stop in parse_val_clips(spec):
            if clip_id not in lengths:
                raise UsageError(f"--val-clips: no clip {clip_id!r} in the dataset")
            n = lengths[clip_id]
            start, stop = (0, n) if start is None else (start, stop)
            if stop > n:
                raise UsageError(f"--val-clips {clip_id}:{start}-{stop}: the clip has {n} frames")
            val.setdefault(clip_id, []).append((start, stop))
    elif len(lengths) >= MIN_CLIPS_FOR_CLIP_SPLIT:
        target = val_fraction * sum(lengths.values())
        order = sorted(lengths, key=lambda c: hashlib.sha256(c.encode()).hexdigest())
        taken = 0
        for clip_id in order[:-1]:
            if taken >= target:
                break
            val[clip_id] = [(0, lengths[clip_id])]
            taken += lengths[clip_id]
    else:
        for clip_id, n in lengths.items():
            if n >= 2:
                val[clip_id] = [(n - max(1, math.ceil(val_fraction * n)), n)]
    split = Split()
    for clip_id, n in lengths.items():
        ranges = _merge(val.get(clip_id, []))
        if ranges:
            split.val[clip_id] = ranges
        rest = _complement(ranges, n)
        if rest:
            split.train[clip_id] = rest
    if not split.train:
        if spec:
            raise UsageError(f"--val-clips {spec} leaves no frames to train on")
        raise UsageError(f"the dataset's {sum(lengths.values())} frames are too few to split "
                         "off validation frames and still train: give --val-clips")
    return split


def _merge(ranges: list[tuple[int, int]]) -> list[tuple[int, int]]:
    merged: list[tuple[int, int]] = []
    for start, stop in sorted(ranges):
        if merged and start <= merged[-1][1]:
            merged[-1] = (merged[-1][0], max(merged[-1][1], stop))
        else:
            merged.append((start, stop))
    return merged


def _complement(ranges: list[tuple[int, int]], n: int) -> list[tuple[int, int]]:
    out, cursor = [], 0
    for start, stop in ranges:
        if start > cursor:
            out.append((cursor, start))
        cursor = stop
    if cursor < n:
        out.append((cursor, n))
    return out
