"""The convert stage: motion-capture files -> a V2020 `motion` dataset.

Per clip: read the source, retarget to V2020 hinge angles at t_k = k * dt, optionally
canonicalise, place on the ground, compute dm_control's feature set with MuJoCo, and attach the
retarget report. Per dataset: discover sources, filter by subset, take a ``--partition`` slice,
convert in a process pool, reuse unchanged clips of an existing output (cache key = sha256 of the
source file, its skeleton, the resolved conversion config and the mocapkit version), and write
all shards anew in clip-id order — so the result never depends on ``--workers`` and a re-run
equals a fresh run byte for byte.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import traceback
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterator, Sequence

import numpy as np

from mocapkit import __version__
from mocapkit import workers as workers_lib
from mocapkit.checks import above, at_least, check_fields
from mocapkit.clip import Clip
from mocapkit.errors import InputError, MocapkitError, UsageError
from mocapkit.fileio import sha256_file, sha256_json
from mocapkit.interrupts import raise_if_pending
from mocapkit.kinematics import motion_arrays, v2020
from mocapkit.kinematics.resample import check_dt
from mocapkit.outputs import writes
from mocapkit.shards.dataset import Dataset
from mocapkit.shards.writer import DEFAULT_SHARD_BYTES, FORMATS, DatasetWriter, is_dataset
from mocapkit.sources import deepmimic, ids
from mocapkit.sources.amass import amass_clip_id, is_shape_file
from mocapkit.sources.deepmimic import DEFAULT_LOOP_SECONDS

AMC_SUFFIXES = (".amc", ".amc.gz")
AMASS_SUFFIXES = (".npz",)
H5_SUFFIXES = (".h5", ".hdf5")
DEEPMIMIC_SUFFIXES = (".txt",)  # and the content parses as JSON with a "Frames" key


@dataclass
class ConvertConfig:
    """Resolved `mocapkit convert` settings (written into the manifest)."""

    sources: list[str]
    out: str
    formats: tuple[str, ...] = FORMATS
    dt: float = 0.03
    source_fps: float = 120.0  # AMC frame rate; AMASS files carry their own
    asf: str | None = None
    subset: str | None = None
    exclude: str | None = None
    canonicalize: bool = False
    loop_seconds: float = DEFAULT_LOOP_SECONDS  # DeepMimic cycles are tiled to this length
    workers: int = 1
    partition: tuple[int, int] = (1, 1)
    strict: bool = False
    shard_bytes: int = DEFAULT_SHARD_BYTES

    def __post_init__(self) -> None:
        check_fields(self, dt=above(0.0), source_fps=above(0.0), workers=at_least(1),
                     shard_bytes=at_least(1), loop_seconds=above(0.0))

    def clip_settings(self) -> dict:
        """The settings that change a converted clip (part of its cache key)."""
        return {"dt": self.dt, "source_fps": self.source_fps, "canonicalize": self.canonicalize,
                "mocapkit": __version__}

    def to_json(self) -> dict:
        """The settings recorded in the manifest: all that shape the dataset, input paths
        absolute. Not ``out`` (the manifest lies in it), ``workers`` or ``strict`` (they never
        change the result), so the same inputs give the same bytes wherever and however they
        are converted, from whatever working directory."""
        settings = {k: list(v) if isinstance(v, tuple) else v
                    for k, v in dataclasses.asdict(self).items()
                    if k not in ("out", "workers", "strict")}
        settings["sources"] = [_absolute(s) for s in self.sources]
        settings["asf"] = _absolute(self.asf) if self.asf else None
        settings["exclude"] = _absolute(self.exclude) if self.exclude else None
        if self.loop_seconds == DEFAULT_LOOP_SECONDS:  # added later: at its default, the
            del settings["loop_seconds"]  # manifests (and every key on them) stay as they were
        return settings


def _absolute(path: str) -> str:
    return str(Path(path).expanduser().resolve())


@dataclass(frozen=True)
class SourceFile:
    """A discovered input: ``path`` (absolute) found under ``root`` (a SOURCES argument)."""

    path: Path
    root: Path
    format: str  # "amc" | "amass" | "h5" | "deepmimic"

    @property
    def relative(self) -> str:
        """Path relative to its SOURCES root (the root's own name for a single file)."""
        if self.root == self.path:
            return self.path.name
        return self.path.relative_to(self.root).as_posix()

    @functools.cached_property
    def sha256(self) -> str:
        """The file's content hash (computed once; travels to worker processes with it)."""
        return sha256_file(self.path)

    @property
    def clip_id(self) -> str | None:
        """The clip id known from the path alone, the one its clip will have (None for .h5,
        which hold several)."""
        if self.format == "amc":
            return ids.amc_clip_id(self.path)
        if self.format == "amass":
            return amass_clip_id(self.path, self.root)
        if self.format == "deepmimic":
            return deepmimic.clip_id(self.path)
        return None


@dataclass
class Rejection:
    """An input that did not convert: ``reason`` names the file at fault when it is not the
    source itself (its skeleton); ``bug`` marks an unexpected exception (an internal error,
    not a bad input), with its ``traceback``."""

    source: str
    reason: str
    bug: bool = False
    traceback: str | None = None


@dataclass
class ConvertResult:
    """What a conversion did, for the summary table and the exit code."""

    out: Path
    converted: list[str] = field(default_factory=list)
    reused: list[str] = field(default_factory=list)
    filtered: int = 0
    rejected: list[Rejection] = field(default_factory=list)
    frames: int = 0
    seconds: float = 0.0
    reports: dict[str, dict] = field(default_factory=dict)
    written: bool = False  # False: no clip converted, no dataset written


def source_format(path: Path) -> str | None:
    name = path.name.lower()
    if name.endswith(AMC_SUFFIXES):
        return "amc"
    if name.endswith(AMASS_SUFFIXES):
        return "amass"
    if name.endswith(H5_SUFFIXES):
        return "h5"
    if name.endswith(DEEPMIMIC_SUFFIXES) and deepmimic.is_deepmimic_file(path):
        return "deepmimic"
    return None


def discover(sources: Sequence[str | Path], exclude: Path | None = None
             ) -> tuple[list[SourceFile], list[Rejection]]:
    """Files under SOURCES (folders recursed, sorted). A named file of an unknown type or a
    missing path is a rejection; unknown files inside folders (ASF, README, ...), the
    ``dataset.h5`` link files of mocapkit datasets and anything under ``exclude`` (the output)
    are ignored."""
    exclude = exclude.resolve() if exclude is not None else None

    def ignored(path: Path) -> bool:
        if exclude is not None and (path == exclude or exclude in path.parents):
            return True
        if path.name == "dataset.h5" and (path.parent / "manifest.json").is_file():
            return True
        if source_format(path) == "amass" and is_shape_file(path):  # AMASS body shapes
            return True
        return path.name.startswith(".")

    found: dict[Path, SourceFile] = {}
    rejected = []
    for item in sources:
        root = Path(item).resolve()
        if root.is_file():
            fmt = source_format(root)
            if fmt is None:
                rejected.append(Rejection(str(item), "not a motion file (.amc, .amc.gz, .npz, "
                                                     ".h5, DeepMimic .txt)"))
            else:
                found.setdefault(root, SourceFile(root, root, fmt))
        elif root.is_dir():
            for path in sorted(p for p in root.rglob("*") if p.is_file()):
                fmt = source_format(path)
                if fmt is not None and not ignored(path):
                    found.setdefault(path, SourceFile(path, root, fmt))
        else:
            rejected.append(Rejection(str(item), "no such file or directory"))
    return sorted(found.values(), key=lambda s: (s.relative, str(s.path))), rejected


def parse_partition(value: str | None) -> tuple[int, int]:
    """``"K/N"`` (1 <= K <= N) -> (K, N)."""
    if not value:
        return (1, 1)
    try:
        k, n = (int(part) for part in value.split("/"))
    except ValueError:
        raise UsageError(f"--partition must look like K/N (e.g. 2/8), not {value!r}") from None
    if not 1 <= k <= n:
        raise UsageError(f"--partition {value}: need 1 <= K <= N")
    return (k, n)


def partition(files: Sequence[SourceFile], part: tuple[int, int]) -> list[SourceFile]:
    """The K-th of N round-robin slices of the sorted inputs (balanced, deterministic)."""
    k, n = part
    return list(files[k - 1::n])


# -- one file -----------------------------------------------------------------------------------
def cache_key(source: SourceFile, config: ConvertConfig, skeleton: Path | None) -> str:
    settings = config.clip_settings()
    if source.format == "deepmimic":  # only DeepMimic cycles depend on it
        settings["loop_seconds"] = config.loop_seconds
    return sha256_json({
        "source": source.sha256,
        "skeleton": sha256_file(skeleton) if skeleton else None,
        "settings": settings,
    })


def skeleton_for(source: SourceFile, config: ConvertConfig) -> Path | None:
    """The ASF an AMC needs (``--asf`` or ``<subject>.asf`` beside it), None for others."""
    if source.format != "amc":
        return None
    from mocapkit.sources.cmu import find_skeleton

    return find_skeleton(source.path, Path(config.asf) if config.asf else None)


def convert_file(source: SourceFile, config: ConvertConfig) -> list[Clip]:
    """Convert one file into V2020 clips (several for a dm_control .h5). Raises InputError."""
    if source.format == "h5":
        return list(_reshard_dm_control(source, config))
    if source.format == "amc":
        from mocapkit.retarget.cmu import retarget_cmu
        from mocapkit.sources.cmu import load_cmu

        motion = load_cmu(source.path, Path(config.asf) if config.asf else None,
                          config.source_fps)
        retargeted = retarget_cmu(motion, config.dt)
    elif source.format == "deepmimic":
        from mocapkit.retarget.deepmimic import retarget_deepmimic

        motion = deepmimic.load_deepmimic(source.path)
        retargeted = retarget_deepmimic(motion, config.dt, config.loop_seconds)
    else:
        from mocapkit.retarget.amass import retarget_amass
        from mocapkit.sources.amass import load_amass

        motion = load_amass(source.path, source.root)
        retargeted = retarget_amass(motion, config.dt)
    return [_finish_clip(motion.clip_id, retargeted.qpos, config, source, {
        "format": motion.format,
        "fps": float(motion.fps),
        "frames": int(motion.num_frames),
        "skeleton": (Path(motion.skeleton_path).name if motion.skeleton_path else None),
        "skeleton_sha256": (sha256_file(motion.skeleton_path) if motion.skeleton_path
                            else None),
    }, {
        "clipped_frames": int(retargeted.clipped_frames),
        "clipped_joints": sorted(retargeted.clipped_joints),
        **{k: float(v) for k, v in retargeted.report.items()},
    }, motion.license, motion.citation)]


def _finish_clip(clip_id: str, qpos: np.ndarray, config: ConvertConfig, source: SourceFile,
                 source_info: dict, report: dict, license: str, citation: str,
                 place: bool = True) -> Clip:
    from mocapkit.kinematics import ground

    if len(qpos) < 2:
        raise InputError(source.path, f"{clip_id}: fewer than 2 frames at dt={config.dt} s")
    if config.canonicalize:
        qpos = ground.canonicalize(qpos)
    model, _ = v2020.shared_model()
    kinematics = motion_arrays.body_kinematics(model, qpos)  # one pass: ground + features
    if place:
        offset, ground_report = ground.ground_offset(kinematics, config.dt)
        qpos = qpos.copy()
        qpos[:, 2] += offset
        kinematics = kinematics.shifted(offset)
        report.update({k: float(v) for k, v in ground_report.items()})
    arrays = motion_arrays.motion_arrays(qpos, config.dt, model, kinematics=kinematics)
    if not all(np.isfinite(a).all() for a in arrays.values()):
        raise InputError(source.path, f"{clip_id}: non-finite values after conversion")
    return Clip(
        clip_id=clip_id, dt=config.dt, arrays=arrays,
        source={"path": source.relative, "sha256": source.sha256,
                "output_frames": len(qpos), **source_info},
        report=report, license=license, citation=citation)


def _reshard_dm_control(source: SourceFile, config: ConvertConfig) -> Iterator[Clip]:
    """Clips of a dm_control cmu_2020-layout file. At the file's own dt the stored features are
    kept exactly (a pure re-shard); at another dt qpos is resampled and features recomputed."""
    import h5py

    from mocapkit.kinematics.resample import resample_qpos
    from mocapkit.kinematics.vae_features import vae_features
    from mocapkit.shards import dm_control_h5
    from mocapkit.sources.base import CMU_CITATION, CMU_LICENSE

    try:
        h5 = h5py.File(source.path, "r")
    except OSError as err:
        raise InputError(source.path, f"not a readable HDF5 file: {err}") from None
    with h5:
        for clip_id in sorted(h5.keys()):
            group = h5[clip_id]
            if "walkers" not in group:
                raise InputError(source.path, f"{clip_id}: not in dm_control's cmu_2020 layout")
            dt, stored = dm_control_h5.read_clip_group(group)
            missing = set(dm_control_h5.DM_CONTROL_FEATURE_NAMES) - set(stored)
            if missing:
                raise InputError(source.path, f"{clip_id}: missing {sorted(missing)}")
            qpos, qvel = dm_control_h5.qpos_qvel(stored)
            info = {"format": "dm_control_h5", "fps": 1.0 / dt, "frames": len(qpos),
                    "clip": clip_id}
            if abs(dt - config.dt) < 1e-9 and not config.canonicalize:
                stored["qpos"], stored["qvel"] = qpos, qvel
                stored["vae_features"] = vae_features(qpos, dt)
                yield Clip(clip_id, config.dt, stored,
                           source={"path": source.relative, "sha256": source.sha256,
                                   "output_frames": len(qpos), **info},
                           report={}, license=CMU_LICENSE, citation=CMU_CITATION)
            else:
                yield _finish_clip(clip_id, resample_qpos(qpos, 1.0 / dt, config.dt), config,
                                   source, info, {}, CMU_LICENSE, CMU_CITATION, place=False)


def input_rejection(source: SourceFile, err: MocapkitError) -> Rejection:
    """A bad input: the problem, prefixed by the file at fault when it is another one (the
    ASF of an AMC)."""
    path = getattr(err, "path", None)
    if path is None or Path(path).resolve() == source.path:
        return Rejection(source.relative, getattr(err, "problem", str(err)))
    return Rejection(source.relative, str(err))


def _convert_task(args: tuple[SourceFile, ConvertConfig]) -> tuple[list[Clip], Rejection | None]:
    source, config = args
    try:
        return convert_file(source, config), None
    except MocapkitError as err:
        return [], input_rejection(source, err)
    except Exception as err:  # a bug must not abort the other files either; it is told apart
        raise_if_pending()  # a library (mujoco) wrapped an interrupt in its own exception
        return [], Rejection(source.relative, f"internal error (a bug in mocapkit; please "
                             f"report it): {type(err).__name__}: {err}", bug=True,
                             traceback=traceback.format_exc())


# -- a dataset ----------------------------------------------------------------------------------
@writes("config.out")
def run_convert(config: ConvertConfig,
                progress: Callable[[int, int], None] | None = None) -> ConvertResult:
    """Convert ``config.sources`` into the dataset ``config.out`` (see module docstring),
    holding its output lock. When no clip converts nor is reused, nothing is written (an
    existing output stays as it was) and ``result.written`` is False."""
    config.dt = check_dt(config.dt)
    out = Path(config.out)
    if out.exists() and not out.is_dir():
        raise UsageError(f"--out {out} exists and is not a directory")
    if out.is_dir() and any(out.iterdir()) and not is_dataset(out):
        raise UsageError(f"--out {out} exists, is not empty and is not a mocapkit dataset")
    keep = _subset_filter(config)
    files, rejected = discover(config.sources, exclude=out)
    result = ConvertResult(out=out, rejected=rejected)
    if config.strict and rejected:
        raise InputError(rejected[0].source, rejected[0].reason)
    selected = []
    for source in files:
        if source.clip_id is not None and not keep(source.clip_id):
            result.filtered += 1
        else:
            selected.append(source)
    selected = partition(selected, config.partition)

    previous = _previous_clips(out)
    todo, reuse = [], []
    for source in selected:
        try:
            key = cache_key(source, config, skeleton_for(source, config))
        except MocapkitError as err:
            if config.strict:
                raise
            result.rejected.append(input_rejection(source, err))
            continue
        old = previous.get(source.relative)
        if old is not None and old[0] == key:
            reuse.append((key, old[1]))
        else:
            todo.append((source, key))

    clips: dict[str, tuple[Clip | None, str]] = {}  # None: reuse, read from the old shards
    for key, clip_ids in reuse:
        for clip_id in clip_ids:
            if keep(clip_id):
                clips[clip_id] = (None, key)
                result.reused.append(clip_id)
    done = 0
    converted = _map(todo, config)
    with contextlib.closing(converted):
        for (source, key), (new_clips, rejection) in zip(todo, converted):
            raise_if_pending()
            done += 1
            if progress:
                progress(done, len(todo))
            if rejection is not None:
                if config.strict:
                    raise InputError(source.path, rejection.reason)
                result.rejected.append(rejection)
                continue
            for clip in new_clips:
                if not keep(clip.clip_id):
                    result.filtered += 1
                    continue
                if clip.clip_id in clips:
                    result.rejected.append(Rejection(source.relative,
                                                     f"duplicate clip id {clip.clip_id}"))
                    continue
                clips[clip.clip_id] = (clip, key)
                result.converted.append(clip.clip_id)
    if not clips:
        return result  # nothing to write: no dataset (and an existing one stays)
    _write_dataset(out, clips, config)
    result.written = True
    return _summarise(result, out)


def _map(todo: list[tuple[SourceFile, str]], config: ConvertConfig) -> Iterator:
    tasks = [(source, config) for source, _ in todo]
    workers = max(1, min(config.workers, len(tasks)))
    if workers == 1:
        return (_convert_task(task) for task in tasks)
    return _pool_map(workers, tasks)


def _pool_map(workers: int, tasks: list) -> Iterator:
    """``_convert_task`` over ``tasks`` in worker processes (`mocapkit.workers.pool`), in
    order; the workers are killed at once when the consumer stops (an interrupt, an error),
    not waited for."""
    processes = workers_lib.pool(workers)
    try:
        yield from processes.imap(_convert_task, tasks, chunksize=1)
        processes.close()
    finally:
        processes.terminate()
        processes.join()


def _subset_filter(config: ConvertConfig) -> Callable[[str], bool]:
    from mocapkit.sources.subsets import ids_from_file, subset_ids

    wanted = subset_ids(config.subset) if config.subset else None
    excluded = ids_from_file(config.exclude) if config.exclude else frozenset()
    return lambda clip_id: (wanted is None or clip_id in wanted) and clip_id not in excluded


def _previous_clips(out: Path) -> dict[str, tuple[str, list[str]]]:
    """Existing output: source relative path -> (cache key, clip ids)."""
    if not is_dataset(out):
        return {}
    try:
        manifest = Dataset.open(out).manifest
    except MocapkitError:
        return {}
    previous: dict[str, tuple[str, list[str]]] = {}
    for entry in manifest.clips:
        path = entry.source.get("path")
        if path and entry.cache_key and entry.h5_shard:
            previous.setdefault(path, (entry.cache_key, []))[1].append(entry.id)
    return previous


def _write_dataset(out: Path, clips: dict[str, tuple[Clip | None, str]],
                   config: ConvertConfig) -> None:
    old = Dataset.open(out) if is_dataset(out) else None
    with DatasetWriter(out, "motion", motion_arrays.MOTION_ARRAYS,
                       formats=config.formats, shard_bytes=config.shard_bytes,
                       config={"convert": config.to_json()}) as writer:
        for clip_id in sorted(clips):
            clip, key = clips[clip_id]
            if clip is None:
                clip = old.read_clip(clip_id, full_precision=True)
            writer.add(clip, cache_key=key)
    if old is not None:
        old.close()


def _summarise(result: ConvertResult, out: Path) -> ConvertResult:
    manifest = Dataset.open(out).manifest
    result.frames = manifest.total_frames
    result.seconds = manifest.total_seconds
    result.reports = {entry.id: entry.report for entry in manifest.clips}
    return result
