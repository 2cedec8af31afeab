"""The jointly trained encoder + behaviour-cloning policy of the offline experiments (C.6).

The encoder q(z | s_{t+1..t+5}) maps the next F = 5 observations (the ``observation`` field
only, normalized with the dataset statistics, flattened) and their mask (which of them are real:
past an episode's end its last observation is repeated) to a diagonal Gaussian latent (8-d
AntMaze, 10-d Kitchen) through a 2 x 256 MLP. Runs made before the mask was an input
(``future_mask`` false in their config) load and encode as they did. The policy pi(s, tanh z)
is a 4 x 256 ReLU MLP over the current observation (Kitchen: the current and last 3, stacked)
and the squashed latent, with D2RL skip connections (every hidden layer after the first also
sees the input); it outputs the action. As for the motion VAE, latents live in tanh space:
``encode`` returns the pre-tanh posterior, the policy (and the prior, and ``mocapkit encode``'s
``latent``) sees tanh(z).

Loss per batch (documented choice; the paper gives no more detail): ``loss = bc + kl_weight *
kl`` with ``bc`` = mean over the batch of ||pi(s, tanh z) - a||^2 (summed over action
dimensions; z ~ q by reparameterisation, noise from torch's global generator, which the shared
`train_loop` reseeds every step) and ``kl`` = mean over the batch of KL(q || N(0, I)) summed
over latent dimensions; kl_weight 1e-3.

`BCTrainConfig` (kind ``bc``) is a `TrainConfig` for the shared loop; `AntMazeBCConfig` and
`KitchenBCConfig` hold the paper's per-environment defaults (0.2M steps, batch 256, Adam 3e-4).
"""

from __future__ import annotations

import typing
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from mocapkit.checks import at_least, check_fields, one_of
from mocapkit.errors import UsageError
from mocapkit.models.losses import gaussian_kl
from mocapkit.models.mlp import D2RLMLP
from mocapkit.normalization import OBSERVATION_STD_FLOOR, floored_std
from mocapkit.offline.steps import ACTION_FEATURE, OBSERVATION_FEATURE
from mocapkit.shards.dataset import Dataset
from mocapkit.train.config import NORMALIZATIONS, TrainConfig, replace_config

_LOG_STD_RANGE = (-10.0, 2.0)
BC_ENVS = ("antmaze", "kitchen")


@dataclass
class BCModelConfig:
    """Architecture and loss of `OfflineBC`; the dims come from the dataset
    (`resolve_bc_config`)."""

    observation_dim: int = 0
    action_dim: int = 0
    latent_dim: int = 8
    history: int = 1  # observations stacked as the policy input (current + history - 1 past)
    future: int = 5  # observations after the current one the encoder sees
    hidden: int = 256
    layers: int = 4
    encoder_hidden: int = 256
    encoder_layers: int = 2
    kl_weight: float = 1e-3
    future_mask: bool = True  # the encoder also sees which future observations are real

    LEGACY_DEFAULTS: typing.ClassVar[dict[str, Any]] = {"future_mask": False}
    """Values of settings that config.json files written before them lack."""

    def __post_init__(self) -> None:
        check_fields(self, observation_dim=at_least(0), action_dim=at_least(0),
                     latent_dim=at_least(1), history=at_least(1), future=at_least(1),
                     hidden=at_least(1), layers=at_least(1), encoder_hidden=at_least(1),
                     encoder_layers=at_least(1), kl_weight=at_least(0.0))


@dataclass
class BCTrainConfig(TrainConfig):
    """`train bc` (App. C.6): 0.2M steps, batch 256, Adam 3e-4 (no warm-up)."""

    env: str = "antmaze"
    steps: int = 200_000
    batch_size: int = 256
    lr: float = 3e-4
    warmup_steps: int = 0
    normalization: str = "train-split"  # observation statistics of: train-split | dataset
    data: str | None = None  # the offline dataset trained on (absolute path; set by `train_bc`)
    model: BCModelConfig = field(default_factory=BCModelConfig)

    kind: typing.ClassVar[str] = "bc"
    LEGACY_DEFAULTS: typing.ClassVar[dict[str, Any]] = {"normalization": "dataset"}

    def __post_init__(self) -> None:
        super().__post_init__()
        check_fields(self, env=one_of(*BC_ENVS), normalization=one_of(*NORMALIZATIONS))


@dataclass
class AntMazeBCConfig(BCTrainConfig):
    """AntMaze: 8-d latent, the current observation as the policy input."""

    env: str = "antmaze"
    model: BCModelConfig = field(default_factory=lambda: BCModelConfig(latent_dim=8, history=1))


@dataclass
class KitchenBCConfig(BCTrainConfig):
    """Kitchen: 10-d latent, the current and last 3 observations as the policy input."""

    env: str = "kitchen"
    model: BCModelConfig = field(default_factory=lambda: BCModelConfig(latent_dim=10,
                                                                       history=4))


BC_CONFIGS: dict[str, type[BCTrainConfig]] = {"antmaze": AntMazeBCConfig,
                                              "kitchen": KitchenBCConfig}


def bc_config(env: str, **overrides) -> BCTrainConfig:
    """The defaults for ``env`` (``antmaze`` | ``kitchen``) with ``overrides`` (None values
    ignored; nested as ``"model.latent_dim"``)."""
    if env not in BC_CONFIGS:
        raise UsageError(f"--env must be one of {tuple(BC_CONFIGS)}, not {env!r}")
    return replace_config(BC_CONFIGS[env](), **overrides)


def resolve_bc_config(config: BCTrainConfig, dataset: Dataset) -> BCTrainConfig:
    """``config`` with ``model.observation_dim`` / ``action_dim`` from an ``offline`` dataset."""
    observation = dataset.manifest.feature(OBSERVATION_FEATURE)
    action = dataset.manifest.feature(ACTION_FEATURE)
    if len(observation.shape) != 1 or len(action.shape) != 1:
        raise UsageError(f"BC needs vector {OBSERVATION_FEATURE} and {ACTION_FEATURE} "
                         f"features, got {observation.shape} and {action.shape}")
    return replace(config, model=replace(config.model, observation_dim=observation.shape[0],
                                         action_dim=action.shape[0]))


class OfflineBC(nn.Module):
    """Encoder q(z | next F observations) and policy pi(a | last H observations, tanh z).

    Takes raw observations (float32, (..., D)) and normalizes them with the buffers
    ``observation_mean`` / ``observation_std`` (dataset statistics, in the state dict), so a
    checkpoint carries its normalization. No dropout or batch norm: train and eval mode agree.
    """

    def __init__(self, config: BCModelConfig):
        super().__init__()
        if config.observation_dim < 1 or config.action_dim < 1:
            raise ValueError("BCModelConfig needs observation_dim and action_dim (see "
                             "resolve_bc_config)")
        self.config = config
        dim = config.observation_dim
        self.register_buffer("observation_mean", torch.zeros(dim))
        self.register_buffer("observation_std", torch.ones(dim))
        mask_inputs = config.future if config.future_mask else 0
        self.encoder = D2RLMLP(config.future * dim + mask_inputs, config.encoder_hidden,
                               config.encoder_layers, 2 * config.latent_dim, activation="relu",
                               input_norm=False)
        self.policy = D2RLMLP(config.history * dim + config.latent_dim, config.hidden,
                              config.layers, config.action_dim, activation="relu",
                              input_norm=False)

    def set_normalization(self, mean: np.ndarray, std: np.ndarray) -> None:
        """Observation mean and std (D,); std is floored at `OBSERVATION_STD_FLOOR`."""
        self.observation_mean.copy_(torch.as_tensor(mean, dtype=torch.float32))
        self.observation_std.copy_(torch.as_tensor(floored_std(std, OBSERVATION_STD_FLOOR),
                                                   dtype=torch.float32))

    def _normalize(self, observations: Tensor) -> Tensor:
        return (observations - self.observation_mean) / self.observation_std

    def encode(self, future_observations: Tensor, future_mask: Tensor | None = None
               ) -> tuple[Tensor, Tensor]:
        """(B, F, D) raw next observations and their (B, F) bool mask (None: all real) ->
        posterior (mean, std), each (B, latent_dim), pre-tanh. Deterministic; the latent of a
        step is tanh(mean)."""
        flat = self._normalize(future_observations).flatten(-2)
        if self.config.future_mask:
            if future_mask is None:
                future_mask = torch.ones(flat.shape[:-1] + (self.config.future,),
                                         dtype=torch.bool, device=flat.device)
            flat = torch.cat([flat, future_mask.to(flat.dtype)], -1)
        mean, log_std = self.encoder(flat).chunk(2, -1)
        return mean, log_std.clamp(*_LOG_STD_RANGE).exp()

    def act(self, observation_stack: Tensor, latent: Tensor) -> Tensor:
        """(B, H, D) raw observations (oldest first, current last) and (B, Z) latents in tanh
        space (-1, 1) -> (B, A) actions."""
        flat = self._normalize(observation_stack).flatten(-2)
        return self.policy(torch.cat([flat, latent], -1))

    def loss(self, batch: dict[str, Tensor]) -> dict[str, Tensor]:
        """Terms on an `OfflineSteps` batch: ``loss`` (to minimise), ``bc``, ``kl`` and
        ``action_error`` (mean ||pi(s, tanh z) - a||, detached)."""
        mean, std = self.encode(batch["future"], batch["future_mask"])
        z = mean + std * torch.randn_like(std)
        error = self.act(batch["history"], torch.tanh(z)) - batch["actions"]
        bc = error.square().sum(-1).mean()
        kl = gaussian_kl(mean, std).sum(-1).mean()
        return {"loss": bc + self.config.kl_weight * kl, "bc": bc, "kl": kl,
                "action_error": error.detach().norm(dim=-1).mean()}


def build_bc_model(config: BCTrainConfig, dataset: Dataset, train_steps=None) -> OfflineBC:
    """An `OfflineBC` for ``dataset`` (dims resolved from it), normalized with the observation
    statistics of ``train_steps`` (an `OfflineSteps`: the training split, when
    ``config.normalization`` is ``train-split``) or of the whole dataset, initialized from
    ``config.seed`` (global RNG untouched)."""
    config = resolve_bc_config(config, dataset)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(config.seed)
        model = OfflineBC(config.model)
    if config.normalization == "train-split" and train_steps is not None:
        mean, std = train_steps.observation_statistics()
    else:
        stats = dataset.stats(OBSERVATION_FEATURE)
        mean, std = stats.mean, stats.std
    model.set_normalization(mean, std)
    return model


@torch.no_grad()
def action_errors(model: OfflineBC, steps, batch_size: int = 4096) -> dict[str, float]:
    """Over ``steps`` (an `OfflineSteps`, e.g. the validation split): ``action_error`` = mean
    ||pi(s, tanh(mean)) - a|| with the encoder's mean, and ``action_error_zero`` = mean ||a||
    (the error of predicting zeros). The shared loop's ``validate`` prefixes ``val_``."""
    device = next(model.parameters()).device
    error_sum = zero_sum = 0.0
    for first in range(0, len(steps), batch_size):
        batch = steps.batch(np.arange(first, min(first + batch_size, len(steps))))
        batch = {k: v.to(device) for k, v in batch.items()}
        mean, _ = model.encode(batch["future"], batch["future_mask"])
        error = model.act(batch["history"], torch.tanh(mean)) - batch["actions"]
        error_sum += float(error.norm(dim=-1).sum())
        zero_sum += float(batch["actions"].norm(dim=-1).sum())
    count = max(len(steps), 1)
    return {"action_error": error_sum / count, "action_error_zero": zero_sum / count}
