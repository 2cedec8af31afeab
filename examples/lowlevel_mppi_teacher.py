"""How well the planning teacher (`mocapkit.rl.mppi`) tracks a clip in physics, with no learning.

Episodes on one clip of a motion dataset (e.g. a converted DeepMimic clip), one humanoid at a
time, from ``--starts`` frames, each up to ``--steps`` control steps (0.03 s). Prints and writes
OUT (JSON) per episode: control steps before a termination, the reward per step over the frames
played and over the full ``--steps`` (a fall counting the missing steps as 0), the MPJPE and the
seconds of compute per step.

    python examples/lowlevel_mppi_teacher.py runs/dm_data DM_humanoid3d_walk --starts 0 \\
        --steps 333 --out runs/mppi_walk.json
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

import numpy as np

from mocapkit.envs.references import REFERENCE_ARRAYS
from mocapkit.envs.tracking import TrackingEnv, TrackingEnvConfig
from mocapkit.rl.mppi import MPPIConfig, MPPITracker
from mocapkit.shards.dataset import Dataset


def episode(env: TrackingEnv, tracker: MPPITracker, start: int, steps: int) -> dict:
    env.reset_at(np.zeros(1, np.int64), np.array([start]))
    tracker.restart(np.zeros(1, np.int64))
    rewards, mpjpe, began = [], [], time.perf_counter()
    terminated = [False]
    for _ in range(steps):
        _, reward, terminated, truncated, info = env.step(tracker.act())
        rewards.append(float(reward[0]))
        mpjpe.append(float(info["mpjpe"][0]))
        if terminated[0] or truncated[0]:
            break
    return {"start": start, "steps": len(rewards), "terminated": bool(terminated[0]),
            "reward_per_step_played": float(np.mean(rewards)),
            "reward_per_step_full": float(np.sum(rewards) / steps),
            "mpjpe_m": float(np.mean(mpjpe)),
            "seconds_per_step": (time.perf_counter() - began) / len(rewards)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("dataset", type=Path)
    parser.add_argument("clip")
    parser.add_argument("--starts", default="0", help="comma-separated start frames")
    parser.add_argument("--steps", type=int, default=333)
    parser.add_argument("--candidates", type=int, default=MPPIConfig.candidates)
    parser.add_argument("--horizon", type=int, default=MPPIConfig.horizon)
    parser.add_argument("--sigma", type=float, default=MPPIConfig.sigma)
    parser.add_argument("--actuators", default=MPPIConfig.actuators, choices=("legs", "all"))
    parser.add_argument("--rollout-timestep", type=float, default=None,
                        help="s per physics step in the plans (default: the env's 0.005)")
    parser.add_argument("--control-weight", type=float, default=MPPIConfig.control_weight,
                        help="cost per mean squared control away from the reference-following ones")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args()
    clip = next(Dataset.open(args.dataset).iter_clips(REFERENCE_ARRAYS, clip_ids=[args.clip],
                                                      full_precision=True))
    env = TrackingEnv([clip], 1, TrackingEnvConfig(latent_dim=32), seed=args.seed)
    config = MPPIConfig(candidates=args.candidates, horizon=args.horizon, sigma=args.sigma,
                        actuators=args.actuators, rollout_timestep=args.rollout_timestep,
                        control_weight=args.control_weight)
    tracker = MPPITracker(env, config, seed=args.seed)
    results = []
    for start in map(int, args.starts.split(",")):
        results.append(episode(env, tracker, start, args.steps))
        print(json.dumps(results[-1]), flush=True)
    if args.out:
        args.out.write_text(json.dumps({"clip": args.clip, "config": dataclasses.asdict(config),
                                        "episodes": results}, indent=1))


if __name__ == "__main__":
    main()
