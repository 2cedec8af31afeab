"""Speed of `mocapkit plan`'s re-plan, one torch thread, per preset: ``replan_ms`` (encode the
history, sample the candidates from the prior, decode, integrate, score), and the prior's
key/value cache against recomputing the context at every step (``cache_speedup``, the
paper-size prior generating the cpu preset's 64 candidates x 32 latents; target >= 5x).

The models are untrained at the paper's sizes (the humanoid VAE, the 4 x 256 prior with 8
components, seq_len 64): the cost does not depend on the weights.
Usage: ``python benchmarks/plan.py [--repeats 3] [--json]``.
"""

from __future__ import annotations

import argparse
import json

import numpy as np
import torch

from mocapkit.envs.humanoid_task import standing_qpos
from mocapkit.kinematics import v2020
from mocapkit.models.prior import LatentPrior, PriorConfig
from mocapkit.models.vae import MotionVAE, VAEConfig
from mocapkit.planning.planner import PLANNER_PRESETS, LatentPlanner, planner_preset

from timing import best_time


def models() -> tuple[MotionVAE, LatentPrior]:
    torch.manual_seed(0)
    vae = MotionVAE(VAEConfig()).eval()
    prior = LatentPrior(PriorConfig(latent_dim=vae.config.latent_dim)).eval()
    return vae, prior


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    args = parser.parse_args()
    torch.set_num_threads(1)
    vae, prior = models()
    history = np.repeat(standing_qpos()[None], 32, axis=0)
    goal = np.array([4.0, 0.0])
    figures: dict[str, float] = {}
    for name in PLANNER_PRESETS:
        planner = LatentPlanner(vae, prior, planner_preset(name), 2.5, v2020.CONTROL_TIMESTEP)
        seconds, _ = best_time(lambda: planner.plan(history, goal, now=0), args.repeats)
        figures[f"{name}_replan_ms"] = 1000 * seconds
    context = torch.tanh(torch.randn(64, 1, prior.config.latent_dim))
    times = {}
    for cache in (True, False):
        times[cache], _ = best_time(lambda: prior.generate(
            context, 32, 9.0, torch.Generator().manual_seed(0), std_scale=3.0, cache=cache),
            args.repeats)
    figures.update(generate_cached_ms=1000 * times[True],
                   generate_recomputed_ms=1000 * times[False],
                   cache_speedup=times[False] / times[True])
    if args.json:
        print(json.dumps(figures))
        return
    print("| figure | value |\n|---|---|")
    for key, value in figures.items():
        print(f"| {key} | {value:.2f} |")


if __name__ == "__main__":
    main()
