"""The encoded-latent dataset: what `mocapkit encode` writes and the prior / low-level stages read.

A ``latent`` dataset has one clip per clip of its source dataset (same ids, same frame counts:
one latent per frame of a motion clip, per step of an offline episode) and three float32
features of the encoder's latent size D:

  ``mean``    (T, D)  posterior mean, before tanh
  ``std``     (T, D)  posterior standard deviation, before tanh
  ``latent``  (T, D)  tanh(mean): the latent the policies and the prior's targets use

Its manifest's ``provenance`` records where it comes from (`latent_provenance`): the source
dataset's path and manifest sha256 (``data_manifest_sha256``), the encoder run, its kind
(``vae`` | ``bc``) and checkpoint sha256 (``encoder_checkpoint_sha256``). `check_encodes`
verifies that a latent dataset encodes a given dataset; `provenance_of_latents` is what a model
trained on latents records.
"""

from __future__ import annotations

from pathlib import Path

from mocapkit import provenance
from mocapkit.clip import FeatureSpec
from mocapkit.errors import ProvenanceError
from mocapkit.shards.dataset import Dataset


def latent_features(latent_dim: int) -> tuple[FeatureSpec, ...]:
    """The three feature specs of a latent dataset with D = ``latent_dim``."""
    return (
        FeatureSpec("mean", (latent_dim,), "-", "posterior mean (before tanh)",
                    hist_range=(-5.0, 5.0)),
        FeatureSpec("std", (latent_dim,), "-", "posterior standard deviation (before tanh)",
                    hist_range=(0.0, 5.0)),
        FeatureSpec("latent", (latent_dim,), "-", "tanh(mean), in (-1, 1)",
                    hist_range=(-1.0, 1.0)),
    )


def latent_provenance(source: Dataset, encoder_run: str | Path, encoder_kind: str,
                      encoder_checkpoint_sha256: str) -> dict[str, str]:
    """The provenance record of a latent dataset encoding ``source`` with an encoder run
    (absolute paths: `mocapkit sample` finds the VAE and the dataset by them)."""
    return {
        "source_dataset": str(Path(source.root).resolve()),
        provenance.DATA_MANIFEST: source.manifest_sha256 or "",
        "encoder_run": str(Path(encoder_run).resolve()),
        "encoder_kind": encoder_kind,
        provenance.ENCODER_CHECKPOINT: encoder_checkpoint_sha256,
    }


def check_encodes(latents: Dataset, dataset: Dataset) -> None:
    """Raise `ProvenanceError` unless ``latents`` is a latent dataset encoding ``dataset``
    (recorded manifest hash, then clip ids and frame counts)."""
    if latents.kind != "latent":
        raise ProvenanceError(f"{latents.root} is a {latents.kind} dataset, not latents")
    provenance.check(latents.manifest.provenance,
                     {provenance.DATA_MANIFEST: dataset.manifest_sha256 or ""},
                     f"latents {latents.root}", f"dataset {dataset.root}")
    frames = {entry.id: entry.frames for entry in dataset.clips}
    for entry in latents.clips:
        if frames.get(entry.id) != entry.frames:
            raise ProvenanceError(f"latents {latents.root}: clip {entry.id} does not match "
                                  f"dataset {dataset.root}")


def latent_dim(latents: Dataset) -> int:
    """D of a latent dataset (its ``mean`` / ``std`` / ``latent`` features are (T, D))."""
    return int(latents.manifest.feature("mean").shape[0])


def provenance_of_latents(latents: Dataset) -> dict[str, str]:
    """What a model trained on ``latents`` records (the prior, the low-level policy): the
    latents' manifest, and the encoder checkpoint and source dataset manifest recorded in it."""
    recorded = latents.manifest.provenance
    out = {provenance.LATENTS_MANIFEST: latents.manifest_sha256 or ""}
    for key in (provenance.ENCODER_CHECKPOINT, provenance.DATA_MANIFEST):
        if recorded.get(key):
            out[key] = recorded[key]
    return out
