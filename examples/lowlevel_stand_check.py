"""The quickest test bed for a low-level recipe: track a 20 s clip of the V2020 standing pose.

A humanoid that holds the pose with position targets falls over within about 1.5 s (its
actuators are soft: docs/lowlevel.md), so standing for the clip's 20 s needs learned balance
feedback, the first thing any tracking controller needs. ``--pose balanced`` (the default)
stands with flat feet and the centre of mass over them; ``--pose zero`` is every hinge at 0,
on the toes with the centre of mass over the heels' back edge (`synthetic.standing_clip`).
Modes:

- ``--recipe baseline``: the reference-following controls (targets at the standing pose) and
  zero actions: mean episode length, 64 humanoids, 400 steps;
- ``--recipe cpu``: `train lowlevel --preset cpu` (PPO, fitted to the reference-following
  controls first) on the clip with zero latents; ``--set KEY=VALUE`` overrides a setting
  (e.g. ``--set ppo.init_std=0.05``); OUT is a resumable run directory;
- ``--recipe sac``: an off-policy prototype, the high level's SAC learner (`highlevel.sac`, 2 x
  256, gamma 0.95, batch 256, ``--updates-per-step`` updates per lock-step of 16 humanoids,
  5,000 warm-up samples of the reference-following controls plus noise) acting on the controls
  directly, from scratch; OUT.jsonl gets a row every 8,000 samples.

- ``--recipe mppi``: no learning, a planning teacher (`mocapkit.rl.mppi`: model-predictive
  path integral control with the simulator itself), one humanoid, ``--candidates`` plans of
  ``--horizon`` steps with noise ``--sigma``. It prints the episode's length (up to
  ``--steps``).

- ``--recipe dagger``: distils a teacher into the `cpu` preset's policy network (zero
  latents) with `dagger.pretrain_policy` over ``--rounds`` (DAgger: the teacher's share
  of the acting per round; ``--rollout-steps`` steps of ``--humanoids`` humanoids each), first
  from the reference-following labels (what `train lowlevel --preset cpu` starts from), then
  from the planning teacher; each student is then tested alone on 16 humanoids for 10 s.

The learning recipes print the mean length (0.03 s control steps) of the training episodes that
ended.

    python examples/lowlevel_stand_check.py --recipe cpu --samples 600000 --out runs/stand_cpu
"""

from __future__ import annotations

import argparse
import csv
import json
import time
from pathlib import Path

import numpy as np
import torch

from mocapkit.clip import Clip
from mocapkit.envs.tracking import TrackingEnv, TrackingEnvConfig
from mocapkit.rl.dagger import ReferenceFollowing
from mocapkit.sources import synthetic

FRAMES, LATENT_DIM = 667, 32  # 20 s at 0.03 s; the humanoid VAE's latent size


def standing_clip(pose: str = "balanced") -> Clip:
    return synthetic.standing_clip(FRAMES, pose)


def baseline(pose: str) -> None:
    for name in ("reference-following controls", "zero actions"):
        env = TrackingEnv([standing_clip(pose)], 64, TrackingEnvConfig(latent_dim=LATENT_DIM))
        env.reset()
        lengths = []
        for _ in range(400):
            actions = ReferenceFollowing(env, 1).act() if name.startswith("reference") else \
                np.zeros((64, 56))
            _, _, terminated, truncated, info = env.step(actions)
            lengths += list(info["episode_length"][terminated | truncated])
        print(f"{name}: {len(lengths)} episodes, mean length {np.mean(lengths):.1f} steps")


def train_cpu(out: Path, samples: int, overrides: dict, pose: str) -> None:
    from mocapkit.rl.lowlevel import LowLevelData, fit_lowlevel, lowlevel_preset
    from mocapkit.train.config import replace_config
    from mocapkit.train.distributed import DistContext, resolve_device
    from mocapkit.train.run_dir import RunDir
    from mocapkit.train.trainer import prepare_run

    config = lowlevel_preset("cpu", threads=1, log_every=36, latent_dim=LATENT_DIM,
                             eval_every=12 * 10**6, checkpoint_every=1200, **overrides)
    per_iteration = config.ppo.epochs * config.ppo.minibatches  # steps of one PPO iteration
    iterations = max(1, round(samples / (config.samples_per_step * per_iteration)))
    config = replace_config(config, steps=iterations * per_iteration)
    run, ctx = RunDir(out), DistContext(device=resolve_device("cpu"))
    config = prepare_run(run, config, out.exists(), ctx)
    fit_lowlevel(config, LowLevelData([standing_clip(pose)], [np.zeros((FRAMES, LATENT_DIM),
                                                                    np.float32)]), run, ctx)
    with open(run.log_path, newline="") as handle:
        for row in csv.DictReader(handle):
            print(f"{int(int(row['step']) * config.samples_per_step):>9,} samples: episodes of "
                  f"{float(row['train_episode_length']):.1f} steps")


def train_sac(out: Path, samples: int, updates_per_step: int, pose: str, seed: int = 0) -> None:
    from mocapkit.highlevel.sac import SACConfig, SACLearner

    envs, warmup, gamma, capacity = 16, 5_000, 0.95, 1_000_000
    torch.manual_seed(seed)
    env = TrackingEnv([standing_clip(pose)], envs, TrackingEnvConfig(latent_dim=LATENT_DIM),
                      seed=seed)
    names = env.policy_observations

    def vector(observations: dict) -> np.ndarray:
        return np.concatenate([observations[n] for n in names], axis=-1).astype(np.float32)

    observation = vector(env.reset())
    size = observation.shape[1]
    learner = SACLearner(size, env.action_size, SACConfig(hidden=256, layers=2, gamma=gamma,
                                                          init_temperature=0.05), 3e-4)
    replay = {"observation": np.zeros((capacity, size), np.float32),
              "action": np.zeros((capacity, env.action_size), np.float32),
              "reward": np.zeros(capacity, np.float32),
              "discount": np.zeros(capacity, np.float32),
              "next_observation": np.zeros((capacity, size), np.float32)}
    rng, generator = np.random.default_rng(seed), torch.Generator().manual_seed(seed)
    count, lengths, start = 0, [], time.perf_counter()
    with open(out.with_suffix(".jsonl"), "w") as log:
        while count < samples:
            if count < warmup:
                actions = (ReferenceFollowing(env, 1).act()
                           + 0.1 * rng.standard_normal((envs, env.action_size))).clip(-1, 1)
            else:
                with torch.no_grad():
                    actions = learner.act(torch.from_numpy(observation),
                                          generator=generator).numpy()
            following, reward, terminated, truncated, info = env.step(actions)
            rows = np.arange(count, count + envs) % capacity
            for name, value in (("observation", observation), ("action", actions),
                                ("reward", reward), ("discount", np.where(terminated, 0, gamma)),
                                ("next_observation", vector(info["final_observation"]))):
                replay[name][rows] = value
            count += envs
            observation = vector(following)
            lengths += list(info["episode_length"][terminated | truncated])
            if count == warmup:
                seen = replay["observation"][:count]
                learner.standardize.set(torch.from_numpy(seen.mean(0)),
                                        torch.from_numpy(seen.std(0) + 1e-3))
            if count >= warmup:
                for _ in range(updates_per_step):
                    picked = rng.integers(0, min(count, capacity), 256)
                    learner.update({k: torch.from_numpy(v[picked]) for k, v in replay.items()},
                                   generator)
            if count % 8_000 == 0:
                row = {"samples": count, "episode_length": float(np.mean(lengths or [0])),
                       "samples_per_s": count / (time.perf_counter() - start)}
                print(f"{count:>9,} samples: episodes of {row['episode_length']:.1f} steps",
                      flush=True)
                log.write(json.dumps(row) + "\n")
                log.flush()
                lengths = []


def mppi(pose: str, steps: int, candidates: int, horizon: int, sigma: float) -> None:
    from mocapkit.rl.mppi import MPPIConfig, MPPITracker

    env = TrackingEnv([standing_clip(pose)], 1, TrackingEnvConfig(latent_dim=LATENT_DIM,
                                                                  init_at_clip_start=True))
    env.reset()
    tracker = MPPITracker(env, MPPIConfig(candidates=candidates, horizon=horizon, sigma=sigma))
    start = time.perf_counter()
    for step in range(steps):
        _, _, terminated, truncated, _ = env.step(tracker.act())
        if terminated[0] or truncated[0]:
            break
    print(f"mppi: {step + 1} control steps ({'terminated' if terminated[0] else 'up'}), "
          f"{(time.perf_counter() - start) / (step + 1):.2f} s per step")


def dagger(pose: str, humanoids: int, rollout_steps: int, rounds: tuple[float, ...],
           gradient_steps: int, candidates: int, horizon: int, sigma: float,
           seed: int = 0) -> None:
    from mocapkit.rl.dagger import pretrain_policy
    from mocapkit.rl.lowlevel import build_learner, lowlevel_preset
    from mocapkit.rl.mppi import MPPIConfig, MPPITracker
    from mocapkit.rl.rollout import observation_vector

    config = lowlevel_preset("cpu", latent_dim=LATENT_DIM)
    clips, latents = [standing_clip(pose)], [np.zeros((FRAMES, LATENT_DIM), np.float32)]
    env = TrackingEnv(clips, humanoids, config.env_config(), latents=latents, seed=seed)
    teachers = {"reference-following labels": ReferenceFollowing(env, config.bc_lead),
                "mppi": MPPITracker(env, MPPIConfig(candidates=candidates, horizon=horizon,
                                                    sigma=sigma), seed=seed)}
    for name, teacher in teachers.items():
        torch.manual_seed(seed)
        learner, layout = build_learner(config)
        started = time.perf_counter()
        error = pretrain_policy(learner, env, layout, gradient_steps, teacher, seed,
                                shares=rounds, rollout_steps=rollout_steps)
        seconds = time.perf_counter() - started
        # the student alone, its mean actions, 16 humanoids for the clip's first 10 s
        test = TrackingEnv(clips, 16, config.env_config(), latents=latents, seed=seed + 1)
        observed, lengths = test.reset(), np.full(16, 333)
        for step in range(333):
            with torch.no_grad():
                actions = learner.act(torch.from_numpy(observation_vector(observed, layout)))
            observed, _, terminated, _, _ = test.step(actions.numpy().astype(np.float64))
            lengths = np.where(terminated & (lengths == 333), step + 1, lengths)
        print(f"dagger from {name}: {len(rounds) * rollout_steps * humanoids:,} labels in "
              f"{seconds:.0f} s (fit error {error:.4f}); the student alone stands "
              f"{lengths.mean():.1f} of 333 control steps on average, "
              f"{(lengths == 333).sum()} of 16 to the end", flush=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--recipe", choices=("baseline", "cpu", "sac", "mppi", "dagger"),
                        default="baseline")
    parser.add_argument("--out", type=Path, default=Path("runs/stand_check"))
    parser.add_argument("--pose", choices=("balanced", "zero"), default="balanced",
                        help="the standing pose (see standing_clip)")
    parser.add_argument("--samples", type=int, default=600_000)
    parser.add_argument("--updates-per-step", type=int, default=2, help="sac")
    parser.add_argument("--steps", type=int, default=333, help="mppi: episode length")
    parser.add_argument("--candidates", type=int, default=32, help="mppi")
    parser.add_argument("--horizon", type=int, default=15, help="mppi: control steps")
    parser.add_argument("--sigma", type=float, default=0.3, help="mppi: control noise std")
    parser.add_argument("--humanoids", type=int, default=8, help="dagger: labelled per step")
    parser.add_argument("--rollout-steps", type=int, default=100, help="dagger: per round")
    parser.add_argument("--rounds", default="1,0.5,0.25,0",
                        help="dagger: the teacher's share of the acting in each round")
    parser.add_argument("--gradient-steps", type=int, default=2000, help="dagger: in all")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="cpu: a setting of the preset (JSON value)")
    args = parser.parse_args()
    torch.set_num_threads(1)
    if args.recipe == "baseline":
        baseline(args.pose)
    elif args.recipe == "cpu":
        overrides = {k: json.loads(v) for k, v in (item.split("=", 1) for item in args.set)}
        train_cpu(args.out, args.samples, overrides, args.pose)
    elif args.recipe == "dagger":
        dagger(args.pose, args.humanoids, args.rollout_steps,
               tuple(float(share) for share in args.rounds.split(",")), args.gradient_steps,
               args.candidates, args.horizon, args.sigma)
    elif args.recipe == "mppi":
        mppi(args.pose, args.steps, args.candidates, args.horizon, args.sigma)
    else:
        train_sac(args.out, args.samples, args.updates_per_step, args.pose)


if __name__ == "__main__":
    main()
