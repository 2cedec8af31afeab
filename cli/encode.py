"""`mocapkit encode`: a dataset through a trained encoder into an encoded-latent dataset."""

from __future__ import annotations

from pathlib import Path

import typer

from mocapkit.cli.common import command, console, progress_bar


@command(writes=True, reads=True)
def encode(
    model: Path = typer.Option(..., "--model", "-m", help="Trained encoder run: a `train vae` "
                               "run (or an offline `train bc` run)."),
    data: Path = typer.Option(None, "--data", help="Dataset to encode (default: the dataset "
                              "the VAE was trained on)."),
    out: Path = typer.Option(..., "--out", "-o", help="New latent dataset directory."),
    format: str = typer.Option("both", "--format", help="Shard format: h5, mcap or both."),
    device: str = typer.Option("auto", "--device", help="auto (CUDA when available), cpu or "
                               "cuda."),
    allow_other_data: bool = typer.Option(False, "--allow-other-data", help="Encode a dataset "
                                          "the VAE was not trained on (default: a provenance "
                                          "error)."),
) -> None:
    """Encode every clip whole (model in eval mode) into a `latent` dataset: per frame the
    posterior mean and std (pre-tanh) and latent = tanh(mean), same clip ids and frame counts
    as the source, provenance (source manifest sha256, encoder run and checkpoint sha256) in
    its manifest. The model type comes from RUN/config.json.

    Example: mocapkit encode --model runs/vae --data data/v2020 --out data/latents
    """
    from mocapkit.data.latents import latent_dim
    from mocapkit.pipelines.representation import encode_stage
    from mocapkit.shards.dataset import Dataset
    from mocapkit.shards.writer import parse_formats

    with progress_bar("encoding", "clips") as progress:
        path = encode_stage(model, data, out, formats=parse_formats(format), device=device,
                            allow_other_data=allow_other_data,
                            progress=progress)
    latents = Dataset.open(path)
    console.print(f"encoded {len(latents.clips)} clips, {latents.manifest.total_frames:,} "
                  f"frames, {latent_dim(latents)}-d latents -> {path}", highlight=False)
