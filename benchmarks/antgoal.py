"""Throughput of the goal-reaching ant, one process, one torch thread (figures per CPU core):
the batched ant (`mocapkit.envs.ant.AntBatch`, N ants, random actions) against gymnasium's own
single environments measured in the same run (``AntMaze_UMaze-v4`` ``env.step`` and
``Ant-v4``), the same N ants through `mujoco.rollout` (one thread, states copied in and out
every control step), and end-to-end `train antgoal` training (PPO: unrolls, GAE, updates).

Usage: ``python benchmarks/antgoal.py [--envs 64] [--seconds 5] [--iterations 8] [--json]``.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import tempfile
import time
import warnings
from pathlib import Path

import mujoco
import mujoco.rollout
import numpy as np
import torch

from mocapkit.envs.ant import FRAME_SKIP, AntBatch
from mocapkit.offline.envs import make_env
from mocapkit.rl.antgoal import AntGoalTrainConfig, train_antgoal


def timed_steps(step, batch: int, seconds: float) -> float:
    """Control steps per second of ``step()`` (each advancing ``batch`` envs) over ~seconds."""
    count, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        step()
        count += batch
    return count / (time.perf_counter() - start)


def batched_sps(num_envs: int, seconds: float) -> float:
    ants = AntBatch(num_envs)
    ants.reset(np.arange(num_envs))
    rng = np.random.default_rng(0)
    return timed_steps(lambda: ants.step(rng.uniform(-1, 1, (num_envs, 8))), num_envs, seconds)


def rollout_sps(num_envs: int, seconds: float) -> float:
    ants = AntBatch(num_envs)
    ants.reset(np.arange(num_envs))
    model, spec = ants.model, mujoco.mjtState.mjSTATE_FULLPHYSICS
    state = np.empty((num_envs, mujoco.mj_stateSize(model, spec)))
    for env, data in enumerate(ants.datas):
        mujoco.mj_getState(model, data, state[env], spec)
    out = np.empty((num_envs, FRAME_SKIP, state.shape[1]))
    rng = np.random.default_rng(0)

    def step() -> None:
        controls = np.repeat(rng.uniform(-1, 1, (num_envs, 1, 8)), FRAME_SKIP, axis=1)
        mujoco.rollout.rollout(model, ants.datas[0], state, controls, state=out)
        state[:] = out[:, -1]
    return timed_steps(step, num_envs, seconds)


def gymnasium_sps(env_id: str, seconds: float) -> float:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        env = make_env(env_id) if env_id.startswith("AntMaze") else _gym_make(env_id)
    env.reset(seed=0)
    env.action_space.seed(0)
    sps = timed_steps(lambda: env.step(env.action_space.sample()), 1, seconds)
    env.close()
    return sps


def _gym_make(env_id: str):
    import gymnasium as gym

    return gym.make(env_id)


def training_sps(num_envs: int, iterations: int) -> dict[str, float]:
    """End-to-end samples/s of `train_antgoal` (no evaluation), and where an iteration's
    time goes, from its log (the first iteration left out)."""
    base = AntGoalTrainConfig(batch_size=num_envs, device="cpu", eval_goals=0)
    per = base.ppo.steps_per_iteration
    config = dataclasses.replace(base, steps=(iterations + 1) * per, log_every=per,
                                 checkpoint_every=(iterations + 1) * per,
                                 eval_every=(iterations + 1) * per)
    with tempfile.TemporaryDirectory() as workdir:
        train_antgoal(config, Path(workdir) / "run")
        with open(Path(workdir) / "run" / "log.csv", newline="") as handle:
            rows = list(csv.DictReader(handle))[1:]
    mean = {k: float(np.mean([float(r[k]) for r in rows]))
            for k in ("samples_per_s", "stepping_s", "inference_s", "update_s")}
    return {"samples_per_s": mean["samples_per_s"], "stepping_s": mean["stepping_s"],
            "inference_s": mean["inference_s"], "learning_s": mean["update_s"] * per,
            "samples_per_iteration": config.samples_per_iteration}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--envs", type=int, default=64, help="ants stepped together")
    parser.add_argument("--seconds", type=float, default=5.0, help="per env measurement")
    parser.add_argument("--iterations", type=int, default=8, help="timed PPO iterations")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    args = parser.parse_args()
    torch.set_num_threads(1)

    result = {
        "batched_sps": batched_sps(args.envs, args.seconds),
        "rollout_sps": rollout_sps(args.envs, args.seconds),
        "gymnasium_antmaze_sps": gymnasium_sps("AntMaze_UMaze-v4", args.seconds),
        "gymnasium_ant_v4_sps": gymnasium_sps("Ant-v4", args.seconds),
        "training": training_sps(args.envs, args.iterations),
        "num_envs": args.envs,
    }
    result["batched_vs_antmaze"] = result["batched_sps"] / result["gymnasium_antmaze_sps"]
    if args.json:
        print(json.dumps(result))
        return
    print(f"control steps (0.05 s) per second, one core, {args.envs} ants batched")
    print(f"{'what':<44}{'steps/s':>10}{'vs AntMaze':>12}")
    rows = [("gymnasium AntMaze_UMaze-v4 env.step (1 env)", result["gymnasium_antmaze_sps"]),
            ("gymnasium Ant-v4 env.step (1 env)", result["gymnasium_ant_v4_sps"]),
            (f"AntBatch serial loop ({args.envs} ants)", result["batched_sps"]),
            (f"mujoco.rollout, 1 thread ({args.envs} ants)", result["rollout_sps"]),
            ("train antgoal end to end (PPO)", result["training"]["samples_per_s"])]
    for name, sps in rows:
        print(f"{name:<44}{sps:>10.0f}{sps / result['gymnasium_antmaze_sps']:>11.2f}x")
    t = result["training"]
    print(f"per PPO iteration ({t['samples_per_iteration']} samples): stepping "
          f"{t['stepping_s']:.3f} s, inference {t['inference_s']:.3f} s, learning "
          f"{t['learning_s']:.3f} s")


if __name__ == "__main__":
    main()
