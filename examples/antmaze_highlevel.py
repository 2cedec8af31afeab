"""The paper's offline AntMaze experiment (§4.3, Fig. 8) at CPU scale, end to end.

generate medium-diverse (1M samples with the shipped goal-reaching ant, Minari's v1 procedure)
-> import -> encoder + BC -> encode -> offline prior -> one high-level SAC run (`cpu` preset) per
prior integration (none, explore, regularize, options) and seed, each step a `mocapkit` command
timed in CPU and wall seconds. Prints the comparison table and the acceptance check (every prior
integration's mean evaluation return over its last 3 evaluations beats `none`'s on every seed)
and writes OUT/summary.json and OUT/pipeline/compare.png. Re-running continues where it stopped
(the dataset is kept, the pipeline skips finished stages and resumes killed runs).

    python examples/antmaze_highlevel.py [--out runs/antmaze_highlevel] [--samples 150000]
        [--seeds 0,1] [--workers 2] [--dataset-id mocapkit/antmaze-medium-diverse-v1]

The Minari dataset goes to $MINARI_DATASETS_PATH (default ~/.minari/datasets). The paper's scale
is `--preset offline --samples 3000000` (README: its measured cost per sample).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

STAGES = ("import", "train_bc", "encode", "train_prior", "train_highlevel")


def mocapkit(*args: object) -> tuple[float, float, str]:
    """Run ``mocapkit ARGS`` (its output passed through); (CPU seconds of it and its children,
    wall seconds, its output). Exits on failure."""
    command = [sys.executable, "-m", "mocapkit.cli.app", *map(str, args)]
    print("$ mocapkit " + " ".join(map(str, args)), flush=True)
    before, wall = resource.getrusage(resource.RUSAGE_CHILDREN), time.perf_counter()
    process = subprocess.Popen(command, stdout=subprocess.PIPE, text=True)
    lines = []
    for line in process.stdout:
        print(line, end="", flush=True)
        lines.append(line)
    code = process.wait()
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if code != 0:
        sys.exit(f"mocapkit {args[0]} failed with exit code {code}")
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return cpu, time.perf_counter() - wall, "".join(lines)


def minari_root() -> Path:
    return Path(os.environ.get("MINARI_DATASETS_PATH", Path.home() / ".minari" / "datasets"))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("runs/antmaze_highlevel"))
    parser.add_argument("--dataset-id", default="mocapkit/antmaze-medium-diverse-v1")
    parser.add_argument("--dataset-samples", type=int, default=1_000_000)
    parser.add_argument("--generate-envs", type=int, default=2)
    parser.add_argument("--bc-steps", type=int, default=20_000,
                        help="BC optimizer steps (the paper's 200,000 take hours on a CPU)")
    parser.add_argument("--prior-steps", type=int, default=3_000,
                        help="prior optimizer steps (the paper's 1,000,000 take days on a CPU)")
    parser.add_argument("--preset", default="cpu")
    parser.add_argument("--samples", type=int, default=150_000, help="per high-level run")
    parser.add_argument("--seeds", default="0,1")
    parser.add_argument("--integrations", default="none,explore,regularize,options")
    parser.add_argument("--eval-every", type=int, default=15_000)
    parser.add_argument("--eval-episodes", type=int, default=20)
    parser.add_argument("--workers", type=int, default=2,
                        help="high-level runs trained at once, a process and a core each")
    args = parser.parse_args(argv)

    args.out.mkdir(parents=True, exist_ok=True)
    times_path = args.out / "times.json"  # each step's time when it last ran (kept across runs)
    times: dict[str, dict[str, float]] = \
        json.loads(times_path.read_text()) if times_path.is_file() else {}
    dataset = minari_root() / args.dataset_id
    if not (dataset / "data").is_dir():
        cpu, wall, _ = mocapkit("d4rl", "generate", "antmaze", "--maze", "medium", "--mode",
                                "diverse", "--samples", args.dataset_samples, "--dataset-id",
                                args.dataset_id, "--envs", args.generate_envs)
        times["generate"] = {"cpu_s": cpu, "wall_s": wall}
        times_path.write_text(json.dumps(times, indent=1))
    pipeline = args.out / "pipeline"
    settings = ["--bc-steps", args.bc_steps, "--prior-steps", args.prior_steps,
                "--highlevel-preset", args.preset, "--highlevel-samples", args.samples,
                "--seeds", args.seeds, "--integrations", args.integrations,
                "--highlevel-eval-every", args.eval_every, "--highlevel-eval-episodes",
                args.eval_episodes, "--highlevel-workers", args.workers, "--device", "cpu"]
    for stage in STAGES:  # one command per stage: each one's CPU time
        cpu, wall, output = mocapkit("run", "antmaze", args.dataset_id, "--out", pipeline,
                                     "--stages", stage, *settings)
        if f"ran {stage}" in output:
            times[stage] = {"cpu_s": cpu, "wall_s": wall}
            times_path.write_text(json.dumps(times, indent=1))

    from mocapkit.plots.compare import format_summary, read_curve, summary

    runs = sorted((pipeline / "highlevel").iterdir())
    rows = summary([read_curve(run) for run in runs])
    none = next((row for row in rows if row["integration"] == "none"), None)
    accepted = {}
    if none is not None:
        for row in rows:
            if row["integration"] != "none":
                accepted[row["integration"]] = all(
                    mine > theirs for mine, theirs in zip(row["return_last3_per_seed"],
                                                          none["return_last3_per_seed"]))
    total_cpu_h = sum(t["cpu_s"] for t in times.values()) / 3600
    result = {"settings": {k: str(v) if isinstance(v, Path) else v for k, v in vars(args).items()},
              "times": times,
              "cpu_hours_total": total_cpu_h, "summary": rows,
              "beats_none_on_every_seed": accepted, "compare_png": str(pipeline / "compare.png")}
    (args.out / "summary.json").write_text(json.dumps(result, indent=1))
    print(format_summary(rows))
    for stage, spent in times.items():
        print(f"{stage:16s} {spent['cpu_s'] / 60:7.1f} CPU-min  {spent['wall_s'] / 60:7.1f} "
              "wall-min")
    print(f"total {total_cpu_h:.2f} CPU-hours (each step when it last ran)")
    for integration, ok in accepted.items():
        print(f"{integration}: {'beats' if ok else 'does NOT beat'} none's last-3 return on "
              "every seed")
    print(f"-> {pipeline / 'compare.png'}, {args.out / 'summary.json'}")
    return 0 if accepted and all(accepted.values()) else 1


if __name__ == "__main__":
    sys.exit(main())
