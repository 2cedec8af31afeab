"""The VAE and prior on real CMU trials, validated on a trial neither model saw, on CPU.

convert CMU 01_01-01_05 -> `train vae --preset cpu` on 01_01-01_04 with 01_05 held out
(``--val-clips CMU_001_05``) -> encode -> train the prior on the same split -> its validation
NLL on 01_05 against the two baselines (a standard normal and a Gaussian fitted to the training
latents). Prints the figures against the targets (train MPJPE <= 5 cm, validation MPJPE
<= 10 cm, validation root orientation per 256-frame window <= 15 deg, prior below both
baselines, <= 15 wall-minutes in all), the path of curves.png and the time. Outputs go under
--out (not committed).

    python examples/cmu_multiclip.py [--out runs/cmu_multiclip] [--overwrite] [--threads 1]

Needs /work/shared/data/cmu/01_0{1..5}.amc and 01.asf (or $MOCAPKIT_SHARED_DATA/cmu/...);
without them it prints a message and exits 0.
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
TRAIN_TRIALS = ("01_01", "01_02", "01_03", "01_04")
VAL_TRIAL = "01_05"
VAL_CLIP_ID = "CMU_001_05"
WALL_MINUTES_TARGET = 15.0


def timed(function, *args, **kwargs):
    """(result, CPU seconds of this process (all threads), wall seconds)."""
    cpu, wall = time.process_time(), time.perf_counter()
    result = function(*args, **kwargs)
    return result, time.process_time() - cpu, time.perf_counter() - wall


def read_log(path: Path) -> list[dict[str, float]]:
    with open(path, newline="") as handle:
        return [{k: float(v) for k, v in row.items() if v != ""} for row in csv.DictReader(handle)]


def plot_curves(vae_log: Path, prior_log: Path, prior_metrics: dict, path: Path) -> Path | None:
    """curves.png: the VAE's train d_jpos, validation MPJPE and windowed root orientation; the
    prior's train / validation NLL and its baselines (None without matplotlib)."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return None
    vae_rows, prior_rows = read_log(vae_log), read_log(prior_log)
    figure, (left, middle, right) = plt.subplots(1, 3, figsize=(15, 4))
    left.plot([r["step"] for r in vae_rows], [r["d_jpos"] * 100 for r in vae_rows],
              label="train d_jpos (cm, world, windows)")
    val = [r for r in vae_rows if "val_mpjpe_cm" in r]
    left.plot([r["step"] for r in val], [r["val_mpjpe_cm"] for r in val], "o-",
              label=f"val MPJPE {VAL_TRIAL} (cm, root frame)")
    left.axhline(10.0, linestyle="--", color="grey", label="val target")
    left.set(xlabel="step", ylabel="cm", title="VAE", yscale="log")
    left.legend()
    key = "val_window_root_orientation_error_deg"
    middle.plot([r["step"] for r in val if key in r], [r[key] for r in val if key in r], "o-",
                label=f"val root orientation {VAL_TRIAL} (per 256 frames)")
    middle.axhline(15.0, linestyle="--", color="grey", label="target")
    middle.set(xlabel="step", ylabel="deg", title="VAE heading")
    middle.legend()
    right.plot([r["step"] for r in prior_rows], [r["nll"] for r in prior_rows],
               label="train NLL (sampled context)")
    val = [r for r in prior_rows if "val_nll_per_dim" in r]
    right.plot([r["step"] for r in val], [r["val_nll_per_dim"] for r in val], "o-",
               label=f"val NLL {VAL_TRIAL}")
    for name, style in (("baseline_standard_normal_nll_per_dim", ":"),
                        ("baseline_fitted_gaussian_nll_per_dim", "--")):
        right.axhline(prior_metrics[name], linestyle=style, color="grey",
                      label=name.removeprefix("baseline_").removesuffix("_nll_per_dim"))
    right.set(xlabel="step", ylabel="nats / dim / frame", title="prior")
    right.legend()
    figure.tight_layout()
    figure.savefig(path, dpi=120)
    plt.close(figure)
    return path


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("runs/cmu_multiclip"))
    parser.add_argument("--overwrite", action="store_true", help="delete --out first")
    parser.add_argument("--threads", type=int, default=1, help="torch intra-op threads")
    parser.add_argument("--vae-steps", type=int, default=None,
                        help="default: the cpu preset's")
    parser.add_argument("--prior-steps", type=int, default=200)
    parser.add_argument("--prior-batch-size", type=int, default=16)
    args = parser.parse_args(argv)

    cmu = SHARED_DATA / "cmu"
    sources = [cmu / f"{trial}.amc" for trial in (*TRAIN_TRIALS, VAL_TRIAL)]
    missing = [p for p in (*sources, cmu / "01.asf") if not p.is_file()]
    if missing:
        print(f"skipped: real data not available ({', '.join(map(str, missing))})")
        return 0
    if args.out.exists() and any(args.out.iterdir()):
        if not args.overwrite:
            print(f"{args.out} exists: pass --overwrite to start again", file=sys.stderr)
            return 2
        shutil.rmtree(args.out)
    torch.set_num_threads(args.threads)
    start = time.perf_counter()

    from mocapkit.pipelines.convert import ConvertConfig, run_convert
    from mocapkit.pipelines.representation import (
        default_prior_config,
        encode_stage,
        train_prior_stage,
        train_vae_stage,
    )
    from mocapkit.shards.dataset import Dataset
    from mocapkit.train.config import vae_preset

    out = args.out
    run_convert(ConvertConfig(sources=[str(p) for p in sources], out=str(out / "data")))
    manifest = Dataset.open(out / "data").manifest
    for entry in manifest.clips:
        side = "validate" if entry.id == VAL_CLIP_ID else "train"
        print(f"{entry.id}: {entry.frames} frames at {entry.dt} s ({side})")

    vae_config = vae_preset("cpu", steps=args.vae_steps, val_clips=VAL_CLIP_ID, device="cpu",
                            threads=args.threads, log_every=25, eval_every=500,
                            checkpoint_every=1000)
    vae_metrics, vae_cpu, vae_wall = timed(train_vae_stage, out / "data", out / "vae",
                                           vae_config)
    encode_stage(out / "vae", None, out / "latents")
    prior_config = dataclasses.replace(
        default_prior_config(out / "latents"), steps=args.prior_steps,
        batch_size=args.prior_batch_size, val_clips=VAL_CLIP_ID, device="cpu",
        threads=args.threads, log_every=10, eval_every=50, checkpoint_every=1000)
    prior_metrics, prior_cpu, prior_wall = timed(train_prior_stage, out / "latents",
                                                 out / "prior", prior_config)
    png = plot_curves(out / "vae" / "log.csv", out / "prior" / "log.csv", prior_metrics,
                      out / "curves.png")
    wall = time.perf_counter() - start

    nll = prior_metrics["val_nll_per_dim"]
    checks = {
        f"wall minutes <= {WALL_MINUTES_TARGET:g}": wall / 60 <= WALL_MINUTES_TARGET,
        "train_mpjpe_cm <= 5": vae_metrics["train_mpjpe_cm"] <= 5,
        "val_mpjpe_cm <= 10": vae_metrics["val_mpjpe_cm"] <= 10,
        "val_window_root_orientation_error_deg <= 15":
            vae_metrics["val_window_root_orientation_error_deg"] <= 15,
        "val NLL < standard normal": nll < prior_metrics["baseline_standard_normal_nll_per_dim"],
        "val NLL < fitted Gaussian": nll < prior_metrics["baseline_fitted_gaussian_nll_per_dim"],
    }
    summary = {
        "wall_minutes": wall / 60,
        "threads": args.threads,
        "load_average_1min_at_end": os.getloadavg()[0],
        "vae": {"preset": vae_config.preset, "steps": vae_config.steps,
                "cpu_minutes": vae_cpu / 60, "wall_minutes": vae_wall / 60,
                **{k: vae_metrics[k] for k in (
                    "train_mpjpe_cm", "val_mpjpe_cm", "val_window_root_orientation_error_deg",
                    "val_root_orientation_error_deg", "val_joint_angle_error_deg")}},
        "prior": {"steps": prior_config.steps, "cpu_minutes": prior_cpu / 60,
                  "wall_minutes": prior_wall / 60,
                  **{k: prior_metrics[k] for k in ("val_nll_per_dim",
                                                   "baseline_standard_normal_nll_per_dim",
                                                   "baseline_fitted_gaussian_nll_per_dim")}},
        "checks": checks,
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=1))
    print(json.dumps(summary, indent=1))
    for name, ok in checks.items():
        print(f"{'PASS' if ok else 'FAIL'}  {name}")
    print(f"curves: {png or '(matplotlib not installed) ' + str(out / 'vae' / 'log.csv')}")
    print(f"time: {wall / 60:.1f} wall-minutes ({args.threads} thread(s); VAE {vae_wall / 60:.1f}"
          f", prior {prior_wall / 60:.1f})")
    return 0 if all(checks.values()) else 1


if __name__ == "__main__":
    sys.exit(main())
