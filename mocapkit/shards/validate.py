"""`validate`: check a dataset against its manifest, first bad item first.

Checks, in order: the manifest parses and lists at least one clip; every shard exists with the
recorded size and sha256; each shard's header (kind, features) matches the manifest; every clip
is present in its shards with the recorded frame count, dt and per-feature shape/dtype; no
NaN/Inf; dt is consistent (motion: a whole multiple of the physics step); motion HDF5 shards load
with dm_control's `HDF5TrajectoryLoader` (its keys, and one trajectory per shard); ``dataset.h5``
(what dm_control opens) opens, lists exactly the manifest's clips of HDF5 shards, and each of its
external links resolves to its clip.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import h5py
import numpy as np

from mocapkit.errors import InputError
from mocapkit.fileio import sha256_file
from mocapkit.kinematics import v2020
from mocapkit.shards import hdf5_shard
from mocapkit.shards.dataset import Dataset
from mocapkit.shards.writer import DATASET_LINKS_NAME


@dataclass
class ValidationReport:
    path: str
    problems: list[str] = field(default_factory=list)
    checked: dict[str, int] = field(default_factory=lambda: {"shards": 0, "clips": 0,
                                                             "frames": 0})

    @property
    def ok(self) -> bool:
        return not self.problems


def validate(path: str | Path, stop_at_first: bool = False) -> ValidationReport:
    """Validate a dataset directory (or a single shard); problems name the file and item."""
    report = ValidationReport(str(path))
    try:
        dataset = Dataset.open(path)
    except InputError as err:
        report.problems.append(str(err))
        return report

    def problem(message: str) -> bool:
        report.problems.append(message)
        return stop_at_first

    manifest = dataset.manifest
    if not manifest.clips and problem(f"{dataset.root}: the dataset holds no clips"):
        return report
    for shard in manifest.shards:
        shard_path = dataset.root / shard.path
        if not shard_path.is_file():
            if problem(f"{shard_path}: shard listed in the manifest is missing"):
                return report
            continue
        size = shard_path.stat().st_size
        if size != shard.bytes:
            if problem(f"{shard_path}: {size} bytes, manifest says {shard.bytes} (truncated or "
                       "rewritten)"):
                return report
            continue
        if sha256_file(shard_path) != shard.sha256:
            if problem(f"{shard_path}: sha256 differs from the manifest (corrupted)"):
                return report
            continue
        checker = _check_h5_shard if shard.format == "h5" else _check_mcap_shard
        for message in checker(dataset, shard_path, [manifest.clip(c) for c in shard.clip_ids]):
            if problem(message):
                return report
        report.checked["shards"] += 1
    for entry in manifest.clips:
        if manifest.kind == "motion":
            steps = entry.dt / v2020.PHYSICS_TIMESTEP
            if abs(steps - round(steps)) > 1e-6 and problem(
                    f"{dataset.root}: clip {entry.id} has dt {entry.dt}, not a whole multiple of "
                    f"{v2020.PHYSICS_TIMESTEP} s"):
                return report
        report.checked["clips"] += 1
        report.checked["frames"] += entry.frames
    if dataset.manifest_sha256 is not None and any(e.h5_shard for e in manifest.clips):
        for message in _check_links(dataset):
            if problem(message):
                return report
    return report


def _check_links(dataset: Dataset) -> list[str]:
    """``dataset.h5`` opens, holds exactly the clips with an HDF5 shard, and every external
    link resolves to its clip's group."""
    path = dataset.root / DATASET_LINKS_NAME
    if not path.is_file():
        return [f"{path}: missing (dm_control opens this file)"]
    try:
        h5 = h5py.File(path, "r")
    except OSError as err:
        return [f"{path}: cannot open HDF5: {err}"]
    with h5:
        expected = {e.id for e in dataset.manifest.clips if e.h5_shard}
        listed = set(h5.keys())
        if listed != expected:
            extra, missing = sorted(listed - expected), sorted(expected - listed)
            return [f"{path}: links {len(listed)} clips, the manifest {len(expected)} (missing "
                    f"{missing[:3]}, extra {extra[:3]})"]
        for clip_id in sorted(listed):
            try:
                group = h5[clip_id]
                group.attrs["num_steps"]
            except (KeyError, OSError) as err:
                return [f"{path}: the link of clip {clip_id} does not resolve: {err}"]
    return []


def _check_arrays(where: str, entry, arrays: dict, specs) -> list[str]:
    problems = []
    for spec in specs:
        values = arrays.get(spec.name)
        if values is None:
            problems.append(f"{where}: clip {entry.id} lacks feature {spec.name}")
            continue
        expected = (entry.frames + spec.extra_frames, *spec.shape)
        if tuple(values.shape) != expected:
            problems.append(f"{where}: clip {entry.id} feature {spec.name} has shape "
                            f"{tuple(values.shape)}, expected {expected}")
        elif np.dtype(values.dtype) != np.dtype(spec.dtype):
            problems.append(f"{where}: clip {entry.id} feature {spec.name} is {values.dtype}, "
                            f"expected {spec.dtype}")
        elif np.issubdtype(values.dtype, np.floating) and not np.isfinite(values).all():
            problems.append(f"{where}: clip {entry.id} feature {spec.name} has NaN/Inf")
    return problems


def _check_h5_shard(dataset: Dataset, path: Path, entries) -> list[str]:
    manifest = dataset.manifest
    try:
        h5 = h5py.File(path, "r")
    except OSError as err:
        return [f"{path}: cannot open HDF5: {err}"]
    problems = []
    with h5:
        try:
            kind, specs = hdf5_shard.shard_header(h5)
        except (ValueError, KeyError) as err:
            return [f"{path}: {err}"]
        if kind != manifest.kind or [s.to_json() for s in specs] != \
                [s.to_json() for s in manifest.features]:
            return [f"{path}: shard header (kind/features) differs from the manifest"]
        for entry in entries:
            if entry.id not in h5:
                problems.append(f"{path}: clip {entry.id} missing")
                continue
            group = h5[entry.id]
            if int(group.attrs["num_steps"]) != entry.frames:
                problems.append(f"{path}: clip {entry.id} has {group.attrs['num_steps']} "
                                f"steps, manifest says {entry.frames}")
            if abs(float(group.attrs["dt"]) - entry.dt) > 1e-12:
                problems.append(f"{path}: clip {entry.id} dt {group.attrs['dt']} differs from "
                                f"the manifest's {entry.dt}")
            training = group[hdf5_shard.TRAINING_GROUP]
            arrays = {name: training[name][()] for name in training}
            problems += _check_arrays(str(path), entry, arrays, manifest.features)
    if manifest.kind == "motion" and not problems:
        problems += _check_dm_control_loads(path, entries)
    return problems


def _check_dm_control_loads(path: Path, entries) -> list[str]:
    from dm_control.locomotion.mocap import loader

    try:
        trajectories = loader.HDF5TrajectoryLoader(str(path))
        keys = set(k.decode() if isinstance(k, bytes) else k for k in trajectories.keys())
        missing = [e.id for e in entries if e.id not in keys]
        if missing:
            return [f"{path}: dm_control's loader does not list {missing[0]}"]
        if entries:
            shortest = min(entries, key=lambda e: e.frames)
            trajectory = trajectories.get_trajectory(shortest.id)
            if trajectory.num_steps != shortest.frames:
                return [f"{path}: dm_control reads {trajectory.num_steps} steps of "
                        f"{shortest.id}, manifest says {shortest.frames}"]
    except Exception as err:  # any failure of dm_control's loader is the finding
        return [f"{path}: dm_control's HDF5TrajectoryLoader fails: {type(err).__name__}: {err}"]
    return []


def _check_mcap_shard(dataset: Dataset, path: Path, entries) -> list[str]:
    from mocapkit.shards.mcap_shard import read_mcap_shard

    try:
        clips = {clip.clip_id: clip for clip in read_mcap_shard(path)}
    except Exception as err:  # the mcap library raises many exception types
        return [f"{path}: cannot read MCAP: {type(err).__name__}: {err}"]
    problems = []
    for entry in entries:
        clip = clips.get(entry.id)
        if clip is None:
            problems.append(f"{path}: clip {entry.id} missing")
            continue
        problems += _check_arrays(str(path), entry, clip.arrays, dataset.manifest.features)
    return problems
