"""`mocapkit train vae` and `mocapkit train prior` (other trainers add their commands to `app`).

Each command builds its typed config (paper defaults, a resumed run's config.json, then the
flags given), trains through `pipelines.representation`, and prints RUN/metrics.json. Under
``torchrun --nproc-per-node N -m mocapkit.cli.app train ...`` every process is one
data-parallel rank (gloo on CPU, nccl on CUDA); rank 0 writes the run.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Callable

import typer
from rich.table import Table

from mocapkit.cli.common import command, console
from mocapkit.errors import UsageError

app = typer.Typer(
    help=("Train the models: the motion VAE, the latent prior, the low-level tracking policy "
          "and the offline encoder + BC policy. Runs are directories: config.json, "
          "checkpoints/, log.csv, metrics.json; --resume RUN continues one exactly.\n\n"
          "Example: mocapkit train vae --data data/v2020 --out runs/vae"),
    no_args_is_help=True,
    context_settings={"help_option_names": ["-h", "--help"]},
)

# Options every trainer takes (defaults None: unset flags keep the config's value).
OUT = typer.Option(None, "--out", "-o", help="New run directory (must not exist or be empty).")
RESUME = typer.Option(None, "--resume", help="RUN: continue that run exactly from its latest "
                      "checkpoint; its config.json gives every setting (--steps may extend it).")
STEPS = typer.Option(None, "--steps", min=1, help="Optimiser steps in total.")
BATCH_SIZE = typer.Option(None, "--batch-size", min=1, help="Windows per step and process.")
LR = typer.Option(None, "--lr", min=0.0, help="Adam learning rate (after the linear warm-up).")
SEED = typer.Option(None, "--seed", help="Seed of initialization, batches and noise (default 0; "
                    "--resume keeps the run's).")
DEVICE = typer.Option("auto", "--device", help="auto (CUDA when available), cpu or cuda.")
VAL_CLIPS = typer.Option(None, "--val-clips", help="Validation frames: comma-separated ID or "
                         "ID:START-END (0-based, END exclusive); default a deterministic 10 % "
                         "(whole clips when there are >= 10, else each clip's last 10 %).")
WARMUP = typer.Option(None, "--warmup-steps", min=0, help="Linear learning-rate warm-up steps.")
CHECKPOINT_EVERY = typer.Option(None, "--checkpoint-every", min=1,
                                help="Steps between checkpoints (final.pt is always written).")
EVAL_EVERY = typer.Option(None, "--eval-every", min=0, help="Steps between validation passes "
                          "logged to log.csv (0: at the end only).")
LOG_EVERY = typer.Option(None, "--log-every", min=1, help="Steps between log.csv rows.")
WORKERS = typer.Option(None, "--loader-workers", min=0, help="DataLoader worker processes "
                       "(default 0: batches are made in the training process).")
KEEP_CHECKPOINTS = typer.Option(None, "--keep-checkpoints", min=0, help="Step checkpoints kept "
                                "besides final.pt (default 2; the newest are kept).")
THREADS = typer.Option(None, "--threads", min=0, help="torch threads per process (0: by the "
                       "work's size and the CPUs other processes keep busy; see README).")


def resolve_run(out: Path | None, resume: Path | None) -> tuple[Path, bool]:
    """The run directory and whether it is resumed (``--resume RUN`` alone, or with the same
    ``--out``)."""
    if resume is None:
        if out is None:
            raise UsageError("--out is required (or --resume RUN to continue a run)")
        return out, False
    if out is not None and out.resolve() != resume.resolve():
        raise UsageError("--out and --resume name different runs: --resume RUN continues RUN "
                         "in place")
    return resume, True


def run_trainer(stage: Callable[..., dict[str, Any]], run: Path, device: str) -> dict[str, Any]:
    """Join torchrun's process group (if any), run ``stage(ctx)``, print the metrics on rank 0
    and tear the group down."""
    from mocapkit.train.distributed import setup_distributed, teardown_distributed

    ctx = setup_distributed(device)
    try:
        metrics = stage(ctx)
    except BaseException:
        teardown_distributed(completed=False)
        raise
    teardown_distributed()
    if ctx.is_main:
        print_metrics(run, metrics)
    return metrics


def print_metrics(run: Path, metrics: dict[str, Any]) -> None:
    table = Table(title=f"{run}/metrics.json", show_header=False)
    table.add_column("metric")
    table.add_column("value", justify="right")
    for name, value in metrics.items():
        table.add_row(name, f"{value:.4g}" if isinstance(value, float) else str(value))
    console.print(table)


@app.command("vae")
@command(writes=True, reads=True)
def vae(
    data: Path = typer.Option(None, "--data", help="Motion dataset (from `mocapkit convert`)."),
    out: Path = OUT, resume: Path = RESUME, steps: int = STEPS, batch_size: int = BATCH_SIZE,
    lr: float = LR, seed: int = SEED, device: str = DEVICE, val_clips: str = VAL_CLIPS,
    window: int = typer.Option(None, "--window", min=1, help="Frames per training window "
                               "(paper: 256)."),
    latent_dim: int = typer.Option(None, "--latent-dim", min=1, help="Latent size (paper: 32)."),
    channels: int = typer.Option(None, "--channels", min=1, help="Convolution channels "
                                 "(paper: 64)."),
    res_blocks: int = typer.Option(None, "--res-blocks", min=0, help="Residual blocks per "
                                   "encoder / decoder (paper: 4)."),
    kl_weight: float = typer.Option(None, "--kl-weight", min=0.0, help="KL weight beta "
                                    "(paper: 0.2)."),
    preset: str = typer.Option(None, "--preset", help="Defaults to start from: paper (App. "
                               "C.1, the default) or cpu (a few-minute CPU budget; see README); "
                               "flags given override them."),
    lr_schedule: str = typer.Option(None, "--lr-schedule", help="After the warm-up: constant "
                                    "or cosine (down to --lr-final-fraction x --lr)."),
    lr_final_fraction: float = typer.Option(None, "--lr-final-fraction", min=0.0, max=1.0,
                                            help="cosine: the last step's lr over --lr."),
    loss_frame_stride: int = typer.Option(None, "--loss-frame-stride", min=1, help="FK loss on "
                                          "every k-th window frame, random phase (paper: 1)."),
    feature_loss_weight: float = typer.Option(None, "--feature-loss-weight", min=0.0,
                                              help="Auxiliary normalized-feature MSE weight at "
                                              "step 0 (paper: 0)."),
    feature_loss_steps: int = typer.Option(None, "--feature-loss-steps", min=0, help="Steps "
                                           "over which it is annealed linearly to 0."),
    heading_loss_weight: float = typer.Option(None, "--heading-loss-weight", min=0.0,
                                              help="Auxiliary integrated-heading error weight "
                                              "(per rad; paper: 0)."),
    heading_loss_steps: int = typer.Option(None, "--heading-loss-steps", min=0, help="Steps "
                                           "over which it is annealed to 0 (0: constant)."),
    joint_offset_std: float = typer.Option(None, "--joint-offset-std", min=0.0, help="Each "
                                           "training window's hinges offset by one normal draw "
                                           "of this std in units of each hinge's std "
                                           "(augmentation; paper: 0)."),
    warmup_steps: int = WARMUP, checkpoint_every: int = CHECKPOINT_EVERY,
    eval_every: int = EVAL_EVERY, log_every: int = LOG_EVERY, workers: int = WORKERS,
    keep_checkpoints: int = KEEP_CHECKPOINTS, threads: int = THREADS,
) -> None:
    """Train the convolutional motion VAE (forward-kinematics loss) on a V2020 dataset.

    Trains on the frames outside --val-clips; metrics.json gets train_mpjpe_cm, val_mpjpe_cm,
    val_root_orientation_error_deg (whole clips), val_window_root_orientation_error_deg (per
    256-frame window) and val_joint_angle_error_deg (whole clips encoded and decoded at once).
    --preset paper (the default) is the paper's App. C.1 (window 256, batch 128, Adam 3e-4,
    100k steps); --preset cpu fits a few minutes of motion on a CPU in minutes.

    Example: mocapkit train vae --data data/v2020 --out runs/vae --preset cpu
    """
    from mocapkit.pipelines.representation import train_vae_stage
    from mocapkit.train.config import VAETrainConfig, replace_config, vae_preset
    from mocapkit.train.run_dir import RunDir

    run, resumed = resolve_run(out, resume)
    if resumed:
        base = RunDir(run).read_config(VAETrainConfig)
        if preset is not None and preset != base.preset:
            raise UsageError(f"--preset {preset}: {run} was started from --preset "
                             f"{base.preset} (--resume keeps the run's settings)")
    else:
        base = vae_preset(preset or "paper")
    config = replace_config(
        base, steps=steps, batch_size=batch_size, lr=lr, seed=seed, device=device,
        val_clips=val_clips, window=window, warmup_steps=warmup_steps, lr_schedule=lr_schedule,
        lr_final_fraction=lr_final_fraction, checkpoint_every=checkpoint_every,
        eval_every=eval_every, log_every=log_every, num_workers=workers,
        keep_checkpoints=keep_checkpoints, threads=threads,
        **{"model.latent_dim": latent_dim, "model.kl_weight": kl_weight,
           "model.channels": channels, "model.num_res_blocks": res_blocks,
           "model.loss_frame_stride": loss_frame_stride,
           "model.feature_loss_weight": feature_loss_weight,
           "model.feature_loss_steps": feature_loss_steps,
           "model.heading_loss_weight": heading_loss_weight,
           "model.heading_loss_steps": heading_loss_steps,
           "model.joint_offset_std": joint_offset_std})
    run_trainer(lambda ctx: train_vae_stage(data, run, config, resume=resumed, ctx=ctx), run,
                config.device)


@app.command("prior")
@command(writes=True, reads=True)
def prior(
    latents: Path = typer.Option(None, "--latents", help="Latent dataset (from `mocapkit "
                                 "encode`)."),
    out: Path = OUT, resume: Path = RESUME, steps: int = STEPS, batch_size: int = BATCH_SIZE,
    lr: float = LR, seed: int = SEED, device: str = DEVICE, val_clips: str = VAL_CLIPS,
    seq_len: int = typer.Option(None, "--seq-len", min=1, help="Context length (paper: 64)."),
    layers: int = typer.Option(None, "--layers", min=1, help="Transformer blocks."),
    d_model: int = typer.Option(None, "--d-model", min=1, help="Transformer width."),
    components: int = typer.Option(None, "--components", min=1, help="Mixture components."),
    entropy_weight: float = typer.Option(None, "--entropy-weight", min=0.0,
                                         help="Entropy bonus weight."),
    warmup_steps: int = WARMUP, checkpoint_every: int = CHECKPOINT_EVERY,
    eval_every: int = EVAL_EVERY, log_every: int = LOG_EVERY, workers: int = WORKERS,
    keep_checkpoints: int = KEEP_CHECKPOINTS, threads: int = THREADS,
) -> None:
    """Train the causal Transformer mixture prior on an encoded-latent dataset.

    Context latents are sampled from q(z|x), targets are tanh(mean). Defaults depend on the
    encoder: VAE latents get the paper's humanoid prior (4 blocks x 256, 8 components, entropy
    0.2, seq 64, batch 32), offline (bc) latents the offline one (2 blocks, 4 components,
    entropy 0.01). metrics.json gets val_nll_per_dim and, on the same validation targets,
    baseline_standard_normal_nll_per_dim and baseline_fitted_gaussian_nll_per_dim (nats per
    latent dimension per frame).

    Example: mocapkit train prior --latents data/latents --out runs/prior --steps 500
    """
    from mocapkit.pipelines.representation import default_prior_config, train_prior_stage
    from mocapkit.train.config import PriorTrainConfig, replace_config
    from mocapkit.train.run_dir import RunDir

    run, resumed = resolve_run(out, resume)
    if resumed:
        base = RunDir(run).read_config(PriorTrainConfig)
    elif latents is None:
        raise UsageError("--latents is required (or --resume RUN to continue a run)")
    else:
        base = default_prior_config(latents)
    config = replace_config(
        base, steps=steps, batch_size=batch_size, lr=lr, seed=seed, device=device,
        val_clips=val_clips, warmup_steps=warmup_steps, checkpoint_every=checkpoint_every,
        eval_every=eval_every, log_every=log_every, num_workers=workers,
        keep_checkpoints=keep_checkpoints, threads=threads,
        **{"model.seq_len": seq_len, "model.num_layers": layers, "model.d_model": d_model,
           "model.num_components": components, "model.entropy_weight": entropy_weight})
    run_trainer(lambda ctx: train_prior_stage(latents, run, config, resume=resumed, ctx=ctx),
                run, config.device)
