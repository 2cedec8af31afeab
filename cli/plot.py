"""`mocapkit plot DATASET --out PNG`: a figure of a dataset, by its kind."""

from __future__ import annotations

from pathlib import Path

import typer

from mocapkit.cli.common import command, console
from mocapkit.errors import UsageError


@command(reads=True)
def plot(
    dataset: Path = typer.Argument(..., help="A dataset directory: an AntMaze `offline` dataset "
                                             "(from `mocapkit d4rl import`)."),
    out: Path = typer.Option(..., "--out", "-o", help="New PNG file."),
) -> None:
    """Draw a dataset: for AntMaze, the maze with every episode's XY path (its coverage).

    Example: mocapkit plot data/antmaze --out antmaze.png
    """
    from mocapkit.offline.plots import plot_antmaze_dataset
    from mocapkit.offline.training import dataset_env_family
    from mocapkit.shards.dataset import Dataset

    if out.exists():
        raise UsageError(f"--out {out} already exists; choose a new file")
    opened = Dataset.open(dataset)
    if opened.kind != "offline" or dataset_env_family(opened) != "antmaze":
        kind = opened.kind if opened.kind != "offline" else \
            f"offline {dataset_env_family(opened) or 'unknown-environment'}"
        raise UsageError(f"mocapkit plot draws AntMaze offline datasets for now; {dataset} is a "
                         f"{kind} dataset")
    plot_antmaze_dataset(opened, out)
    console.print(f"-> {out}", highlight=False)
