"""AntMaze dataset generation throughput, one run: `mocapkit d4rl generate antmaze` against the
raw environment step rate.

Measures, best of ``--repeats``, interleaved (the machine is shared, so each figure is the best
of its own repeats and the baseline is measured between the generations):

  single env     the baseline: ``env.step`` of one AntMaze v4 environment (the medium maze,
                 D4RL settings) in a plain loop with pre-drawn uniform actions, steps/s
  parallel envs  E processes each stepping its own environment that way at the same time, no
                 coordination: the aggregate steps/s the machine gives E environments right
                 now (on a shared machine it can be far below E x single env)
  generate       `mocapkit.offline.generate.generate` with ``--envs`` E environments: the
                 waypoint planner, a policy (``--policy linear``: a fixed linear map of the
                 observation and the waypoint vector, so everything but a network's inference
                 is measured; ``random``: uniform actions, no planner), noise, recording and
                 writing the Minari dataset, samples/s from the first step to the last
                 episode written
                 (``generate_total_s`` also counts starting the workers and finishing the
                 dataset)

The target is ``ratio`` = generate / (E x single env) >= 0.7 (E up to the idle cores);
``ratio_to_parallel`` = generate / parallel envs shows the lock-step's own cost.

    python benchmarks/generate.py [--envs 2] [--samples 20000] [--policy linear|random]
                                  [--repeats 3] [--json]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np

MAZE = "medium"


class LinearPolicy:
    """A fixed linear map of [observation, goal vector] squashed by tanh (no network)."""

    def __init__(self):
        self.weights = np.random.default_rng(0).normal(0, 0.1, (29, 8)).astype(np.float32)

    def act(self, observation, goal_vector, deterministic=True):
        return np.tanh(np.concatenate([observation, goal_vector], axis=1) @ self.weights)


def single_env_rate(steps: int) -> float:
    """Steps/s of one environment's ``env.step`` with uniform actions (no recording)."""
    from mocapkit.offline.envs import make_env
    from mocapkit.offline.maze import builtin_maze

    maze = builtin_maze(MAZE, "diverse")
    env = make_env(maze.env_id, maze_map=maze.maze_map, max_episode_steps=steps + 1)
    actions = np.random.default_rng(0).uniform(-1, 1, (steps, 8)).astype(np.float32)
    env.reset(seed=0)
    start = time.perf_counter()
    for action in actions:
        env.step(action)
    rate = steps / (time.perf_counter() - start)
    env.close()
    return rate


def _timed_steps(steps: int, queue) -> None:
    rate = single_env_rate(steps)  # warm-up inside: env built before the clock starts
    queue.put(steps / rate)


def parallel_env_rate(count: int, steps: int) -> float:
    """Aggregate steps/s of ``count`` processes each timing ``steps`` steps of its own
    environment at the same time."""
    import multiprocessing as mp

    context = mp.get_context("spawn")
    queue = context.Queue()
    processes = [context.Process(target=_timed_steps, args=(steps, queue))
                 for _ in range(count)]
    for process in processes:
        process.start()
    seconds = [queue.get() for _ in processes]
    for process in processes:
        process.join()
    return count * steps / max(seconds)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--envs", type=int, default=2)
    parser.add_argument("--samples", type=int, default=20_000)
    parser.add_argument("--policy", choices=("linear", "random"), default="linear")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    args = parser.parse_args()
    warnings.filterwarnings("ignore")

    from mocapkit.offline.env_pool import usable_cores
    from mocapkit.offline.generate import GenerateConfig, generate

    with tempfile.TemporaryDirectory() as tmp:
        os.environ["MINARI_DATASETS_PATH"] = str(Path(tmp) / "minari")
        single, parallel, rates, totals = [], [], [], []
        for repeat in range(args.repeats):
            single.append(single_env_rate(min(args.samples, 5000)))
            parallel.append(parallel_env_rate(args.envs, min(args.samples, 5000)))
            config = GenerateConfig(MAZE, f"bench/generate-{repeat}-v0", samples=args.samples,
                                    envs=args.envs, seed=repeat,
                                    policy="random" if args.policy == "random" else "linear")
            result = generate(config, policy=LinearPolicy() if args.policy == "linear" else None)
            rates.append(result.samples_per_s)
            totals.append(result.total_seconds)
            shutil.rmtree(result.folder)
        single.append(single_env_rate(min(args.samples, 5000)))
    figures = {
        "single_env_sps": max(single), "envs": args.envs, "generate_sps": max(rates),
        "ratio": max(rates) / (args.envs * max(single)),
        "parallel_envs_sps": max(parallel), "ratio_to_parallel": max(rates) / max(parallel),
        "generate_total_s": min(totals), "samples": args.samples, "policy": args.policy,
        "usable_cores": usable_cores(),
    }
    if args.json:
        print(json.dumps(figures))
        return
    print(f"{'measure':<16}{'value':>14}")
    print(f"{'single env':<16}{figures['single_env_sps']:>10,.0f} /s")
    print(f"{'parallel envs':<16}{figures['parallel_envs_sps']:>10,.0f} /s  ({args.envs} "
          "free-running processes)")
    print(f"{'generate E=' + str(args.envs):<16}{figures['generate_sps']:>10,.0f} /s  "
          f"({figures['ratio']:.0%} of E x single env; {figures['generate_total_s']:.1f} s "
          f"for {args.samples:,} samples end to end; {figures['ratio_to_parallel']:.0%} of "
          "parallel envs)")


if __name__ == "__main__":
    main()
