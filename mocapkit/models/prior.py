"""Causal Transformer latent prior with a tanh-transformed diagonal Gaussian-mixture head
(paper App. C.2; the offline-RL prior of C.6 is the same class with another `PriorConfig`).

Training windows hold S + 1 consecutive frames of VAE posteriors (pre-tanh ``mean``, ``std``).
Context inputs are samples ``tanh(mean + std * eps)`` of q(z|x) at frames 0..S-1; the target at
position t is the next frame's ``tanh(mean)`` (in (-1, 1)). The head predicts, per position, a
K-component diagonal Gaussian mixture over pre-tanh values, pushed through tanh, so
log-densities of targets include the tanh Jacobian. Loss per dimension:

    loss = nll - entropy_weight * H,  H = -sum_k pi_k E_{eps} log p(tanh(mu_k + sigma_k eps))

with one reparameterised sample per component (gradients reach means, scales and weights);
minimising the loss *increases* the entropy (the public code had the sign wrong and no
gradient). NLLs are in nats per latent dimension per frame.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor, nn
from torch.nn import functional as F

from mocapkit.checks import at_least, between, check_fields
from mocapkit.errors import UsageError
from mocapkit.models.losses import masked_mean

LOG_2PI = math.log(2.0 * math.pi)
TANH_EPS = 1e-6
"""Targets given in (-1, 1) are clamped to +-(1 - TANH_EPS) before atanh."""


@dataclass
class PriorConfig:
    """Architecture and loss of `LatentPrior` (defaults: the humanoid prior of the paper)."""

    latent_dim: int = 32
    d_model: int = 256
    num_layers: int = 4
    num_heads: int = 1
    num_components: int = 8
    seq_len: int = 64  # predictions per training window (and the longest context)
    mlp_ratio: int = 4
    dropout: float = 0.0
    entropy_weight: float = 0.2
    min_log_std: float = -7.0
    max_log_std: float = 2.0

    def __post_init__(self) -> None:
        check_fields(self, latent_dim=at_least(1), d_model=at_least(1), num_layers=at_least(1),
                     num_heads=at_least(1), num_components=at_least(1), seq_len=at_least(1),
                     mlp_ratio=at_least(1), dropout=between(0.0, 1.0),
                     entropy_weight=at_least(0.0))
        if self.d_model % self.num_heads:
            raise UsageError(f"PriorConfig.d_model = {self.d_model}: must be a multiple of "
                             f"num_heads = {self.num_heads}")


def offline_prior_config(latent_dim: int) -> PriorConfig:
    """The offline-RL prior of App. C.6: 2 layers x 256, 4 components, entropy 0.01."""
    return PriorConfig(latent_dim=latent_dim, num_layers=2, num_components=4,
                       entropy_weight=0.01)


def log_tanh_jacobian(u: Tensor) -> Tensor:
    """log(1 - tanh(u)^2) elementwise, stable for large |u|: 2 (log 2 - u - softplus(-2u))."""
    return 2.0 * (math.log(2.0) - u - F.softplus(-2.0 * u))


def safe_atanh(y: Tensor) -> Tensor:
    return torch.atanh(y.clamp(-1.0 + TANH_EPS, 1.0 - TANH_EPS))


def tanh_gaussian_log_prob(u: Tensor, mean: Tensor, std: Tensor) -> Tensor:
    """Elementwise log-density of y = tanh(u) when u ~ N(mean, std^2), given the pre-tanh u."""
    z = (u - mean) / std
    return -0.5 * (z.square() + LOG_2PI) - torch.log(std) - log_tanh_jacobian(u)


class TanhGaussianMixture:
    """A diagonal Gaussian mixture over R^D pushed through tanh, batched over leading dims.

    ``logits`` (..., K), ``means`` / ``log_stds`` (..., K, D) are pre-tanh parameters.
    """

    def __init__(self, logits: Tensor, means: Tensor, log_stds: Tensor):
        self.logits, self.means, self.log_stds = logits, means, log_stds

    def log_prob_pre_tanh(self, u: Tensor) -> Tensor:
        """(...,) log-density of y = tanh(u) for (..., D) pre-tanh u (tanh Jacobian included)."""
        return self._log_prob_pre_tanh(u, self.logits, self.means, self.log_stds)

    def log_prob(self, y: Tensor) -> Tensor:
        """(...,) log-density of (..., D) targets in (-1, 1)."""
        return self.log_prob_pre_tanh(safe_atanh(y))

    @staticmethod
    def _log_prob_pre_tanh(u: Tensor, logits: Tensor, means: Tensor, log_stds: Tensor) -> Tensor:
        z = (u[..., None, :] - means) / torch.exp(log_stds)
        normal = (-0.5 * (z.square() + LOG_2PI) - log_stds).sum(-1)  # (..., K)
        mixture = torch.logsumexp(F.log_softmax(logits, -1) + normal, dim=-1)
        return mixture - log_tanh_jacobian(u).sum(-1)

    def entropy_estimate(self) -> Tensor:
        """(...,) reparameterised estimate of the entropy of y (nats): one sample
        y_k = tanh(mu_k + sigma_k eps) per component, H ~ -sum_k pi_k log p(y_k)."""
        u = self.means + torch.exp(self.log_stds) * torch.randn_like(self.means)  # (..., K, D)
        log_p = self._log_prob_pre_tanh(u, self.logits[..., None, :], self.means[..., None, :, :],
                                        self.log_stds[..., None, :, :])  # (..., K samples)
        return -(torch.softmax(self.logits, -1) * log_p).sum(-1)

    def sample(self, temperature: float = 1.0, generator: torch.Generator | None = None,
               std_scale: float | None = None) -> Tensor:
        """(..., D) samples in (-1, 1). ``temperature`` divides the component logits and
        scales the standard deviations (``std_scale``, when given, scales them instead);
        0 takes the most likely component's mean."""
        if temperature == 0:
            component = self.logits.argmax(-1)
            noise = 0.0
        else:
            probs = torch.softmax(self.logits / temperature, -1)
            component = torch.multinomial(probs.reshape(-1, probs.shape[-1]), 1,
                                          generator=generator).reshape(probs.shape[:-1])
            scale = temperature if std_scale is None else std_scale
            noise = scale * torch.randn(self.means.shape[:-2] + self.means.shape[-1:],
                                              generator=generator, dtype=self.means.dtype,
                                              device=self.means.device)
        index = component[..., None, None].expand(component.shape + (1, self.means.shape[-1]))
        mean = self.means.gather(-2, index).squeeze(-2)
        std = torch.exp(self.log_stds.gather(-2, index).squeeze(-2))
        return torch.tanh(mean + std * noise)


class CausalSelfAttention(nn.Module):
    def __init__(self, config: PriorConfig):
        super().__init__()
        self.num_heads = config.num_heads
        self.qkv = nn.Linear(config.d_model, 3 * config.d_model)
        self.out = nn.Linear(config.d_model, config.d_model)
        self.dropout = config.dropout

    def forward(self, x: Tensor, cache: "KVCache | None" = None, layer: int = 0) -> Tensor:
        """Causal attention over (B, T, d) ``x``; with ``cache``, ``x`` is one new frame
        (T = 1) that attends to the cached keys and values of ``layer`` too, and its own are
        appended (an empty cache takes a whole causal context)."""
        b, t, d = x.shape
        q, k, v = (part.transpose(1, 2) for part in
                   self.qkv(x).view(b, t, 3, self.num_heads, d // self.num_heads).unbind(2))
        causal = True
        if cache is not None:
            if layer < len(cache.keys):
                if t != 1:
                    raise ValueError("a cached step takes one new frame")
                k = torch.cat((cache.keys[layer], k), dim=2)
                v = torch.cat((cache.values[layer], v), dim=2)
                cache.keys[layer], cache.values[layer] = k, v
                causal = False  # the one query attends to every key before it
            else:
                cache.keys.append(k)
                cache.values.append(v)
        y = F.scaled_dot_product_attention(q, k, v, is_causal=causal,
                                           dropout_p=self.dropout if self.training else 0.0)
        return self.out(y.transpose(1, 2).reshape(b, t, d))


@dataclass
class KVCache:
    """Per layer, the attention keys and values (B, heads, T, d_model / heads) of the T frames
    a `LatentPrior` has seen, at positions 0..T-1 (`LatentPrior.extend`)."""

    keys: list[Tensor]
    values: list[Tensor]

    @property
    def length(self) -> int:
        return self.keys[0].shape[2] if self.keys else 0


class Block(nn.Module):
    """Pre-LayerNorm Transformer block: x + attn(ln(x)), x + mlp(ln(x)) with a GELU MLP."""

    def __init__(self, config: PriorConfig):
        super().__init__()
        d = config.d_model
        self.ln1, self.ln2 = nn.LayerNorm(d), nn.LayerNorm(d)
        self.attn = CausalSelfAttention(config)
        self.mlp = nn.Sequential(nn.Linear(d, config.mlp_ratio * d), nn.GELU(),
                                 nn.Linear(config.mlp_ratio * d, d), nn.Dropout(config.dropout))

    def forward(self, x: Tensor, cache: KVCache | None = None, layer: int = 0) -> Tensor:
        x = x + self.attn(self.ln1(x), cache, layer)
        return x + self.mlp(self.ln2(x))


class LatentPrior(nn.Module):
    """p(z_{t+1} | z_{<=t}): a causal Transformer over (B, L <= seq_len, D) latents in (-1, 1)."""

    def __init__(self, config: PriorConfig = PriorConfig()):
        super().__init__()
        self.config = config
        d, k, dim = config.d_model, config.num_components, config.latent_dim
        self.embed = nn.Linear(dim, d)
        self.position = nn.Parameter(torch.zeros(config.seq_len, d))
        nn.init.normal_(self.position, std=0.02)
        self.blocks = nn.ModuleList(Block(config) for _ in range(config.num_layers))
        self.ln = nn.LayerNorm(d)
        self.head = nn.Linear(d, k * (1 + 2 * dim))

    def forward(self, context: Tensor) -> TanhGaussianMixture:
        """Mixture for the next latent at every position of (B, L, D) context in (-1, 1)."""
        return self.extend(context, None)

    def extend(self, frames: Tensor, cache: KVCache | None) -> TanhGaussianMixture:
        """`forward` of (B, L, D) ``frames`` that follow the frames held in ``cache`` (at
        positions ``cache.length`` on; one frame at a time once it holds any), whose keys
        and values are appended: the same mixtures as `forward` on the whole context."""
        start = 0 if cache is None else cache.length
        length = start + frames.shape[1]
        if length > self.config.seq_len:
            raise ValueError(f"context of {length} frames exceeds seq_len {self.config.seq_len}")
        x = self.embed(frames) + self.position[start:length]
        for layer, block in enumerate(self.blocks):
            x = block(x, cache, layer)
        out = self.head(self.ln(x))
        k, dim = self.config.num_components, self.config.latent_dim
        logits, means, log_stds = out.split((k, k * dim, k * dim), dim=-1)
        log_stds = log_stds.clamp(self.config.min_log_std, self.config.max_log_std)
        shape = out.shape[:-1] + (k, dim)
        return TanhGaussianMixture(logits, means.reshape(shape), log_stds.reshape(shape))

    def loss(self, batch: dict[str, Tensor]) -> dict[str, Tensor]:
        """Training loss of ``{"mean", "std": (B, S + 1, D) pre-tanh posteriors, "mask":
        (B, S + 1) bool (optional)}``: ``loss``, ``nll`` and ``entropy`` per dim (masked means
        over predicted frames)."""
        mean, std, mask = batch["mean"], batch["std"], batch.get("mask")
        context = torch.tanh(mean[:, :-1] + std[:, :-1] * torch.randn_like(std[:, :-1]))
        mixture = self(context)
        dim = self.config.latent_dim
        nll = -mixture.log_prob_pre_tanh(mean[:, 1:]) / dim
        entropy = mixture.entropy_estimate() / dim
        valid = None if mask is None else mask[:, 1:] & mask[:, :-1]
        result = {"nll": masked_mean(nll, valid), "entropy": masked_mean(entropy, valid)}
        result["loss"] = result["nll"] - self.config.entropy_weight * result["entropy"]
        return result

    @torch.no_grad()
    def nll_per_dim(self, mean: Tensor) -> Tensor:
        """(B, S) nats per dim of targets tanh(mean[:, 1:]) given the context tanh(mean[:, :-1])
        (posterior means, no sampling: the evaluation setting), at every position; callers drop
        padded frames."""
        mixture = self(torch.tanh(mean[:, :-1]))
        return -mixture.log_prob_pre_tanh(mean[:, 1:]) / self.config.latent_dim

    @torch.no_grad()
    def generate(self, context: Tensor, steps: int, temperature: float = 1.0,
                 generator: torch.Generator | None = None, std_scale: float | None = None,
                 cache: bool = False) -> Tensor:
        """Continue (B, L, D) context latents in (-1, 1) by ``steps`` frames sampled
        autoregressively (context window: the last ``seq_len`` frames) -> (B, steps, D).
        ``temperature`` and ``std_scale``: `TanhGaussianMixture.sample`.

        With ``cache`` each new frame attends to the cached keys and values of the frames
        before it instead of recomputing them (the same mixtures to float rounding; the planner
        uses it). Once the window is full it slides, and the positions being learned and
        absolute, every frame's keys change: each step past ``seq_len`` frames then recomputes
        the window. Without it (the default, which the high-level integrations' recorded
        figures were made with) every step recomputes the window."""
        window = self.config.seq_len
        frames, kv, out = context, None, []
        for _ in range(steps):
            if not cache or kv is None or frames.shape[1] > window:
                kv = KVCache([], []) if cache else None
                mixture = self.extend(frames[:, -window:], kv)
            else:
                mixture = self.extend(frames[:, -1:], kv)
            last = TanhGaussianMixture(mixture.logits[:, -1], mixture.means[:, -1],
                                       mixture.log_stds[:, -1])
            nxt = last.sample(temperature, generator, std_scale)[:, None]
            out.append(nxt)
            frames = torch.cat((frames, nxt), dim=1)
        return torch.cat(out, dim=1)


# ---------------------------------------------------------------------------------------------
# Baselines: per-dimension Gaussians in pre-tanh space, tanh-transformed like the prior

def fit_gaussian(latent_means: Tensor) -> tuple[Tensor, Tensor]:
    """Per-dimension mean and std (D,) of (N, D) pre-tanh training latents (std >= 1e-6)."""
    return latent_means.mean(0), latent_means.std(0, unbiased=False).clamp_min(1e-6)


def gaussian_baseline_nll_per_dim(targets_pre_tanh: Tensor, mean: Tensor | float = 0.0,
                                  std: Tensor | float = 1.0) -> Tensor:
    """(...,) nats per dim of y = tanh(u) for (..., D) pre-tanh u under u ~ N(mean, std^2)
    per dimension (defaults: the standard normal baseline)."""
    mean = torch.as_tensor(mean, dtype=targets_pre_tanh.dtype)
    std = torch.as_tensor(std, dtype=targets_pre_tanh.dtype)
    return -tanh_gaussian_log_prob(targets_pre_tanh, mean, std).mean(-1)
