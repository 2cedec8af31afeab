"""Speed of the humanoid transfer tasks (`envs.transfer_tasks`), 16 humanoids, one thread, per
task (humanoid control steps per second):

- ``env_sps``: the task stepped with the actions the low level gives for random latents (its
  observations included; the cost of a physics step depends on what the humanoid does, so every
  figure uses those actions);
- ``inference_sps``: the low level alone, acting on the task's observations (``--lowlevel RUN``,
  else an untrained network of the ``cpu`` preset's shape: the cost does not depend on the
  weights);
- ``both_sps``: `LatentControl`, the low level and the task together, random latents;
- ``raw_sps``: the task's own ``mj_step`` loop over its models with the same actions (no
  observations, rewards, contact checks or the final ``mj_forward`` of dm_control's sensors).

Targets: ``both_ratio`` = both_sps / (1 / (1/env_sps + 1/inference_sps)) >= 0.7, and
``env_ratio`` = env_sps / raw_sps >= 0.7.
Usage: ``python benchmarks/tasks.py [--lowlevel RUN] [--envs 16] [--steps 100] [--json]``.
"""

from __future__ import annotations

import argparse
import json

import mujoco
import numpy as np
import torch

from mocapkit.envs.humanoid_task import SUBSTEPS, LatentControl
from mocapkit.envs.transfer_tasks import TRANSFER_TASKS, make_transfer_task
from mocapkit.rl.lowlevel import build_learner, lowlevel_preset
from mocapkit.rl.policy import LowLevelPolicy, load_lowlevel

from timing import best_rate


def lowlevel(run: str | None) -> LowLevelPolicy:
    if run:
        return load_lowlevel(run)
    config = lowlevel_preset("cpu", latent_dim=32)  # the humanoid VAE's latents
    learner, layout = build_learner(config)
    return LowLevelPolicy(learner.policy.eval().requires_grad_(False), config, {}, None, "",
                          layout)


def task_figures(name: str, policy: LowLevelPolicy, envs: int, steps: int, repeats: int
                 ) -> dict[str, float]:
    env = make_transfer_task(name, envs, seed=0)
    rng = np.random.default_rng(0)
    latents = rng.uniform(-1.0, 1.0, size=(steps, envs, policy.latent_size)).astype(np.float32)
    count = steps * envs
    control = LatentControl(env, policy)
    actions = np.zeros((steps, envs, env.action_size))  # what the low level does with them
    control.reset()
    for t in range(steps):
        actions[t] = policy.act(env.lowlevel_observations(np.zeros((envs, 2))), latents[t])
        env.step(actions[t])

    def stepped() -> None:
        env.reset()
        for t in range(steps):
            env.step(actions[t])

    def inference() -> None:
        observations = env.lowlevel_observations(np.zeros((envs, 2)))
        for t in range(steps):
            policy.act(observations, latents[t])

    def both() -> None:
        control.reset()
        for t in range(steps):
            control.step(latents[t])

    def raw() -> None:  # the same controls, the task's models and contacts as reset left them
        env.reset()
        for index, (model, data) in enumerate(zip(env.physics.models, env.physics.datas)):
            for t in range(steps):
                data.ctrl[:] = actions[t, index]
                for _ in range(SUBSTEPS):
                    mujoco.mj_step(model, data)

    figures = {"env_sps": best_rate(count, stepped, repeats),
               "inference_sps": best_rate(count, inference, repeats),
               "both_sps": best_rate(count, both, repeats),
               "raw_sps": best_rate(count, raw, repeats)}
    serial = 1.0 / (1.0 / figures["env_sps"] + 1.0 / figures["inference_sps"])
    figures["both_ratio"] = figures["both_sps"] / serial
    figures["env_ratio"] = figures["env_sps"] / figures["raw_sps"]
    return figures


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--lowlevel", default=None, help="a train lowlevel run")
    parser.add_argument("--envs", type=int, default=16)
    parser.add_argument("--steps", type=int, default=100)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    args = parser.parse_args()
    torch.set_num_threads(1)
    policy = lowlevel(args.lowlevel)
    tasks = {name: task_figures(name, policy, args.envs, args.steps, args.repeats)
             for name in TRANSFER_TASKS}
    if args.json:
        print(json.dumps({"tasks": tasks}))
        return
    columns = list(next(iter(tasks.values())))
    print("| task | " + " | ".join(columns) + " |\n|" + "---|" * (len(columns) + 1))
    for name, figures in tasks.items():
        print(f"| {name} | " + " | ".join(f"{figures[c]:,.2f}" for c in columns) + " |")


if __name__ == "__main__":
    main()
