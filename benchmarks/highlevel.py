"""Throughput of `train highlevel` on AntMaze, one process, one torch thread (so the figures are
per CPU core), against its two parts measured in the same run.

The load of a shared machine drifts, so each preset runs ``--rounds`` rounds of A, B and the
trainer back to back; the figures are the rounds' medians (``ratios``: every round's).

* A, ``env_lowlevel_samples_per_s``: AntMaze v4 (``AntMaze_Medium_Diverse_GR-v4``, D4RL
  settings) stepped through a frozen 4 x 256 low level (an `OfflineBC` of the ``train bc``
  shape) with uniform random latents, resets included.
* B, ``sac_updates_per_s``: SAC updates of the paper-size learner (actor and twin critics
  4 x 256 D2RL MLPs) on one batch of 256 (`SACLearner.update` alone: no replay sampling).
* ``end_to_end_samples_per_s`` per preset: the real trainer (`fit_highlevel`: acting with the
  policy, the low level, the environment, the replay, the update bursts) after its warm-up,
  from log.csv's intervals; ``preset_updates_per_sample`` u = updates / update_every. The
  target is end to end >= 80 % of 1 / (1/A + u/B), the rate if acting and learning cost only
  what they cost alone.

The warm-up is shortened to ``--warmup`` samples (the steady state after it does not depend on
it); the networks are untrained (same cost). ``replay_mb`` gives the RAM of each preset's full
replay ring for AntMaze (O = 31, Z = 8) and Kitchen (H x O = 4 x 59 stored as 59 per row,
Z = 10), without and with regularize's stored prior mixtures.
Usage: ``python benchmarks/highlevel.py [--presets offline,cpu,transfer] [--json]``.
"""

from __future__ import annotations

import argparse
import csv
import json
import resource
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from mocapkit.highlevel.config import PRESETS, highlevel_config
from mocapkit.highlevel.integrations import INTEGRATIONS
from mocapkit.highlevel.replay import ReplayBuffer
from mocapkit.highlevel.sac import SACConfig, SACLearner
from mocapkit.highlevel.tasks import FrozenLowLevel, make_task
from mocapkit.highlevel.trainer import HighLevelData, fit_highlevel
from mocapkit.models.prior import LatentPrior, offline_prior_config
from mocapkit.offline.envs import ANTMAZE_ENV, env_kwargs
from mocapkit.offline.models import BCModelConfig, OfflineBC
from mocapkit.train.trainer import train

OBSERVATION, LATENT, ACTION = 27, 8, 8
KITCHEN_OBSERVATION, KITCHEN_LATENT = 59, 10


def lowlevel_model(seed: int = 0) -> OfflineBC:
    torch.manual_seed(seed)
    return OfflineBC(BCModelConfig(observation_dim=OBSERVATION, action_dim=ACTION,
                                   latent_dim=LATENT)).eval()


def env_lowlevel_rate(seconds: float) -> float:
    """A: samples/s of AntMaze + the frozen low level with uniform random latents."""
    task = make_task("antmaze-medium", 1, ANTMAZE_ENV, env_kwargs(ANTMAZE_ENV),
                     FrozenLowLevel(lowlevel_model()))
    rng = np.random.default_rng(0)
    task.reset(np.arange(1), [0])
    samples, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        step = task.step(rng.uniform(-1, 1, (1, LATENT)).astype(np.float32))
        samples += 1
        if step.truncated[0] or step.terminated[0]:
            task.reset(np.arange(1), [samples])
    rate = samples / (time.perf_counter() - start)
    task.close()
    return rate


def sac_update_rate(updates: int, batch_size: int = 256) -> float:
    """B: paper-size SAC updates/s on one batch."""
    torch.manual_seed(0)
    observation = OBSERVATION + 4
    learner = SACLearner(observation, LATENT, SACConfig(), lr=3e-4)
    batch = {"observation": torch.randn(batch_size, observation),
             "action": torch.rand(batch_size, LATENT) * 2 - 1,
             "reward": torch.randn(batch_size), "discount": torch.full((batch_size,), 0.99),
             "next_observation": torch.randn(batch_size, observation)}
    generator = torch.Generator().manual_seed(0)
    for _ in range(3):
        learner.update(batch, generator)
    start = time.perf_counter()
    for _ in range(updates):
        learner.update(batch, generator)
    return updates / (time.perf_counter() - start)


def end_to_end(preset: str, integration: str, warmup: int, measure: int) -> dict[str, float]:
    """The trainer's samples/s after the warm-up (log.csv intervals), and where time went."""
    config = highlevel_config(
        "antmaze-medium", preset, integration, samples=warmup + measure,
        warmup_samples=warmup, eval_every=0, eval_episodes=1, eval_envs=1,
        max_episode_steps=1000, log_every=max(measure // 4, 1), env_id=ANTMAZE_ENV,
        env_kwargs=env_kwargs(ANTMAZE_ENV), observation_dim=OBSERVATION + 4, history=1,
        latent_dim=LATENT, threads=1, device="cpu")
    prior = None
    if integration != "none":
        torch.manual_seed(1)
        prior = LatentPrior(offline_prior_config(LATENT)).eval()
    with tempfile.TemporaryDirectory() as workdir:
        run = Path(workdir) / "run"
        train(fit_highlevel, config, HighLevelData(lowlevel_model(), prior), run)
        with open(run / "log.csv", newline="") as handle:
            rows = list(csv.DictReader(handle))
    samples = seconds = 0.0
    timed = []
    previous = 0
    for row in rows:
        step = int(row["step"])
        if previous >= warmup:
            samples += step - previous
            seconds += (step - previous) / float(row["samples_per_s"])
            timed.append(row)
        previous = step
    mean = {name: float(np.mean([float(r[name]) for r in timed]))
            for name in ("act_ms_per_sample", "env_ms_per_sample", "update_ms")}
    return {"end_to_end_samples_per_s": samples / seconds,
            "preset_updates_per_sample": config.updates_per_sample, **mean,
            "samples_timed": int(samples)}


def replay_mb() -> dict[str, dict[str, float]]:
    """MB of each preset's full replay ring, for AntMaze and Kitchen, and with regularize's
    stored prior mixtures (the offline prior: 4 components)."""
    def columns(latent: int) -> dict:
        return {"prior_mixture": ((4 * (1 + 2 * latent),), np.float32),
                "prior_given": ((), bool)}

    out = {}
    for preset, settings in PRESETS.items():
        rows = settings["replay_size"] / 2**20
        out[preset] = {
            "antmaze": rows * ReplayBuffer.bytes_per_row(OBSERVATION + 4, LATENT),
            "antmaze_regularize": rows * ReplayBuffer.bytes_per_row(
                OBSERVATION + 4, LATENT, columns(LATENT)),
            "kitchen": rows * ReplayBuffer.bytes_per_row(KITCHEN_OBSERVATION, KITCHEN_LATENT),
            "kitchen_regularize": rows * ReplayBuffer.bytes_per_row(
                KITCHEN_OBSERVATION, KITCHEN_LATENT, columns(KITCHEN_LATENT))}
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--presets", default="offline,cpu,transfer")
    parser.add_argument("--integrations", default="none",
                        help=f"comma-separated, of {', '.join(INTEGRATIONS)} (cpu preset)")
    parser.add_argument("--warmup", type=int, default=500, help="warm-up samples (untimed)")
    parser.add_argument("--measure", type=int, default=0,
                        help="timed samples per round (0: about --seconds at the bound)")
    parser.add_argument("--seconds", type=float, default=12.0)
    parser.add_argument("--rounds", type=int, default=3, help="rounds of A, B, end to end")
    parser.add_argument("--env-seconds", type=float, default=3.0, help="A per round")
    parser.add_argument("--updates", type=int, default=20, help="timed SAC updates (B) per round")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    args = parser.parse_args()
    torch.set_num_threads(1)

    runs = [(p, "none") for p in args.presets.split(",") if p] + \
        [("cpu", i) for i in args.integrations.split(",") if i and i != "none"]
    result: dict = {"presets": {}, "replay_mb": replay_mb(), "rounds": args.rounds}
    rates_a, rates_b = [], []
    for preset, integration in runs:
        u = PRESETS[preset]["updates"] / PRESETS[preset]["update_every"]
        rounds = []
        for _ in range(args.rounds):  # A, B and the trainer back to back: the load drifts
            a, b = env_lowlevel_rate(args.env_seconds), sac_update_rate(args.updates)
            bound = 1.0 / (1.0 / a + u / b)
            measure = args.measure or max(200, int(args.seconds * bound) // 50 * 50)
            figures = end_to_end(preset, integration, args.warmup, measure)
            figures.update(env_lowlevel_samples_per_s=a, sac_updates_per_s=b,
                           bound_samples_per_s=bound,
                           ratio_to_bound=figures["end_to_end_samples_per_s"] / bound)
            rounds.append(figures)
            rates_a.append(a)
            rates_b.append(b)
        median = {name: float(np.median([r[name] for r in rounds])) for name in rounds[0]}
        median["target_samples_per_s"] = 0.8 * median["bound_samples_per_s"]
        median["ratios"] = [round(r["ratio_to_bound"], 3) for r in rounds]
        key = preset if integration == "none" else f"{preset}+{integration}"
        result["presets"][key] = {k: round(v, 3) if isinstance(v, float) else v
                                  for k, v in median.items()}
    result["env_lowlevel_samples_per_s"] = round(float(np.median(rates_a)), 1)
    result["sac_updates_per_s"] = round(float(np.median(rates_b)), 2)
    result["peak_rss_mb"] = round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1)
    result["torch_threads"] = torch.get_num_threads()
    if args.json:
        print(json.dumps(result))
        return
    a, b = result["env_lowlevel_samples_per_s"], result["sac_updates_per_s"]
    print(f"A  AntMaze + frozen 4x256 low level, random latents: {a:.0f} samples/s (median)")
    print(f"B  SAC update, 4x256 actor + twin critics, batch 256: {b:.1f} updates/s (median)")
    print(f"medians of {args.rounds} rounds of A, B and the trainer back to back")
    print(f"{'preset':<16}{'u':>7}{'A':>6}{'B':>6}{'end to end':>12}{'bound':>8}{'ratio':>7}"
          f"{'act ms':>8}{'env ms':>8}{'update ms':>10}   (target ratio >= 0.80)")
    for key, row in result["presets"].items():
        print(f"{key:<16}{row['preset_updates_per_sample']:>7.3f}"
              f"{row['env_lowlevel_samples_per_s']:>6.0f}{row['sac_updates_per_s']:>6.1f}"
              f"{row['end_to_end_samples_per_s']:>12.1f}{row['bound_samples_per_s']:>8.1f}"
              f"{row['ratio_to_bound']:>7.2f}{row['act_ms_per_sample']:>8.2f}"
              f"{row['env_ms_per_sample']:>8.2f}{row['update_ms']:>10.1f}")
    print("replay RAM at full size (MB; with regularize's mixtures): " + "; ".join(
        f"{p} AntMaze {v['antmaze']:.0f} ({v['antmaze_regularize']:.0f}), Kitchen "
        f"{v['kitchen']:.0f} ({v['kitchen_regularize']:.0f})"
        for p, v in result["replay_mb"].items()))
    print(f"peak RSS of this process: {result['peak_rss_mb']:.0f} MB")


if __name__ == "__main__":
    main()
