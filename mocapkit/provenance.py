"""Provenance: which source dataset and encoder an artifact comes from.

Each stage records sha256 hashes (keys such as ``data_manifest_sha256`` — the manifest of the
dataset it was trained on or encodes — and ``encoder_checkpoint_sha256``) in its checkpoints and
outputs; a later stage compares what it is given against what was recorded. Keys present on
both sides must agree; a mismatch raises `ProvenanceError` naming both artifacts.
"""

from __future__ import annotations

from pathlib import Path
from typing import Mapping

from mocapkit.errors import ProvenanceError
from mocapkit.fileio import sha256_file

DATA_MANIFEST = "data_manifest_sha256"
ENCODER_CHECKPOINT = "encoder_checkpoint_sha256"
LATENTS_MANIFEST = "latents_manifest_sha256"
PRIOR_CHECKPOINT = "prior_checkpoint_sha256"


def record(data_manifest: str | Path | None = None, encoder_checkpoint: str | Path | None = None,
           **hashes: str) -> dict[str, str]:
    """Provenance dict from file paths (hashed here) and already known hashes."""
    out = dict(hashes)
    if data_manifest is not None:
        out[DATA_MANIFEST] = sha256_file(data_manifest)
    if encoder_checkpoint is not None:
        out[ENCODER_CHECKPOINT] = sha256_file(encoder_checkpoint)
    return out


def check(recorded: Mapping[str, str], actual: Mapping[str, str], what: str,
          against: str) -> None:
    """Raise `ProvenanceError` if any key present in both differs.

    ``what``: the artifact whose record is checked (e.g. ``"latents LATENTS"``); ``against``:
    what it is used with (e.g. ``"dataset DATA"``).
    """
    for key in sorted(set(recorded) & set(actual)):
        if recorded[key] != actual[key]:
            raise ProvenanceError(
                f"{what} was made from a different {key.removesuffix('_sha256').replace('_', ' ')}"
                f" than {against} ({recorded[key][:12]} != {actual[key][:12]})")
