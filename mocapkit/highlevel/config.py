"""`train highlevel`'s configuration: `HighLevelTrainConfig` (a `RunConfig` in samples),
the presets (`PRESETS`; App. C.6 and C.4): ``offline`` lr 3e-4, replay 1M, 50 updates per 50
samples, 5,000 warm-up samples, 1 environment; ``transfer`` lr 1e-4, replay 5M, 50 updates per
300 samples, 10,000 warm-up samples, 5 environments; ``cpu`` the offline preset with 8 updates
per 50 samples (a deviation from the paper for CPU budgets: 6x fewer updates per sample); the
integrations' settings per task family (`INTEGRATION_DEFAULTS`, C.6's table), and the
resolution of a config for a low level (`resolve_highlevel_config`: its environment and
dimensions).
"""

from __future__ import annotations

import dataclasses
import typing
from dataclasses import dataclass, field
from typing import Any

from mocapkit.checks import above, at_least, check_fields, one_of, optional
from mocapkit.errors import UsageError
from mocapkit.highlevel.integrations import INTEGRATION_CLASSES, INTEGRATIONS
from mocapkit.highlevel.sac import SACConfig
from mocapkit.highlevel.tasks import check_task_env, task_env_kwargs, task_family
from mocapkit.train.config import RunConfig, replace_config
from mocapkit.train.trainer import TrainedRun

PRESETS: dict[str, dict[str, Any]] = {
    "offline": {"lr": 3e-4, "replay_size": 1_000_000, "update_every": 50, "updates": 50,
                "warmup_samples": 5_000, "envs": 1},
    "transfer": {"lr": 1e-4, "replay_size": 5_000_000, "update_every": 300, "updates": 50,
                 "warmup_samples": 10_000, "envs": 5},
    "cpu": {"lr": 3e-4, "replay_size": 1_000_000, "update_every": 50, "updates": 8,
            "warmup_samples": 5_000, "envs": 1},
}
INTEGRATION_DEFAULTS: dict[tuple[str, str], dict[str, Any]] = {
    ("antmaze", "explore"): {"prior_steps": 16.0, "context": 4, "prior_temperature": 1.0,
                             "explore_eps": 0.01, "anneal": 0},
    ("kitchen", "explore"): {"prior_steps": 5.0, "context": 4, "prior_temperature": 0.0,
                             "explore_eps": 0.01, "anneal": 1_000_000},
    ("antmaze", "regularize"): {"delta": 0.5, "context": 1, "anneal": 2_000_000},
    ("kitchen", "regularize"): {"delta": 0.01, "context": 4, "anneal": 500_000},
    ("antmaze", "options"): {"option_length": 10, "context": 1, "prior_temperature": 0.0},
    ("kitchen", "options"): {"option_length": 10, "context": 1, "prior_temperature": 0.0},
    ("humanoid", "explore"): {"prior_steps": 5.0, "context": 1, "prior_temperature": 1.0,
                              "explore_eps": 0.1, "anneal": 10_000_000},
    ("humanoid", "regularize"): {"delta": 0.01, "context": 1, "anneal": 1_000_000},
    ("humanoid", "options"): {"option_length": 2, "context": 1, "prior_temperature": 0.0},
}
"""Per (task family, integration): App. C.6's table for AntMaze and Kitchen (explore lambda =
``prior_steps``, c, the temperature, eps and w; regularize delta, c, w; options k) and C.4's
for the humanoid transfer tasks (explore lambda 5, eps 0.1 annealed over 10M samples;
regularize delta 0.01 annealed over 1M; c = 1; options k = 2). Options' context 1 and
temperature 0, and the humanoid's explore temperature 1, are this implementation's."""
FAMILY_PRESETS = {"humanoid": "transfer"}
"""The preset a task family gets when none is given (else ``offline``): C.4's for the humanoid."""


def default_preset(task: str) -> str:
    """The preset of ``task`` when ``--preset`` is not given."""
    return FAMILY_PRESETS.get(task_family(task), "offline")
INTEGRATION_SETTINGS: dict[str, frozenset[str]] = {
    name: cls.settings for name, cls in INTEGRATION_CLASSES.items()}
"""The settings each integration reads (the others must stay None)."""
_RETIRED_VALUES: dict[str, Any] = {
    "warmup_steps": 0, "lr_schedule": "constant", "lr_final_fraction": 0.1, "grad_clip": None,
    "val_clips": None, "checkpoint_every": 1000, "num_workers": 0}
"""The values every high-level run stored for the retired settings (``steps``, the planned
updates, aside)."""


@dataclass
class HighLevelTrainConfig(RunConfig):
    """`train highlevel` (see the module docstring). ``samples``, ``warmup_samples``,
    ``update_every``, ``eval_every`` and ``log_every`` count environment samples; the run
    checkpoints at every evaluation; ``planned_updates()`` is the optimiser updates the
    schedule makes."""

    task: str = "antmaze-medium"  # antmaze-* | kitchen | a humanoid transfer task | gym:<id>
    preset: str = "offline"
    integration: str = "none"
    samples: int = 1_000_000
    envs: int = 1
    replay_size: int = 1_000_000
    warmup_samples: int = 5_000
    update_every: int = 50
    updates: int = 50
    batch_size: int = 256
    lr: float = 3e-4
    device: str = "cpu"
    eval_every: int = 100_000  # samples between evaluations (0: at the end only)
    eval_episodes: int = 50
    eval_envs: int = 10  # evaluation environments stepped in lock-step
    log_every: int = 10_000  # samples between log.csv rows (and one at every evaluation)
    keep_checkpoints: int = 1
    max_episode_steps: int | None = None  # cap below the environment's time limit
    # the integration's settings, resolved from `INTEGRATION_DEFAULTS` (None: not used)
    context: int | None = None  # c: latents of context
    option_length: int | None = None  # k
    prior_steps: float | None = None  # explore's lambda
    anneal: int | None = None  # w: samples over which eps / delta fall to 0 (0: never)
    delta: float | None = None
    explore_eps: float | None = None
    prior_temperature: float | None = None
    # inputs, resolved by the pipeline (absolute paths, the environment, the dimensions)
    lowlevel: str | None = None
    prior: str | None = None
    env_id: str | None = None
    env_kwargs: dict[str, Any] = field(default_factory=dict)
    observation_dim: int = 0  # O: high-level observation values per step
    history: int = 1  # H: steps stacked as the policy input
    latent_dim: int = 0  # Z
    sac: SACConfig = field(default_factory=SACConfig)

    kind: typing.ClassVar[str] = "highlevel"
    large_work: typing.ClassVar[bool] = False  # small batches and one environment at a time
    draws_own_curves: typing.ClassVar[bool] = True  # evaluation curves against samples
    step_unit: typing.ClassVar[str] = "environment samples"
    RETIRED_SETTINGS: typing.ClassVar[frozenset[str]] = frozenset({"steps", *_RETIRED_VALUES})
    """The `TrainConfig` settings that runs made while this class derived from it stored."""

    def retired_keys(self) -> dict[str, Any]:
        return {"steps": max(1, self.planned_updates()), **_RETIRED_VALUES}

    def __post_init__(self) -> None:
        super().__post_init__()
        task_family(self.task)
        check_fields(self, preset=one_of(*PRESETS), integration=one_of(*INTEGRATIONS),
                     samples=at_least(1), envs=at_least(1), replay_size=at_least(1),
                     warmup_samples=at_least(0), update_every=at_least(1),
                     updates=at_least(0), eval_episodes=at_least(1), eval_envs=at_least(1),
                     max_episode_steps=optional(at_least(1)), context=optional(at_least(1)),
                     option_length=optional(at_least(1)), prior_steps=optional(above(0.0)),
                     anneal=optional(at_least(0)), delta=optional(at_least(0.0)),
                     explore_eps=optional(at_least(0.0)),
                     prior_temperature=optional(at_least(0.0)), history=at_least(1))
        if self.explore_eps is not None and self.explore_eps > 1:
            raise UsageError(f"explore_eps = {self.explore_eps}: must be a probability")
        used = INTEGRATION_SETTINGS[self.integration]
        for name in sorted(set().union(*INTEGRATION_SETTINGS.values())):
            value = getattr(self, name)
            if name in used and value is None:
                raise UsageError(f"--integration {self.integration} needs a value for {name}")
            if name not in used and value is not None:
                raise UsageError(f"{name} = {value!r} does not apply to --integration "
                                 f"{self.integration} (it uses "
                                 f"{', '.join(sorted(used)) or 'none of them'})")

    def final_step(self) -> int:
        """Checkpoints count environment samples."""
        return self.samples

    def planned_updates(self) -> int:
        """Gradient steps the schedule makes over ``samples`` (one environment; with E the
        bursts fall on the lock-steps that cross each multiple of ``update_every``)."""
        bursts = self.samples // self.update_every - self.warmup_samples // self.update_every
        return max(0, bursts) * self.updates

    @property
    def updates_per_sample(self) -> float:
        """u: gradient steps per sample after the warm-up."""
        return self.updates / self.update_every

    @property
    def replay_rows(self) -> int:
        """The replay ring's capacity: ``replay_size`` whatever ``samples`` is (its arrays grow
        as rows arrive), so that a run extended to more samples holds what a run started with
        that many would."""
        return self.replay_size

    def eval_points(self) -> list[int]:
        """Samples at which the run evaluates and checkpoints (one environment)."""
        every = self.eval_every or self.samples
        return list(range(every, self.samples, every)) + [self.samples]


def highlevel_config(task: str, preset: str = "offline", integration: str = "none",
                     **overrides: Any) -> HighLevelTrainConfig:
    """``task``'s config for ``preset`` and ``integration``: the preset's settings, the
    integration's defaults for the task's family, then ``overrides`` (None values ignored)."""
    if preset not in PRESETS:
        raise UsageError(f"--preset must be one of {', '.join(PRESETS)}, not {preset!r}")
    if integration not in INTEGRATIONS:
        raise UsageError(f"--integration must be one of {', '.join(INTEGRATIONS)}, not "
                         f"{integration!r}")
    family = task_family(task)
    defaults = INTEGRATION_DEFAULTS.get((family, integration), {})
    if integration != "none" and not defaults:  # gym:<id>: the AntMaze settings
        defaults = INTEGRATION_DEFAULTS[("antmaze", integration)]
    base = HighLevelTrainConfig(task=task, preset=preset, integration=integration,
                                **PRESETS[preset], **defaults)
    return replace_config(base, **overrides)


def resolve_highlevel_config(config: HighLevelTrainConfig, lowlevel: TrainedRun
                             ) -> HighLevelTrainConfig:
    """``config`` with its environment (the low level's dataset's evaluation spec,
    `mocapkit.offline.evaluate.env_spec_of`, unless the config records one already: a resumed
    run) and dimensions (O, H, Z) for the low level ``lowlevel`` (a ``train bc`` run; for the
    humanoid tasks a ``train lowlevel`` run); UsageError when the low level is not one of the
    task's."""
    from mocapkit.offline.evaluate import env_spec_of
    from mocapkit.offline.models import OfflineBC
    from mocapkit.offline.training import open_offline

    family = task_family(config.task)
    if family == "humanoid":
        return _resolve_humanoid(config, lowlevel)
    if not isinstance(lowlevel.model, OfflineBC):
        raise UsageError(f"--lowlevel {lowlevel.run} is not a train bc run")
    bc = lowlevel.config
    if bc.env != family:
        raise UsageError(f"--task {config.task}, but --lowlevel {lowlevel.run} is a {bc.env} "
                         "policy")
    env_id, env_kwargs = config.env_id, dict(config.env_kwargs)
    if env_id is None:
        if bc.data is None:
            raise UsageError(f"{lowlevel.run}: no dataset recorded in config.json, so no "
                             "environment to learn in")
        env_id, env_kwargs = env_spec_of(open_offline(bc.data))
    check_task_env(config.task, env_id, env_kwargs)
    env_kwargs = task_env_kwargs(config.task, env_id, env_kwargs)
    model = bc.model
    observation_dim = model.observation_dim + (4 if family == "antmaze" else 0)
    history = 1 if family == "antmaze" else model.history
    return _with_dimensions(config, lowlevel, observation_dim, history, model.latent_dim,
                            env_id=env_id, env_kwargs=env_kwargs)


def _resolve_humanoid(config: HighLevelTrainConfig, lowlevel: TrainedRun
                      ) -> HighLevelTrainConfig:
    from mocapkit.highlevel.humanoid import high_observation_dim
    from mocapkit.rl.policy import LowLevelPolicy

    if not isinstance(lowlevel, LowLevelPolicy):
        raise UsageError(f"--task {config.task} needs a train lowlevel run as --lowlevel, not "
                         f"{lowlevel.run}")
    if lowlevel.config.policy == "comic" and config.integration != "none":
        raise UsageError(f"--lowlevel {lowlevel.run} is a comic policy: its latents are not "
                         "the VAE's, so only --integration none applies")
    return _with_dimensions(config, lowlevel, high_observation_dim(config.task), 1,
                            lowlevel.latent_size, env_id=None, env_kwargs={})


def _with_dimensions(config: HighLevelTrainConfig, lowlevel: TrainedRun, observation_dim: int,
                     history: int, latent_dim: int, **environment: Any) -> HighLevelTrainConfig:
    """``config`` with (O, H, Z); UsageError when a resumed run recorded others."""
    for name, value in (("observation_dim", observation_dim), ("history", history),
                        ("latent_dim", latent_dim)):
        recorded = getattr(config, name)
        if recorded not in (0, value) and not (name == "history" and recorded == 1):
            raise UsageError(f"the run was made for {name} {recorded}; --lowlevel "
                             f"{lowlevel.run} gives {value}")
    return dataclasses.replace(config, observation_dim=observation_dim, history=history,
                               latent_dim=latent_dim, **environment)
