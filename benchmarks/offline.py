"""Offline D4RL throughput, one run: Minari import and encoder + BC training steps.

Collects a random-policy AntMaze dataset (``--episodes`` x ``--steps``, real environment, real
Minari) under a temporary ``MINARI_DATASETS_PATH``, then measures, best of ``--repeats``:

  import           `mocapkit.offline.minari_io.import_minari` (read through Minari, write HDF5
                   shards + manifest statistics), steps/s
  read ceiling     Minari's own ``iterate_episodes`` over the same dataset, every array
                   touched, steps/s: it only reads, while import also writes shards and computes
                   statistics, so import / ceiling says how much of the reading rate is left
  bc               training steps/s of `mocapkit train bc` (AntMaze config, batch 256, the
                   shared loop) on the imported data, CPU (``--threads`` intra-op threads;
                   default torch's), and on CUDA when present (``bc_cuda_steps_per_s``)

    python benchmarks/offline.py [--episodes 5] [--steps 1000] [--bc-steps 100] [--json]
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np
import torch

from timing import best_rate

ENV_ID = "AntMaze_Medium_Diverse_GR-v4"
DATASET_ID = "bench/antmaze-random-v0"


def bc_rate(dataset_path: Path, device: str, steps: int, work: Path) -> float:
    """Training steps/s of `mocapkit train bc` (`mocapkit.pipelines.offline.train_bc_stage`: the
    AntMaze config, batch 256, the shared loop with its DataLoader batches, logging and
    checkpoints) on ``device``, from the loop's own log.csv rates; the first logged interval
    (warm-up) is left out."""
    from mocapkit.offline.models import bc_config
    from mocapkit.pipelines.offline import train_bc_stage

    interval = max(1, steps // 5)
    run = work / f"bc-{device}"
    config = bc_config("antmaze", steps=interval * 6, log_every=interval, device=device,
                       checkpoint_every=10 ** 9)
    train_bc_stage(config, dataset_path, run)
    with open(run / "log.csv", newline="") as handle:
        rates = [float(row["steps_per_s"]) for row in csv.DictReader(handle)][1:]
    return len(rates) * interval / sum(interval / rate for rate in rates)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--episodes", type=int, default=5)
    parser.add_argument("--steps", type=int, default=1000, help="steps per episode")
    parser.add_argument("--bc-steps", type=int, default=100)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--threads", type=int, default=None, help="torch intra-op threads")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
        os.environ["MOCAPKIT_THREADS"] = str(args.threads)  # the trainers' thread rule

    with tempfile.TemporaryDirectory() as tmp:
        os.environ["MINARI_DATASETS_PATH"] = str(Path(tmp) / "minari")
        import minari

        from mocapkit.offline.minari_io import collect, import_minari

        start = time.perf_counter()
        collect(ENV_ID, args.episodes, args.steps, DATASET_ID, seed=0)
        collect_s = time.perf_counter() - start
        total_steps = minari.load_dataset(DATASET_ID).total_steps
        figures: dict[str, float] = {"dataset_steps": total_steps,
                                     "collect_steps_per_s": total_steps / collect_s}
        outs = iter(Path(tmp) / f"imported-{i}" for i in range(args.repeats))

        def run_import() -> None:
            import_minari(DATASET_ID, next(outs))

        def run_minari() -> None:
            for episode in minari.load_dataset(DATASET_ID).iterate_episodes():
                for leaf in (*episode.observations.values(), episode.actions, episode.rewards,
                             episode.terminations, episode.truncations, *episode.infos.values()):
                    np.asarray(leaf).sum()

        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            figures["import_steps_per_s"] = best_rate(total_steps, run_import, args.repeats)
            figures["minari_iterate_steps_per_s"] = best_rate(total_steps, run_minari,
                                                              args.repeats)
        figures["import_ratio"] = figures["import_steps_per_s"] / figures[
            "minari_iterate_steps_per_s"]
        imported = Path(tmp) / "imported-0"
        figures["bc_steps_per_s"] = bc_rate(imported, "cpu", args.bc_steps, Path(tmp))
        figures["bc_threads"] = torch.get_num_threads()
        if torch.cuda.is_available():
            figures["bc_cuda_steps_per_s"] = bc_rate(imported, "cuda", args.bc_steps, Path(tmp))

    if args.json:
        print(json.dumps({k: round(v, 3) for k, v in figures.items()}))
        return
    print(f"{total_steps:,} steps of random-policy {ENV_ID} ({args.episodes} episodes); "
          f"BC batch 256, AntMaze config")
    print(f"{'measurement':40s} {'steps/s':>12s}")
    rows = [("collect (real env + Minari write)", "collect_steps_per_s"),
            ("import (Minari -> offline HDF5)", "import_steps_per_s"),
            ("read ceiling (Minari iterate_episodes)", "minari_iterate_steps_per_s"),
            (f"BC training, CPU ({figures['bc_threads']} threads)", "bc_steps_per_s"),
            ("BC training, CUDA", "bc_cuda_steps_per_s")]
    for label, key in rows:
        if key in figures:
            print(f"{label:40s} {figures[key]:12,.0f}")
    print(f"import / read ceiling: {figures['import_ratio']:.2f}x")


if __name__ == "__main__":
    main()
