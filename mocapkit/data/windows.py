"""`MotionWindows`: fixed-length training windows over any mocapkit dataset.

A *segment* is a frame range ``[start, end)`` of one clip (a whole clip by default; a train or
validation split can cut a clip into several). An *anchor* is a segment and a window start: the
anchor index is built once. With ``pad=True`` a window may run past its segment's end: those
frames repeat the last real frame and have ``mask == False``; with ``pad=False`` only windows
entirely inside a segment exist (segments shorter than the window then yield nothing).

Small datasets (the paper's is ~40k frames) are decoded once into RAM as one contiguous array
per feature and batches are gathered with one fancy index; larger ones (``in_memory=False``, or
over ``max_memory_bytes``) stream shard by shard: `order` groups anchors by shard, and only one
decoded shard is held at a time per process / DataLoader worker.

The sample order depends on (seed, epoch, rank, world size) alone (`order`).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np
import torch

from mocapkit.shards.dataset import Dataset

DEFAULT_MAX_MEMORY_BYTES = 4 << 30


@dataclass(frozen=True)
class Segment:
    """Frames ``[start, end)`` of clip ``clip_id``."""

    clip_id: str
    start: int
    end: int

    @property
    def frames(self) -> int:
        return self.end - self.start


class MotionWindows(torch.utils.data.Dataset):
    """Windows of ``window`` frames every ``stride`` frames over ``segments`` of a dataset.

    Items are dicts: one float32 tensor (window, D) per feature (normalized when ``normalize``:
    with ``statistics[name]`` = (mean, std) where given, e.g. of a training split, else the
    manifest's statistics), ``mask`` (window,) bool, ``segment`` and ``start`` ints.
    `batch` returns the same, stacked, for a list of indices (one vectorised gather).
    """

    def __init__(self, path: str | Path | Dataset, features: Sequence[str], window: int,
                 stride: int = 1, pad: bool = True, segments: Sequence[Segment] | None = None,
                 normalize: bool = True, in_memory: bool | None = None,
                 statistics: dict[str, tuple[np.ndarray, np.ndarray]] | None = None,
                 max_memory_bytes: int = DEFAULT_MAX_MEMORY_BYTES, format: str | None = None):
        self.dataset = path if isinstance(path, Dataset) else Dataset.open(path)
        self.features = list(features)
        self.window, self.stride, self.pad = int(window), int(stride), bool(pad)
        if self.window < 1 or self.stride < 1:
            raise ValueError("window and stride must be positive")
        self.format = format
        manifest = self.dataset.manifest
        self.specs = [manifest.feature(name) for name in self.features]
        self.segments = list(segments) if segments is not None else [
            Segment(entry.id, 0, entry.frames) for entry in manifest.clips]
        frames = {entry.id: entry.frames for entry in manifest.clips}
        for seg in self.segments:
            if seg.clip_id not in frames or not 0 <= seg.start < seg.end <= frames[seg.clip_id]:
                raise ValueError(f"segment {seg} is outside the dataset's clips")
        self.anchors = self._anchor_index()
        self._seg_start = np.array([seg.start for seg in self.segments], np.int64)
        self._seg_end = np.array([seg.end for seg in self.segments], np.int64)
        self._shard_of_segment = np.array([self._shard_key(s.clip_id) for s in self.segments])
        self.mean, self.std = self._normalization(normalize, statistics or {})
        needed = sum(seg.frames for seg in self.segments) * \
            sum(4 * spec.size for spec in self.specs)
        self.in_memory = needed <= max_memory_bytes if in_memory is None else bool(in_memory)
        self._arrays: dict[str, np.ndarray] | None = None  # name -> (frames, D), RAM mode
        self._offsets = np.zeros(len(self.segments), np.int64)  # segment -> row in _arrays
        self._cached_shard: str | None = None

    # -- index ----------------------------------------------------------------------------------
    def _anchor_index(self) -> np.ndarray:
        """(N, 2) int64 of (segment index, start frame within the clip)."""
        rows = []
        for i, seg in enumerate(self.segments):
            last = seg.end - 1 if self.pad else seg.end - self.window
            starts = np.arange(seg.start, last + 1, self.stride)
            rows.append(np.stack([np.full(len(starts), i), starts], 1))
        return np.concatenate(rows).astype(np.int64) if rows else np.zeros((0, 2), np.int64)

    def _shard_key(self, clip_id: str) -> str:
        return self.dataset.manifest.clip(clip_id).shard_for(self.format)[1]

    def _normalization(self, normalize: bool, statistics: dict) -> tuple[dict, dict]:
        mean, std = {}, {}
        for spec in self.specs:
            if normalize and spec.name in statistics:
                mean[spec.name], std[spec.name] = (np.asarray(v, np.float32)
                                                   for v in statistics[spec.name])
            elif normalize and spec.name in self.dataset.manifest.statistics:
                mean[spec.name], std[spec.name] = self.dataset.stats(spec.name).normalization()
            else:
                mean[spec.name] = np.zeros(spec.size, np.float32)
                std[spec.name] = np.ones(spec.size, np.float32)
        return mean, std

    def __len__(self) -> int:
        return len(self.anchors)

    def order(self, seed: int, epoch: int = 0, rank: int = 0, world_size: int = 1,
              shuffle: bool = True) -> np.ndarray:
        """This rank's anchor indices for ``epoch``: a permutation determined by (seed, epoch)
        alone, dealt round-robin to ``world_size`` ranks (padded by wrapping so every rank gets
        the same count). Streaming datasets keep each shard's anchors together."""
        count = len(self.anchors)
        rng = np.random.default_rng([seed, epoch])
        if not shuffle:
            perm = np.arange(count)
        elif self.in_memory:
            perm = rng.permutation(count)
        else:
            shards = np.unique(self._shard_of_segment)
            shard_rank = {s: r for r, s in enumerate(rng.permutation(shards))}
            key = np.array([shard_rank[s] for s in self._shard_of_segment])[self.anchors[:, 0]]
            perm = np.lexsort((rng.random(count), key))
        per_rank = -(-count // world_size) if count else 0
        perm = np.resize(perm, per_rank * world_size) if count else perm
        return perm[rank::world_size]

    # -- data -----------------------------------------------------------------------------------
    def _load(self, shard: str | None = None) -> None:
        """Decode the segments (all of them, or in stream mode only ``shard``'s) into one
        normalized float32 array per feature."""
        chosen = [i for i in range(len(self.segments))
                  if shard is None or self._shard_of_segment[i] == shard]
        clip_ids = list(dict.fromkeys(self.segments[i].clip_id for i in chosen))
        clips = {clip.clip_id: clip for clip in self.dataset.iter_clips(
            self.features, self.format, clip_ids=clip_ids)}
        parts: dict[str, list[np.ndarray]] = {name: [] for name in self.features}
        row = 0
        for i in chosen:
            seg = self.segments[i]
            for name in self.features:
                values = clips[seg.clip_id].arrays[name][seg.start:seg.end]
                parts[name].append(np.asarray(values, np.float32).reshape(seg.frames, -1))
            self._offsets[i] = row
            row += seg.frames
        self._arrays = {}
        for name, chunks in parts.items():  # normalized once, so a batch is a pure gather
            values = np.concatenate(chunks) if chunks else np.zeros((0, len(self.mean[name])),
                                                                    np.float32)
            values -= self.mean[name]
            values /= self.std[name]
            self._arrays[name] = values
        self._cached_shard = shard

    def _gather(self, anchor_rows: np.ndarray) -> dict[str, np.ndarray]:
        segment = self.anchors[anchor_rows, 0]
        start = self.anchors[anchor_rows, 1]
        seg_start, seg_end = self._seg_start[segment], self._seg_end[segment]
        frame = start[:, None] + np.arange(self.window)[None, :]  # clip frame numbers
        mask = frame < seg_end[:, None]
        rows = self._offsets[segment][:, None] + np.minimum(frame, seg_end[:, None] - 1) \
            - seg_start[:, None]
        out = {name: self._arrays[name][rows] for name in self.features}
        out["mask"] = mask
        out["segment"] = segment
        out["start"] = start
        return out

    def batch(self, indices: Sequence[int] | np.ndarray) -> dict[str, torch.Tensor]:
        """Stacked items for anchor ``indices``: (B, window, D) per feature, mask (B, window)."""
        indices = np.asarray(indices, np.int64)
        if self.in_memory:
            if self._arrays is None:
                self._load()
            parts = [self._gather(indices)]
        else:
            shards = self._shard_of_segment[self.anchors[indices, 0]]
            parts, order = [], []
            for shard in dict.fromkeys(shards):  # first-seen order, one shard in RAM at a time
                where = np.flatnonzero(shards == shard)
                if self._cached_shard != shard:
                    self._load(shard)
                parts.append(self._gather(indices[where]))
                order.append(where)
            inverse = np.argsort(np.concatenate(order))
            parts = [{k: np.concatenate([p[k] for p in parts])[inverse] for k in parts[0]}]
        return {key: torch.from_numpy(np.ascontiguousarray(value))
                for key, value in parts[0].items()}

    def __getitem__(self, index) -> dict[str, torch.Tensor]:
        """One item for an int index; a stacked batch for a list/array of indices."""
        if np.ndim(index):
            return self.batch(index)
        return {key: value[0] for key, value in self.batch([index]).items()}

    def __getitems__(self, indices: list[int]) -> dict[str, torch.Tensor]:
        """Batched fetch for `torch.utils.data.DataLoader` (use ``collate_fn=lambda b: b``)."""
        return self.batch(indices)

    def __getstate__(self):  # DataLoader workers decode their own copy lazily
        state = self.__dict__.copy()
        state["_arrays"], state["_cached_shard"] = None, None
        return state
