"""The low-level stage: a motion dataset and its encoded latents -> a low-level policy run.

``train_lowlevel_stage(data, latents, out, config)`` checks that the latents encode the dataset
(`mocapkit.data.latents.check_encodes`, else `ProvenanceError`), reads every clip's reference
features (float64, the dm_control layer) and its ``latent`` feature, and trains
(`mocapkit.rl.lowlevel.fit_lowlevel`). Checkpoints record the dataset's and the latents'
manifest hashes and the encoder checkpoint's; a resume with other inputs is refused.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import numpy as np

from mocapkit import provenance
from mocapkit.data.latents import check_encodes, latent_dim, provenance_of_latents
from mocapkit.envs.references import REFERENCE_ARRAYS
from mocapkit.errors import ProvenanceError, UsageError
from mocapkit.models.vae import VAE_FEATURES_KEY
from mocapkit.outputs import writes
from mocapkit.pipelines.representation import input_path, open_dataset
from mocapkit.rl.lowlevel import LowLevelData, LowLevelTrainConfig, fit_lowlevel
from mocapkit.train.distributed import DistContext
from mocapkit.train.trainer import train


def clip_latents_of(latent_set, clips) -> list[np.ndarray]:
    """The ``latent`` feature (T_c, d) float32 of every clip of ``clips`` in ``latent_set``
    (which `check_encodes` their dataset)."""
    return [np.asarray(latent_set.read_clip(clip.clip_id, ["latent"]).arrays["latent"],
                       np.float32) for clip in clips]


@writes("out")
def train_lowlevel_stage(data: str | Path | None, latents: str | Path | None, out: str | Path,
                         config: LowLevelTrainConfig, resume: bool = False, *,
                         ctx: DistContext | None = None) -> dict[str, Any]:
    """Train the low-level policy on ``data`` (a `motion` dataset) with ``latents`` (its
    `latent` dataset; optional for ``config.policy == "comic"``). With ``resume``, missing
    paths come from the run's config. Returns RUN/metrics.json's figures (rank 0; {} on other
    ranks)."""
    data_path = input_path(data, config.data if resume else None,
                           "--data is required (--resume RUN alone reads it from the run)")
    latents_path = input_path(latents, config.latents if resume else None)
    if latents_path is None and config.policy != "comic":
        raise UsageError("--latents is required for the vmpo-latent policy")
    dataset = open_dataset(data_path, "motion", "--data")
    record = {provenance.DATA_MANIFEST: dataset.manifest_sha256}
    clips = list(dataset.iter_clips(REFERENCE_ARRAYS, full_precision=True))
    clip_latents = None
    if latents_path is not None:
        latent_set = open_dataset(latents_path, "latent", "--latents")
        check_encodes(latent_set, dataset)
        dim = latent_dim(latent_set)
        if config.latent_dim not in (None, dim):
            raise UsageError(f"--latents {latents_path} has latents of size {dim}, the run was "
                             f"configured for {config.latent_dim}")
        config = dataclasses.replace(config, latent_dim=dim)
        clip_latents = clip_latents_of(latent_set, clips)
        record.update(provenance_of_latents(latent_set))
    config = dataclasses.replace(config, data=str(data_path),
                                 latents=None if latents_path is None else str(latents_path))
    held_out = _val_clip_ids(config.val_clips, [clip.clip_id for clip in clips])
    keep = [clip.clip_id not in held_out for clip in clips]

    def part(items, wanted: bool):
        return None if items is None else [x for x, k in zip(items, keep) if k == wanted]

    data = LowLevelData(part(clips, True), part(clip_latents, True), record,
                        val_clips=part(clips, False), val_latents=part(clip_latents, False))
    return train(fit_lowlevel, config, data, out, resume=resume, ctx=ctx)


def encoded_latents(encoder: Any, policy: Any, dataset: Any) -> list[np.ndarray]:
    """The latents (T_c, d) float32 of every clip of ``dataset`` by the loaded VAE run
    ``encoder``, which must be the one whose latents ``policy`` was trained on."""
    from mocapkit.models.encoding import encode_features

    trained_on = policy.provenance.get(provenance.ENCODER_CHECKPOINT)
    if trained_on != encoder.checkpoint_sha256:
        raise ProvenanceError(f"--vae {encoder.run}: not the VAE whose latents the controller "
                              "was trained on")
    return [np.tanh(encode_features(encoder.model, clip.arrays[VAE_FEATURES_KEY])[0])
            .astype(np.float32) for clip in dataset.iter_clips([VAE_FEATURES_KEY])]


def _val_clip_ids(spec: str | None, clip_ids: list[str]) -> set[str]:
    """The clip ids of ``--val-clips`` (comma-separated whole clips), all in ``clip_ids`` and
    leaving at least one clip to train on."""
    if not spec:
        return set()
    wanted = {item.strip() for item in spec.split(",") if item.strip()}
    ranged = sorted(item for item in wanted if ":" in item)
    if ranged:
        raise UsageError(f"--val-clips {ranged[0]}: train lowlevel holds out whole clips (ID)")
    unknown = sorted(wanted - set(clip_ids))
    if unknown:
        raise UsageError(f"--val-clips: no clip {unknown[0]} in --data")
    if wanted >= set(clip_ids):
        raise UsageError("--val-clips holds out every clip: nothing is left to train on")
    return wanted


def report_lowlevel(run: str | Path, data: str | Path, out: str | Path, *,
                    latents: str | Path | None = None, vae: str | Path | None = None,
                    prior: str | Path | None = None, episodes: int = 10,
                    seed: int = 0) -> dict[str, Any]:
    """`mocapkit lowlevel-report`: `lowlevel_report.lowlevel_report` of the finished `train
    lowlevel` run ``run`` (or ``shipped``) on the clips of ``data``, with their ``latents``
    (default: the run's latent dataset, which must encode ``data``) or, with ``vae`` (default
    for ``shipped``: the shipped VAE), latents encoded here; built in a staging folder and
    moved to the new folder ``out`` complete. Returns report.json's content."""
    from mocapkit.fileio import is_occupied
    from mocapkit.outputs import install_staged_dir, make_staging_dir
    from mocapkit.pipelines.lowlevel_report import lowlevel_report
    from mocapkit.pipelines.representation import check_prior_of_vae
    from mocapkit.runs import SHIPPED, load_run

    out = Path(out)
    if is_occupied(out):
        raise UsageError(f"--out {out} exists and is not empty: choose another --out")
    policy = load_run(run, expect="lowlevel", flag="RUN ")
    dataset = open_dataset(data, "motion", "--data")
    clips = list(dataset.iter_clips(REFERENCE_ARRAYS, full_precision=True))
    if vae is None and latents is None and str(run) == SHIPPED:
        vae = SHIPPED
    if vae is not None:
        encoder = load_run(vae, expect="vae", flag="--vae ")
        clip_latents = encoded_latents(encoder, policy, dataset)
    else:
        latents_path = latents or policy.config.latents
        if latents_path is None:
            raise UsageError("--latents or --vae is required: the run has no latent dataset")
        latent_set = open_dataset(latents_path, "latent", "--latents")
        check_encodes(latent_set, dataset)
        clip_latents = clip_latents_of(latent_set, clips)
        recorded = latent_set.manifest.provenance.get("encoder_run")
        encoder = (load_run(recorded, expect="vae") if recorded and Path(recorded).is_dir()
                   else None)  # for the decoded references, where the VAE is at hand
    prior_run = None if prior is None else load_run(prior, expect="prior", flag="--prior ")
    if prior_run is not None and encoder is not None:
        check_prior_of_vae(prior_run, encoder, str(prior), str(vae or "the latents' VAE"))
    features = None if encoder is None else [
        clip.arrays[VAE_FEATURES_KEY] for clip in dataset.iter_clips([VAE_FEATURES_KEY])]
    staging = make_staging_dir(out)
    report = lowlevel_report(policy, clips, clip_latents, staging, prior=prior_run, vae=encoder,
                             features=features, episodes_per_clip=episodes, seed=seed)
    install_staged_dir(staging, out)
    return report
