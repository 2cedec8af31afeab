"""Typed trainer configurations (paper values as defaults) and their JSON form.

Every run's config derives from `RunConfig` (what every run has: ``--batch-size --lr --seed
--device``, threads, logging, evaluation, checkpoints kept). Every trainer of optimizer steps
derives from `TrainConfig` (``--steps``, the learning-rate schedule, ``--val-clips`` where a
trainer splits its data) and nests its model config; the high level, whose runs count
environment samples, has a config of its own (`highlevel.config.HighLevelTrainConfig`). A run
writes the resolved config as ``RUN/config.json``
(`config_to_dict`, with a ``kind`` tag); `config_from_dict` rebuilds the dataclass and rejects
unknown keys (`mocapkit.runs` maps every ``kind`` to its class).
"""

from __future__ import annotations

import dataclasses
import typing
from dataclasses import dataclass, field
from typing import Any

from mocapkit.checks import above, at_least, between, check_fields, one_of, optional
from mocapkit.errors import UsageError
from mocapkit.models.prior import PriorConfig
from mocapkit.models.vae import VAEConfig

NORMALIZATIONS = ("train-split", "dataset")
"""Where input statistics come from: the training split only (validation frames unseen), or the
whole dataset's manifest (runs made before the split statistics)."""

LR_SCHEDULES = ("constant", "cosine")
"""The learning rate after the warm-up (`loop.learning_rate`): constant, or a cosine decay to
``lr_final_fraction * lr`` at the last step."""


@dataclass
class RunConfig:
    """What every run's config has. ``log_every`` and ``eval_every`` count the run's unit of
    work (`step_unit`)."""

    batch_size: int = 32
    lr: float = 3e-4  # Adam
    seed: int = 0
    device: str = "auto"  # auto | cpu | cuda
    keep_checkpoints: int = 2  # step checkpoints kept besides final.pt
    log_every: int = 10  # steps between log.csv rows
    eval_every: int = 0  # steps between validation passes (0: only at the end)
    threads: int = 0  # torch threads per process; 0: the thread rule (`mocapkit.threads`)
    threads_chosen: int | None = None  # what the thread rule chose when the run (re)started

    kind: typing.ClassVar[str] = "run"
    large_work: typing.ClassVar[bool] = True
    """Whether a step is large enough to use several threads (the thread rule)."""
    step_unit: typing.ClassVar[str] = "optimizer steps"
    """What a step is (the x axis of RUN/curves.png)."""
    draws_own_curves: typing.ClassVar[bool] = False
    """The trainer writes RUN/curves.png itself (else `train` draws it from log.csv)."""
    RETIRED_SETTINGS: typing.ClassVar[frozenset[str]] = frozenset()
    """Settings that older runs' config.json hold and the class no longer has: dropped when
    read (`config_from_dict`), and back at their old values in `key_dict` (`retired_keys`), so
    that old runs resume and old pipeline stages keep their keys."""

    def final_step(self) -> int:
        """The ``step`` a finished run's checkpoint records."""
        raise NotImplementedError

    def retired_keys(self) -> dict[str, Any]:
        """The `RETIRED_SETTINGS` as every run before their retirement stored them."""
        return {}

    def __post_init__(self) -> None:
        check_fields(self, batch_size=at_least(1), lr=above(0.0),
                     device=one_of("auto", "cpu", "cuda"), keep_checkpoints=at_least(0),
                     log_every=at_least(1), eval_every=at_least(0), threads=at_least(0))

    @property
    def samples_per_step(self) -> int:
        """Samples one process trains on per step (log.csv's samples/s counts these)."""
        return self.batch_size


@dataclass
class TrainConfig(RunConfig):
    """Settings of the generic training loop (`loop.train_loop`), in optimizer steps."""

    steps: int = 1000
    warmup_steps: int = 100  # linear learning-rate warm-up from lr / warmup_steps
    lr_schedule: str = "constant"  # after the warm-up: constant | cosine (to the final lr)
    lr_final_fraction: float = 0.1  # cosine: the last step's lr over lr
    grad_clip: float | None = None  # max global gradient norm (None: no clipping)
    val_clips: str | None = None  # `splits.parse_val_clips` spec; None: deterministic 10 %
    checkpoint_every: int = 1000  # steps between checkpoints (and at the end: final.pt)
    num_workers: int = 0  # DataLoader worker processes for dataset batches

    kind: typing.ClassVar[str] = "train"

    def final_step(self) -> int:
        return self.steps

    def __post_init__(self) -> None:
        super().__post_init__()
        check_fields(self, steps=at_least(1), warmup_steps=at_least(0),
                     lr_schedule=one_of(*LR_SCHEDULES), lr_final_fraction=between(0.0, 1.0),
                     grad_clip=optional(above(0.0)), checkpoint_every=at_least(1),
                     num_workers=at_least(0))


@dataclass
class VAETrainConfig(TrainConfig):
    """`train vae` (App. C.1): windows 256, batch 128, Adam 3e-4, 100-step warm-up, 100k steps.
    ``preset`` names the defaults a run started from (`vae_preset`; flags override them)."""

    steps: int = 100_000
    batch_size: int = 128
    window: int = 256  # frames per training window (the caller builds its windows with it)
    normalization: str = "train-split"  # feature statistics of: train-split | dataset
    data: str | None = None  # the motion dataset trained on (absolute path; `--resume` reads it)
    preset: str = "paper"  # the defaults started from: paper | cpu (`VAE_PRESETS`)
    model: VAEConfig = field(default_factory=VAEConfig)

    kind: typing.ClassVar[str] = "vae"
    LEGACY_DEFAULTS: typing.ClassVar[dict[str, Any]] = {"normalization": "dataset"}
    """Runs written before a setting existed behaved as these values."""

    def __post_init__(self) -> None:
        super().__post_init__()
        check_fields(self, window=at_least(1), normalization=one_of(*NORMALIZATIONS),
                     preset=one_of(*VAE_PRESETS))


VAE_PRESETS: dict[str, dict[str, Any]] = {
    "paper": {},
    "cpu": {
        "steps": 3000, "batch_size": 32, "window": 128, "lr": 1e-3, "warmup_steps": 100,
        "lr_schedule": "cosine", "lr_final_fraction": 0.05,
        "model.loss_frame_stride": 4, "model.feature_loss_weight": 1.0,
        "model.feature_loss_steps": 1500, "model.heading_loss_weight": 1.0,
        "model.heading_loss_steps": 3000, "model.joint_offset_std": 0.25,
    },
}
"""`train vae --preset NAME`: the settings that differ from `VAETrainConfig`'s defaults (the
paper's). ``cpu``: what fits 4 CMU trials (~4,400 frames) in ~10 CPU-minutes and generalises to an
unseen one (`examples/cmu_multiclip.py`, the README): shorter windows and batches, a higher
learning rate decayed by a cosine, the FK terms on every 4th frame, a feature-space MSE annealed
away by mid-run, an integrated-heading term annealed away by the end, and hinge-offset
augmentation."""


def vae_preset(name: str, **overrides: Any) -> VAETrainConfig:
    """The `VAETrainConfig` of preset ``name`` (`VAE_PRESETS`), then ``overrides`` (None values
    ignored, nested as ``"model.kl_weight"``: `replace_config`)."""
    if name not in VAE_PRESETS:
        raise UsageError(f"--preset {name!r}: must be one of {', '.join(VAE_PRESETS)}")
    return replace_config(replace_config(VAETrainConfig(preset=name), **VAE_PRESETS[name]),
                          **overrides)


@dataclass
class PriorTrainConfig(TrainConfig):
    """`train prior` (App. C.2): seq 64, batch 32, Adam 3e-4, 1M steps. The window length is
    ``model.seq_len + 1`` frames (context + next-frame targets)."""

    steps: int = 1_000_000
    batch_size: int = 32
    latents: str | None = None  # the latent dataset trained on (absolute path)
    model: PriorConfig = field(default_factory=PriorConfig)

    kind: typing.ClassVar[str] = "prior"


def config_to_dict(config: Any) -> dict[str, Any]:
    """The resolved config as JSON-ready data, with its ``kind`` at the top level."""
    data = dataclasses.asdict(config)
    data["kind"] = type(config).kind
    return data


def key_dict(config: Any) -> dict[str, Any]:
    """`config_to_dict` without the settings added after stage keys were first recorded that
    are still at the value they were added with (a class's ``ADDED_DEFAULTS``, nested configs
    too): what pipeline stage keys and resume checks compare, so that a new setting left at its
    default changes no key. Change such a setting's default later and the old value stays in
    ``ADDED_DEFAULTS``: runs at the new default then differ, as they should. A class's retired
    settings come back at their old values (`RunConfig.retired_keys`)."""
    retired = config.retired_keys() if hasattr(config, "retired_keys") else {}
    return {**retired, **_without_added(config, config_to_dict(config))}


def _without_added(config: Any, data: dict[str, Any]) -> dict[str, Any]:
    added = getattr(type(config), "ADDED_DEFAULTS", {})
    out = {}
    for name, value in data.items():
        if name in added and value == added[name]:
            continue
        field_value = getattr(config, name, None)
        if dataclasses.is_dataclass(field_value) and isinstance(value, dict):
            value = _without_added(field_value, value)
        out[name] = value
    return out


RENAMED_SETTINGS = {"torch_threads": "threads"}
"""Settings renamed since runs were first written (old name -> new), so old config.json files
still load."""


def config_from_dict(data: dict[str, Any], cls: type) -> Any:
    """Rebuild the config dataclass ``cls`` from its JSON form (``data["kind"]`` must match)."""
    data = {RENAMED_SETTINGS.get(key, key): value for key, value in data.items()}
    kind = data.pop("kind", None)
    if kind is not None and kind != cls.kind:
        raise UsageError(f"the run is a {kind} run, not a {cls.kind} run")
    return _build(cls, data)


def _build(cls: type, data: dict[str, Any]) -> Any:
    hints = typing.get_type_hints(cls)
    fields = {f.name for f in dataclasses.fields(cls)}
    legacy = getattr(cls, "LEGACY_DEFAULTS", {})  # settings newer than the stored file
    retired = getattr(cls, "RETIRED_SETTINGS", frozenset())  # settings older than the class
    data = {**{k: v for k, v in legacy.items() if k not in data},
            **{k: v for k, v in data.items() if k not in retired}}
    unknown = set(data) - fields
    if unknown:
        raise UsageError(f"{cls.__name__}: unknown settings {sorted(unknown)}")
    values = {}
    for name, value in data.items():
        hint = hints[name]
        if dataclasses.is_dataclass(hint) and isinstance(value, dict):
            value = _build(hint, value)
        values[name] = value
    return cls(**values)


def replace_config(config: Any, **overrides: Any) -> Any:
    """``dataclasses.replace`` that ignores None values (unset CLI flags) and names the
    unknown field in a `UsageError`; nested fields as ``"model.latent_dim"``."""
    top, nested = {}, {}
    for key, value in overrides.items():
        if value is None:
            continue
        head, _, rest = key.partition(".")
        (nested.setdefault(head, {}).__setitem__(rest, value) if rest else
         top.__setitem__(head, value))
    names = {f.name for f in dataclasses.fields(config)}
    for key in list(top) + list(nested):
        if key not in names:
            raise UsageError(f"{type(config).__name__} has no setting {key!r}")
    for head, sub in nested.items():
        top[head] = replace_config(getattr(config, head), **sub)
    return dataclasses.replace(config, **top)
