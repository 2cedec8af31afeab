"""The trained low-level policy, frozen, for high-level training: `load_lowlevel(RUN)` (what
`mocapkit.runs.load_run` returns for a ``lowlevel`` run)."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from mocapkit.errors import UsageError
from mocapkit.fileio import sha256_file
from mocapkit.rl.lowlevel import LowLevelTrainConfig, build_learner
from mocapkit.rl.networks import ComicPolicy, ObservationLayout
from mocapkit.train.run_dir import RunDir, load_checkpoint
from mocapkit.train.trainer import TrainedRun


@dataclass
class LowLevelPolicy(TrainedRun):
    """A frozen low-level policy (``model``: eval mode, no gradients) and what it reads.

    ``act(observations, latent)`` -> (N, 56) actions in [-1, 1] (the Gaussian's mean, or a
    sample with ``deterministic=False``): ``observations`` maps the `observation_sizes` names
    to (N, size) arrays or tensors (`TrackingEnv` observations by name); ``latent`` (N,
    `latent_size`) is the skill latent a high-level policy chooses (vmpo-latent: in place of
    ``reference_latent``; comic: the encoder's latent). ``latent=None`` uses the observed
    ``reference_latent`` (vmpo-latent) or encodes the reference observations (comic), which
    then must be among the observations.
    """

    layout: ObservationLayout

    @property
    def device(self) -> torch.device:
        return next(self.model.parameters()).device

    @property
    def latent_size(self) -> int:
        return self.model.latent_size

    @property
    def observation_sizes(self) -> dict[str, int]:
        """Observations `act` needs when given a latent (name -> size)."""
        sizes = dict(zip(self.layout.names, self.layout.sizes))
        return {name: sizes[name] for name in self._reads(with_latent=True)}

    def _reads(self, with_latent: bool) -> tuple[str, ...]:
        network = self.model
        if isinstance(network, ComicPolicy):
            return network.decoder_inputs if with_latent else network.encoder_inputs + tuple(
                n for n in network.decoder_inputs if n not in network.encoder_inputs)
        return tuple(n for n in network.inputs if n != "reference_latent" or not with_latent)

    @torch.no_grad()
    def act(self, observations: Mapping[str, np.ndarray | Tensor],
            latent: np.ndarray | Tensor | None = None, deterministic: bool = True,
            generator: torch.Generator | None = None) -> Tensor:
        vector = self._vector(observations, self._reads(with_latent=latent is not None))
        if latent is None:
            out = self.model(vector)
        else:
            latent = torch.as_tensor(latent, dtype=torch.float32, device=self.device)
            if latent.shape != (len(vector), self.latent_size):
                raise UsageError(f"latent must be ({len(vector)}, {self.latent_size}), got "
                                 f"{tuple(latent.shape)}")
            out = self.model.decode(vector, latent)
        if deterministic:
            return out.mean
        noise = torch.randn(out.mean.shape, generator=generator).to(self.device)
        return (out.mean + out.std * noise).clamp(-1.0, 1.0)

    def _vector(self, observations: Mapping[str, np.ndarray | Tensor],
                needed: tuple[str, ...]) -> Tensor:
        """(N, layout.size) float32 from ``observations`` (zeros for what is not read)."""
        missing = [name for name in needed if name not in observations]
        if missing:
            raise UsageError(f"the low-level policy needs observations {missing}")
        num_rows = len(observations[needed[0]])
        parts = []
        for name, size in zip(self.layout.names, self.layout.sizes):
            if name not in needed:
                parts.append(torch.zeros(num_rows, size))
                continue
            value = torch.as_tensor(observations[name], dtype=torch.float32).cpu()
            if value.shape != (num_rows, size):
                raise UsageError(f"observation {name} must be ({num_rows}, {size}), got "
                                 f"{tuple(value.shape)}")
            parts.append(value)
        return torch.cat(parts, dim=-1).to(self.device)


def load_lowlevel(run: str | Path, device: str | torch.device = "cpu") -> LowLevelPolicy:
    """The low-level policy of ``RUN/checkpoints/final.pt`` (a `train lowlevel` run)."""
    run_dir = RunDir(run)
    config = run_dir.read_config(LowLevelTrainConfig)
    path = run_dir.finished_checkpoint()
    state = load_checkpoint(path, device)
    learner, layout = build_learner(config)
    learner.load_state_dict(state["model"])
    network = learner.policy.to(device).eval().requires_grad_(False)
    return LowLevelPolicy(network, config, dict(state.get("provenance", {})), path,
                          sha256_file(path), layout)
