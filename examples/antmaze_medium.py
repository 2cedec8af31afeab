"""AntMaze medium diverse made locally with the shipped goal-reaching ant, and what it teaches.

For each data source -- ``policy`` (the goal-reaching ant mocapkit ships, the waypoint planner,
N(0, 0.2^2) action noise: Minari's v1 procedure) and ``random`` (uniform random actions, the
same procedure otherwise) -- the D4RL pipeline: ``d4rl generate antmaze --maze medium --mode
diverse`` -> ``d4rl import`` -> ``train bc`` -> ``d4rl eval`` with latents re-enacted from
demonstrations (each from the demonstration's own start state and goal) on ``--episodes``
fixed seeds. Prints and writes OUT/summary.json (the share of episodes that reach their goal,
BC success per source and their ratio, wall and CPU seconds per stage) and OUT/antmaze_medium.png
(the policy data's coverage and the two success rates).

    python examples/antmaze_medium.py --out runs/antmaze_medium [--samples 1000000]
        [--random-samples 1000000] [--bc-steps 200000] [--episodes 50]

Each stage that already has its output (the Minari dataset under $MINARI_DATASETS_PATH, the
imported dataset, the BC run's metrics.json, its eval.json) is reused, so an interrupted run
continues where it stopped; ``--overwrite`` deletes OUT first (the Minari datasets stay).
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from pathlib import Path

import torch

SOURCES = ("policy", "random")


def timed(function, *args, **kwargs):
    """(result, CPU seconds of this process (all threads), wall seconds)."""
    cpu, wall = time.process_time(), time.perf_counter()
    result = function(*args, **kwargs)
    return result, time.process_time() - cpu, time.perf_counter() - wall


def generate_dataset(dataset_id: str, samples: int, policy: str, envs: int, seed: int
                     ) -> dict:
    """The Minari dataset ``dataset_id`` (generated unless it exists) and its episode counts."""
    import minari

    from mocapkit.offline.generate import GenerateConfig, generate
    from mocapkit.offline.minari_io import minari_root
    from mocapkit.progress import Progress

    if not (minari_root() / dataset_id).exists():
        bar = Progress(f"generating {dataset_id}", samples, unit="samples")
        try:
            generate(GenerateConfig(maze="medium", mode="diverse", dataset_id=dataset_id,
                                    samples=samples, policy=policy, envs=envs, seed=seed),
                     progress=lambda done, total, successes: bar.update(
                         done, total, **{"episodes at the goal": successes}))
        finally:
            bar.close()
    record = minari.load_dataset(dataset_id).storage.metadata["mocapkit_generate"]
    episodes = -(-record["samples"] // record["max_episode_steps"])
    return {"dataset_id": dataset_id, "samples": record["samples"], "episodes": episodes,
            "successful_episodes": record["successful_episodes"],
            "episodes_reaching_goal": record["successful_episodes"] / episodes,
            "policy": record["policy"], "policy_sha256": record["policy_sha256"]}


def run_source(name: str, dataset_id: str, samples: int, policy: str, args, out: Path,
               times: dict) -> dict:
    """Generate -> import -> train bc -> eval for one data source; returns its figures."""
    from mocapkit.offline.minari_io import import_minari
    from mocapkit.offline.models import bc_config
    from mocapkit.pipelines.offline import evaluate_policy, train_bc_stage

    stage_times = times.setdefault(name, {})

    def stage(label: str, done: bool, function, *call_args, **call_kwargs):
        if done:
            return None
        result, cpu, wall = timed(function, *call_args, **call_kwargs)
        stage_times[label] = {"wall_s": round(wall, 1), "cpu_s": round(cpu, 1)}
        return result

    figures = stage("generate", False, generate_dataset, dataset_id, samples, policy,
                    args.envs, args.seed)
    data, bc = out / f"{name}_data", out / f"{name}_bc"
    stage("import", (data / "manifest.json").exists(), import_minari, dataset_id, data)
    config = bc_config("antmaze", steps=args.bc_steps, device="cpu", threads=args.threads,
                       checkpoint_every=5000, log_every=100, seed=args.seed)
    if not (bc / "metrics.json").exists():
        resume = (bc / "checkpoints").is_dir() and any((bc / "checkpoints").iterdir())
        stage("train_bc", False, train_bc_stage, config, data, bc, resume=resume)
    report_path = bc / "eval.json"
    if not report_path.exists() or json.loads(report_path.read_text()).get(
            "episodes") != args.episodes:
        stage("eval", False, evaluate_policy, bc, episodes=args.episodes, seed=args.seed)
    report = json.loads(report_path.read_text())
    bc_metrics = json.loads((bc / "metrics.json").read_text())
    reenacted = report["sources"]["reenactment"]
    figures.update(data=str(data.resolve()), bc_run=str(bc.resolve()),
                   bc_steps=bc_metrics.get("steps"),
                   bc_val_action_error=bc_metrics.get("val_action_error"),
                   bc_success_rate=reenacted["success_rate"],
                   eval_episodes=reenacted["episodes"])
    return figures


def plot_summary(summary: dict, out: Path) -> Path | None:
    """antmaze_medium.png: the policy data's XY paths in the maze and BC success per source
    (None without matplotlib)."""
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return None
    from mocapkit.plots.antmaze import plot_antmaze_dataset

    coverage = plot_antmaze_dataset(summary["policy"]["data"], out / "policy_coverage.png")
    figure, (left, right) = plt.subplots(1, 2, figsize=(11, 4.5),
                                         gridspec_kw={"width_ratios": [1.4, 1]})
    left.imshow(plt.imread(coverage))
    left.set_axis_off()
    left.set_title(f"shipped policy data: {summary['policy']['episodes_reaching_goal']:.0%} of "
                   "episodes reach their goal")
    names = [name for name in SOURCES if name in summary]
    rates = [summary[name]["bc_success_rate"] for name in names]
    right.bar([f"{name} data\n({summary[name]['samples']:,} steps)" for name in names], rates,
              color=["tab:green", "tab:grey"][:len(names)])
    for x, rate in enumerate(rates):
        right.text(x, rate + 0.01, f"{rate:.2f}", ha="center")
    right.axhline(0.2, color="grey", linestyle="--", linewidth=0.8)
    right.set(ylim=(0, 1), ylabel="BC success (re-enacted latents)",
              title=f"train bc -> d4rl eval, {summary['policy']['eval_episodes']} seeds")
    figure.tight_layout()
    path = out / "antmaze_medium.png"
    figure.savefig(path, dpi=110)
    plt.close(figure)
    return path


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("runs/antmaze_medium"))
    parser.add_argument("--overwrite", action="store_true", help="delete --out first")
    parser.add_argument("--samples", type=int, default=1_000_000, help="policy data (D4RL: 1M)")
    parser.add_argument("--random-samples", type=int, default=1_000_000,
                        help="random-action data")
    parser.add_argument("--dataset-id", default="mocapkit/antmaze-medium-diverse-v1")
    parser.add_argument("--random-dataset-id", default="mocapkit/antmaze-medium-random-v1")
    parser.add_argument("--envs", type=int, default=1, help="generation processes")
    parser.add_argument("--bc-steps", type=int, default=200_000, help="paper: 0.2M")
    parser.add_argument("--episodes", type=int, default=50, help="evaluation seeds")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=1, help="torch intra-op threads")
    parser.add_argument("--sources", default=",".join(SOURCES),
                        help="comma-separated: policy, random")
    args = parser.parse_args(argv)
    if args.overwrite and args.out.exists():
        shutil.rmtree(args.out)
    args.out.mkdir(parents=True, exist_ok=True)
    torch.set_num_threads(args.threads)
    summary_path = args.out / "summary.json"
    summary = json.loads(summary_path.read_text()) if summary_path.exists() else {}
    times = summary.setdefault("times", {})
    plan = {"policy": (args.dataset_id, args.samples, "shipped"),
            "random": (args.random_dataset_id, args.random_samples, "random")}
    for name in args.sources.split(","):
        if name not in plan:
            print(f"unknown source {name!r} (policy, random)", file=sys.stderr)
            return 2
        dataset_id, samples, policy = plan[name]
        summary[name] = run_source(name, dataset_id, samples, policy, args, args.out, times)
        summary_path.write_text(json.dumps(summary, indent=2) + "\n")
        print(f"{name}: {json.dumps(summary[name])}", flush=True)
    if "policy" in summary and "random" in summary:
        random_rate = summary["random"]["bc_success_rate"]
        policy_rate = summary["policy"]["bc_success_rate"]
        summary["bc_success_ratio"] = (policy_rate / random_rate if random_rate > 0 else
                                       float("inf") if policy_rate > 0 else float("nan"))
        png = plot_summary(summary, args.out)
        summary_path.write_text(json.dumps(summary, indent=2) + "\n")
        checks = {
            "policy data: >= 80 % of episodes reach the goal":
                summary["policy"]["episodes_reaching_goal"] >= 0.8,
            "BC success >= 0.2": summary["policy"]["bc_success_rate"] >= 0.2,
            "BC success >= 3 x random data's": summary["bc_success_ratio"] >= 3,
        }
        for label, passed in checks.items():
            print(f"{'PASS' if passed else 'FAIL'}  {label}")
        print(f"-> {summary_path}" + (f", {png}" if png else ""))
    return 0


if __name__ == "__main__":
    sys.exit(main())
