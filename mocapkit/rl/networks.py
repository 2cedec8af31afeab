"""Networks of the low-level policy on the project's D2RL MLP (`mocapkit.models.mlp`: skip
connections from the inputs to every hidden layer, LayerNorm on the inputs, ELU): the Gaussian
tracking policies and the per-term value function.

Every module reads its inputs from one observation vector, the concatenation of the
environment's observations in ``layout`` order (`ObservationLayout`), and picks its columns.

- `LatentPolicy` (``vmpo-latent``): proprioception, the reference latent z_{t+k} and the XY
  offset -> a diagonal Gaussian over the 56 actions.
- `ComicPolicy` (``comic``): a CoMic-style encoder from proprioception and the reference
  observations of the next frames to a latent (diagonal Gaussian, KL to N(0, 1)), then the same
  MLP policy on proprioception, that latent and the XY offset.
- `ValueNetwork`: one value per reward term from the value observations.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor, nn
from torch.nn import functional as F

from mocapkit.envs.observations import PROPRIOCEPTION
from mocapkit.models.losses import gaussian_kl, inverse_softplus
from mocapkit.models.mlp import D2RLMLP


@dataclass(frozen=True)
class ObservationLayout:
    """Names and sizes of the observations concatenated (in this order) into one vector."""

    names: tuple[str, ...]
    sizes: tuple[int, ...]

    @staticmethod
    def of(sizes: dict[str, int], names: tuple[str, ...]) -> "ObservationLayout":
        return ObservationLayout(tuple(names), tuple(int(sizes[n]) for n in names))

    @property
    def size(self) -> int:
        return sum(self.sizes)

    def columns(self, names: tuple[str, ...]) -> list[int]:
        """Indices of ``names``' values in the vector, in ``names`` order."""
        starts = dict(zip(self.names, [sum(self.sizes[:i]) for i in range(len(self.sizes))]))
        widths = dict(zip(self.names, self.sizes))
        return [c for name in names for c in range(starts[name], starts[name] + widths[name])]


class GaussianHead(nn.Module):
    """D2RL MLP -> (mean (..., A) = tanh(.), in [-1, 1]; std (..., A) = softplus(.) + min_std),
    initialised near mean 0, std ``init_std``."""

    def __init__(self, input_size: int, hidden: int, layers: int, action_size: int,
                 init_std: float, min_std: float):
        super().__init__()
        self.mlp = D2RLMLP(input_size, hidden, layers, 2 * action_size)
        self.action_size = action_size
        self.min_std = min_std
        with torch.no_grad():
            self.mlp.output.weight.mul_(0.01)
            self.mlp.output.bias.zero_()
        self.std_offset = inverse_softplus(init_std - min_std)

    def forward(self, inputs: Tensor) -> tuple[Tensor, Tensor]:
        out = self.mlp(inputs)
        mean, raw_std = out[..., :self.action_size], out[..., self.action_size:]
        return torch.tanh(mean), F.softplus(raw_std + self.std_offset) + self.min_std


@dataclass
class PolicyOutput:
    """Action distribution (mean, std: (..., 56)) and, for `ComicPolicy`, the encoder's latent
    KL to N(0, 1) per sample (...,)."""

    mean: Tensor
    std: Tensor
    latent_kl: Tensor | None = None


class LatentPolicy(nn.Module):
    """The paper's low-level policy: a Gaussian over actions given proprioception, the
    reference latent and the XY offset (``latent_noise_size`` 0: nothing to sample but
    actions)."""

    latent_noise_size = 0
    inputs: tuple[str, ...] = tuple(PROPRIOCEPTION) + ("reference_latent", "reference_xy_offset")

    def __init__(self, layout: ObservationLayout, hidden: int, layers: int, action_size: int,
                 init_std: float, min_std: float):
        super().__init__()
        self.latent_size = layout.sizes[layout.names.index("reference_latent")]
        for name, names in (("columns", self.inputs), ("proprio_columns", tuple(PROPRIOCEPTION)),
                            ("offset_columns", ("reference_xy_offset",))):
            self.register_buffer(name, torch.tensor(layout.columns(names)), persistent=False)
        self.head = GaussianHead(len(self.columns), hidden, layers, action_size, init_std,
                                 min_std)

    def forward(self, observations: Tensor, latent_noise: Tensor | None = None) -> PolicyOutput:
        """observations (..., layout.size); ``latent_noise`` unused."""
        return PolicyOutput(*self.head(observations.index_select(-1, self.columns)))

    def decode(self, observations: Tensor, latent: Tensor) -> PolicyOutput:
        """The action distribution with ``latent`` (..., d) in place of the observed one."""
        inputs = torch.cat([observations.index_select(-1, self.proprio_columns), latent,
                            observations.index_select(-1, self.offset_columns)], dim=-1)
        return PolicyOutput(*self.head(inputs))


class ComicPolicy(nn.Module):
    """CoMic-style baseline: z ~ q(z | proprioception, reference observations of the next
    frames) = N(mu, sigma) (reparameterised with ``latent_noise``; the mean without), then
    a Gaussian over actions given proprioception, z and the XY offset."""

    decoder_inputs: tuple[str, ...] = tuple(PROPRIOCEPTION) + ("reference_xy_offset",)

    def __init__(self, layout: ObservationLayout, reference_names: tuple[str, ...],
                 hidden: int, layers: int, action_size: int, init_std: float, min_std: float,
                 latent_size: int):
        super().__init__()
        self.latent_noise_size = latent_size
        self.latent_size = latent_size
        self.encoder_inputs = tuple(PROPRIOCEPTION) + tuple(reference_names)
        self.register_buffer("encoder_columns",
                             torch.tensor(layout.columns(self.encoder_inputs)),
                             persistent=False)
        self.register_buffer("decoder_columns",
                             torch.tensor(layout.columns(self.decoder_inputs)), persistent=False)
        self.encoder = D2RLMLP(len(self.encoder_columns), hidden, layers, 2 * latent_size)
        self.head = GaussianHead(len(self.decoder_columns) + latent_size, hidden, layers,
                                 action_size, init_std, min_std)

    def encode(self, observations: Tensor) -> tuple[Tensor, Tensor]:
        """Latent mean and std (..., d)."""
        out = self.encoder(observations.index_select(-1, self.encoder_columns))
        mean, raw_std = out[..., :self.latent_size], out[..., self.latent_size:]
        return mean, F.softplus(raw_std) + 1e-4

    def forward(self, observations: Tensor, latent_noise: Tensor | None = None) -> PolicyOutput:
        mean, std = self.encode(observations)
        latent = mean if latent_noise is None else mean + std * latent_noise
        out = self.decode(observations, latent)
        out.latent_kl = gaussian_kl(mean, std).sum(-1)
        return out

    def decode(self, observations: Tensor, latent: Tensor) -> PolicyOutput:
        inputs = torch.cat([observations.index_select(-1, self.decoder_columns), latent], -1)
        return PolicyOutput(*self.head(inputs))


class ValueNetwork(nn.Module):
    """D2RL MLP from the value observations (the whole layout) to one value per reward term."""

    def __init__(self, layout: ObservationLayout, hidden: int, layers: int, num_terms: int):
        super().__init__()
        self.mlp = D2RLMLP(layout.size, hidden, layers, num_terms)

    def forward(self, observations: Tensor) -> Tensor:
        """(..., num_terms)."""
        return self.mlp(observations)
