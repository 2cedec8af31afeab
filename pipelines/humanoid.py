"""The humanoid pipeline (`mocapkit run humanoid`, and `mocapkit quickstart` as a small preset):
motion capture -> V2020 dataset -> VAE -> latents -> prior -> samples (-> low-level policy).

    DIR/data/         convert:        `mocapkit convert SOURCES`
    DIR/vae/          train_vae:      `mocapkit train vae`
    DIR/latents/      encode:         `mocapkit encode --model DIR/vae`
    DIR/prior/        train_prior:    `mocapkit train prior`
    DIR/samples/      sample:         `mocapkit sample` (continuations of the first clip)
    DIR/lowlevel/     train_lowlevel: `mocapkit train lowlevel` (V-MPO; off in quickstart)
    DIR/config.json                   this pipeline's resolved settings
    DIR/pipeline.json                 what finished, with the key of its inputs (`runner`)

Stage keys hash the settings and the content of the inputs (source files, dataset and latent
manifests, checkpoints), so a re-run skips every finished stage whose inputs are unchanged and
redoes the rest; a killed training stage continues from its latest checkpoint when its
settings and data are unchanged (a changed step count is allowed).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Sequence

from mocapkit import provenance as prov
from mocapkit.data.latents import latent_dim
from mocapkit.errors import InputError
from mocapkit.fileio import sha256_file, write_json_atomic
from mocapkit.outputs import writes
from mocapkit.pipelines.convert import ConvertConfig, discover, run_convert
from mocapkit.pipelines.representation import (
    SampleConfig,
    default_prior_config,
    encode_stage,
    sample_stage,
    train_prior_stage,
    train_vae_stage,
)
from mocapkit.pipelines.runner import (
    Stage,
    StageOutcome,
    remove_output,
    resumable_run,
    run_stages,
    with_path,
)
from mocapkit.shards.dataset import Dataset
from mocapkit.shards.manifest import manifest_sha256
from mocapkit.train.config import (
    PriorTrainConfig,
    VAETrainConfig,
    key_dict,
    replace_config,
)
from mocapkit.train.run_dir import RunDir


@dataclass
class HumanoidConfig:
    """Settings of one humanoid pipeline run. The trainer settings are overrides of each
    trainer's defaults (the paper's), as ``{"steps": 600, "model.latent_dim": 16}``."""

    sources: list[str]
    out: str
    dt: float = 0.03
    subset: str | None = None
    workers: int = 1
    vae: dict[str, Any] = field(default_factory=dict)
    prior: dict[str, Any] = field(default_factory=dict)
    lowlevel: dict[str, Any] = field(default_factory=dict)
    sample_seconds: float = 4.0
    sample_count: int = 4
    sample_temperature: float = 1.0
    seed: int = 0
    device: str = "auto"

    def convert_config(self) -> ConvertConfig:
        return ConvertConfig(sources=list(self.sources), out=str(Path(self.out) / "data"),
                             dt=self.dt, subset=self.subset, workers=self.workers)

    def vae_config(self) -> VAETrainConfig:
        return replace_config(VAETrainConfig(seed=self.seed, device=self.device), **self.vae)

    def prior_config(self, latents: Path) -> PriorTrainConfig:
        return replace_config(default_prior_config(latents), seed=self.seed,
                              device=self.device, **self.prior)

    def lowlevel_config(self):
        from mocapkit.rl.lowlevel import LowLevelTrainConfig

        return replace_config(LowLevelTrainConfig(seed=self.seed, device=self.device),
                              **self.lowlevel)


QUICKSTART = {
    "vae": {"steps": 1000, "batch_size": 16, "lr": 1e-3, "checkpoint_every": 250,
            "val_clips": "CMU_001_01:267-334"},
    "prior": {"steps": 250, "batch_size": 16, "checkpoint_every": 250,
              "val_clips": "CMU_001_01:267-334"},
    "lowlevel": {"steps": 20, "batch_size": 8, "hidden": 256, "eval_envs": 8},
    "sample_seconds": 3.0,
    "sample_count": 3,
}
"""`mocapkit quickstart`: the bundled 10 s clip (334 frames at 0.03 s; the last 20 % held out),
the paper's models with small step counts and batches (a few CPU minutes)."""


def _sources_fingerprint(sources: Sequence[str]) -> list[tuple[str, str]]:
    files, _ = discover(sources)
    return [(f.relative, f.sha256) for f in files]


def _convert_settings(convert_config: ConvertConfig) -> dict:
    """The conversion's settings without where the sources lie: their content is keyed by
    `_sources_fingerprint`, so a moved folder keys the same (until 2026-12-24 the absolute
    source paths were keyed too: the earlier key)."""
    settings = convert_config.to_json()
    settings.pop("sources")
    return settings


def stages(config: HumanoidConfig) -> list[Stage]:
    """The pipeline's stages for `runner.run_stages`, in order."""
    out = Path(config.out)
    data, vae, latents = out / "data", out / "vae", out / "latents"
    prior, samples, lowlevel = out / "prior", out / "samples", out / "lowlevel"
    convert_config = config.convert_config()

    def run_convert_stage() -> dict[str, str]:
        result = run_convert(convert_config)
        if result.rejected:
            first = result.rejected[0]
            raise InputError(first.source, first.reason)
        if not result.written:
            raise InputError(", ".join(config.sources), "no motion file found to convert")
        return {"data": str(data)}

    def run_vae() -> dict[str, str]:
        train_config = config.vae_config()
        resolve = with_path("data", data)
        train_vae_stage(data, vae, train_config, resume=resumable_run(
            vae, train_config, manifest_sha256(data), resolve=resolve))
        return {"run": str(vae)}

    def run_encode() -> dict[str, str]:
        remove_output(latents)
        encode_stage(vae, data, latents, device=_device(config.device))
        return {"latents": str(latents)}

    def run_prior() -> dict[str, str]:
        train_config = config.prior_config(latents)
        train_prior_stage(latents, prior, train_config, resume=resumable_run(
            prior, train_config, manifest_sha256(latents), resolve=with_path("latents", latents),
            data_key=prov.LATENTS_MANIFEST))
        return {"run": str(prior)}

    def run_sample() -> dict[str, str]:
        remove_output(samples)
        sample_stage(SampleConfig(
            prior=str(prior), out=str(samples), context=_context(data, prior),
            seconds=config.sample_seconds, num_samples=config.sample_count, vae=str(vae),
            data=str(data), temperature=config.sample_temperature, seed=config.seed,
            device=_device(config.device)))
        return {"samples": str(samples)}

    def run_lowlevel() -> dict[str, str]:
        from mocapkit.pipelines.lowlevel import train_lowlevel_stage

        train_config = config.lowlevel_config()
        resolve = lambda c: dataclasses.replace(  # noqa: E731
            c, data=str(data.resolve()), latents=str(latents.resolve()),
            latent_dim=latent_dim(Dataset.open(latents)))
        train_lowlevel_stage(data, latents, lowlevel, train_config, resume=resumable_run(
            lowlevel, train_config, manifest_sha256(data), resolve=resolve))
        return {"run": str(lowlevel)}

    def checkpoint(run: Path) -> str:
        return sha256_file(RunDir(run).final_checkpoint)

    def convert_key(settings: dict) -> dict:
        return {"settings": settings, "sources": _sources_fingerprint(config.sources)}

    return [
        Stage("convert", lambda: convert_key(_convert_settings(convert_config)),
              run_convert_stage, earlier_keys=lambda: [convert_key(convert_config.to_json())]),
        Stage("train_vae", lambda: {"config": key_dict(config.vae_config()),
                                    "data": manifest_sha256(data)}, run_vae),
        Stage("encode", lambda: {"vae": checkpoint(vae), "data": manifest_sha256(data)},
              run_encode),
        Stage("train_prior", lambda: {"config": key_dict(config.prior_config(latents)),
                                      "latents": manifest_sha256(latents)}, run_prior),
        Stage("sample", lambda: {"prior": checkpoint(prior), "vae": checkpoint(vae),
                                 "data": manifest_sha256(data),
                                 "settings": [config.sample_seconds, config.sample_count,
                                              config.sample_temperature, config.seed]},
              run_sample),
        Stage("train_lowlevel", lambda: {"config": key_dict(config.lowlevel_config()),
                                         "data": manifest_sha256(data),
                                         "latents": manifest_sha256(latents)}, run_lowlevel),
    ]


@writes("config.out")
def run(config: HumanoidConfig, selected: Sequence[str] | None = None,
        log: Callable[[str], None] = print, force: bool = False) -> list[StageOutcome]:
    """Run (or continue) the pipeline in ``config.out``; ``selected`` limits it to some
    stages (the stages before them must have finished); ``force``: see
    `runner.run_stages`."""
    out = Path(config.out)
    out.mkdir(parents=True, exist_ok=True)
    write_json_atomic(out / "config.json", dataclasses.asdict(config))
    return run_stages(out, stages(config), selected, log=log, force=force)


def _device(device: str) -> str:
    from mocapkit.train.distributed import resolve_device

    return str(resolve_device(device))


def _context(data: Path, prior: Path) -> str:
    """``CLIP:FRAME`` of the sample stage: the first clip, after one prior context window."""
    seq_len = RunDir(prior).read_config(PriorTrainConfig).model.seq_len
    first = Dataset.open(data).clips[0]
    return f"{first.id}:{max(1, min(seq_len, first.frames - 1))}"
