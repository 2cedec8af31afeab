"""`encode_offline`: a trained encoder + BC run's latents of every step of an offline dataset.

What `mocapkit encode` calls for a ``bc`` run. The result is a ``latent`` dataset
(`mocapkit.data.latents`): one clip per episode, same ids, one latent per step (T for T
actions), from the encoder over the next F = 5 observations of that step (the episode's last
observation repeated past its end, as in training), in eval mode: ``mean`` and ``std``
(pre-tanh posterior) and ``latent`` = tanh(mean). Deterministic: the same run and dataset give
byte-identical shards.
"""

from __future__ import annotations

from pathlib import Path
from typing import Callable, Sequence

import numpy as np
import torch

from mocapkit.clip import Clip
from mocapkit.data.latents import latent_features, latent_provenance
from mocapkit.errors import InputError, UsageError
from mocapkit.offline.models import OfflineBC
from mocapkit.offline.steps import OBSERVATION_FEATURE, OfflineSteps
from mocapkit.offline.training import open_offline
from mocapkit.shards.dataset import Dataset
from mocapkit.shards.manifest import Manifest
from mocapkit.shards.writer import DEFAULT_SHARD_BYTES, FORMATS, DatasetWriter

ENCODE_BATCH = 8192  # steps per encoder call


def encode_offline(trained, dataset: str | Path | Dataset, out: str | Path, *,
                   formats: Sequence[str] = FORMATS, shard_bytes: int = DEFAULT_SHARD_BYTES,
                   progress: Callable[[int, int], None] | None = None) -> Manifest:
    """Write the latents of ``trained`` (a `mocapkit.train.trainers.TrainedModel` of a ``bc``
    run) for every step of the offline ``dataset`` as the new latent dataset ``out``.

    Encodes on the model's device. The manifest's provenance is `latent_provenance` (source
    manifest sha256, encoder run, kind ``bc``, checkpoint sha256). An existing ``out`` is
    replaced once the new dataset is complete (refusing it is the caller's choice: `mocapkit
    encode` does). UsageError when the model is not an encoder + BC;
    InputError when the dataset's observations do not fit the encoder.
    """
    model = trained.model
    if not isinstance(model, OfflineBC):
        raise UsageError(f"{trained.run} is a {type(model).__name__} run, not an "
                         "encoder + BC (train bc) run")
    source = open_offline(dataset)
    observation = source.manifest.feature(OBSERVATION_FEATURE)
    expected = (model.config.observation_dim,)
    if observation.shape != expected:
        raise InputError(source.root, f"observations are {observation.shape}, the encoder of "
                                      f"{trained.run} takes {expected}")
    steps = OfflineSteps(source, history=1, future=model.config.future)
    device = next(model.parameters()).device
    config = {"encoder": "bc", "encoder_run": str(trained.run),
              "latent_dim": model.config.latent_dim, "future_observations": model.config.future,
              "mode": "eval; latent = tanh(mean)"}
    model.eval()
    with DatasetWriter(out, "latent", latent_features(model.config.latent_dim), formats=formats,
                       shard_bytes=shard_bytes, config=config,
                       provenance=latent_provenance(source, trained.run, "bc",
                                                    trained.checkpoint_sha256)) as writer:
        for index, entry in enumerate(source.clips):
            arrays = _encode_episode(model, *steps.episode_futures(index), device)
            writer.add(Clip(entry.id, entry.dt, arrays,
                            source={"format": "latent", "source_clip": entry.id,
                                    "source_sha256": entry.source_sha256},
                            license=entry.license, citation=entry.citation))
            if progress:
                progress(index + 1, len(source.clips))
    return writer.close()


@torch.no_grad()
def _encode_episode(model: OfflineBC, futures: torch.Tensor, mask: torch.Tensor,
                    device: torch.device) -> dict[str, np.ndarray]:
    """(T, F, D) future observations and their (T, F) mask -> ``mean``, ``std`` (pre-tanh) and
    ``latent`` = tanh(mean), each (T, Z) float32."""
    parts = [model.encode(futures[first:first + ENCODE_BATCH].to(device),
                          mask[first:first + ENCODE_BATCH].to(device))
             for first in range(0, len(futures), ENCODE_BATCH)]
    dim = model.config.latent_dim
    mean = torch.cat([m for m, _ in parts]) if parts else torch.zeros(0, dim)
    std = torch.cat([s for _, s in parts]) if parts else torch.zeros(0, dim)
    return {"mean": mean.cpu().numpy(), "std": std.cpu().numpy(),
            "latent": torch.tanh(mean).cpu().numpy()}
