"""The representation stages: train the VAE, encode a dataset, train the prior, sample motion.

Each is a function the CLI (`train vae`, `encode`, `train prior`, `sample`) and the humanoid
pipeline call; paths are resolved to absolute ones before they are recorded.

  train_vae_stage(data, out, config)        motion dataset -> VAE run (RUN/config.json, ...)
  encode_stage(model_run, data, out)        VAE (or offline encoder) run + dataset -> latents
  train_prior_stage(latents, out, config)   latent dataset -> prior run
  sample_stage(SampleConfig)                prior + VAE + dataset -> a `motion` dataset of
                                            continuations of a real clip

Provenance (sha256 hashes, `mocapkit.provenance`): a VAE checkpoint records its dataset's
manifest; a latent dataset records its source dataset's manifest and the encoder checkpoint; a
prior checkpoint records the latents' manifest and both of those; samples record all three and
the prior checkpoint. Stages refuse inputs whose records disagree (`ProvenanceError`).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np
import torch

from mocapkit import provenance
from mocapkit.data.latents import check_encodes, latent_dim, provenance_of_latents
from mocapkit.data.windows import MotionWindows, Segment
from mocapkit.errors import InputError, ProvenanceError, UsageError
from mocapkit.fileio import is_occupied
from mocapkit.kinematics.vae_features import feature_statistics
from mocapkit.models.prior import PriorConfig, offline_prior_config
from mocapkit.models.vae import VAE_FEATURES_KEY
from mocapkit.outputs import writes
from mocapkit.plots.motion import MotionView
from mocapkit.runs import SHIPPED, load_run, locate_run, read_run_config, run_kind
from mocapkit.shards.dataset import Dataset
from mocapkit.shards.writer import FORMATS
from mocapkit.train.config import PriorTrainConfig, VAETrainConfig
from mocapkit.train.distributed import DistContext
from mocapkit.train.splits import split_frames
from mocapkit.train.trainer import TrainedRun, train
from mocapkit.train.trainers import PriorData, VAEData, fit_prior, fit_vae

Progress = Callable[[int, int], None]


# -- inputs -------------------------------------------------------------------------------------
def open_dataset(path: str | Path, kind: str, what: str) -> Dataset:
    """A dataset directory (with its manifest, so with statistics and a hash) of ``kind``."""
    dataset = Dataset.open(Path(path).resolve())
    if dataset.manifest_sha256 is None:
        raise UsageError(f"{what} {path}: give the dataset directory (with manifest.json), "
                         "not a single shard")
    if dataset.kind != kind:
        raise UsageError(f"{what} {path} is a {dataset.kind} dataset, expected {kind}")
    if not dataset.clips:
        raise InputError(dataset.root, "the dataset holds no clips")
    return dataset


def split_segments(dataset: Dataset, val_clips: str | None
                   ) -> tuple[list[Segment], list[Segment]]:
    """Train and validation `Segment`s of a dataset by ``--val-clips`` (`split_frames`)."""
    split = split_frames([(entry.id, entry.frames) for entry in dataset.clips], val_clips)

    def segments(side: dict[str, list[tuple[int, int]]]) -> list[Segment]:
        return [Segment(clip_id, start, stop) for clip_id in dataset.clip_ids
                for start, stop in side.get(clip_id, [])]
    return segments(split.train), segments(split.val)


def segment_arrays(dataset: Dataset, segments: Sequence[Segment], feature: str
                   ) -> list[np.ndarray]:
    """(frames, D) float32 arrays of ``feature`` for each segment (each clip read once)."""
    cache: dict[str, np.ndarray] = {}
    out = []
    for seg in segments:
        if seg.clip_id not in cache:
            cache[seg.clip_id] = np.asarray(
                dataset.read_clip(seg.clip_id, [feature]).arrays[feature], np.float32)
        out.append(cache[seg.clip_id][seg.start:seg.end])
    return out


def input_path(given: str | Path | None, recorded: str | None,
               missing: str | None = None) -> Path | None:
    """``given`` (resolved; ``shipped`` kept for `load_run`), else the ``recorded`` path, else
    None, or with ``missing`` a UsageError of that message."""
    if given is not None:
        return Path(given) if str(given) == SHIPPED else Path(given).resolve()
    if recorded:
        return Path(recorded)
    if missing is not None:
        raise UsageError(missing)
    return None


def _run_provenance_check(recorded: dict[str, str], actual: dict[str, str], what: str,
                          against: str) -> None:
    provenance.check(recorded, {k: v for k, v in actual.items() if v}, what, against)


# -- train vae ----------------------------------------------------------------------------------
@writes("out")
def train_vae_stage(data: str | Path | None, out: str | Path, config: VAETrainConfig,
                    resume: bool = False, *, ctx: DistContext | None = None) -> dict[str, Any]:
    """Train the motion VAE on the train segments of ``data`` (``config.val_clips`` split).

    Windows of ``config.window`` frames (every frame an anchor, padded and masked at segment
    ends) normalized with the statistics of the training segments (``normalization``
    ``train-split``; ``dataset``: the manifest's, as runs before it); metrics on whole train /
    validation segments. ``data`` may be None with ``resume`` (``config.data`` is used). Returns the
    metrics of RUN/metrics.json (rank 0; {} on other ranks). The process group of a torchrun
    launch is joined, not torn down.
    """
    data_path = input_path(data, config.data if resume else None,
                            "--data is required (--resume RUN alone reads it from the run)")
    dataset = open_dataset(data_path, "motion", "--data")
    if VAE_FEATURES_KEY not in [spec.name for spec in dataset.features]:
        raise UsageError(f"--data {data_path}: no {VAE_FEATURES_KEY} feature (convert it again "
                         "with this mocapkit)")
    config = dataclasses.replace(config, data=str(data_path))
    train_segments, val_segments = split_segments(dataset, config.val_clips)
    statistics = {}
    if config.normalization == "train-split":  # validation frames stay unseen
        statistics[VAE_FEATURES_KEY] = feature_statistics(np.concatenate(
            segment_arrays(dataset, train_segments, VAE_FEATURES_KEY)))
    windows = MotionWindows(dataset, [VAE_FEATURES_KEY], config.window, segments=train_segments,
                            statistics=statistics)
    mean, std = windows.mean[VAE_FEATURES_KEY], windows.std[VAE_FEATURES_KEY]

    def normalized(segments: Sequence[Segment]) -> list[torch.Tensor]:
        return [torch.from_numpy((x - mean) / std)
                for x in segment_arrays(dataset, segments, VAE_FEATURES_KEY)]

    data = VAEData(windows, torch.from_numpy(mean), torch.from_numpy(std),
                   train_clips=normalized(train_segments), val_clips=normalized(val_segments),
                   provenance={provenance.DATA_MANIFEST: dataset.manifest_sha256})
    return train(fit_vae, config, data, out, resume=resume, ctx=ctx)


# -- encode -------------------------------------------------------------------------------------
def check_new_output(out: Path, inputs: Sequence[Path]) -> None:
    """Refuse an existing non-empty ``out`` and an ``out`` that is one of the inputs."""
    for path in inputs:
        if out.resolve() == Path(path).resolve():
            raise UsageError(f"--out {out} is an input of this command")
    if is_occupied(out):
        raise UsageError(f"--out {out} exists and is not empty: choose another --out (or "
                         "delete it)")


@writes("out")
def encode_stage(model_run: str | Path, data: str | Path | None, out: str | Path, *,
                 formats: Sequence[str] = FORMATS, device: str = "auto",
                 allow_other_data: bool = False, progress: Progress | None = None) -> Path:
    """Encode ``data`` with the model of ``model_run`` into a latent dataset at ``out``.

    ``vae`` runs: every motion clip whole, eval mode (`models.encoding`); ``data`` defaults to
    the dataset the VAE was trained on, and another dataset is a `ProvenanceError` unless
    ``allow_other_data``. ``bc`` runs (the offline encoder) go to
    `mocapkit.offline.encode.encode_offline`. Returns ``out``.
    """
    from mocapkit.train.distributed import resolve_device

    run, out = Path(model_run).resolve(), Path(out)
    kind = run_kind(run)
    torch_device = resolve_device(device)
    trained = load_run(run, torch_device, expect=("vae", "bc"), flag="--model ")
    if kind == "bc":
        from mocapkit.offline.encode import encode_offline

        if data is None:
            raise UsageError("--data is required with an offline (bc) encoder")
        dataset = open_dataset(data, "offline", "--data")
        check_new_output(out, [dataset.root, run])
        encode_offline(trained, dataset, out, formats=tuple(formats), progress=progress)
        return out
    data = input_path(data, trained.config.data,
                       f"--data is required: {run} does not record its training dataset")
    dataset = open_dataset(data, "motion", "--data")
    check_new_output(out, [dataset.root, run])
    if not allow_other_data:
        try:
            _run_provenance_check(trained.provenance,
                                  {provenance.DATA_MANIFEST: dataset.manifest_sha256},
                                  f"VAE {run}", f"dataset {dataset.root}")
        except ProvenanceError as err:
            raise ProvenanceError(f"{err}; pass --allow-other-data to encode it anyway"
                                  ) from None
    from mocapkit.models.encoding import encode_dataset

    settings = {"model": str(run), "model_kind": kind, "data": str(dataset.root),
                "device": str(torch_device), "formats": list(formats),
                "allow_other_data": allow_other_data}
    encode_dataset(trained.model, dataset, out, encoder_run=run,
                   checkpoint_sha256=trained.checkpoint_sha256, formats=tuple(formats),
                   config={"encode": settings}, progress=progress)
    return out


# -- train prior --------------------------------------------------------------------------------
def default_prior_config(latents: str | Path | Dataset) -> PriorTrainConfig:
    """`PriorTrainConfig` defaults for a latent dataset: the paper's humanoid prior for VAE
    latents, `offline_prior_config` (2 x 256, 4 components, entropy 0.01) for offline (bc)
    latents; ``latent_dim`` from the dataset."""
    dataset = latents if isinstance(latents, Dataset) else open_dataset(latents, "latent",
                                                                        "--latents")
    dim = latent_dim(dataset)
    kind = dataset.manifest.provenance.get("encoder_kind")
    model = offline_prior_config(dim) if kind == "bc" else PriorConfig(latent_dim=dim)
    return PriorTrainConfig(model=model)


@writes("out")
def train_prior_stage(latents: str | Path | None, out: str | Path, config: PriorTrainConfig,
                      resume: bool = False, *, ctx: DistContext | None = None) -> dict[str, Any]:
    """Train the latent prior on the train segments of ``latents`` (``config.val_clips``).

    Windows of ``seq_len + 1`` frames of (mean, std), unnormalized (context sampled from
    q(z|x), targets tanh(mean)); validation windows every ``seq_len`` frames over the
    validation segments (each target frame predicted once). Returns RUN/metrics.json's figures
    (rank 0): ``val_nll_per_dim`` and the two baselines on the same targets.
    """
    latents_path = input_path(latents, config.latents if resume else None,
                               "--latents is required (--resume RUN alone reads it from the run)")
    dataset = open_dataset(latents_path, "latent", "--latents")
    dim = latent_dim(dataset)
    if config.model.latent_dim != dim:
        raise UsageError(f"--latents {latents_path} has {dim}-d latents, the prior config "
                         f"{config.model.latent_dim}")
    config = dataclasses.replace(config, latents=str(latents_path))
    train_segments, val_segments = split_segments(dataset, config.val_clips)
    length = config.model.seq_len + 1
    windows = MotionWindows(dataset, ["mean", "std"], length, segments=train_segments,
                            normalize=False)
    val_windows = (MotionWindows(dataset, ["mean", "std"], length, stride=config.model.seq_len,
                                 segments=val_segments, normalize=False)
                   if val_segments else None)
    train_means = torch.from_numpy(np.concatenate(segment_arrays(dataset, train_segments,
                                                                 "mean")))
    data = PriorData(windows, train_means, val_windows, provenance_of_latents(dataset))
    return train(fit_prior, config, data, out, resume=resume, ctx=ctx)


# -- sample -------------------------------------------------------------------------------------
@dataclass
class SampleConfig:
    """`mocapkit sample` settings; `resolve_sample_config` fills the defaults."""

    prior: str  # prior run
    out: str  # output motion dataset
    context: str  # CLIP_ID:FRAME: continue the clip from frame FRAME (0-based)
    seconds: float  # continuation length
    num_samples: int = 4
    vae: str | None = None  # default: the encoder recorded in the prior's latents
    data: str | None = None  # default: the source dataset recorded in the prior's latents
    temperature: float = 1.0
    seed: int = 0
    context_frames: int | None = None  # frames before FRAME encoded; default the prior's seq_len
    include_context: bool = True  # write the real context frames before each continuation
    device: str = "auto"
    formats: tuple[str, ...] = FORMATS


def parse_context(spec: str) -> tuple[str, int]:
    """``"CLIP_ID:FRAME"`` -> (clip id, frame)."""
    clip_id, sep, frame = spec.rpartition(":")
    if not sep or not clip_id or not frame.isdigit():
        raise UsageError(f"--from {spec!r}: expected CLIP_ID:FRAME (e.g. CMU_001_01:300)")
    return clip_id, int(frame)


def recorded_input(latents_path: str | None, key: str, flag: str, prior: str) -> str:
    """A path recorded in the manifest of the latents a prior was trained on."""
    if latents_path and (Path(latents_path) / "manifest.json").is_file():
        recorded = Dataset.open(latents_path).manifest.provenance.get(key)
        if recorded and Path(recorded).exists():
            return recorded
    raise UsageError(f"{flag} not given and the latents prior {prior} was trained on do not "
                     f"name an existing one: pass {flag}")


def default_vae(prior: str | Path, prior_config: PriorTrainConfig) -> str:
    """The VAE of a prior when ``--vae`` is not given: the shipped one for the shipped prior,
    else the encoder recorded by the latents it was trained on."""
    if str(prior) == SHIPPED:
        return SHIPPED
    return recorded_input(prior_config.latents, "encoder_run", "--vae", str(prior))


def resolve_sample_config(config: SampleConfig) -> SampleConfig:
    """Absolute paths, ``vae`` / ``data`` from the prior's latents when not given, and
    ``context_frames`` from the prior's ``seq_len``."""
    prior_run = Path(locate_run(config.prior, "prior", "--prior ")).resolve()
    prior_config = read_run_config(prior_run, expect="prior", flag="--prior ")
    vae = locate_run(config.vae or default_vae(config.prior, prior_config), "vae", "--vae ")
    if config.data is None and str(config.prior) == SHIPPED:
        raise UsageError("--data is required with --prior shipped (any motion dataset: the "
                         "shipped VAE encodes its clip)")
    data = config.data or recorded_input(prior_config.latents, "source_dataset", "--data",
                                          str(prior_run))
    context_frames = config.context_frames or prior_config.model.seq_len
    if not 1 <= context_frames <= prior_config.model.seq_len:
        raise UsageError(f"--context-frames must be 1..{prior_config.model.seq_len} (the "
                         "prior's seq_len)")
    if config.seconds <= 0 or config.num_samples < 1:
        raise UsageError("--seconds must be positive and --n at least 1")
    parse_context(config.context)
    return dataclasses.replace(config, prior=str(prior_run), out=str(Path(config.out).resolve()),
                               vae=str(Path(vae).resolve()), data=str(Path(data).resolve()),
                               context_frames=context_frames, formats=tuple(config.formats))


def check_prior_of_vae(prior: TrainedRun, vae: TrainedRun, prior_run: str, vae_run: str
                       ) -> None:
    """The prior must be trained on latents of this VAE (and of its size)."""
    _run_provenance_check(prior.provenance,
                          {provenance.ENCODER_CHECKPOINT: vae.checkpoint_sha256},
                          f"prior {prior_run}", f"VAE {vae_run}")
    if prior.config.model.latent_dim != vae.config.model.latent_dim:
        raise ProvenanceError(f"prior {prior_run} models {prior.config.model.latent_dim}-d "
                              f"latents, VAE {vae_run} has {vae.config.model.latent_dim}")


def check_sample_provenance(prior: TrainedRun, vae: TrainedRun, dataset: Dataset,
                            prior_run: str, vae_run: str) -> None:
    """The prior must be trained on latents of this VAE, encoding this dataset."""
    check_prior_of_vae(prior, vae, prior_run, vae_run)
    _run_provenance_check(prior.provenance,
                          {provenance.DATA_MANIFEST: dataset.manifest_sha256 or ""},
                          f"prior {prior_run}", f"dataset {dataset.root}")


@writes("config.out")
def sample_stage(config: SampleConfig) -> Path:
    """Continue a real clip with the prior, decode with the VAE and write the continuations as
    a V2020 `motion` dataset at ``config.out``: clip ``<CLIP>_from<FRAME>_sample<k>`` holds the
    context (``include_context``: the real frames FRAME - C .. FRAME - 1) then
    ``round(seconds / dt)`` generated frames; its report has the plausibility figures of the
    generated frames (`kinematics.plausibility`) and ``context_frames``. Returns the path."""
    from mocapkit.bundle import data_summary
    from mocapkit.clip import Clip
    from mocapkit.kinematics import motion_arrays, v2020
    from mocapkit.kinematics.motion_arrays import BodyKinematics
    from mocapkit.kinematics.plausibility import plausibility
    from mocapkit.models.continuation import continue_motion
    from mocapkit.shards.writer import DatasetWriter
    from mocapkit.train.distributed import resolve_device

    config = resolve_sample_config(config)
    device = resolve_device(config.device)
    prior = load_run(config.prior, device, expect="prior", flag="--prior ")
    vae = load_run(config.vae, device, expect="vae", flag="--vae ")
    dataset = open_dataset(config.data, "motion", "--data")
    latents = prior.config.latents
    if latents and (Path(latents) / "manifest.json").is_file():
        check_encodes(Dataset.open(latents), dataset)
    if data_summary(config.vae) is None:
        check_sample_provenance(prior, vae, dataset, config.prior, config.vae)
    else:  # a bundled prior continues a clip of any dataset its VAE encodes
        check_prior_of_vae(prior, vae, config.prior, config.vae)
    out = Path(config.out)
    check_new_output(out, [dataset.root, Path(config.prior), Path(config.vae)])

    clip_id, frame = parse_context(config.context)
    if clip_id not in dataset.clip_ids:
        raise UsageError(f"--from {config.context}: no clip {clip_id} in {dataset.root}")
    entry = dataset.manifest.clip(clip_id)
    if not 1 <= frame <= entry.frames:
        raise UsageError(f"--from {config.context}: FRAME must be 1..{entry.frames}")
    if abs(entry.dt - vae.config.model.dt) > 1e-9:
        raise ProvenanceError(f"clip {clip_id} has dt {entry.dt} s, VAE {config.vae} "
                              f"{vae.config.model.dt} s")
    start = max(0, frame - config.context_frames)
    features = dataset.read_clip(clip_id, [VAE_FEATURES_KEY]).arrays[VAE_FEATURES_KEY][start:frame]
    source_clip = dataset.read_clip(clip_id, ["qpos"], full_precision=True)
    context_qpos = source_clip.arrays["qpos"][start:frame]
    steps = max(1, round(config.seconds / entry.dt))
    continuations = continue_motion(vae.model, prior.model, features, context_qpos, steps,
                                    config.num_samples, config.temperature, config.seed)

    model, _ = v2020.shared_model()
    sample_provenance = {provenance.PRIOR_CHECKPOINT: prior.checkpoint_sha256,
                         provenance.ENCODER_CHECKPOINT: vae.checkpoint_sha256,
                         provenance.DATA_MANIFEST: dataset.manifest_sha256 or ""}
    settings = {k: list(v) if isinstance(v, tuple) else v
                for k, v in dataclasses.asdict(config).items()}
    views = []
    with DatasetWriter(out, "motion", motion_arrays.MOTION_ARRAYS,
                       formats=config.formats, config={"sample": settings},
                       provenance=sample_provenance) as writer:
        for k, generated in enumerate(continuations):
            head = context_qpos if config.include_context else context_qpos[:0]
            qpos = np.concatenate((head, generated))
            kinematics = motion_arrays.body_kinematics(model, qpos)
            arrays = motion_arrays.motion_arrays(qpos, entry.dt, model,
                                                         kinematics=kinematics)
            tail = slice(len(head), None)
            report = plausibility(qpos[tail], entry.dt, model, BodyKinematics(
                model, kinematics.xpos[tail], kinematics.xquat[tail], kinematics.xipos[tail]))
            report.update(context_frames=len(head), continuation_frames=steps, sample_index=k)
            sample_id = f"{clip_id}_from{frame}_sample{k:02d}"
            writer.add(Clip(
                sample_id, entry.dt, arrays,
                source={"path": entry.source.get("path"), "format": "sample",
                        "context_clip": clip_id, "context_start": start, "context_end": frame,
                        "temperature": config.temperature, "seed": config.seed},
                report=report, license=entry.license, citation=entry.citation))
            views.append(MotionView.of_arrays(sample_id, arrays, entry.dt, len(head)))
    real = dataset.read_clip(clip_id, ["position", "quaternion", "body_positions"])
    first = start if config.include_context else frame
    real_view = MotionView.of_arrays(
        f"{clip_id} (real)", {k: v[first:frame + steps] for k, v in real.arrays.items()},
        entry.dt)
    write_sample_figures(out, views, real_view)
    return out


FIGURES_DIR = "figures"


def write_sample_figures(out: Path, views: Sequence[MotionView], real: MotionView
                         ) -> list[Path]:
    """Per sample, ``OUT/figures/<sample>_paths.png`` (its root path from above beside the real
    clip's over the same frames) and ``OUT/figures/<sample>_filmstrip.png``."""
    from mocapkit.plots.motion import plot_filmstrip, plot_root_paths

    folder = Path(out) / FIGURES_DIR
    folder.mkdir(exist_ok=True)
    written = []
    for view in views:
        written.append(plot_root_paths([real, view], folder / f"{view.label}_paths.png"))
        written.append(plot_filmstrip(view, folder / f"{view.label}_filmstrip.png"))
    return written
