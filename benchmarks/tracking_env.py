"""Control steps per second of the V2020 tracking environment, one process, one thread.

Three measurements on the same clips, all with uniform random actions in [-1, 1] and episodes
ending as they do (resets included in the time), interleaved in ``--rounds`` windows; each
figure is the best window (the least disturbed by other processes on a shared machine):

  raw bound    plain `mujoco.mj_step` (6 substeps per control step) on one MjData; an episode
               ends after the lengths our environment's episodes had (in order, cycled) and
               restarts by setting a random reference state (qpos, qvel, mj_forward)
  dm_control   `MultiClipMocapTracking(reward_type='comic')` in a composer Environment (its
               resets recompile the MJCF), computing its 8 reference observables x 5 future
               steps; a second row counts only the time of the steps between resets
  ours         `mocapkit.envs.tracking.TrackingEnv` with N humanoids: the default settings
               (one reference observable: the latent the policy reads), the oracle
               configuration (every dm_control reference observable, as dm_control computes
               them), and acceleration sensors read from the last substep

Ratios compare like with like: ours with every reference observable against dm_control, and
against dm_control's steps alone (without its resets, which dominate it under random actions).

Clips are synthetic (`mocapkit.sources.synthetic`) unless ``--h5`` names a dm_control cmu_2020
layout file. Usage: ``python benchmarks/tracking_env.py [--seconds 9] [--envs 16] [--json]``.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import h5py
import mujoco
import numpy as np

from mocapkit.clip import Clip
from mocapkit.envs.dm_control_tracking import dm_control_tracking_env
from mocapkit.envs.observations import REFERENCE_OBSERVATIONS
from mocapkit.envs.tracking import TrackingEnv, TrackingEnvConfig
from mocapkit.shards.dm_control_h5 import read_clip_group, write_clips_file
from mocapkit.sources.synthetic import synthetic_clip


def load_clips(h5_path: str | None, num_clips: int) -> list[Clip]:
    if h5_path is None:
        return [synthetic_clip(f"SYNTH_{i:03d}", 100 + 40 * (i % 5), seed=i)
                for i in range(num_clips)]
    with h5py.File(h5_path, "r") as f:
        ids = sorted(f.keys())[:num_clips]
        return [Clip(clip_id, *read_clip_group(f[clip_id])) for clip_id in ids]


class OursRunner:
    """Our environment with N humanoids, stepped with random actions."""

    def __init__(self, clips: list[Clip], num_envs: int, seed: int, config: TrackingEnvConfig):
        self.env = TrackingEnv(clips, num_envs, config, seed=seed)
        self.rng = np.random.default_rng(seed)
        self.episode_lengths: list[int] = []
        self.env.reset()

    def run(self, seconds: float) -> tuple[int, int]:
        """Step for ``seconds``; (control steps, episodes ended)."""
        env, steps, ended = self.env, 0, 0
        start = time.perf_counter()
        while time.perf_counter() - start < seconds:
            _, _, terminated, truncated, info = env.step(
                self.rng.uniform(-1.0, 1.0, (env.num_envs, 56)))
            steps += env.num_envs
            lengths = info["episode_length"][terminated | truncated].tolist()
            self.episode_lengths.extend(lengths)
            ended += len(lengths)
        return steps, ended


class RawRunner:
    """Plain ``mj_step`` x 6 per control step on one MjData; episodes as long as ours were."""

    def __init__(self, clips: list[Clip], episode_lengths: list[int], seed: int):
        env = TrackingEnv(clips, 1, TrackingEnvConfig(), seed=seed)  # reference table, starts
        self.references, self.model = env.references, env.physics.model
        self.data = mujoco.MjData(self.model)
        self.rng = np.random.default_rng(seed)
        self.episode_lengths = episode_lengths  # grows as ours runs
        self.episodes = 0

    def reset(self) -> None:
        refs, data = self.references, self.data
        row = refs.rows(*refs.sample_starts(self.rng, 1))
        mujoco.mj_resetData(self.model, data)
        data.qpos[:] = np.concatenate([refs.get(n, row)[0]
                                       for n in ("position", "quaternion", "joints")])
        data.qvel[:] = np.concatenate([refs.get(n, row)[0] for n in
                                       ("velocity", "angular_velocity", "joints_velocity")])
        mujoco.mj_forward(self.model, data)

    def run(self, seconds: float) -> tuple[int, int]:
        model, data, lengths = self.model, self.data, self.episode_lengths or [50]
        steps = ended = 0
        start = time.perf_counter()
        while time.perf_counter() - start < seconds:
            self.reset()
            for _ in range(lengths[self.episodes % len(lengths)]):
                data.ctrl[:] = self.rng.uniform(-1.0, 1.0, 56)
                mujoco.mj_step(model, data, 6)
                steps += 1
            self.episodes += 1
            ended += 1
        return steps, ended


class DmControlRunner:
    """dm_control's MultiClipMocapTracking (comic reward) in a composer Environment; also
    keeps the time spent in steps alone (``step_seconds``), without the resets."""

    def __init__(self, clips: list[Clip], seed: int, workdir: Path):
        path = workdir / "clips.h5"
        write_clips_file(path, clips)
        self.env = dm_control_tracking_env(path, [clip.clip_id for clip in clips], seed=seed,
                                           strip_singleton_obs_buffer_dim=True)
        self.rng = np.random.default_rng(seed)
        self.env.reset()
        self.steps = 0
        self.step_seconds = 0.0

    def run(self, seconds: float) -> tuple[int, int]:
        steps = ended = 0
        start = time.perf_counter()
        while time.perf_counter() - start < seconds:
            tick = time.perf_counter()
            timestep = self.env.step(self.rng.uniform(-1.0, 1.0, 56))
            self.step_seconds += time.perf_counter() - tick
            steps += 1
            if timestep.last():
                ended += 1
                self.env.reset()
        self.steps += steps
        return steps, ended


def measure(runners: dict, seconds: float, rounds: int) -> dict[str, dict]:
    """Interleave the runners for ``rounds`` windows of seconds / rounds each (so load from
    other processes hits all alike); per runner the best window's steps/s and the total."""
    results = {name: {"window_sps": [], "episodes": 0} for name in runners}
    for _ in range(rounds):
        for name, runner in runners.items():
            start = time.perf_counter()
            steps, ended = runner.run(seconds / rounds)
            results[name]["window_sps"].append(steps / (time.perf_counter() - start))
            results[name]["episodes"] += ended
    for result in results.values():
        result["sps"] = max(result["window_sps"])
    return results


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=9.0, help="per measurement")
    parser.add_argument("--rounds", type=int, default=3, help="interleaved windows")
    parser.add_argument("--envs", type=int, default=16, help="humanoids in our environment")
    parser.add_argument("--clips", type=int, default=8)
    parser.add_argument("--h5", default=None, help="dm_control cmu_2020-layout clips file")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    args = parser.parse_args()

    clips = load_clips(args.h5, args.clips)
    ours_runner = OursRunner(clips, args.envs, args.seed, TrackingEnvConfig())
    oracle = TrackingEnvConfig(reference_observations=tuple(REFERENCE_OBSERVATIONS))
    with tempfile.TemporaryDirectory() as workdir:
        dm_runner = DmControlRunner(clips, args.seed, Path(workdir))
        runners = {
            "ours": ours_runner,
            "ours_all_references": OursRunner(clips, args.envs, args.seed, oracle),
            "ours_last_substep": OursRunner(clips, args.envs, args.seed,
                                            TrackingEnvConfig(exact_acceleration_sensors=False)),
            "raw": RawRunner(clips, ours_runner.episode_lengths, args.seed),
            "dm": dm_runner,
        }
        results = measure(runners, args.seconds, args.rounds)
    ours, raw, dm = results["ours"], results["raw"], results["dm"]
    ours_all, ours_last_substep = results["ours_all_references"], results["ours_last_substep"]
    dm_steps = {"sps": dm_runner.steps / dm_runner.step_seconds, "episodes": dm["episodes"]}

    lengths = ours_runner.episode_lengths
    result = {
        "raw_bound_sps": round(raw["sps"], 1),
        "dm_control_sps": round(dm["sps"], 1),
        "dm_control_without_resets_sps": round(dm_steps["sps"], 1),
        "ours_sps": round(ours["sps"], 1),
        "ours_all_references_sps": round(ours_all["sps"], 1),
        "ours_last_substep_accel_sps": round(ours_last_substep["sps"], 1),
        "ours_vs_dm_control": round(ours["sps"] / dm["sps"], 2),
        "ours_all_references_vs_dm_control": round(ours_all["sps"] / dm["sps"], 2),
        "ours_all_references_vs_dm_control_without_resets": round(
            ours_all["sps"] / dm_steps["sps"], 2),
        "ours_vs_raw_bound": round(ours["sps"] / raw["sps"], 3),
        "num_envs": args.envs,
        "num_clips": len(clips),
        "clips": "synthetic" if args.h5 is None else args.h5,
        "mean_episode_length": round(float(np.mean(lengths)), 2) if lengths else None,
        "seconds_per_measurement": args.seconds,
        "rounds": args.rounds,
    }
    if args.json:
        print(json.dumps(result))
        return
    print(f"{len(clips)} clips ({result['clips']}), random actions, "
          f"mean episode length {result['mean_episode_length']} control steps")
    print(f"{'measurement':<52}{'control steps/s':>16}{'episodes':>10}")
    rows = [("raw bound (mj_step x6, reference resets)", raw),
            ("dm_control MultiClipMocapTracking", dm),
            ("dm_control, steps between resets only", dm_steps),
            (f"ours, {args.envs} envs (latent observation)", ours),
            (f"ours, {args.envs} envs, all reference observables", ours_all),
            (f"ours, {args.envs} envs, accel. from last substep", ours_last_substep)]
    for name, row in rows:
        print(f"{name:<52}{row['sps']:>16.1f}{row['episodes']:>10d}")
    print(f"ours / dm_control = {result['ours_vs_dm_control']:.1f}x (target >= 10x); "
          f"ours / raw bound = {result['ours_vs_raw_bound']:.0%} (target >= 70%)")
    print(f"like for like: ours with all reference observables / dm_control = "
          f"{result['ours_all_references_vs_dm_control']:.1f}x, / dm_control's steps alone = "
          f"{result['ours_all_references_vs_dm_control_without_resets']:.1f}x")


if __name__ == "__main__":
    main()
