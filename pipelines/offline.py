"""The offline-RL pipelines (`mocapkit run antmaze`, `mocapkit run kitchen`): a local Minari
dataset -> ``offline`` dataset -> encoder + BC -> latents -> offline prior, in one resumable
command.

    DIR/data/       import:      `mocapkit d4rl import SOURCE`
    DIR/bc/         train_bc:    `mocapkit train bc` (the environment's C.6 settings)
    DIR/latents/    encode:      `mocapkit encode --model DIR/bc` (one latent per step)
    DIR/prior/      train_prior: `mocapkit train prior` with the offline prior config
                                 (2 layers x 256, 4 components, seq 64, entropy 0.01)
    DIR/highlevel/<integration>-seed<k>/
                    train_highlevel (opt-in): `mocapkit train highlevel` over DIR/bc, one run
                                 per integration (none, explore, regularize, options) and
                                 seed, ``highlevel_workers`` of them at once;
                                 DIR/compare.png (`mocapkit compare` of them all)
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
from mocapkit.highlevel.config import (
    HighLevelTrainConfig,
    highlevel_config,
    resolve_highlevel_config,
)
from mocapkit.highlevel.tasks import antmaze_task
from mocapkit.offline.evaluate import env_spec_of
from mocapkit.offline.models import BCTrainConfig, bc_config, resolve_bc_config
from mocapkit.offline.training import bc_data, check_env, fit_bc, open_offline
from mocapkit.outputs import writes
from mocapkit.pipelines.highlevel import train_highlevel_runs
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
from mocapkit.plots.compare import (
    INTEGRATION_ORDER,
    format_summary,
    plot_comparison,
    read_curve,
    summary,
)
from mocapkit.runs import load_run
from mocapkit.shards.dataset import Dataset
from mocapkit.shards.manifest import manifest_sha256
from mocapkit.train.config import PriorTrainConfig, key_dict, replace_config
from mocapkit.train.distributed import DistContext
from mocapkit.train.run_dir import RunDir
from mocapkit.train.trainer import train

DEFAULT_STAGES = ("import", "train_bc", "encode", "train_prior")
"""What runs without ``--stages`` (train_highlevel is opt-in)."""
COMPARE_PNG = "compare.png"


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
    # train_highlevel: one run per integration and seed
    highlevel_samples: int = 100_000
    seeds: tuple[int, ...] = (0,)
    highlevel_preset: str = "cpu"
    integrations: tuple[str, ...] = INTEGRATION_ORDER
    highlevel_eval_every: int | None = None  # None: a tenth of highlevel_samples
    highlevel_eval_episodes: int | None = None  # None: the preset's (50)
    highlevel_workers: int = 1  # runs trained at once, a process each

    def bc_config(self) -> BCTrainConfig:
        """`train bc`'s defaults for the environment (App. C.6) with these overrides."""
        return bc_config(self.env, steps=self.bc_steps, batch_size=self.bc_batch_size,
                         seed=self.seed, device=self.device, val_clips=self.val_clips)

    def prior_config(self, latents: Path) -> PriorTrainConfig:
        """`train prior`'s defaults for these latents (the offline prior of C.6)."""
        return replace_config(default_prior_config(latents), steps=self.prior_steps,
                              batch_size=self.prior_batch_size, seed=self.seed,
                              device=self.device, val_clips=self.val_clips)

    def highlevel_configs(self, data: Path) -> dict[Path, HighLevelTrainConfig]:
        """The high-level runs of train_highlevel (by their directory) for the imported
        dataset ``data`` (AntMaze: its maze's task)."""
        task = "kitchen" if self.env == "kitchen" else \
            antmaze_task(*env_spec_of(open_offline(data)))
        eval_every = self.highlevel_eval_every if self.highlevel_eval_every is not None else \
            max(1, self.highlevel_samples // 10)
        root = Path(self.out) / "highlevel"
        return {root / f"{integration}-seed{seed}": highlevel_config(
                    task, self.highlevel_preset, integration, samples=self.highlevel_samples,
                    seed=seed, eval_every=eval_every, eval_episodes=self.highlevel_eval_episodes,
                    device=self.device)
                for integration in self.integrations for seed in self.seeds}


def stages(config: OfflinePipelineConfig, log: Callable[[str], None] = print) -> list[Stage]:
    """The stages of ``config`` for `runner.run_stages` (`DEFAULT_STAGES`, then
    train_highlevel)."""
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
        return {"config": key_dict(config.bc_config()), "data": manifest_sha256(data)}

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
        return {"config": key_dict(config.prior_config(latents)),
                "latents": manifest_sha256(latents)}

    def run_prior() -> dict[str, str]:
        train_config = config.prior_config(latents)
        resume = resumable_run(prior, train_config, manifest_sha256(latents),
                               resolve=with_path("latents", latents),
                               data_key=prov.LATENTS_MANIFEST)
        train_prior_stage(latents, prior, train_config, resume=resume)
        return {"run": str(prior)}

    def highlevel_key() -> dict:
        return {"runs": {path.name: key_dict(run_config) for path, run_config in
                         config.highlevel_configs(data).items()},
                "lowlevel": sha256_file(RunDir(bc).final_checkpoint),
                "prior": sha256_file(RunDir(prior).final_checkpoint)}

    def run_highlevel() -> dict[str, str]:
        low = load_run(bc, expect="bc", flag="DIR/bc ")
        lowlevel_sha256 = low.checkpoint_sha256
        runs = config.highlevel_configs(data)
        jobs = []
        for path, run_config in runs.items():
            prior_path = None if run_config.integration == "none" else prior

            def resolve(given: HighLevelTrainConfig, prior_path=prior_path
                        ) -> HighLevelTrainConfig:
                return dataclasses.replace(
                    resolve_highlevel_config(given, low), lowlevel=str(bc.resolve()),
                    prior=None if prior_path is None else str(prior_path.resolve()))

            resume = resumable_run(path, run_config, lowlevel_sha256, resolve=resolve,
                                   data_key=prov.ENCODER_CHECKPOINT)
            log(f"[train_highlevel] {path.name}: {'continuing' if resume else 'training'}")
            jobs.append((run_config, bc, prior_path, path, resume))
        train_highlevel_runs(jobs, config.highlevel_workers)
        curves = [read_curve(path) for path in runs]
        plot_comparison(curves, out / COMPARE_PNG)
        log(format_summary(summary(curves)))
        return {"compare": str(out / COMPARE_PNG), **{path.name: str(path) for path in runs}}

    return [Stage("import", import_key, run_import), Stage("train_bc", bc_key, run_bc),
            Stage("encode", encode_key, run_encode), Stage("train_prior", prior_key, run_prior),
            Stage("train_highlevel", highlevel_key, run_highlevel)]


@writes("config.out")
def run(config: OfflinePipelineConfig, selected: Sequence[str] | None = None,
        log: Callable[[str], None] = print, force: bool = False) -> list[StageOutcome]:
    """Run (or continue) the pipeline in ``config.out``: the ``selected`` stages (default:
    `DEFAULT_STAGES`); ``force``: see `runner.run_stages`."""
    return run_stages(Path(config.out), stages(config, log), selected or DEFAULT_STAGES,
                      log=log, force=force)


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
    return train(fit_bc, config, bc_data(dataset), out, resume=resume, ctx=ctx)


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
