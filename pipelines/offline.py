"""The offline-RL pipelines (`mocapkit run antmaze`, `mocapkit run kitchen`): a local Minari
dataset -> ``offline`` dataset -> encoder + BC -> latents -> offline prior, in one resumable
command.

    DIR/data/       import:      `mocapkit d4rl import SOURCE`
    DIR/bc/         train_bc:    `mocapkit train bc` (the environment's C.6 settings)
    DIR/latents/    encode:      `mocapkit encode --model DIR/bc` (one latent per step)
    DIR/prior/      train_prior: `mocapkit train prior` with the offline prior config
                                 (2 layers x 256, 4 components, seq 64, entropy 0.01)
    DIR/pipeline.json            what finished, with the key of its inputs (`runner`)

Stage keys hash the settings and the content of the inputs (the Minari data file's sha256, the
dataset and latent manifests' sha256, the BC checkpoint's sha256), so a re-run skips every
finished stage whose inputs are unchanged and redoes the rest. A training stage that was
killed continues from its latest checkpoint when its settings and data are unchanged (only a
changed step count is allowed), and starts afresh otherwise; the stale outputs of a stage that
has to run again are removed first (they all live inside DIR).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Sequence

from mocapkit import provenance as prov
from mocapkit.errors import UsageError
from mocapkit.fileio import sha256_file
from mocapkit.offline.models import BCTrainConfig, bc_config, resolve_bc_config
from mocapkit.offline.training import check_env, fit_bc, open_offline
from mocapkit.outputs import writes
from mocapkit.pipelines.representation import (
    default_prior_config,
    encode_stage,
    train_prior_stage,
)
from mocapkit.pipelines.runner import (
    Stage,
    StageOutcome,
    remove_output,
    resumable_run,
    run_stages,
    with_path,
)
from mocapkit.runs import load_run
from mocapkit.shards.dataset import Dataset
from mocapkit.shards.manifest import manifest_sha256
from mocapkit.train.config import PriorTrainConfig, config_to_dict, replace_config
from mocapkit.train.distributed import DistContext
from mocapkit.train.run_dir import RunDir
from mocapkit.train.trainer import train


@dataclass
class OfflinePipelineConfig:
    """Settings of one offline pipeline run; None means the trainer's default (the paper's)."""

    env: str  # antmaze | kitchen
    source: str  # Minari dataset id under $MINARI_DATASETS_PATH, or a dataset folder
    out: str
    bc_steps: int | None = None
    bc_batch_size: int | None = None
    prior_steps: int | None = None
    prior_batch_size: int | None = None
    seed: int | None = None
    device: str | None = None
    val_clips: str | None = None

    def bc_config(self) -> BCTrainConfig:
        """`train bc`'s defaults for the environment (App. C.6) with these overrides."""
        return bc_config(self.env, steps=self.bc_steps, batch_size=self.bc_batch_size,
                         seed=self.seed, device=self.device, val_clips=self.val_clips)

    def prior_config(self, latents: Path) -> PriorTrainConfig:
        """`train prior`'s defaults for these latents (the offline prior of C.6)."""
        return replace_config(default_prior_config(latents), steps=self.prior_steps,
                              batch_size=self.prior_batch_size, seed=self.seed,
                              device=self.device, val_clips=self.val_clips)


def stages(config: OfflinePipelineConfig) -> list[Stage]:
    """The four stages of ``config`` for `runner.run_stages`."""
    out = Path(config.out)
    data, bc, latents, prior = out / "data", out / "bc", out / "latents", out / "prior"

    def import_key() -> dict:
        from mocapkit.errors import InputError
        from mocapkit.offline.minari_io import IMPORTER_VERSION, content_sha256, resolve_source

        try:
            source = resolve_source(config.source)
            dataset_id, sha256 = source.dataset_id, content_sha256(source.data_path)
        except InputError:
            if not (data / "manifest.json").is_file():
                raise
            # the Minari copy is gone (e.g. deleted after the import): what was imported stands
            recorded = Dataset.open(data).manifest.config
            dataset_id, sha256 = recorded["minari_dataset_id"], recorded["content_sha256"]
        return {"minari_dataset_id": dataset_id, "content_sha256": sha256,
                "importer": IMPORTER_VERSION}

    def run_import() -> dict[str, str]:
        from mocapkit.offline.minari_io import import_minari

        remove_output(data)
        import_minari(config.source, data)
        return {"data": str(data)}

    def bc_key() -> dict:
        return {"config": config_to_dict(config.bc_config()), "data": manifest_sha256(data)}

    def run_bc() -> dict[str, str]:
        train_config = config.bc_config()
        resume = resumable_run(bc, train_config, manifest_sha256(data), resolve=_resolved_bc(data))
        train_bc_stage(train_config, data, bc, resume=resume)
        return {"run": str(bc)}

    def encode_key() -> dict:
        return {"checkpoint": sha256_file(RunDir(bc).final_checkpoint),
                "data": manifest_sha256(data)}

    def run_encode() -> dict[str, str]:
        remove_output(latents)
        encode_stage(bc, data, latents)
        return {"latents": str(latents)}

    def prior_key() -> dict:
        return {"config": config_to_dict(config.prior_config(latents)),
                "latents": manifest_sha256(latents)}

    def run_prior() -> dict[str, str]:
        train_config = config.prior_config(latents)
        resume = resumable_run(prior, train_config, manifest_sha256(latents),
                               resolve=with_path("latents", latents),
                               data_key=prov.LATENTS_MANIFEST)
        train_prior_stage(latents, prior, train_config, resume=resume)
        return {"run": str(prior)}

    return [Stage("import", import_key, run_import), Stage("train_bc", bc_key, run_bc),
            Stage("encode", encode_key, run_encode), Stage("train_prior", prior_key, run_prior)]


@writes("config.out")
def run(config: OfflinePipelineConfig, selected: Sequence[str] | None = None,
        log: Callable[[str], None] = print) -> list[StageOutcome]:
    """Run (or continue) the pipeline in ``config.out``; ``selected`` limits it to some stages."""
    return run_stages(Path(config.out), stages(config), selected, log=log)


# -- the stages as commands ----------------------------------------------------------------------
@writes("out")
def train_bc_stage(config: BCTrainConfig, data: str | Path | None, out: str | Path,
                   resume: bool = False, *, ctx: DistContext | None = None) -> dict[str, Any]:
    """`train bc`: the encoder + BC on the offline dataset ``data`` (None with ``resume``: the
    dataset recorded in RUN/config.json) into the run ``out``. The resolved config records the
    dataset's dims and absolute path (what ``d4rl eval`` re-enacts). Returns the metrics."""
    if data is None:
        data = RunDir(out).read_config(BCTrainConfig).data if resume else None
        if data is None:
            raise UsageError("--data is required (only --resume reads it from RUN/config.json)")
    dataset = open_offline(data)
    check_env(config, dataset)
    config = dataclasses.replace(resolve_bc_config(config, dataset),
                                 data=str(Path(dataset.root).resolve()))
    return train(fit_bc, config, dataset, out, resume=resume, ctx=ctx)


@writes("policy_run")
def evaluate_policy(policy_run: str | Path, prior_run: str | Path | None = None,
                    device: str = "cpu", **settings: Any) -> dict[str, Any]:
    """`d4rl eval`: load the ``train bc`` run (and the prior run) and roll them out
    (`mocapkit.offline.evaluate.evaluate`, which writes RUN/eval.json)."""
    from mocapkit.offline.evaluate import evaluate

    policy = load_run(policy_run, device, expect="bc", flag="--policy ")
    prior = None if prior_run is None else load_run(prior_run, device, expect="prior",
                                                    flag="--prior ")
    return evaluate(policy, prior, device=device, **settings)


def collect_episodes(env_id: str, episodes: int, max_steps: int, dataset_id: str,
                     policy: str = "random", prior: str | None = None, **settings: Any
                     ) -> Path:
    """`d4rl collect`: ``policy`` ``random`` or a ``train bc`` run (with an optional prior run)
    recording a local Minari dataset (`mocapkit.offline.minari_io.collect`)."""
    from mocapkit.offline.minari_io import POLICIES, collect

    actor: Any = policy
    if policy not in POLICIES:
        actor = load_run(policy, expect="bc", flag="--policy ")
    elif prior is not None:
        raise UsageError("--prior needs --policy RUN (a train bc run)")
    prior_run = None if prior is None else load_run(prior, expect="prior", flag="--prior ")
    return collect(env_id, episodes, max_steps, dataset_id, policy=actor, prior=prior_run,
                   **settings)


# -- helpers ------------------------------------------------------------------------------------
def _resolved_bc(data: Path) -> Callable[[Any], Any]:
    """The config `train_bc` writes for ``data``: dims and the dataset's absolute path."""
    def resolve(config):
        return dataclasses.replace(resolve_bc_config(config, Dataset.open(data)),
                                   data=str(data.resolve()))
    return resolve
