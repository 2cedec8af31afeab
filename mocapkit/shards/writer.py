"""`DatasetWriter`: clips in, a complete dataset directory out (shards, dataset.h5, manifest).

Clips are buffered until a shard reaches its size target (uncompressed training bytes; a clip is
never split), then written in every requested format (``h5``, ``mcap``) as ``shard-NNNNN.h5`` /
``shard-NNNNN.mcap``. Everything is built in a hidden staging directory beside the destination
(`mocapkit.outputs.make_staging_dir`); `close` writes ``dataset.h5`` (HDF5 external links to
every clip, one path for dm_control), the manifest last, and only then swaps the directory into
place (`mocapkit.outputs.install_staged_dir`: the old dataset is renamed aside, never lost). An
exception leaves the destination untouched. The writer holds the destination's output lock
from creation to `close` / `abort`.
"""

from __future__ import annotations

import contextlib
from dataclasses import replace
from pathlib import Path
from typing import Any, Sequence

import h5py
import numpy as np

from mocapkit.clip import Clip, FeatureSpec
from mocapkit.fileio import sha256_file
from mocapkit.interrupts import raise_if_pending
from mocapkit.outputs import (
    discard_staging,
    install_staged_dir,
    make_staging_dir,
    output_lock,
    pause_for_tests,
)
from mocapkit.shards.hdf5_shard import open_h5_for_writing, write_h5_shard
from mocapkit.shards.manifest import KINDS, MANIFEST_NAME, ClipEntry, Manifest, ShardEntry
from mocapkit.shards.stats import FeatureStats

FORMATS = ("h5", "mcap")
DATASET_LINKS_NAME = "dataset.h5"
DEFAULT_SHARD_BYTES = 256 * 1000 * 1000


def parse_formats(value: str) -> tuple[str, ...]:
    """``"h5" | "mcap" | "both"`` -> the tuple of shard formats."""
    if value == "both":
        return FORMATS
    if value in FORMATS:
        return (value,)
    from mocapkit.errors import UsageError

    raise UsageError(f"--format must be h5, mcap or both, not {value!r}")


class DatasetWriter:
    """Write a dataset of one ``kind`` to ``root``.

    Use as a context manager, or call `close` (returns the `Manifest`) / `abort`.
    """

    def __init__(self, root: str | Path, kind: str, features: Sequence[FeatureSpec], *,
                 formats: Sequence[str] = FORMATS, shard_bytes: int = DEFAULT_SHARD_BYTES,
                 config: dict[str, Any] | None = None,
                 provenance: dict[str, Any] | None = None):
        if kind not in KINDS:
            raise ValueError(f"kind must be one of {KINDS}, not {kind!r}")
        unknown = set(formats) - set(FORMATS)
        if unknown or not formats:
            raise ValueError(f"formats must be a subset of {FORMATS}, got {formats}")
        self.root = Path(root)
        self.kind = kind
        self.features = list(features)
        self.formats = tuple(f for f in FORMATS if f in formats)
        self.shard_bytes = int(shard_bytes)
        self.root.parent.mkdir(parents=True, exist_ok=True)
        self._lock = contextlib.ExitStack()
        self._lock.enter_context(output_lock(self.root))
        try:
            self._staging = make_staging_dir(self.root)
        except BaseException:
            self._lock.close()
            raise
        self._manifest = Manifest(kind=kind, features=self.features, config=config or {},
                                  provenance=provenance or {})
        self._manifest.statistics = {spec.name: FeatureStats.empty(spec) for spec in features}
        self._pending: list[tuple[Clip, str | None]] = []
        self._pending_bytes = 0
        self._seen: set[str] = set()
        self._closed = False

    # -- adding clips -------------------------------------------------------------------------
    def add(self, clip: Clip, cache_key: str | None = None) -> None:
        """Queue a clip (arrays keyed by feature name; float64 for motion)."""
        raise_if_pending()
        if clip.clip_id in self._seen:
            raise ValueError(f"duplicate clip id {clip.clip_id!r}")
        missing = [spec.name for spec in self.features if spec.name not in clip.arrays]
        if missing:
            raise ValueError(f"{clip.clip_id}: missing features {missing}")
        self._seen.add(clip.clip_id)
        self._pending.append((clip, cache_key))
        self._pending_bytes += sum(
            clip.arrays[spec.name].size * np.dtype(spec.dtype).itemsize for spec in self.features)
        if self._pending_bytes >= self.shard_bytes:
            self._flush()

    def _flush(self) -> None:
        if not self._pending:
            return
        index = len(self._manifest.shards) // len(self.formats)
        clips = [clip for clip, _ in self._pending]
        stored = [self._stored_arrays(clip) for clip in clips]
        names: dict[str, str] = {}
        for fmt in self.formats:
            raise_if_pending()
            name = f"shard-{index:05d}.{fmt}"
            path = self._staging / name
            if fmt == "h5":
                write_h5_shard(path, clips, self.features, self.kind)
            else:
                from mocapkit.shards.mcap_shard import write_mcap_shard

                write_mcap_shard(path, [replace(c, arrays=a) for c, a in zip(clips, stored)],
                                 self.features, kind=self.kind,
                                 metadata={"shard_index": str(index)})
            names[fmt] = name
            pause_for_tests("shard-written")
            self._manifest.shards.append(ShardEntry(
                path=name, format=fmt, bytes=path.stat().st_size, sha256=sha256_file(path),
                clip_ids=[clip.clip_id for clip in clips],
                frames=sum(clip.num_frames for clip in clips)))
        for (clip, cache_key), arrays in zip(self._pending, stored):
            for spec in self.features:
                self._manifest.statistics[spec.name].add(arrays[spec.name])
            self._manifest.clips.append(ClipEntry(
                id=clip.clip_id, frames=clip.num_frames, dt=clip.dt,
                h5_shard=names.get("h5"), mcap_shard=names.get("mcap"), source=clip.source,
                license=clip.license, citation=clip.citation, report=clip.report,
                cache_key=cache_key))
        self._pending, self._pending_bytes = [], 0

    def _stored_arrays(self, clip: Clip) -> dict[str, np.ndarray]:
        """The arrays as the training layer stores them (each spec's dtype)."""
        return {spec.name: np.asarray(clip.arrays[spec.name], dtype=spec.dtype)
                for spec in self.features}

    # -- finishing ----------------------------------------------------------------------------
    def close(self) -> Manifest:
        """Write the remaining shard, dataset.h5 and the manifest; move the dataset into place."""
        if self._closed:
            return self._manifest
        try:
            self._flush()
            if "h5" in self.formats:
                write_links(self._staging, self._manifest.clips)
            self._manifest.save(self._staging)
            install_staged_dir(self._staging, self.root)
        except BaseException:
            self.abort()
            raise
        self._closed = True
        self._lock.close()
        return self._manifest

    def abort(self) -> None:
        """Discard everything written so far; the destination is left as it was."""
        self._closed = True
        discard_staging(self._staging)
        self._lock.close()

    def __enter__(self) -> "DatasetWriter":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()


def write_links(root: Path, clips: Sequence[ClipEntry]) -> None:
    """``root/dataset.h5``: an HDF5 external link per clip to its group in its HDF5 shard
    (relative file names, resolved beside dataset.h5), so dm_control opens one path."""
    with open_h5_for_writing(Path(root) / DATASET_LINKS_NAME) as h5:
        h5.attrs["format"] = "mocapkit-links"
        for entry in clips:
            if entry.h5_shard:
                h5[entry.id] = h5py.ExternalLink(entry.h5_shard, "/" + entry.id)


def is_dataset(root: Path) -> bool:
    return (Path(root) / MANIFEST_NAME).is_file()
