"""The high-level stage: a frozen low level (a ``train bc`` run), optionally a prior trained on
its latents -> a high-level policy run (`mocapkit train highlevel`).

``train_highlevel_stage(config, lowlevel, prior, out)`` loads both runs (`load_run`), checks
that the prior models this low level's latents (`check_prior_for`: the prior's checkpoints
record the encoder checkpoint's sha256, else `ProvenanceError`), resolves the task's
environment and dimensions from the low level (`resolve_highlevel_config`) and trains
(`mocapkit.highlevel.trainer.fit_highlevel`). Checkpoints record the low level's checkpoint
(as the encoder), its dataset's manifest and the prior's checkpoint; a resume with other
inputs is refused.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

from mocapkit import provenance
from mocapkit.errors import UsageError
from mocapkit.highlevel.config import HighLevelTrainConfig, resolve_highlevel_config
from mocapkit.highlevel.trainer import HighLevelData, build_integration, fit_highlevel
from mocapkit.offline.evaluate import check_prior_for
from mocapkit.outputs import writes
from mocapkit.pipelines.representation import input_path
from mocapkit.runs import load_run
from mocapkit.train.distributed import DistContext
from mocapkit.train.trainer import train


@writes("out")
def train_highlevel_stage(config: HighLevelTrainConfig, lowlevel: str | Path | None,
                          prior: str | Path | None, out: str | Path, resume: bool = False, *,
                          ctx: DistContext | None = None) -> dict[str, Any]:
    """Train the high-level policy of ``config`` over the ``train bc`` run ``lowlevel`` with
    the ``train prior`` run ``prior`` (needed by every integration but ``none``) into the run
    ``out``. With ``resume``, missing paths come from the run's config. Returns the
    metrics."""
    lowlevel_path = input_path(lowlevel, config.lowlevel if resume else None,
                               "--lowlevel is required (a train bc run: the frozen low level)")
    prior_path = input_path(prior, config.prior if resume else None)
    if config.integration != "none" and prior_path is None:
        raise UsageError(f"--integration {config.integration} needs --prior RUN (a train prior "
                         "run on the low level's latents)")
    low = load_run(lowlevel_path, expect="bc", flag="--lowlevel ")
    prior_run = None if prior_path is None else load_run(prior_path, expect="prior",
                                                         flag="--prior ")
    if prior_run is not None:
        check_prior_for(prior_run, low)
    config = dataclasses.replace(resolve_highlevel_config(config, low), lowlevel=str(low.run),
                                 prior=None if prior_run is None else str(prior_run.run))
    record = {provenance.ENCODER_CHECKPOINT: low.checkpoint_sha256,
              provenance.DATA_MANIFEST: low.provenance.get(provenance.DATA_MANIFEST, "")}
    if prior_run is not None:
        record[provenance.PRIOR_CHECKPOINT] = prior_run.checkpoint_sha256
    data = HighLevelData(low.model, None if prior_run is None else prior_run.model, record)
    build_integration(config, data.prior, config.envs)  # settings the prior cannot take
    return train(fit_highlevel, config, data, out, resume=resume, ctx=ctx)
