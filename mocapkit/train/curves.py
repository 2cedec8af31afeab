"""RUN/curves.png: a run's learning curves from its log.csv, one small panel per logged figure
(training terms, with the matching ``val_*`` column drawn in the same panel), against steps.

Drawn with matplotlib's Agg canvas (no display, no global pyplot state); `mocapkit.train.trainer
.train` writes it at the end of every run. `plot_panels` is the one curve writer: the high
level's and the goal-reaching ant's curves (against environment samples) use it too.
"""

from __future__ import annotations

import csv
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from mocapkit.fileio import atomic_path

CURVES_NAME = "curves.png"
BOOKKEEPING = ("step", "lr", "threads", "steps_per_s", "batch_s", "update_s", "stepping_s",
               "inference_s")
"""log.csv columns that are not learning curves (samples_per_s is kept: the throughput)."""
MAX_PANELS = 20


def unit_of(name: str) -> str:
    """The unit a figure's name says it has ("" when it says none)."""
    for suffix, unit in (("_cm", "cm"), ("_deg", "deg"), ("per_s", "1/s"), ("_per_dim", "nats"),
                         ("_m", "m"), ("_s", "s")):
        if name.endswith(suffix):
            return unit
    return ""


def read_log(path: Path) -> dict[str, list[tuple[float, float]]]:
    """log.csv as column -> [(step, value)] over the rows where the column has a number."""
    with open(path, newline="") as handle:
        rows = list(csv.DictReader(handle))
    columns: dict[str, list[tuple[float, float]]] = {}
    for row in rows:
        step = float(row["step"])
        for name, text in row.items():
            if name == "step" or text in (None, ""):
                continue
            try:
                value = float(text)
            except ValueError:
                continue
            if math.isfinite(value):
                columns.setdefault(name, []).append((step, value))
    return columns


@dataclass
class Panel:
    """One plot of `plot_panels`: its ``title``, y label, and lines (label, xs, ys, style)."""

    title: str
    y_label: str
    lines: list[tuple[str, Sequence[float], Sequence[float], str]]
    reference: float | None = None  # a dashed horizontal line (a target)
    y_limits: tuple[float, float] | None = None


def plot_panels(panels: Sequence[Panel], out: str | Path, x_label: str, title: str = "",
                columns: int = 4) -> Path:
    """Draw ``panels`` into the PNG ``out`` (at most ``columns`` a row), written atomically:
    the one curve writer of every trainer (matplotlib's Agg canvas, no pyplot state)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    cols = max(1, min(columns, len(panels)))
    rows = max(1, math.ceil(len(panels) / cols))
    figure = Figure(figsize=(3.6 * cols, 2.7 * rows + 0.4), layout="constrained")
    FigureCanvasAgg(figure)
    if title:
        figure.suptitle(title)
    for index, panel in enumerate(panels):
        axes = figure.add_subplot(rows, cols, index + 1)
        for label, xs, ys, style in panel.lines:
            axes.plot(xs, ys, style, markersize=3, linewidth=1.2, label=label)
        if panel.reference is not None:
            axes.axhline(panel.reference, color="grey", linestyle="--", linewidth=0.8)
        if panel.y_limits is not None:
            axes.set_ylim(*panel.y_limits)
        axes.set_title(panel.title, fontsize=9)
        axes.set_xlabel(x_label, fontsize=8)
        axes.set_ylabel(panel.y_label, fontsize=8)
        axes.tick_params(labelsize=7)
        axes.grid(alpha=0.3)
        if len(panel.lines) > 1:
            axes.legend(fontsize=7)
    out = Path(out)
    with atomic_path(out) as tmp:
        figure.savefig(tmp, format="png", dpi=100)
    return out


def plot_curves(log: str | Path, out: str | Path, x_label: str = "optimizer steps",
                title: str = "") -> Path | None:
    """Draw ``log`` (a log.csv) into the PNG ``out``, a panel per figure (training and
    validation together); None (nothing written) when the log has no rows."""
    columns = read_log(Path(log))
    train = [n for n in columns if not n.startswith("val_") and n not in BOOKKEEPING]
    alone = [n for n in columns if n.startswith("val_") and n[4:] not in columns]
    names = (sorted(train, key=lambda n: (n != "loss", n)) + sorted(alone))[:MAX_PANELS]
    if not names:
        return None
    panels = []
    for name in names:
        series = [(name, "validation", "o-")] if name.startswith("val_") else \
            [(name, "train", "-")] + ([(f"val_{name}", "validation", "o-")]
                                      if f"val_{name}" in columns else [])
        lines = [(label, *zip(*columns[column]), style) for column, label, style in series]
        panels.append(Panel(name, unit_of(name) or "value", lines))
    return plot_panels(panels, out, x_label, title)
