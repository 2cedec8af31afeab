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

Then where a VAE step's time goes (`throughput.vae_step_parts`), ms per part at batch 128 x 256
frames, for the paper's loss and for `--preset cpu`'s (the FK terms on every 4th frame plus the
annealed feature MSE and heading terms at their step-0 weights; its hinge-offset augmentation, a
few elementwise operations, is left out), in the same run: data (a `MotionWindows` batch),
encoder/decoder forward, FK forward (both poses), loss forward, backward through the loss and
FK, backward through the encoder/decoder, Adam; and each setting's windows/s (``speedup``: cpu
over paper).

    python benchmarks/train.py [--threads N] [--json]
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import torch

from mocapkit.train.throughput import VAE_PARTS, measure, vae_step_parts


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


def step_parts(device: str, fetch_windows_per_s: float | None, batch_size: int = 128,
               window: int = 256) -> dict:
    """{"paper": parts, "cpu": parts, "speedup": cpu / paper windows/s} at batch x window."""
    from mocapkit.train.config import vae_preset

    out = {}
    for name in ("paper", "cpu"):
        parts = vae_step_parts(torch.device(device), vae_preset(name).model, batch_size, window)
        if fetch_windows_per_s:
            parts = {"data_ms": 1000 * batch_size / fetch_windows_per_s, **parts}
        out[name] = parts
    out["speedup"] = out["cpu"]["windows_per_s"] / out["paper"]["windows_per_s"]
    return out


def run(threads: int | None) -> dict:
    if threads:
        torch.set_num_threads(threads)
    cpu = measure("cpu")
    cpu["window_fetch_windows_per_s"] = window_fetch_rate()
    cpu["vae_step_parts"] = step_parts("cpu", cpu["window_fetch_windows_per_s"])
    cpu["vae_fk_cost_ratio"] = cpu["vae_conv_only_windows_per_s"] / cpu["vae_windows_per_s"]
    cpu["fetch_over_train_ratio"] = cpu["window_fetch_windows_per_s"] / cpu["vae_windows_per_s"]
    figures = {"device": "cpu", **cpu, "cuda": None}
    if torch.cuda.is_available():
        cuda = measure("cuda")
        cuda["vae_fk_cost_ratio"] = cuda["vae_conv_only_windows_per_s"] / cuda[
            "vae_windows_per_s"]
        cuda["vae_step_parts"] = step_parts("cuda", None)
        figures["cuda"] = {"device_name": torch.cuda.get_device_name(0), **cuda}
    return figures


def print_parts(label: str, parts: dict) -> None:
    print(f"\nVAE step parts on {label}, batch 128 x 256 frames (ms per step)")
    print(f"{'part':32s} {'paper loss':>12s} {'cpu preset':>12s}")
    for name in ("data_ms", *VAE_PARTS, "step_ms", "windows_per_s"):
        if name in parts["paper"]:
            print(f"{name:32s} {parts['paper'][name]:12.1f} {parts['cpu'][name]:12.1f}")
    print(f"{'speedup (cpu / paper)':32s} {'':12s} {parts['speedup']:12.2f}")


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
    print_parts(f"cpu ({figures['torch_threads']} threads)", figures["vae_step_parts"])
    if cuda:
        print_parts(cuda["device_name"], cuda["vae_step_parts"])


if __name__ == "__main__":
    main()
