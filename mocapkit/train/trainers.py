"""The VAE and prior trainers (`trainer.train` runs them; data in memory: torch Datasets and
tensors) and their loaders.

Dataset items (batched by `sampling.collate_items`; ``MotionWindows`` batches come as is):
  VAE windows:   {"vae_features": (window, 66) float32 normalized, "mask": (window,) bool}
                 (= `MotionWindows(path, ["vae_features"], window)` items)
  prior windows: {"mean": (seq_len + 1, D) float32 pre-tanh posterior means, "std": same shape,
                  "mask": (seq_len + 1,) bool} (`MotionWindows(..., normalize=False)` over a
                 latent dataset's ``mean`` / ``std``)

``VAETrainConfig.window`` is what the caller builds its windows with.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable, Sequence

import torch
from torch import Tensor, nn
from torch.utils.data import Dataset

from mocapkit.models.prior import LatentPrior, fit_gaussian, gaussian_baseline_nll_per_dim
from mocapkit.models.vae import MotionVAE, reconstruction_metrics
from mocapkit.train.config import PriorTrainConfig, TrainConfig, VAETrainConfig
from mocapkit.train.distributed import DistContext
from mocapkit.train.loop import LoopResult, Validate, train_loop
from mocapkit.train.run_dir import RunDir
from mocapkit.train.sampling import collate_items, dataset_batches
from mocapkit.train.trainer import TrainedRun, load_trained


# -- the VAE -------------------------------------------------------------------------------------
@dataclass
class VAEData:
    """What `fit_vae` learns from: training ``windows``, the features' normalization
    (``feature_mean``, ``feature_std``: (66,)), whole ``train_clips`` / ``val_clips`` ((T, 66)
    normalized features, for the metrics) and the ``provenance`` to record."""

    windows: Dataset
    feature_mean: Tensor
    feature_std: Tensor
    train_clips: Sequence[Tensor] = ()
    val_clips: Sequence[Tensor] = ()
    provenance: dict[str, str] = field(default_factory=dict)


def fit_vae(config: VAETrainConfig, data: VAEData, run: RunDir, ctx: DistContext
            ) -> dict[str, Any]:
    """Train the motion VAE; metrics ``train_mpjpe_cm`` / ``val_mpjpe_cm`` and the validation
    root-orientation (whole clip and per 256-frame window) and joint-angle errors, on whole clips
    encoded and decoded at once; validation passes log MPJPE and the windowed orientation."""
    logged = ("mpjpe_cm", "window_root_orientation_error_deg")
    validate = (lambda m: {k: v for k, v in reconstruction_metrics(m, data.val_clips).items()
                           if k in logged}) if data.val_clips else None
    model, result = _train_on_windows(
        lambda: MotionVAE(config.model, data.feature_mean, data.feature_std), data.windows,
        data.provenance, config, run, ctx, validate)
    if not ctx.is_main:
        return {}
    metrics = result.summary()
    if data.train_clips:
        metrics["train_mpjpe_cm"] = reconstruction_metrics(model, data.train_clips)["mpjpe_cm"]
    if data.val_clips:
        val = reconstruction_metrics(model, data.val_clips)
        metrics.update({f"val_{k}": v for k, v in val.items()})
    return metrics


def load_vae(run: str | Path, device: str | torch.device = "cpu") -> TrainedRun:
    return load_trained(run, VAETrainConfig, lambda config: MotionVAE(config.model), device)


# -- the prior -----------------------------------------------------------------------------------
@dataclass
class PriorData:
    """What `fit_prior` learns from: training ``windows``, optional ``val_windows``, the
    training latents' pre-tanh means (N, D) (for the fitted-Gaussian baseline) and the
    ``provenance`` to record."""

    windows: Dataset
    train_latent_means: Tensor
    val_windows: Dataset | None = None
    provenance: dict[str, str] = field(default_factory=dict)


def fit_prior(config: PriorTrainConfig, data: PriorData, run: RunDir, ctx: DistContext
              ) -> dict[str, Any]:
    """Train the latent prior; metrics ``val_nll_per_dim`` and, on the same validation windows
    and targets, the standard-normal and fitted-Gaussian baselines."""
    fitted = fit_gaussian(torch.as_tensor(data.train_latent_means, dtype=torch.float32))
    val_batches = ((lambda: _batches(data.val_windows, config.batch_size))
                   if data.val_windows else None)
    validate = (lambda m: {"nll_per_dim": prior_metrics(m, val_batches(), fitted)["nll_per_dim"]}
                ) if val_batches else None
    model, result = _train_on_windows(lambda: LatentPrior(config.model), data.windows,
                                      data.provenance, config, run, ctx, validate)
    if not ctx.is_main:
        return {}
    metrics = result.summary()
    if val_batches:
        model.eval()
        val = prior_metrics(model, val_batches(), fitted)
        metrics.update({"val_nll_per_dim": val["nll_per_dim"],
                        "baseline_standard_normal_nll_per_dim": val["standard_normal_nll_per_dim"],
                        "baseline_fitted_gaussian_nll_per_dim": val["fitted_gaussian_nll_per_dim"],
                        "val_frames": val["frames"]})
    return metrics


def load_prior(run: str | Path, device: str | torch.device = "cpu") -> TrainedRun:
    return load_trained(run, PriorTrainConfig, lambda config: LatentPrior(config.model), device)


def _train_on_windows(build_model: Callable[[], nn.Module], windows: Dataset,
                      provenance: dict[str, str], config: TrainConfig, run: RunDir,
                      ctx: DistContext, validate: Validate | None
                      ) -> tuple[nn.Module, LoopResult]:
    """What both trainers share: the model built from ``config.seed`` and trained on shuffled
    batches of ``windows`` (this rank's share)."""
    torch.manual_seed(config.seed)
    model = build_model()
    batches = dataset_batches(windows, config.batch_size, config.seed, ctx.rank,
                              ctx.world_size, config.num_workers)
    return model, train_loop(model, batches, config, run, ctx, provenance=provenance,
                             validate=validate)


def _batches(dataset: Dataset, batch_size: int) -> Iterable[dict[str, Tensor]]:
    """The dataset in order, in batches (validation)."""
    loader = torch.utils.data.DataLoader(dataset, batch_size=batch_size, shuffle=False,
                                         collate_fn=collate_items)
    return iter(loader)


@torch.no_grad()
def prior_metrics(prior: LatentPrior, batches: Iterable[dict[str, Tensor]],
                  fitted: tuple[Tensor, Tensor]) -> dict[str, float]:
    """NLL per dim (nats, of the tanh'd next-frame means, context = tanh'd means) of the prior,
    a standard-normal and a fitted per-dim Gaussian, all on the same valid targets."""
    device = next(prior.parameters()).device
    sums = {"nll_per_dim": 0.0, "standard_normal_nll_per_dim": 0.0,
            "fitted_gaussian_nll_per_dim": 0.0}
    frames = 0
    for batch in batches:
        mean = batch["mean"].to(device)
        mask = batch.get("mask")
        valid = (torch.ones(mean.shape[:2], dtype=torch.bool, device=device) if mask is None
                 else mask.to(device))
        valid = valid[:, 1:] & valid[:, :-1]
        targets = mean[:, 1:]
        per_frame = {
            "nll_per_dim": prior.nll_per_dim(mean),
            "standard_normal_nll_per_dim": gaussian_baseline_nll_per_dim(targets),
            "fitted_gaussian_nll_per_dim": gaussian_baseline_nll_per_dim(
                targets, fitted[0].to(device), fitted[1].to(device)),
        }
        for name, value in per_frame.items():
            sums[name] += value[valid].sum().item()
        frames += int(valid.sum())
    out = {name: value / max(frames, 1) for name, value in sums.items()}
    out["frames"] = frames
    return out
