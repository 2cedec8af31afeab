"""Encoding motion datasets with a trained VAE into a `latent` dataset (`mocapkit encode`).

Every clip is encoded whole, in one call, with the model in eval mode (no sampling): per frame
the posterior ``mean`` and ``std`` (pre-tanh) and ``latent`` = tanh(mean), float32
(`mocapkit.data.latents`). The encoder is convolutional without striding, so frame t depends on
frames t - R .. t + R only (R = `encoder_receptive_field`): interior frames of a window encode
exactly as in the whole clip. Features are normalized with the VAE's own statistics (those of
the dataset it was trained on), not the encoded dataset's.
"""

from __future__ import annotations

from pathlib import Path
from typing import Callable

import numpy as np
import torch

from mocapkit.clip import Clip
from mocapkit.data.latents import latent_features, latent_provenance
from mocapkit.models.vae import VAE_FEATURES_KEY, MotionVAE, VAEConfig
from mocapkit.shards.dataset import Dataset
from mocapkit.shards.manifest import Manifest
from mocapkit.shards.writer import FORMATS, DatasetWriter


def encoder_receptive_field(config: VAEConfig) -> int:
    """Frames each side of a frame that its posterior depends on: (k // 2) per convolution,
    2 + 2 * num_res_blocks convolutions (10 at the paper's size)."""
    return (config.kernel_size // 2) * (2 + 2 * config.num_res_blocks)


@torch.no_grad()
def encode_features(vae: MotionVAE, features: np.ndarray | torch.Tensor
                    ) -> tuple[np.ndarray, np.ndarray]:
    """(T, 66) *un-normalized* `vae_features` of one clip -> posterior mean and std, each
    (T, latent_dim) float32 C-contiguous, pre-tanh (eval mode, whole sequence at once)."""
    was_training = vae.training
    vae.eval()
    x = torch.as_tensor(np.ascontiguousarray(features), dtype=vae.feature_mean.dtype,
                        device=vae.feature_mean.device)
    mean, std = vae.encode(vae.normalize(x)[None])
    vae.train(was_training)
    return (np.ascontiguousarray(mean[0].cpu().numpy()),
            np.ascontiguousarray(std[0].cpu().numpy()))


def latent_clip(source: Clip, mean: np.ndarray, std: np.ndarray) -> Clip:
    """A latent-dataset clip for ``source`` (same id, dt, source, license and citation)."""
    arrays = {"mean": mean.astype(np.float32), "std": std.astype(np.float32),
              "latent": np.tanh(mean).astype(np.float32)}
    return Clip(source.clip_id, source.dt, arrays, source=dict(source.source),
                report={}, license=source.license, citation=source.citation)


def encode_dataset(vae: MotionVAE, dataset: Dataset, out: str | Path, *, encoder_run: str | Path,
                   checkpoint_sha256: str, formats: tuple[str, ...] = FORMATS,
                   config: dict | None = None,
                   progress: Callable[[int, int], None] | None = None) -> Manifest:
    """Encode every clip of a `motion` ``dataset`` into a latent dataset at ``out`` (clips in
    the source's order; provenance from `latent_provenance`). Returns its manifest."""
    specs = latent_features(vae.config.latent_dim)
    provenance = latent_provenance(dataset, encoder_run, "vae", checkpoint_sha256)
    total = len(dataset.clip_ids)
    with DatasetWriter(out, "latent", specs, formats=formats, config=config or {},
                       provenance=provenance) as writer:
        for done, clip in enumerate(dataset.iter_clips([VAE_FEATURES_KEY]), start=1):
            mean, std = encode_features(vae, clip.arrays[VAE_FEATURES_KEY])
            writer.add(latent_clip(clip, mean, std))
            if progress:
                progress(done, total)
    return writer.close()
