"""Re-measure every benchmark in one run and write the table of docs/benchmarks.md.

Each ``benchmarks/<name>.py --json`` runs in its own process, one after another (never two at
once: they would share the cores), and its JSON object is kept whole in the output's JSON
file; the table shows each benchmark's numeric top-level figures and those one level down.
The machine (CPU model, cores, load averages before and after each benchmark) is written beside
them: a figure measured under load says so.

Usage: ``python benchmarks/run_all.py [--only convert,shards] [--out docs/benchmarks_measured.md]``
(about 30-60 minutes for all of them on a quiet 2-core machine).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

from mocapkit.fileio import atomic_path, write_json_atomic

HERE = Path(__file__).resolve().parent
BENCHMARKS = ("convert", "shards", "tracking_env", "lowlevel", "antgoal", "train", "generate",
              "offline", "highlevel", "plan", "tasks", "teacher", "under_load")


def cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def figures(result: dict, prefix: str = "") -> list[str]:
    """``key value`` of the numeric entries, one level of nesting deep."""
    out = []
    for key, value in result.items():
        if isinstance(value, bool):
            continue
        if isinstance(value, (int, float)):
            out.append(f"{prefix}{key} {value:,.4g}" if isinstance(value, float)
                       else f"{prefix}{key} {value:,}")
        elif isinstance(value, dict) and not prefix:
            out.extend(figures(value, prefix=f"{key}."))
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--only", default=None, help="comma-separated benchmark names")
    parser.add_argument("--out", default=str(HERE.parent / "docs" / "benchmarks_measured.md"))
    args = parser.parse_args()
    names = args.only.split(",") if args.only else list(BENCHMARKS)
    unknown = sorted(set(names) - set(BENCHMARKS))
    if unknown:
        parser.error(f"unknown benchmarks {unknown}; known: {', '.join(BENCHMARKS)}")
    rows, raw = [], {}
    for name in names:
        load_before = os.getloadavg()[0]
        start = time.monotonic()
        done = subprocess.run([sys.executable, str(HERE / f"{name}.py"), "--json"],
                              capture_output=True, text=True)
        seconds = time.monotonic() - start
        load_after = os.getloadavg()[0]
        if done.returncode != 0:
            raise SystemExit(f"benchmarks/{name}.py failed ({done.returncode}):\n{done.stderr}")
        result = json.loads(done.stdout.strip().splitlines()[-1])
        raw[name] = {"result": result, "seconds": seconds, "load_before": load_before,
                     "load_after": load_after}
        rows.append(f"| `benchmarks/{name}.py` | {'; '.join(figures(result))} | "
                    f"{seconds:.0f} s, load {load_before:.1f} -> {load_after:.1f} |")
        print(rows[-1], flush=True)
    machine = (f"{cpu_model()}, {os.cpu_count()} cores, Python {platform.python_version()}, "
               f"{time.strftime('%Y-%m-%d')}")
    table = "\n".join([
        "# Benchmarks, re-measured (`python benchmarks/run_all.py`)", "",
        f"Machine: {machine}. Each benchmark ran alone; the load averages before and after it "
        "say whether anything else shared the machine.", "",
        "| benchmark | figures (`--json`) | time, 1-minute load average |", "|---|---|---|",
        *rows, ""])
    out = Path(args.out)
    with atomic_path(out) as tmp:
        tmp.write_text(table)
    write_json_atomic(out.with_suffix(".json"), {"machine": machine, **raw}, indent=1)
    print(f"-> {out}")


if __name__ == "__main__":
    main()
