"""Learning check of the low-level policy on CPU (11 minutes on a 2-core machine; under 15):
V-MPO on short segments of the real CMU clip 01_01 must clearly beat the zero-action policy from
the segment starts.

Steps, all through mocapkit's own commands and stages:
  1. ``mocapkit convert`` 01_01.amc (+ 01.asf) into a motion dataset;
  2. cut it into segments of ``--segment-frames`` frames (a new motion dataset, one clip per
     segment);
  3. ``mocapkit train vae`` (tiny: ``--vae-steps``) and ``mocapkit encode`` on the segments;
  4. ``mocapkit train lowlevel`` (4 x 256 networks, 16 environments, the target policy
     refreshed every ``--target-update-period`` updates) with an evaluation from every
     segment's first frame every ``--eval-every`` updates;
  5. the learning curve (log.csv's evaluation columns, with the zero-action figures) as
     ``curve.csv`` and ``curve.png`` in ``--out``.

Usage: ``python examples/lowlevel_learning_check.py --out runs/lowlevel_check``
(needs /work/shared/data/cmu or ``--cmu DIR`` with 01_01.amc and 01.asf; matplotlib for the
PNG).
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import shlex
import shutil
import subprocess
import sys
import time
from pathlib import Path

from mocapkit.kinematics.motion_arrays import MOTION_ARRAYS
from mocapkit.shards.dataset import Dataset
from mocapkit.shards.writer import DatasetWriter

DEFAULT_CMU = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "cmu"


def mocapkit(*args: str) -> None:
    """Run a mocapkit command in a subprocess (as a user would); raise if it fails."""
    command = [sys.executable, "-m", "mocapkit.cli.app", *args]
    print("$ mocapkit " + " ".join(args), flush=True)
    subprocess.run(command, check=True)


def write_segments(source: Path, out: Path, frames: int) -> int:
    """Cut every clip of a motion dataset into consecutive ``frames``-frame clips."""
    dataset = Dataset.open(source)
    count = 0
    with DatasetWriter(out, "motion", MOTION_ARRAYS, formats=("h5",),
                       config={"segments_of": str(source), "segment_frames": frames}) as writer:
        for clip in dataset.iter_clips(full_precision=True):
            for start in range(0, clip.num_frames - frames + 1, frames):
                arrays = {name: value[start:start + frames] for name, value in clip.arrays.items()}
                writer.add(dataclasses.replace(clip, clip_id=f"{clip.clip_id}_{start:04d}",
                                               arrays=arrays))
                count += 1
    return count


def write_curve(run: Path, out: Path) -> list[dict[str, float]]:
    """curve.csv (+ .png): evaluation rows of log.csv and the zero-action reference."""
    metrics = json.loads((run / "metrics.json").read_text())
    with open(run / "log.csv", newline="") as handle:
        rows = [r for r in csv.DictReader(handle) if r.get("val_reward_per_step")]
    per_update = metrics["env_samples"] // metrics["steps"]
    curve = [{"update": int(r["step"]), "env_samples": int(r["step"]) * per_update,
              "eval_reward_per_step": float(r["val_reward_per_step"]),
              "eval_episode_length": float(r["val_episode_length"]),
              "zero_action_reward_per_step": metrics["zero_action_reward_per_step"],
              "zero_action_episode_length": metrics["zero_action_episode_length"]}
             for r in rows]
    with open(out / "curve.csv", "w", newline="") as handle:
        writer = csv.DictWriter(handle, list(curve[0]))
        writer.writeheader()
        writer.writerows(curve)
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        print("matplotlib is not installed: no curve.png (pip install matplotlib)")
        return curve
    samples = [row["env_samples"] / 1e3 for row in curve]
    figure, axes = plt.subplots(1, 2, figsize=(10, 4))
    for axis, key, label in ((axes[0], "reward_per_step", "reward per step"),
                             (axes[1], "episode_length", "episode length (control steps)")):
        axis.plot(samples, [row[f"eval_{key}"] for row in curve], marker="o", label="V-MPO")
        axis.axhline(metrics[f"zero_action_{key}"], color="gray", linestyle="--",
                     label="zero action")
        axis.set_xlabel("environment samples (thousands)")
        axis.set_ylabel(label)
        axis.legend()
    figure.suptitle("low-level policy on CMU 01_01 segments, from segment starts")
    figure.tight_layout()
    figure.savefig(out / "curve.png", dpi=120)
    return curve


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, required=True, help="new output directory")
    parser.add_argument("--cmu", type=Path, default=DEFAULT_CMU, help="folder with 01_01.amc")
    parser.add_argument("--segment-frames", type=int, default=48)
    parser.add_argument("--vae-steps", type=int, default=150)
    parser.add_argument("--steps", type=int, default=1200, help="V-MPO updates")
    parser.add_argument("--target-update-period", type=int, default=10,
                        help="updates between target-policy refreshes (paper scale: 100)")
    parser.add_argument("--envs", type=int, default=16)
    parser.add_argument("--eval-every", type=int, default=100)
    parser.add_argument("--extra", default="", help="more `train lowlevel` flags, one string")
    args = parser.parse_args()

    out = args.out
    out.mkdir(parents=True, exist_ok=False)
    source = out / "cmu_src"
    source.mkdir()
    for name in ("01_01.amc", "01.asf"):
        shutil.copy(args.cmu / name, source / name)
    start = time.perf_counter()
    mocapkit("convert", str(source), "--out", str(out / "cmu"), "--format", "h5")
    segments = write_segments(out / "cmu", out / "segments", args.segment_frames)
    print(f"{segments} segments of {args.segment_frames} frames")
    mocapkit("train", "vae", "--data", str(out / "segments"), "--out", str(out / "vae"),
             "--steps", str(args.vae_steps), "--batch-size", "16", "--window", "64",
             "--device", "cpu", "--val-clips", Dataset.open(out / "segments").clip_ids[-1])
    mocapkit("encode", "--model", str(out / "vae"), "--out", str(out / "latents"),
             "--format", "h5")
    prepared = time.perf_counter()
    mocapkit("train", "lowlevel", "--data", str(out / "segments"), "--latents",
             str(out / "latents"), "--out", str(out / "lowlevel"), "--steps", str(args.steps),
             "--envs", str(args.envs), "--hidden", "256", "--layers", "4", "--device", "cpu",
             "--eval-every", str(args.eval_every), "--log-every", "10",
             "--target-update-period", str(args.target_update_period), *shlex.split(args.extra))
    finished = time.perf_counter()
    curve = write_curve(out / "lowlevel", out)
    metrics = json.loads((out / "lowlevel" / "metrics.json").read_text())
    summary = {
        "eval_reward_per_step": metrics["eval_reward_per_step"],
        "eval_episode_length": metrics["eval_episode_length"],
        "zero_action_reward_per_step": metrics["zero_action_reward_per_step"],
        "zero_action_episode_length": metrics["zero_action_episode_length"],
        "best_eval_reward_per_step": max(r["eval_reward_per_step"] for r in curve),
        "env_samples": metrics["env_samples"],
        "preparation_s": round(prepared - start, 1), "training_s": round(finished - prepared, 1),
        "curve_csv": str(out / "curve.csv"), "curve_png": str(out / "curve.png"),
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    print(json.dumps(summary, indent=2))
    passed = (metrics["eval_reward_per_step"] > 1.2 * metrics["zero_action_reward_per_step"]
              and metrics["eval_episode_length"] > 1.5 * metrics["zero_action_episode_length"])
    print("PASS" if passed else "FAIL: not clearly above the zero-action policy")
    sys.exit(0 if passed else 1)


if __name__ == "__main__":
    main()
