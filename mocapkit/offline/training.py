"""`fit_bc`: the jointly trained encoder + BC policy (a `mocapkit.train.trainer` trainer on the
shared `train_loop`), and `load_bc`.

The dataset's episodes are split into training and validation steps with
`mocapkit.train.splits.split_frames` (``--val-clips``; by default whole episodes when there are
at least 10, else the last 10 % of every episode). The run directory is the shared one
(config.json, checkpoints, log.csv with ``val_action_error`` / ``val_action_error_zero``
columns, metrics.json); checkpoints record the dataset's manifest sha256 as provenance, so a
resume with other data is refused.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from mocapkit import provenance as prov
from mocapkit.errors import InputError, UsageError
from mocapkit.offline.envs import FAMILIES
from mocapkit.offline.models import BCTrainConfig, OfflineBC, action_errors, build_bc_model
from mocapkit.offline.steps import OfflineSteps
from mocapkit.shards.dataset import Dataset
from mocapkit.train.distributed import DistContext
from mocapkit.train.loop import train_loop
from mocapkit.train.run_dir import RunDir
from mocapkit.train.sampling import dataset_batches
from mocapkit.train.splits import split_frames
from mocapkit.train.trainer import TrainedRun, load_trained


def open_offline(data: str | Path | Dataset) -> Dataset:
    """An ``offline`` dataset, opened by its absolute path (InputError for any other kind)."""
    dataset = data if isinstance(data, Dataset) else Dataset.open(Path(data).resolve())
    if dataset.kind != "offline":
        raise InputError(dataset.root, f"a {dataset.kind} dataset, not an offline one (make one "
                                       "with mocapkit d4rl import)")
    if not dataset.clips:
        raise InputError(dataset.root, "the dataset holds no episodes")
    return dataset


def dataset_env_family(dataset: Dataset) -> str | None:
    """``antmaze`` | ``kitchen`` as recorded by the import, None when unknown."""
    family = dataset.manifest.config.get("env_family")
    return family if family in FAMILIES else None


def check_env(config: BCTrainConfig, dataset: Dataset) -> None:
    """UsageError when ``config.env`` contradicts the environment the dataset was recorded in."""
    family = dataset_env_family(dataset)
    if family is not None and family != config.env:
        raise UsageError(f"--env {config.env}, but {dataset.root} holds {family} episodes")


def split_steps(config: BCTrainConfig, dataset: Dataset) -> tuple[OfflineSteps, OfflineSteps]:
    """Training and validation steps of ``dataset`` by ``config.val_clips``."""
    split = split_frames([(entry.id, entry.frames) for entry in dataset.clips], config.val_clips)
    history, future = config.model.history, config.model.future
    return (OfflineSteps(dataset, history, future, ranges=split.train),
            OfflineSteps(dataset, history, future, ranges=split.val))


@dataclass
class BCData:
    """What `fit_bc` learns from: the offline ``dataset`` (its steps split by the config) and
    the ``provenance`` to record (`bc_data`)."""

    dataset: Dataset
    provenance: dict[str, str] = field(default_factory=dict)


def bc_data(dataset: Dataset) -> BCData:
    """`BCData` of an offline dataset, its manifest's hash as the provenance."""
    return BCData(dataset, {prov.DATA_MANIFEST: dataset.manifest_sha256 or ""})


def fit_bc(config: BCTrainConfig, data: BCData, run: RunDir, ctx: DistContext
           ) -> dict[str, Any]:
    """Train the encoder + BC on ``data.dataset`` (``config`` resolved for it:
    `resolve_bc_config`, ``config.data`` its path, which ``d4rl eval`` re-enacts).

    Metrics: ``val_action_error`` and ``val_action_error_zero`` (mean ||pi(s, tanh(mean)) - a||
    and mean ||a|| over the validation steps), the same on the training steps as
    ``train_action_error(_zero)``, ``train_steps`` / ``val_steps`` counts and the last log
    interval's loss terms as ``final_train_*``.
    """
    train, val = split_steps(config, data.dataset)
    model = build_bc_model(config, data.dataset, train)
    batches = dataset_batches(train, config.batch_size, config.seed, ctx.rank, ctx.world_size,
                              config.num_workers)
    validate = (lambda m: action_errors(m, val)) if len(val) else None
    result = train_loop(model, batches, config, run, ctx,
                        provenance=data.provenance, validate=validate)
    if not ctx.is_main:
        return {}
    model.eval()
    metrics = result.summary()
    metrics.update({f"train_{k}": v for k, v in action_errors(model, train).items()})
    if len(val):
        metrics.update({f"val_{k}": v for k, v in action_errors(model, val).items()})
    metrics.update(train_steps=len(train), val_steps=len(val))
    return metrics


def load_bc(run: str | Path, device: str | torch.device = "cpu") -> TrainedRun:
    return load_trained(run, BCTrainConfig, lambda config: OfflineBC(config.model), device)
