"""The VAE and prior trainers (data in memory: torch Datasets and tensors), and loading a
trained model back from its run directory.

Dataset items (batched by `sampling.collate_items`; ``MotionWindows`` batches come as is):
  VAE windows:   {"vae_features": (window, 66) float32 normalized, "mask": (window,) bool}
                 (= `MotionWindows(path, ["vae_features"], window)` items)
  prior windows: {"mean": (seq_len + 1, D) float32 pre-tanh posterior means, "std": same shape,
                  "mask": (seq_len + 1,) bool} (`MotionWindows(..., normalize=False)` over a
                 latent dataset's ``mean`` / ``std``)

``ctx`` defaults to `setup_distributed(config.device)` (joins torchrun's process group when there
is one); tearing the group down is the caller's job. ``VAETrainConfig.window`` is what the
caller builds its windows with.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterable, Sequence

import torch
from torch import Tensor, nn
from torch.utils.data import Dataset

from mocapkit.fileio import sha256_file
from mocapkit.models.prior import LatentPrior, fit_gaussian, gaussian_baseline_nll_per_dim
from mocapkit.models.vae import MotionVAE, reconstruction_metrics
from mocapkit.offline.models import OfflineBC  # also registers the ``bc`` config kind
from mocapkit.train.config import PriorTrainConfig, VAETrainConfig
from mocapkit.train.distributed import DistContext, setup_distributed
from mocapkit.train.loop import LoopResult, prepare_run, train_loop
from mocapkit.train.run_dir import RunDir, load_checkpoint
from mocapkit.train.sampling import collate_items, dataset_batches


def train_vae(config: VAETrainConfig, train_windows: Dataset, out: str | Path, *,
              feature_mean: Tensor, feature_std: Tensor,
              train_clips: Sequence[Tensor] = (), val_clips: Sequence[Tensor] = (),
              provenance: dict[str, str] | None = None, resume: bool = False,
              progress: bool = True, ctx: DistContext | None = None) -> dict[str, float]:
    """Train the motion VAE; RUN/metrics.json gets ``train_mpjpe_cm`` / ``val_mpjpe_cm`` and the
    validation root-orientation and joint-angle errors, on whole clips ((T, 66) normalized
    features) encoded and decoded at once. Returns the metrics (rank 0; {} elsewhere)."""
    validate = (lambda m: {"mpjpe_cm": reconstruction_metrics(m, val_clips)["mpjpe_cm"]}
                ) if val_clips else None
    model, result, run, ctx = _fit_on_windows(
        lambda: MotionVAE(config.model, feature_mean, feature_std), config, train_windows, out,
        resume=resume, ctx=ctx, provenance=provenance, validate=validate, progress=progress)
    if not ctx.is_main:
        return {}
    metrics = result.summary()
    if train_clips:
        metrics["train_mpjpe_cm"] = reconstruction_metrics(model, train_clips)["mpjpe_cm"]
    if val_clips:
        val = reconstruction_metrics(model, val_clips)
        metrics.update({f"val_{k}": v for k, v in val.items()})
    run.write_metrics(metrics)
    return metrics


def train_prior(config: PriorTrainConfig, train_windows: Dataset, out: str | Path, *,
                train_latent_means: Tensor, val_windows: Dataset | None = None,
                provenance: dict[str, str] | None = None, resume: bool = False,
                progress: bool = True, ctx: DistContext | None = None) -> dict[str, float]:
    """Train the latent prior; RUN/metrics.json gets ``val_nll_per_dim`` and, on the same
    validation windows and targets, the standard-normal and fitted-Gaussian baselines
    (fitted to ``train_latent_means`` (N, D), pre-tanh)."""
    fitted = fit_gaussian(torch.as_tensor(train_latent_means, dtype=torch.float32))
    val_batches = (lambda: _batches(val_windows, config.batch_size)) if val_windows else None
    validate = (lambda m: {"nll_per_dim": prior_metrics(m, val_batches(), fitted)["nll_per_dim"]}
                ) if val_batches else None
    model, result, run, ctx = _fit_on_windows(
        lambda: LatentPrior(config.model), config, train_windows, out,
        resume=resume, ctx=ctx, provenance=provenance, validate=validate, progress=progress)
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
    run.write_metrics(metrics)
    return metrics


def _fit_on_windows(build_model: Callable[[], nn.Module], config: VAETrainConfig | PriorTrainConfig,
                    train_windows: Dataset, out: str | Path, *, resume: bool,
                    ctx: DistContext | None, provenance: dict[str, str] | None,
                    validate: Callable[[nn.Module], dict[str, float]] | None, progress: bool
                    ) -> tuple[nn.Module, LoopResult, RunDir, DistContext]:
    """What both trainers share: check and prepare RUN, build the model from ``config.seed``,
    and train it on shuffled batches of ``train_windows`` (this rank's share)."""
    ctx = ctx or setup_distributed(config.device)
    run = RunDir(out)
    config = prepare_run(run, config, resume, ctx)
    torch.manual_seed(config.seed)
    model = build_model()
    batches = dataset_batches(train_windows, config.batch_size, config.seed, ctx.rank,
                              ctx.world_size, config.num_workers)
    result = train_loop(model, batches, config, run, ctx, provenance=provenance,
                        validate=validate, progress=progress)
    return model, result, run, ctx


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


# -- loading trained models ----------------------------------------------------------------------
MODEL_BUILDERS: dict[str, Callable[[Any], nn.Module]] = {
    "vae": lambda config: MotionVAE(config.model),
    "prior": lambda config: LatentPrior(config.model),
    "bc": lambda config: OfflineBC(config.model),
}
"""config ``kind`` -> a function building the (untrained) model from its config."""


@dataclass
class TrainedModel:
    model: nn.Module  # in eval mode
    config: Any
    provenance: dict[str, str]
    checkpoint: Path
    checkpoint_sha256: str

    @property
    def run(self) -> Path:
        """The run directory, absolute (``RUN`` of ``RUN/checkpoints/final.pt``)."""
        return Path(self.checkpoint).resolve().parent.parent


def load_trained(run: str | Path, map_location: str | torch.device = "cpu") -> TrainedModel:
    """The model of ``RUN/checkpoints/final.pt``, built from ``RUN/config.json``'s kind."""
    run_dir = RunDir(run)
    config = run_dir.read_config()
    path = run_dir.finished_checkpoint()
    state = load_checkpoint(path, map_location)
    model = MODEL_BUILDERS[type(config).kind](config)
    model.load_state_dict(state["model"])
    model.to(map_location).eval()
    return TrainedModel(model, config, dict(state.get("provenance", {})), path,
                        sha256_file(path))
