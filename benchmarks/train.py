"""Training throughput of the VAE and the prior at paper sizes, CPU and (when present) CUDA.

Full optimiser steps (loss, backward, Adam) on random inputs, median of a few after a warm-up
(`mocapkit.train.throughput`):

  vae_windows_per_s            batch 128 x 256 frames, conv VAE + FK loss
  vae_conv_only_windows_per_s  the same network with a plain MSE loss (baseline: convolutions)
  fk_forward_backward_ms       the FK layer alone on 128 x 256 frames, forward + backward
  prior_windows_per_s          batch 32 x 65 frames, 4 x 256 Transformer, 8-component head
  window_fetch_windows_per_s   `MotionWindows` batches of 128 x 256 frames from a synthetic
                               dataset through `dataset_batches` (CPU only: the data side)

Ratios in the same run: ``vae_fk_cost_ratio`` = conv-only rate / full rate (how much the FK loss
slows a step), ``fetch_over_train_ratio`` = fetch rate / VAE training rate (> 1: data loading is
not the bottleneck).

    python benchmarks/train.py [--threads N] [--json]
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import torch

from mocapkit.train.throughput import measure


def window_fetch_rate(batch_size: int = 128, window: int = 256, batches: int = 10) -> float:
    """Windows/s gathered by `dataset_batches` over a 3-clip synthetic dataset (in RAM)."""
    from mocapkit.data.windows import MotionWindows
    from mocapkit.kinematics.motion_arrays import MOTION_ARRAYS
    from mocapkit.shards.writer import DatasetWriter
    from mocapkit.sources.synthetic import synthetic_clip
    from mocapkit.train.sampling import dataset_batches

    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp) / "data"
        with DatasetWriter(root, "motion", MOTION_ARRAYS, formats=("h5",)) as writer:
            for i in range(3):
                writer.add(synthetic_clip(f"SYN_{i}", 600, seed=i))
        windows = MotionWindows(root, ["vae_features"], window)
        source = dataset_batches(windows, batch_size, seed=0)
        next(source(0, 1))  # decode the dataset into RAM once
        start = time.perf_counter()
        for _ in source(1, 1 + batches):
            pass
        return batch_size * batches / (time.perf_counter() - start)


def run(threads: int | None) -> dict:
    if threads:
        torch.set_num_threads(threads)
    cpu = measure("cpu")
    cpu["window_fetch_windows_per_s"] = window_fetch_rate()
    cpu["vae_fk_cost_ratio"] = cpu["vae_conv_only_windows_per_s"] / cpu["vae_windows_per_s"]
    cpu["fetch_over_train_ratio"] = cpu["window_fetch_windows_per_s"] / cpu["vae_windows_per_s"]
    figures = {"device": "cpu", **cpu, "cuda": None}
    if torch.cuda.is_available():
        cuda = measure("cuda")
        cuda["vae_fk_cost_ratio"] = cuda["vae_conv_only_windows_per_s"] / cuda[
            "vae_windows_per_s"]
        figures["cuda"] = {"device_name": torch.cuda.get_device_name(0), **cuda}
    return figures


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=None,
                        help="torch intra-op threads on CPU (default: torch's)")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    args = parser.parse_args(argv)
    figures = run(args.threads)
    if args.json:
        print(json.dumps(figures))
        return
    cuda = figures["cuda"] or {}
    print(f"{'figure':32s} {'cpu':>12s} {'cuda':>12s}")
    for name, value in figures.items():
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            other = cuda.get(name)
            cells = ["-" if v is None else f"{v:.2f}" if isinstance(v, float) else str(v)
                     for v in (value, other)]
            print(f"{name:32s} {cells[0]:>12s} {cells[1]:>12s}")
    if cuda:
        print(f"cuda device: {cuda['device_name']}")


if __name__ == "__main__":
    main()
