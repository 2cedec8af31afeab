"""`mocapkit plot DATASET --out PNG`: a figure of a dataset, by its kind."""

from __future__ import annotations

from pathlib import Path

import typer

from mocapkit.cli.common import command, console
from mocapkit.errors import UsageError


@command(reads=True)
def plot(
    dataset: Path = typer.Argument(..., help="A dataset directory: a `motion` dataset (from "
                                             "`mocapkit convert` or `sample`) or an AntMaze "
                                             "`offline` dataset (from `mocapkit d4rl import`)."),
    out: Path = typer.Option(..., "--out", "-o", help="New PNG file."),
    clip: str = typer.Option(None, "--clip", help="Motion datasets: the clip to draw (default: "
                             "the first)."),
) -> None:
    """Draw a dataset. Motion: one clip's root path from above and a filmstrip of side-view stick
    figures at evenly spaced frames. AntMaze: the maze with every episode's XY path (its
    coverage).

    Example: mocapkit plot data/v2020 --clip CMU_001_01 --out clip.png
    """
    from mocapkit.offline.training import dataset_env_family
    from mocapkit.shards.dataset import Dataset

    if out.exists():
        raise UsageError(f"--out {out} already exists; choose a new file")
    opened = Dataset.open(dataset)
    if opened.kind == "motion":
        from mocapkit.plots.motion import MotionView, plot_clip

        clip_id = clip or opened.clip_ids[0]
        if clip_id not in opened.clip_ids:
            raise UsageError(f"--clip {clip_id}: no such clip in {dataset}")
        arrays = opened.read_clip(clip_id, ["position", "quaternion", "body_positions"])
        plot_clip(MotionView.of_arrays(clip_id, arrays.arrays, arrays.dt), out)
    elif opened.kind == "offline" and dataset_env_family(opened) == "antmaze":
        from mocapkit.plots.antmaze import plot_antmaze_dataset

        if clip is not None:
            raise UsageError("--clip is for motion datasets; an AntMaze plot draws every "
                             "episode")
        plot_antmaze_dataset(opened, out)
    else:
        kind = opened.kind if opened.kind != "offline" else \
            f"offline {dataset_env_family(opened) or 'unknown-environment'}"
        raise UsageError(f"mocapkit plot draws motion and AntMaze offline datasets; {dataset} "
                         f"is a {kind} dataset")
    console.print(f"-> {out}", highlight=False)


@command()
def compare(
    runs: list[Path] = typer.Argument(..., help="`train highlevel` runs (any tasks, "
                                                "integrations and seeds)."),
    out: Path = typer.Option(..., "--out", "-o", help="New PNG file."),
) -> None:
    """Draw high-level runs side by side: evaluation success rate and return against samples,
    one line per integration (the mean over its seeds, their range shaded), and print a table
    of each integration's mean over its last 3 evaluations.

    Example: mocapkit compare runs/none-seed0 runs/options-seed0 runs/options-seed1 --out cmp.png
    """
    from mocapkit.plots.compare import format_summary, plot_comparison, read_curve, summary

    if out.exists():
        raise UsageError(f"--out {out} already exists; choose a new file")
    curves = [read_curve(run) for run in runs]
    plot_comparison(curves, out)
    console.print(format_summary(summary(curves)), highlight=False, markup=False)
    console.print(f"-> {out}", highlight=False)

