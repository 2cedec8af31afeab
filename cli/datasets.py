"""`mocapkit inspect`, `mocapkit validate`, `mocapkit export`."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import typer
from rich.table import Table

from mocapkit.cli.common import EXIT_OK, EXIT_REJECTED, command, console


def _inspect_json(dataset) -> dict:
    manifest = dataset.manifest
    stats = {}
    for name, feature_stats in manifest.statistics.items():
        if feature_stats.count:
            stats[name] = {"count": feature_stats.count,
                           "mean": feature_stats.mean.tolist(), "std": feature_stats.std.tolist(),
                           "min": feature_stats.min.tolist(), "max": feature_stats.max.tolist()}
    return {
        "path": str(dataset.root), "kind": manifest.kind, "formats": manifest.formats,
        "features": [spec.to_json() for spec in manifest.features],
        "totals": {"clips": len(manifest.clips), "frames": manifest.total_frames,
                   "seconds": manifest.total_seconds},
        "clips": [{"id": e.id, "frames": e.frames, "seconds": e.duration, "dt": e.dt,
                   "source": e.source.get("path"), "h5_shard": e.h5_shard,
                   "mcap_shard": e.mcap_shard, "license": e.license, "report": e.report}
                  for e in manifest.clips],
        "statistics": stats,
        "provenance": manifest.provenance,
    }


@command()
def inspect(
    path: Path = typer.Argument(..., help="Dataset directory, manifest.json, or one shard."),
    as_json: bool = typer.Option(False, "--json", help="Print one JSON object (for scripts)."),
) -> None:
    """Show a dataset's clips (id, frames, seconds, source), totals and per-feature statistics.

    Example: mocapkit inspect data/v2020 --json
    """
    from mocapkit.shards.dataset import Dataset

    with Dataset.open(path) as dataset:
        info = _inspect_json(dataset)
    if as_json:
        typer.echo(json.dumps(info, indent=1))
        return
    clips = Table(title=f"{info['path']} ({info['kind']}, {'+'.join(info['formats'])})")
    for column in ("clip", "frames", "seconds", "source"):
        clips.add_column(column, justify="right" if column in ("frames", "seconds") else "left")
    for clip in info["clips"]:
        clips.add_row(clip["id"], f"{clip['frames']:,}", f"{clip['seconds']:.2f}",
                      str(clip["source"] or ""))
    totals = info["totals"]
    clips.add_section()
    clips.add_row(f"{totals['clips']} clips", f"{totals['frames']:,}",
                  f"{totals['seconds']:.2f}", f"{totals['seconds'] / 3600:.3f} h")
    console.print(clips)
    if info["statistics"]:
        stats = Table(title="feature statistics (over all elements)")
        for column in ("feature", "shape", "units", "mean", "std", "min", "max"):
            stats.add_column(column)
        specs = {spec["name"]: spec for spec in info["features"]}
        for name, values in info["statistics"].items():
            spec = specs[name]
            stats.add_row(name, "x".join(map(str, spec["shape"])), spec["units"],
                          f"{np.mean(values['mean']):.4g}", f"{np.mean(values['std']):.4g}",
                          f"{np.min(values['min']):.4g}", f"{np.max(values['max']):.4g}")
        console.print(stats)


@command()
def validate(
    path: Path = typer.Argument(..., help="Dataset directory or one shard."),
) -> None:
    """Re-hash shards against the manifest and check schema, shapes, NaN/Inf, dt consistency
    and dm_control loadability. Exit 0 when clean, 1 naming the first bad item.

    Example: mocapkit validate data/v2020
    """
    from mocapkit.shards.validate import validate as run_validate

    with console.status("validating..."):
        report = run_validate(path, stop_at_first=True)
    if report.ok:
        checked = report.checked
        console.print(f"[green]OK[/] {path}: {checked['shards']} shards, {checked['clips']} "
                      f"clips, {checked['frames']:,} frames")
        raise typer.Exit(EXIT_OK)
    console.print(f"[bold red]INVALID[/] {report.problems[0]}", highlight=False)
    raise typer.Exit(EXIT_REJECTED)


@command(writes=True, reads=True)
def export(
    path: Path = typer.Argument(..., help="Dataset directory."),
    format: str = typer.Option(..., "--format", help="Target shard format: h5 or mcap."),
    out: Path = typer.Option(..., "--out", "-o", help="New output dataset directory."),
) -> None:
    """Rewrite a dataset in the other shard format, with a new manifest (training arrays are
    carried bit for bit).

    Example: mocapkit export data/v2020 --format mcap --out data/v2020-mcap
    """
    from mocapkit.shards.rewrite import export_dataset

    with console.status(f"exporting to {format}..."):
        manifest = export_dataset(path, format, out)
    console.print(f"exported {len(manifest.clips)} clips ({manifest.total_frames:,} frames) as "
                  f"{format} -> {out}")
