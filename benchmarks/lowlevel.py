"""End-to-end V-MPO training throughput of `train lowlevel`, one process, one torch thread (so
the figures are per CPU core), against the environment alone measured in the same run.

For each network size (hidden units x 4 D2RL layers, policy and value), V-MPO updates on
``--envs`` humanoids x 32 steps each are timed through the real trainer (`fit_lowlevel`: the
shared training loop, rollout collection with the target policy, loss, backward, Adam); the
first ``--warmup`` updates are left out. Each update's time splits into environment stepping,
policy inference (acting) and learning (the loss, backward and Adam: the loop's ``update_s``).
The baseline is the environment stepped with random actions, resets included.

Clips are synthetic (`mocapkit.sources.synthetic`) unless ``--data`` names a motion dataset.
With ``--processes N`` (default 2) the cpu preset (PPO, 2 x 512, 128 humanoids per process) is
also timed in one process and in N gloo DDP processes (``one_process_samples_per_s``,
``two_process_samples_per_s``, ``process_speedup``: the issue's target is >= 1.8x on 2 cores).
Usage: ``python benchmarks/lowlevel.py [--envs 16] [--updates 20] [--sizes 256,1024]
[--processes 2] [--json]``.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from mocapkit.clip import Clip
from mocapkit.envs.references import REFERENCE_ARRAYS
from mocapkit.envs.tracking import TrackingEnv
from mocapkit.rl.lowlevel import LowLevelData, LowLevelTrainConfig, fit_lowlevel, lowlevel_preset
from mocapkit.shards.dataset import Dataset
from mocapkit.sources.synthetic import synthetic_clip
from mocapkit.train.distributed import DistContext, resolve_device
from mocapkit.train.run_dir import RunDir
from mocapkit.train.trainer import prepare_run

LATENT_DIM = 32


def load_clips(data: str | None, num_clips: int) -> list[Clip]:
    if data is None:
        return [synthetic_clip(f"SYNTH_{i:03d}", 100 + 40 * (i % 5), seed=i)
                for i in range(num_clips)]
    dataset = Dataset.open(data)
    return list(dataset.iter_clips(REFERENCE_ARRAYS, clip_ids=dataset.clip_ids[:num_clips],
                                   full_precision=True))


def env_alone_sps(clips: list[Clip], latents: list[np.ndarray], config: LowLevelTrainConfig,
                  seconds: float) -> float:
    env = TrackingEnv(clips, config.batch_size, config.env_config(), latents=latents, seed=0)
    rng = np.random.default_rng(0)
    env.reset()
    steps, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        env.step(rng.uniform(-1.0, 1.0, (env.num_envs, env.action_size)))
        steps += env.num_envs
    return steps / (time.perf_counter() - start)


def training_figures(clips: list[Clip], latents: list[np.ndarray], config: LowLevelTrainConfig,
                     warmup: int) -> dict[str, float]:
    """Mean figures of the log rows after the first ``warmup`` updates (one row per update)."""
    with tempfile.TemporaryDirectory() as workdir:
        run = RunDir(Path(workdir) / "run")
        ctx = DistContext(device=resolve_device(config.device))
        config = prepare_run(run, config, False, ctx)
        fit_lowlevel(config, LowLevelData(clips, latents), run, ctx)
        with open(run.log_path, newline="") as handle:
            rows = [r for r in csv.DictReader(handle) if int(r["step"]) > warmup]
    mean = {name: float(np.mean([float(r[name]) for r in rows]))
            for name in ("stepping_s", "inference_s", "update_s", "batch_s")}
    per_update = mean["batch_s"] + mean["update_s"]
    return {"env_samples_per_s": config.samples_per_step / per_update,
            "stepping_s": mean["stepping_s"], "inference_s": mean["inference_s"],
            "learning_s": mean["update_s"],
            "other_s": mean["batch_s"] - mean["stepping_s"] - mean["inference_s"],
            "updates_timed": len(rows)}


def _ddp_worker(rank: int, world_size: int, port: int, out: str, config: LowLevelTrainConfig,
                clips: list[Clip], latents: list[np.ndarray]) -> None:
    import os

    from mocapkit.train.distributed import setup_distributed, teardown_distributed

    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), RANK=str(rank),
                      WORLD_SIZE=str(world_size), LOCAL_RANK=str(rank))
    torch.set_num_threads(1)
    ctx = setup_distributed("cpu")
    run = RunDir(out)
    fit_lowlevel(prepare_run(run, config, False, ctx), LowLevelData(clips, latents), run, ctx)
    teardown_distributed()


def processes_samples_per_s(clips: list[Clip], latents: list[np.ndarray],
                            config: LowLevelTrainConfig, processes: int, warmup: int) -> float:
    """Environment samples/s of ``processes`` gloo DDP processes together: rank 0's log rows
    after ``warmup`` steps (their samples_per_s already counts every rank's samples)."""
    import socket

    import torch.multiprocessing as mp

    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    with tempfile.TemporaryDirectory() as workdir:
        out = str(Path(workdir) / "run")
        mp.spawn(_ddp_worker, args=(processes, port, out, config, clips, latents),
                 nprocs=processes, join=True)
        with open(RunDir(out).log_path, newline="") as handle:
            rows = [r for r in csv.DictReader(handle) if int(r["step"]) > warmup]
    return float(np.mean([float(r["samples_per_s"]) for r in rows]))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--envs", type=int, default=16, help="humanoids (trajectories/update)")
    parser.add_argument("--updates", type=int, default=20, help="timed V-MPO updates per size")
    parser.add_argument("--warmup", type=int, default=2, help="untimed first updates")
    parser.add_argument("--sizes", default="256,1024", help="hidden units (4 layers each)")
    parser.add_argument("--clips", type=int, default=8)
    parser.add_argument("--data", default=None, help="motion dataset (default: synthetic clips)")
    parser.add_argument("--env-seconds", type=float, default=5.0, help="baseline duration")
    parser.add_argument("--threads", type=int, default=1, help="torch intra-op threads")
    parser.add_argument("--device", default="cpu", choices=("cpu", "cuda"),
                        help="where the networks run (the environment is always on CPU)")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument("--processes", type=int, default=2,
                        help="also time the cpu preset (PPO, 2 x 512) in 1 and this many gloo "
                             "processes (0: skip)")
    args = parser.parse_args()

    torch.set_num_threads(args.threads)
    clips = load_clips(args.data, args.clips)
    rng = np.random.default_rng(0)
    latents = [np.tanh(rng.normal(size=(c.num_frames, LATENT_DIM))).astype(np.float32)
               for c in clips]
    base = LowLevelTrainConfig(steps=args.warmup + args.updates, batch_size=args.envs,
                               latent_dim=LATENT_DIM, log_every=1, checkpoint_every=10**9,
                               device=args.device, eval_envs=args.clips,
                               threads=args.threads)
    result: dict = {"env_alone_sps": round(env_alone_sps(clips, latents, base,
                                                         args.env_seconds), 1)}
    for hidden in (int(h) for h in args.sizes.split(",")):
        config = dataclasses.replace(base, hidden=hidden, layers=4)
        figures = training_figures(clips, latents, config, args.warmup)
        result[f"mlp_4x{hidden}"] = {k: round(v, 4) if isinstance(v, float) else v
                                     for k, v in figures.items()}
        result[f"mlp_4x{hidden}"]["vs_env_alone"] = round(
            figures["env_samples_per_s"] / result["env_alone_sps"], 3)
    if args.processes:
        per = lowlevel_preset("cpu").ppo.steps_per_iteration  # minibatch steps per iteration
        steps = per * (args.warmup + args.updates)
        cpu = lowlevel_preset("cpu", steps=steps, latent_dim=LATENT_DIM, log_every=per,
                              checkpoint_every=per * 10**6, eval_every=0, device="cpu",
                              eval_envs=args.clips, threads=1, bc_steps=0)
        one = processes_samples_per_s(clips, latents, cpu, 1, per * args.warmup)
        many = processes_samples_per_s(clips, latents, cpu, args.processes, per * args.warmup)
        result.update({"one_process_samples_per_s": round(one, 1),
                       f"{'two' if args.processes == 2 else args.processes}_process_samples_per_s":
                           round(many, 1),
                       "process_speedup": round(many / one, 3)})
    result.update(num_envs=args.envs, unroll=base.vmpo.unroll, torch_threads=args.threads,
                  device=args.device,
                  clips="synthetic" if args.data is None else args.data)
    if args.json:
        print(json.dumps(result))
        return
    print(f"{len(clips)} clips ({result['clips']}), {args.envs} envs x {base.vmpo.unroll} "
          f"steps per update, {args.threads} torch thread(s), one process, networks on "
          f"{args.device}")
    print(f"environment alone (random actions): {result['env_alone_sps']:.0f} samples/s")
    print(f"{'networks':<12}{'samples/s':>11}{'vs env':>8}{'stepping':>10}{'inference':>11}"
          f"{'learning':>10}{'other':>8}   (s per update)")
    for key, row in result.items():
        if key.startswith("mlp_"):
            print(f"{key[4:]:<12}{row['env_samples_per_s']:>11.0f}{row['vs_env_alone']:>8.2f}"
                  f"{row['stepping_s']:>10.3f}{row['inference_s']:>11.3f}"
                  f"{row['learning_s']:>10.3f}{row['other_s']:>8.3f}")
    print("target: >= 1,000 env samples/s per core end to end with 4x256 networks")
    if args.processes:
        key = next(k for k in result if k.endswith("_process_samples_per_s")
                   and not k.startswith("one"))
        print(f"cpu preset (PPO 2x512, {lowlevel_preset('cpu').batch_size} envs per process): "
              f"1 process "
              f"{result['one_process_samples_per_s']:.0f} samples/s, {args.processes} processes "
              f"{result[key]:.0f} ({result['process_speedup']:.2f}x; target >= 1.8x)")


if __name__ == "__main__":
    main()
