"""`train_bc`: the jointly trained encoder + BC policy on the shared `train_loop`.

The dataset's episodes are split into training and validation steps with
`mocapkit.train.splits.split_frames` (``--val-clips``; by default whole episodes when there are
at least 10, else the last 10 % of every episode). The run directory is the shared one
(config.json, checkpoints, log.csv with ``val_action_error`` / ``val_action_error_zero``
columns, metrics.json); checkpoints record the dataset's manifest sha256 as provenance, so a
resume with other data is refused.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from typing import Any

from mocapkit.errors import InputError, UsageError
from mocapkit.offline.envs import FAMILIES
from mocapkit.outputs import writes
from mocapkit.offline.models import BCTrainConfig, action_errors, build_bc_model, resolve_bc_config
from mocapkit.offline.steps import OfflineSteps
from mocapkit.shards.dataset import Dataset
from mocapkit import provenance as prov
from mocapkit.train.distributed import DistContext, setup_distributed
from mocapkit.train.loop import prepare_run, train_loop
from mocapkit.train.run_dir import RunDir
from mocapkit.train.sampling import dataset_batches
from mocapkit.train.splits import split_frames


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


@writes("out")
def train_bc(config: BCTrainConfig, data: str | Path | Dataset | None, out: str | Path, *,
             resume: bool = False, progress: bool = True,
             ctx: DistContext | None = None) -> dict[str, Any]:
    """Train the encoder + BC on the offline dataset ``data`` into the run directory ``out``
    (``data`` None with ``resume``: the dataset recorded in RUN/config.json). The resolved
    config records the dataset's absolute path as ``data`` (what ``d4rl eval`` re-enacts).

    RUN/metrics.json (returned; {} on ranks other than 0): ``val_action_error`` and
    ``val_action_error_zero`` (mean ||pi(s, tanh(mean)) - a|| and mean ||a|| over the
    validation steps), the same on the training steps as ``train_action_error(_zero)``,
    ``train_steps`` / ``val_steps`` counts and the last log interval's loss terms as
    ``final_train_*``.
    """
    if data is None:
        data = RunDir(out).read_config(BCTrainConfig).data if resume else None
        if data is None:
            raise UsageError("--data is required (only --resume reads it from RUN/config.json)")
    dataset = open_offline(data)
    check_env(config, dataset)
    config = replace(resolve_bc_config(config, dataset),
                     data=str(Path(dataset.root).resolve()))
    ctx = ctx or setup_distributed(config.device)
    run = RunDir(out)
    config = prepare_run(run, config, resume, ctx)
    train, val = split_steps(config, dataset)
    model = build_bc_model(config, dataset)
    batches = dataset_batches(train, config.batch_size, config.seed, ctx.rank, ctx.world_size,
                              config.num_workers)
    validate = (lambda m: action_errors(m, val)) if len(val) else None
    result = train_loop(model, batches, config, run, ctx,
                        provenance={prov.DATA_MANIFEST: dataset.manifest_sha256 or ""},
                        validate=validate, progress=progress)
    if not ctx.is_main:
        return {}
    model.eval()
    metrics = result.summary()
    metrics.update({f"train_{k}": v for k, v in action_errors(model, train).items()})
    if len(val):
        metrics.update({f"val_{k}": v for k, v in action_errors(model, val).items()})
    metrics.update(train_steps=len(train), val_steps=len(val))
    run.write_metrics(metrics)
    return metrics
