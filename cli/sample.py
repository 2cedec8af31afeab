"""`mocapkit sample`: continue a real clip with the prior and write the motion."""

from __future__ import annotations

from pathlib import Path

import typer
from rich.table import Table

from mocapkit.cli.common import command, console


@command(writes=True, reads=True)
def sample(
    prior: Path = typer.Option(..., "--prior", help="Trained prior run (`train prior`)."),
    vae: Path = typer.Option(None, "--vae", help="VAE run that decodes (default: the encoder "
                             "of the latents the prior was trained on)."),
    data: Path = typer.Option(None, "--data", help="Motion dataset holding the context clip "
                              "(default: the dataset those latents encode)."),
    context: str = typer.Option(..., "--from", help="CLIP_ID:FRAME: continue the clip from "
                                "frame FRAME (0-based); the frames before it are the context."),
    seconds: float = typer.Option(..., "--seconds", "-s", help="Seconds to generate."),
    count: int = typer.Option(4, "--count", min=1, help="Continuations to sample."),
    out: Path = typer.Option(..., "--out", "-o", help="New motion dataset directory."),
    temperature: float = typer.Option(1.0, "--temperature", min=0.0, help="Sampling "
                                      "temperature (0: the most likely component's mean)."),
    seed: int = typer.Option(None, "--seed", help="Seed of the sampler (default 0)."),
    context_frames: int = typer.Option(None, "--context-frames", min=1, help="Frames before "
                                       "FRAME encoded as context (default: the prior's "
                                       "seq_len)."),
    with_context: bool = typer.Option(True, "--with-context/--without-context", help="Write "
                                      "the real context frames before each continuation."),
    format: str = typer.Option("both", "--format", help="Shard format: h5, mcap or both."),
    device: str = typer.Option("auto", "--device", help="auto (CUDA when available), cpu or "
                               "cuda."),
) -> None:
    """Continue a real clip with the latent prior, decode with the VAE, and write the COUNT
    continuations as a V2020 `motion` dataset (HDF5 + MCAP, viewable in Foxglove).

    Clip CLIP_fromFRAME_sampleK holds the real context frames (unless
    --without-context), then the generated ones, the root integrated from the last context
    pose. Its report (the clip's "report" in OUT/manifest.json, summarised here) gives
    context_frames and the plausibility of the generated frames: joint-limit violations, foot
    skate, ground offset and penetration.

    Example: mocapkit sample --prior runs/prior --from CMU_001_01:300 --seconds 5 --count 4
    --out runs/samples
    """
    from mocapkit.pipelines.representation import SampleConfig, sample_stage
    from mocapkit.shards.dataset import Dataset
    from mocapkit.shards.writer import parse_formats

    config = SampleConfig(
        prior=str(prior), out=str(out), context=context, seconds=seconds, num_samples=count,
        vae=str(vae) if vae else None, data=str(data) if data else None,
        temperature=temperature, seed=0 if seed is None else seed, context_frames=context_frames,
        include_context=with_context, device=device, formats=parse_formats(format))
    with console.status("sampling..."):
        path = sample_stage(config)
    manifest = Dataset.open(path).manifest
    table = Table(title=f"samples -> {path}", caption="limits: frames with a hinge out of "
                  "range, largest excess; feet: skate, offset to the floor, penetration")
    table.add_column("clip", no_wrap=True)
    for column in ("frames", "limits", "deg", "skate cm/s", "offset cm", "below cm"):
        table.add_column(column, justify="right")
    for entry in manifest.clips:
        r = entry.report
        table.add_row(entry.id, str(entry.frames), str(r["joint_limit_violation_frames"]),
                      f"{r['max_joint_limit_violation_deg']:.2f}",
                      f"{r['foot_skate_cm_per_s']:.1f}", f"{r['ground_offset_cm']:.1f}",
                      f"{r['max_penetration_cm']:.1f}")
    console.print(table)
