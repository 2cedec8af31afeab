"""Whole-dataset operations: `export` to another shard format, `merge` partial datasets.

`export` re-reads every clip and writes it in the other format with a new manifest (training
arrays are carried bit for bit, so ``h5 -> mcap -> h5`` reproduces them exactly; a motion HDF5
source gives its float64 dm_control layer to the new shards, an MCAP source the float32 values).
`merge` never re-reads frames: it copies the shard files under new names, concatenates the clip
lists and adds the statistics.
"""

from __future__ import annotations

import shutil
from pathlib import Path
from typing import Sequence

from mocapkit.errors import InputError, UsageError
from mocapkit.fileio import is_occupied
from mocapkit.interrupts import raise_if_pending
from mocapkit.outputs import discard_staging, install_staged_dir, make_staging_dir, writes
from mocapkit.shards.dataset import Dataset
from mocapkit.shards.manifest import Manifest, ShardEntry
from mocapkit.shards.writer import DEFAULT_SHARD_BYTES, FORMATS, DatasetWriter, write_links


def check_new_output(out: Path) -> None:
    """An output directory must not exist or be empty (UsageError otherwise)."""
    out = Path(out)
    if is_occupied(out):
        raise UsageError(f"--out {out} already exists; choose a new directory")


@writes("out")
def export_dataset(path: str | Path, fmt: str, out: str | Path,
                   shard_bytes: int = DEFAULT_SHARD_BYTES) -> Manifest:
    """Rewrite the dataset at ``path`` with ``fmt`` shards (``h5`` | ``mcap``) into ``out``."""
    if fmt not in FORMATS:
        raise UsageError(f"--format must be one of {FORMATS}, not {fmt!r}")
    out = Path(out)
    check_new_output(out)
    with Dataset.open(path) as dataset:
        manifest = dataset.manifest
        full_precision = manifest.kind == "motion" and "h5" in manifest.formats
        config = {"export": {"from": str(path), "format": fmt}, **manifest.config}
        with DatasetWriter(out, manifest.kind, manifest.features, formats=(fmt,),
                           shard_bytes=shard_bytes, config=config,
                           provenance=manifest.provenance) as writer:
            for entry in manifest.clips:
                clip = dataset.read_clip(entry.id, full_precision=full_precision)
                writer.add(clip, cache_key=entry.cache_key)
    return Manifest.load(out)


@writes("out")
def merge_datasets(paths: Sequence[str | Path], out: str | Path) -> Manifest:
    """Combine datasets of the same kind and features (e.g. ``convert --partition`` slices)."""
    if not paths:
        raise UsageError("merge needs at least one dataset")
    out = Path(out)
    check_new_output(out)
    datasets = [Dataset.open(p) for p in paths]
    first = datasets[0].manifest
    merged = Manifest(kind=first.kind, features=first.features,
                      config={"merge": {"from": [str(p) for p in paths]},
                              "parts": [d.manifest.config for d in datasets]},
                      provenance=first.provenance)
    seen: dict[str, str] = {}
    for path, dataset in zip(paths, datasets):
        manifest = dataset.manifest
        if manifest.kind != first.kind or [s.to_json() for s in manifest.features] != \
                [s.to_json() for s in first.features]:
            raise InputError(path, "kind or features differ from the first dataset's")
        for entry in manifest.clips:
            if entry.id in seen:
                raise InputError(path, f"clip {entry.id} is also in {seen[entry.id]}")
            seen[entry.id] = str(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    staging = make_staging_dir(out)
    try:
        counters = {fmt: 0 for fmt in FORMATS}
        for dataset in datasets:
            renamed = {}
            for shard in dataset.manifest.shards:
                raise_if_pending()
                dataset.check_shard(shard.path)
                new_name = f"shard-{counters[shard.format]:05d}.{shard.format}"
                counters[shard.format] += 1
                shutil.copyfile(dataset.root / shard.path, staging / new_name)
                renamed[shard.path] = new_name
                merged.shards.append(ShardEntry(new_name, shard.format, shard.bytes,
                                                shard.sha256, list(shard.clip_ids),
                                                shard.frames))
            for entry in dataset.manifest.clips:
                entry.h5_shard = renamed.get(entry.h5_shard) if entry.h5_shard else None
                entry.mcap_shard = renamed.get(entry.mcap_shard) if entry.mcap_shard else None
                merged.clips.append(entry)
            for name, stats in dataset.manifest.statistics.items():
                merged.statistics[name] = (merged.statistics[name].merge(stats)
                                           if name in merged.statistics else stats)
        if any(entry.h5_shard for entry in merged.clips):
            write_links(staging, merged.clips)
        merged.save(staging)
        install_staged_dir(staging, out)
    except BaseException:
        discard_staging(staging)
        raise
    finally:
        for dataset in datasets:
            dataset.close()
    return merged
