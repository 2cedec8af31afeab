"""Representation learning on the real CMU clip 01_01 (forward jumps, turn around), on CPU.

convert -> train the VAE on the first 80 % of the clip, validate on the last 20 %
(``--val-clips CMU_001_01:START-END``) -> encode -> train the prior on the same split -> sample
continuations of the clip from the start of the held-out part (their plausibility next to the
real held-out frames' as a reference). Prints the figures against the
targets (VAE <= 10 CPU-minutes, train MPJPE <= 5 cm, val MPJPE <= 10 cm; prior <= 5 CPU-minutes,
val NLL below both baselines) and saves the curves (each run's log.csv, and curves.png when
matplotlib is installed). Outputs go under --out (not committed).

    python examples/cmu_01_01.py [--out runs/cmu_01_01] [--overwrite] [--threads 1]

Needs /work/shared/data/cmu/01_01.amc and 01.asf (or $MOCAPKIT_SHARED_DATA/cmu/...); without
them it prints a message and exits 0.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import os
import shutil
import sys
import time
from pathlib import Path

import torch

SHARED_DATA = Path(os.environ.get("MOCAPKIT_SHARED_DATA",
                                  Path(__file__).resolve().parents[2] / "shared" / "data"))
CLIP_ID = "CMU_001_01"
TRAIN_FRACTION = 0.8


def timed(function, *args, **kwargs):
    """(result, CPU seconds of this process (all threads), wall seconds)."""
    cpu, wall = time.process_time(), time.perf_counter()
    result = function(*args, **kwargs)
    return result, time.process_time() - cpu, time.perf_counter() - wall


def read_log(path: Path) -> list[dict[str, float]]:
    with open(path, newline="") as handle:
        return [{k: float(v) for k, v in row.items() if v != ""} for row in csv.DictReader(handle)]


def plot_curves(vae_log: Path, prior_log: Path, prior_metrics: dict, path: Path) -> Path | None:
    """curves.png: VAE loss and validation MPJPE, prior NLL and its baselines (None without
    matplotlib)."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return None
    vae_rows, prior_rows = read_log(vae_log), read_log(prior_log)
    figure, (left, right) = plt.subplots(1, 2, figsize=(11, 4))
    left.plot([r["step"] for r in vae_rows], [r["d_jpos"] * 100 for r in vae_rows],
              label="train d_jpos (cm, windows)")
    val = [r for r in vae_rows if "val_mpjpe_cm" in r]
    left.plot([r["step"] for r in val], [r["val_mpjpe_cm"] for r in val], "o-",
              label="val MPJPE (cm, root frame)")
    left.set(xlabel="step", ylabel="cm", title="VAE", yscale="log")
    left.legend()
    right.plot([r["step"] for r in prior_rows], [r["nll"] for r in prior_rows],
               label="train NLL (sampled context)")
    val = [r for r in prior_rows if "val_nll_per_dim" in r]
    right.plot([r["step"] for r in val], [r["val_nll_per_dim"] for r in val], "o-",
               label="val NLL")
    for key, style in (("baseline_standard_normal_nll_per_dim", ":"),
                       ("baseline_fitted_gaussian_nll_per_dim", "--")):
        right.axhline(prior_metrics[key], linestyle=style, color="grey",
                      label=key.removeprefix("baseline_").removesuffix("_nll_per_dim"))
    right.set(xlabel="step", ylabel="nats / dim / frame", title="prior")
    right.legend()
    figure.tight_layout()
    figure.savefig(path, dpi=120)
    plt.close(figure)
    return path


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("runs/cmu_01_01"))
    parser.add_argument("--overwrite", action="store_true", help="delete --out first")
    parser.add_argument("--threads", type=int, default=1, help="torch intra-op threads")
    parser.add_argument("--vae-steps", type=int, default=2500)
    parser.add_argument("--vae-batch-size", type=int, default=16)
    parser.add_argument("--vae-lr", type=float, default=1e-3)
    parser.add_argument("--prior-steps", type=int, default=250,
                        help="the validation NLL is lowest at ~100-300 steps, then the prior "
                             "overfits the 611 training frames")
    parser.add_argument("--prior-batch-size", type=int, default=16)
    parser.add_argument("--seconds", type=float, default=4.0, help="sampled continuation")
    args = parser.parse_args(argv)

    amc, asf = SHARED_DATA / "cmu" / "01_01.amc", SHARED_DATA / "cmu" / "01.asf"
    if not (amc.is_file() and asf.is_file()):
        print(f"skipped: real data not available ({amc}, {asf})")
        return 0
    if args.out.exists() and any(args.out.iterdir()):
        if not args.overwrite:
            print(f"{args.out} exists: pass --overwrite to start again", file=sys.stderr)
            return 2
        shutil.rmtree(args.out)
    torch.set_num_threads(args.threads)

    from mocapkit.kinematics.plausibility import plausibility
    from mocapkit.pipelines.convert import ConvertConfig, run_convert
    from mocapkit.pipelines.representation import (
        SampleConfig,
        default_prior_config,
        encode_stage,
        sample_stage,
        train_prior_stage,
        train_vae_stage,
    )
    from mocapkit.shards.dataset import Dataset
    from mocapkit.train.config import VAETrainConfig

    out = args.out
    run_convert(ConvertConfig(sources=[str(amc)], out=str(out / "data")))
    frames = Dataset.open(out / "data").manifest.clip(CLIP_ID).frames
    split = int(TRAIN_FRACTION * frames)
    val_clips = f"{CLIP_ID}:{split}-{frames}"
    print(f"{CLIP_ID}: {frames} frames at 0.03 s; train 0-{split}, validate {split}-{frames}")

    vae_config = VAETrainConfig(steps=args.vae_steps, batch_size=args.vae_batch_size,
                                lr=args.vae_lr, val_clips=val_clips, device="cpu",
                                log_every=25, eval_every=250, checkpoint_every=1000)
    vae_metrics, vae_cpu, vae_wall = timed(train_vae_stage, out / "data", out / "vae",
                                           vae_config)
    encode_stage(out / "vae", None, out / "latents")
    prior_config = dataclasses.replace(
        default_prior_config(out / "latents"), steps=args.prior_steps,
        batch_size=args.prior_batch_size, val_clips=val_clips, device="cpu", log_every=10,
        eval_every=50, checkpoint_every=1000)
    prior_metrics, prior_cpu, prior_wall = timed(train_prior_stage, out / "latents",
                                                 out / "prior", prior_config)
    samples = sample_stage(SampleConfig(prior=str(out / "prior"), out=str(out / "samples"),
                                        context=f"{CLIP_ID}:{split}", seconds=args.seconds,
                                        num_samples=4))
    png = plot_curves(out / "vae" / "log.csv", out / "prior" / "log.csv", prior_metrics,
                      out / "curves.png")

    nll = prior_metrics["val_nll_per_dim"]
    checks = {
        "VAE CPU minutes <= 10": vae_cpu / 60 <= 10,
        "train_mpjpe_cm <= 5": vae_metrics["train_mpjpe_cm"] <= 5,
        "val_mpjpe_cm <= 10": vae_metrics["val_mpjpe_cm"] <= 10,
        "prior CPU minutes <= 5": prior_cpu / 60 <= 5,
        "val NLL < standard normal": nll < prior_metrics["baseline_standard_normal_nll_per_dim"],
        "val NLL < fitted Gaussian": nll < prior_metrics["baseline_fitted_gaussian_nll_per_dim"],
    }
    reports = [entry.report for entry in Dataset.open(samples).clips]
    held_out = Dataset.open(out / "data").read_clip(CLIP_ID, ["qpos"], full_precision=True)
    steps = reports[0]["continuation_frames"]
    real = plausibility(held_out.arrays["qpos"][split:split + steps], held_out.dt)
    figures = ("joint_limit_violation_fraction", "max_joint_limit_violation_deg",
               "foot_skate_cm_per_s", "ground_offset_cm", "max_penetration_cm")
    summary = {
        "vae": {"cpu_minutes": vae_cpu / 60, "wall_minutes": vae_wall / 60,
                **{k: vae_metrics[k] for k in ("train_mpjpe_cm", "val_mpjpe_cm",
                                               "val_root_orientation_error_deg",
                                               "val_joint_angle_error_deg")}},
        "prior": {"cpu_minutes": prior_cpu / 60, "wall_minutes": prior_wall / 60,
                  **{k: prior_metrics[k] for k in ("val_nll_per_dim",
                                                   "baseline_standard_normal_nll_per_dim",
                                                   "baseline_fitted_gaussian_nll_per_dim")}},
        "samples_mean": {k: sum(r[k] for r in reports) / len(reports) for k in figures},
        "real_held_out_frames": {k: real[k] for k in figures},
        "checks": checks,
        "curves": [str(out / "vae" / "log.csv"), str(out / "prior" / "log.csv")]
                  + ([str(png)] if png else []),
        "threads": args.threads,
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=1))
    print(json.dumps(summary, indent=1))
    for name, ok in checks.items():
        print(f"{'PASS' if ok else 'FAIL'}  {name}")
    return 0 if all(checks.values()) else 1


if __name__ == "__main__":
    sys.exit(main())
