"""Writing the humanoid bundle that ``shipped`` names (`mocapkit.runs.SHIPPED`).

`write_bundle` turns three finished runs (a ``train lowlevel`` controller, the ``train vae``
run whose latents it reads, a ``train prior`` run on those latents) into three slim run
folders, ``lowlevel/``, ``vae/`` and ``prior/``, that `load_run` reads like any run:
- ``checkpoints/final.pt`` keeps the model's weights only (no optimiser, no random states),
  its weight matrices in float16 (vectors and running statistics stay float32);
- the provenance is relinked: the controller and the prior name the slim VAE checkpoint, so
  the checks between them hold;
- config.json drops the paths of this machine's datasets; ``vae/data.json`` keeps what is
  needed of the VAE's training data (its manifest hash, clip ids, largest root speed);
- metrics.json is copied, and ``command.txt`` at the top holds the commands that trained them.
"""

from __future__ import annotations

import io
import shutil
from pathlib import Path
from typing import Any

import torch

from mocapkit import provenance
from mocapkit.errors import ProvenanceError, UsageError
from mocapkit.fileio import read_json, sha256_file, write_json_atomic
from mocapkit.outputs import install_staged_dir, make_staging_dir
from mocapkit.runs import run_kind

DATA_SUMMARY = "data.json"
"""``vae/data.json``: the VAE's training data as far as a bundle needs it."""
DROPPED_PATHS = ("data", "latents")
"""config.json settings that name this machine's files, left out of a bundle."""


def slim_checkpoint(path: Path, relink: dict[str, str]) -> dict[str, Any]:
    """The checkpoint at ``path`` with only ``model`` (matrices as float16), ``step``,
    ``config`` and ``provenance`` (``relink``'s keys replaced)."""
    state = torch.load(path, map_location="cpu", weights_only=True)
    weights = {name: (value.half() if value.is_floating_point() and value.ndim >= 2 else value)
               for name, value in state["model"].items()}
    record = {**state.get("provenance", {}), **relink}
    return {"model": weights, "step": state["step"], "config": state.get("config", {}),
            "provenance": record}


def _write_run(run: Path, out: Path, relink: dict[str, str]) -> Path:
    """The slim copy of ``run`` at ``out``; the path of its final.pt."""
    (out / "checkpoints").mkdir(parents=True)
    config = read_json(run / "config.json")
    write_json_atomic(out / "config.json", {k: (None if k in DROPPED_PATHS else v)
                                            for k, v in config.items()})
    if (run / "metrics.json").is_file():
        shutil.copyfile(run / "metrics.json", out / "metrics.json")
    buffer = io.BytesIO()
    torch.save(slim_checkpoint(run / "checkpoints" / "final.pt", relink), buffer)
    final = out / "checkpoints" / "final.pt"
    final.write_bytes(buffer.getvalue())
    return final


def write_bundle(lowlevel: str | Path, vae: str | Path, prior: str | Path, out: str | Path,
                 commands: str) -> dict[str, int]:
    """Write the bundle of the three finished runs into the new folder ``out`` (staged, then
    moved in complete); ``commands``: command.txt's text. The controller and the prior must
    both record ``vae``'s checkpoint (`ProvenanceError`). Returns each file's bytes."""
    from mocapkit.planning.planner import max_root_speed
    from mocapkit.shards.dataset import Dataset

    runs = {"lowlevel": Path(lowlevel), "vae": Path(vae), "prior": Path(prior)}
    for kind, run in runs.items():
        if run_kind(run) != kind:
            raise UsageError(f"{run}: a {run_kind(run)} run, not a {kind} run")
    vae_sha = sha256_file(runs["vae"] / "checkpoints" / "final.pt")
    for kind in ("lowlevel", "prior"):
        recorded = torch.load(runs[kind] / "checkpoints" / "final.pt", map_location="cpu",
                              weights_only=True).get("provenance", {})
        if recorded.get(provenance.ENCODER_CHECKPOINT) != vae_sha:
            raise ProvenanceError(f"{runs[kind]}: not trained on the latents of VAE {vae}")
    vae_config = read_json(runs["vae"] / "config.json")
    data, dt = Dataset.open(vae_config["data"]), vae_config["model"]["dt"]
    summary = {"manifest_sha256": data.manifest_sha256, "clip_ids": data.clip_ids,
               "max_root_speed": max_root_speed([clip.arrays["qpos"] for clip in
                                                 data.iter_clips(["qpos"], full_precision=True)],
                                                dt)}
    staging = make_staging_dir(out)
    slim_vae = _write_run(runs["vae"], staging / "vae", {})
    write_json_atomic(staging / "vae" / DATA_SUMMARY, summary)
    relink = {provenance.ENCODER_CHECKPOINT: sha256_file(slim_vae)}
    for kind in ("lowlevel", "prior"):
        _write_run(runs[kind], staging / kind, relink)
    (staging / "command.txt").write_text(commands)
    install_staged_dir(staging, out)
    out = Path(out)
    return {str(path.relative_to(out)): path.stat().st_size
            for path in sorted(out.rglob("*")) if path.is_file()}


def data_summary(vae_run: str | Path) -> dict[str, Any] | None:
    """A bundled VAE's `DATA_SUMMARY` (None for a run trained here, whose data is at hand)."""
    path = Path(vae_run) / DATA_SUMMARY
    return read_json(path) if path.is_file() else None

