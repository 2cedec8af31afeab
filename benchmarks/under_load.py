"""The quickstart's VAE training alone and beside a second copy of itself (the thread rule).

Each run is a real `mocapkit train vae` process with the quickstart's VAE settings (batch 16,
windows of 256 frames, the paper's model) on the bundled CMU clip; its rate is the median of
log.csv's ``steps_per_s`` after the first rows.

  alone_steps_per_s       one process, today's thread rule (threads by load, governor)
  loaded_steps_per_s      two such processes started together: the mean of the two
  old_alone_steps_per_s   one process with the old setting forced: 2 threads, libgomp's
                          default spinning (GOMP_SPINCOUNT 300,000)
  old_loaded_steps_per_s  two old-setting processes started together

Targets: loaded >= alone / 2.5 and alone >= 0.9 x old_alone. Run it on an otherwise idle
machine: other load makes "alone" a loaded case.

    python benchmarks/under_load.py [--steps 150] [--json]
"""

from __future__ import annotations

import argparse
import csv
import gzip
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

QUICKSTART_VAE = ("--batch-size", "16", "--lr", "1e-3", "--val-clips", "CMU_001_01:267-334",
                  "--log-every", "10", "--checkpoint-every", "100000", "--device", "cpu")
OLD_SETTING = {"GOMP_SPINCOUNT": "300000", "OMP_WAIT_POLICY": ""}


def prepare(root: Path) -> Path:
    """The bundled clip converted (h5 only) under ``root``."""
    from mocapkit.sources.cmu import bundled_clip

    amc, asf = bundled_clip()
    (root / "01_01.amc").write_bytes(gzip.decompress(amc.read_bytes()))
    (root / "01.asf").write_bytes(gzip.decompress(asf.read_bytes()))
    subprocess.run([sys.executable, "-m", "mocapkit.cli.app", "convert", str(root / "01_01.amc"),
                    "--out", str(root / "data"), "--format", "h5"], check=True,
                   capture_output=True)
    return root / "data"


def train_rates(data: Path, root: Path, copies: int, steps: int, old: bool) -> list[float]:
    """Steps/s of ``copies`` `train vae` processes started together."""
    env = {k: v for k, v in os.environ.items()
           if k not in ("MOCAPKIT_THREADS", "OMP_NUM_THREADS", "GOMP_SPINCOUNT",
                        "OMP_WAIT_POLICY")}
    extra: tuple[str, ...] = ()
    if old:
        env.update({k: v for k, v in OLD_SETTING.items() if v})
        extra = ("--threads", "2")
    runs = [Path(tempfile.mkdtemp(dir=root)) / "run" for _ in range(copies)]
    processes = [subprocess.Popen(
        [sys.executable, "-m", "mocapkit.cli.app", "train", "vae", "--data", str(data),
         "--out", str(run), "--steps", str(steps), *QUICKSTART_VAE, *extra],
        env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        for run in runs]
    for process in processes:
        _, err = process.communicate()
        if process.returncode:
            raise RuntimeError(err)
    return [_median_rate(run / "log.csv") for run in runs]


def _median_rate(log: Path) -> float:
    with open(log, newline="") as handle:
        rows = list(csv.DictReader(handle))
    return statistics.median(float(r["steps_per_s"]) for r in rows[1:])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=150)
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        data = prepare(root)
        old_alone = train_rates(data, root, 1, args.steps, old=True)[0]
        alone = train_rates(data, root, 1, args.steps, old=False)[0]
        loaded = statistics.mean(train_rates(data, root, 2, args.steps, old=False))
        old_loaded = statistics.mean(train_rates(data, root, 2, args.steps, old=True))
    result = {"alone_steps_per_s": round(alone, 3), "loaded_steps_per_s": round(loaded, 3),
              "old_alone_steps_per_s": round(old_alone, 3),
              "old_loaded_steps_per_s": round(old_loaded, 3),
              "loaded_over_alone": round(loaded / alone, 3),
              "alone_over_old_alone": round(alone / old_alone, 3),
              "old_loaded_over_old_alone": round(old_loaded / old_alone, 3),
              "cpus": len(os.sched_getaffinity(0))}
    if args.json:
        print(json.dumps(result))
        return
    print(f"{'setting':34s} {'alone':>8s} {'2 copies':>9s} {'ratio':>7s}")
    print(f"{'thread rule (today)':34s} {alone:8.2f} {loaded:9.2f} {loaded / alone:7.2f}")
    print(f"{'old: 2 threads, default spinning':34s} {old_alone:8.2f} {old_loaded:9.2f} "
          f"{old_loaded / old_alone:7.2f}")
    print(f"targets: loaded / alone {loaded / alone:.2f} >= 0.40; alone / old alone "
          f"{alone / old_alone:.2f} >= 0.90")


if __name__ == "__main__":
    main()
