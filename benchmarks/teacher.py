"""Seconds per label of the planning teacher (`mocapkit.rl.mppi`), the cost of DAgger's labels.

On a standing clip (`sources.synthetic.standing_clip`) with ``--humanoids`` humanoids, each
configuration plans ``--steps`` control steps (the environment stepping with the plans); the
figure is the best of ``--rounds`` windows (the least disturbed on a shared machine):

  0.005 s plans, 1 process    the teacher as the fourth round measured it
  0.01 s plans, 1 process     ``rollout_timestep=0.01``: half the physics per plan
  0.01 s plans, 2 processes   the same, planned in two worker processes (``processes=2``)

Ratios are against the first row, measured in the same run. Run it on an idle machine: the
second process needs a core of its own. Usage: ``python benchmarks/teacher.py [--candidates
64] [--horizon 30] [--humanoids 8] [--steps 3] [--json]``.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from mocapkit.envs.tracking import TrackingEnv, TrackingEnvConfig
from mocapkit.rl.mppi import MPPIConfig, MPPITracker
from mocapkit.sources.synthetic import standing_clip

SETTINGS = (("0.005 s plans, 1 process", None, 1), ("0.01 s plans, 1 process", 0.01, 1),
            ("0.01 s plans, 2 processes", 0.01, 2))


def seconds_per_label(args: argparse.Namespace, rollout_timestep: float | None,
                      processes: int) -> float:
    env = TrackingEnv([standing_clip(400)], args.humanoids,
                      TrackingEnvConfig(latent_dim=4, init_at_clip_start=True), seed=0)
    env.reset()
    config = MPPIConfig(candidates=args.candidates, horizon=args.horizon,
                        rollout_timestep=rollout_timestep)
    teacher = MPPITracker(env, config, seed=0, processes=processes)
    try:
        teacher.act()  # starts the worker processes
        best = np.inf
        for _ in range(args.rounds):
            began = time.perf_counter()
            for _ in range(args.steps):
                env.step(teacher.act())
            best = min(best, (time.perf_counter() - began) / (args.steps * args.humanoids))
        return best
    finally:
        teacher.close()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--candidates", type=int, default=64)
    parser.add_argument("--horizon", type=int, default=30)
    parser.add_argument("--humanoids", type=int, default=8)
    parser.add_argument("--steps", type=int, default=3, help="control steps per window")
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    rows = {name: seconds_per_label(args, timestep, processes)
            for name, timestep, processes in SETTINGS}
    baseline = rows[SETTINGS[0][0]]
    if args.json:
        print(json.dumps({"seconds_per_label": rows,
                          "speedup": {name: baseline / value for name, value in rows.items()}},
                         indent=1))
        return
    print(f"{'teacher':<28} {'s per label':>12} {'vs first':>9}")
    for name, value in rows.items():
        print(f"{name:<28} {value:>12.3f} {baseline / value:>8.2f}x")


if __name__ == "__main__":
    main()
