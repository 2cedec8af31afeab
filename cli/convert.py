"""`mocapkit convert` and `mocapkit merge`."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import typer
from rich.markup import escape
from rich.table import Table

from mocapkit.cli import common
from mocapkit.cli.common import (
    EXIT_OK,
    EXIT_REJECTED,
    command,
    console,
    err_console,
    fail,
    progress_bar,
)
from mocapkit.errors import UsageError
from mocapkit.sources.subsets import subset_names


@command(writes=True, reads=True)
def convert(
    sources: list[Path] = typer.Argument(..., help="AMC / AMASS .npz / dm_control .h5 / "
                                                   "DeepMimic .txt files or folders (recursed)."),
    out: Path = typer.Option(..., "--out", "-o", help="Output dataset directory."),
    format: str = typer.Option("both", "--format", help="Shard format: h5, mcap or both."),
    dt: float = typer.Option(0.03, "--dt", help="Output frame step in seconds; a whole "
                                                "multiple of the 0.005 s physics step."),
    subset: str = typer.Option(None, "--subset", help="Keep only a named clip subset: "
                               f"{', '.join(subset_names())}."),
    exclude: Path = typer.Option(None, "--exclude", help="Text file of clip ids to leave out."),
    asf: Path = typer.Option(None, "--asf", help="ASF skeleton for AMC files (default: "
                                                 "SUBJECT.asf beside each AMC)."),
    source_fps: float = typer.Option(120.0, "--source-fps", help="AMC frame rate in Hz."),
    canonicalize: bool = typer.Option(False, "--canonicalize", help="Start every clip at the "
                                      "origin facing +x (default: keep position and heading)."),
    loop_seconds: float = typer.Option(20.0, "--loop-seconds", help="DeepMimic cycles "
                                       "(\"Loop\": \"wrap\") are tiled to this many seconds."),
    workers: int = typer.Option(1, "--workers", "-j", min=1, help="Conversion processes."),
    partition: str = typer.Option(None, "--partition", help="Convert only the K-th of N slices "
                                  "of the inputs (K/N, 1-based); join with `mocapkit merge`."),
    strict: bool = typer.Option(False, "--strict", help="Stop at the first bad input (nothing "
                                "is written)."),
    shard_mb: float = typer.Option(256.0, "--shard-mb", help="Shard size target in MB "
                                   "(uncompressed training arrays; clips are never split)."),
) -> None:
    """Convert motion capture (CMU ASF/AMC, AMASS SMPL-H/SMPL-X .npz, dm_control .h5,
    DeepMimic motion .txt) to the V2020 humanoid: HDF5 + MCAP shards with a manifest.

    Re-running on an existing output converts only what changed. Exit 0 when every input
    converted, 1 when some were rejected (named in the summary), 2 for usage errors.

    Example: mocapkit convert ~/data/cmu --subset cmu_locomotion_small --out data/v2020 -j 2

    Example: mocapkit convert deepmimic/humanoid3d_walk.txt deepmimic/walker --out data/dm
    """
    from mocapkit.pipelines.convert import ConvertConfig, parse_partition, run_convert
    from mocapkit.shards.writer import parse_formats

    config = ConvertConfig(
        sources=[str(s) for s in sources], out=str(out), formats=parse_formats(format), dt=dt,
        source_fps=source_fps, asf=str(asf) if asf else None, subset=subset,
        exclude=str(exclude) if exclude else None, canonicalize=canonicalize,
        loop_seconds=loop_seconds, workers=workers, partition=parse_partition(partition),
        strict=strict, shard_bytes=int(shard_mb * 1e6))
    if source_fps <= 0:
        raise UsageError("--source-fps must be positive")
    with progress_bar("converting", "files") as progress:
        result = run_convert(config, progress=progress)
    print_summary(result)
    if not result.written:
        raise fail(f"no clip converted: no dataset written to {out}", EXIT_REJECTED)
    raise typer.Exit(EXIT_REJECTED if result.rejected else EXIT_OK)


def print_summary(result) -> None:
    table = Table(title=f"convert -> {result.out}", show_header=False)
    table.add_column("what")
    table.add_column("value", overflow="fold")
    table.add_row("converted", str(len(result.converted)))
    table.add_row("up to date (reused)", str(len(result.reused)))
    table.add_row("filtered out (subset)", str(result.filtered))
    table.add_row("rejected", str(len(result.rejected)))
    table.add_row("clips in dataset", str(len(result.reports)))
    table.add_row("frames", f"{result.frames:,}")
    table.add_row("hours", f"{result.seconds / 3600:.3f}")
    for label, key, reduce in (
            ("frames with clipped joints", "clipped_frames", np.sum),
            ("max ground penetration (cm)", "max_penetration_cm", np.max),
            ("mean foot skate (cm/s)", "foot_skate_cm_per_s", np.mean),
            ("mean keypoint error (cm, AMASS, DeepMimic)", "keypoint_error_cm", np.mean)):
        values = [r[key] for r in result.reports.values() if key in r]
        if values:
            table.add_row(label, f"{reduce(values):.4g}")
    console.print(table)
    for rejection in result.rejected:
        console.print(f"[red]rejected[/] {escape(rejection.source)}: {escape(rejection.reason)}",
                      highlight=False)
        if rejection.bug and common.debug:
            err_console.print(rejection.traceback, highlight=False, markup=False)


@command(writes=True, reads=True)
def merge(
    datasets: list[Path] = typer.Argument(..., help="Datasets to combine (same kind/features)."),
    out: Path = typer.Option(..., "--out", "-o", help="New output dataset directory."),
) -> None:
    """Combine datasets (e.g. `convert --partition K/N` slices) without re-reading frames:
    shards are copied, clip lists concatenated, statistics added.

    Example: mocapkit merge part1 part2 part3 --out data/v2020
    """
    from mocapkit.shards.rewrite import merge_datasets

    manifest = merge_datasets(datasets, out)
    console.print(f"merged {len(datasets)} datasets: {len(manifest.clips)} clips, "
                  f"{manifest.total_frames:,} frames -> {out}")
