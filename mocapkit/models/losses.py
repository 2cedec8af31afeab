"""Loss helpers shared by the models: masked means, the diagonal-Gaussian KL, the inverse
softplus (for parameters kept positive as softplus(raw))."""

from __future__ import annotations

import math

import torch
from torch import Tensor


def masked_mean(values: Tensor, mask: Tensor | None) -> Tensor:
    """Mean of values over the entries where ``mask`` (same shape, bool) is True; all if None."""
    if mask is None:
        return values.mean()
    mask = mask.to(values.dtype)
    return (values * mask).sum() / mask.sum().clamp_min(1.0)


def gaussian_kl(mean: Tensor, std: Tensor) -> Tensor:
    """KL(N(mean, std^2) || N(0, 1)) elementwise, nats."""
    return 0.5 * (mean.square() + std.square() - 1.0) - torch.log(std)


def gaussian_log_prob(actions: Tensor, mean: Tensor, std: Tensor) -> Tensor:
    """log N(actions; mean, diag(std^2)) summed over the last axis (the RL policies')."""
    return (-0.5 * ((actions - mean) / std).square() - torch.log(std)
            - 0.5 * math.log(2.0 * math.pi)).sum(-1)


def inverse_softplus(value: float) -> float:
    """The raw parameter x with softplus(x) = ``value`` (> 0)."""
    return math.log(math.expm1(value))
