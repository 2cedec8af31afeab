"""`fit_highlevel`: SAC over a frozen low level's latents on a task, with an optional latent
prior (`mocapkit train highlevel`), and `load_highlevel`.

The schedule counts *samples* (environment steps of all ``envs`` environments together):

* the first ``warmup_samples`` act with uniform latents in (-1, 1)^Z and train nothing;
* after that, after every ``update_every`` samples, ``updates`` gradient steps on batches of
  ``batch_size`` drawn uniformly from the replay (`mocapkit.highlevel.replay`), whose ring
  grows up to min(``replay_size``, ``samples``) rows;
* every ``eval_every`` samples and at the end: an evaluation (``eval_episodes`` episodes, the
  policy's deterministic latent tanh(mean), episode i resetting with seed i, the same episodes
  at every point) and a checkpoint. Before it, every training episode is truncated; after it
  the training environments are reset with seeds from (seed, samples) and every random stream
  (acting, replay sampling, update noise, the prior's samples) restarts from (seed, samples),
  in uninterrupted runs too, so ``--resume`` continues exactly.

Presets (`PRESETS`; App. C.6 and C.4): ``offline`` lr 3e-4, replay 1M, 50 updates per 50
samples, 5,000 warm-up samples, 1 environment; ``transfer`` lr 1e-4, replay 5M, 50 updates per
300 samples, 10,000 warm-up samples, 5 environments; ``cpu`` the offline preset with 8 updates
per 50 samples (a deviation from the paper for CPU budgets: 6x fewer updates per sample).
Integration settings default per task family (`INTEGRATION_DEFAULTS`, C.6's table).

Run directory (`mocapkit.train.run_dir`): config.json; checkpoints/step_<samples>.pt (only the
latest is kept; it alone holds the replay) and final.pt (networks, no replay);
log.csv (``step`` = samples; updates, rates, loss terms, training episodes' returns);
eval.csv (``samples``, ``success_rate``, ``return_mean``, Kitchen ``completed_subtasks_mean``,
``episodes``, ``length_mean``); curves.png (evaluation success and return against samples);
metrics.json (the last evaluation as ``eval_*``, ``samples``, ``updates``,
``train_return_last10``: the mean return of the last 10 finished training episodes, and the
last log interval's loss terms as ``final_train_*``). Checkpoints record the provenance of the
low level and the prior; a resume with other inputs is refused.
"""

from __future__ import annotations

import csv
import dataclasses
import math
import time
import typing
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from mocapkit import provenance as prov
from mocapkit.checks import above, at_least, check_fields, one_of, optional
from mocapkit.errors import MocapkitError, UsageError
from mocapkit.fileio import atomic_path
from mocapkit.highlevel.integrations import INTEGRATIONS, Explore, Options, Plain, Regularize
from mocapkit.highlevel.replay import ReplayBuffer
from mocapkit.highlevel.sac import SACConfig, SACLearner
from mocapkit.highlevel.tasks import (
    FrozenLowLevel,
    VectorTask,
    check_task_env,
    make_task,
    task_family,
)
from mocapkit.interrupts import raise_if_pending
from mocapkit.outputs import pause_for_tests
from mocapkit.progress import Progress
from mocapkit.train.config import TrainConfig, config_to_dict, replace_config
from mocapkit.train.distributed import DistContext
from mocapkit.train.run_dir import CsvLog, RunDir, load_checkpoint
from mocapkit.train.sampling import stream_seed
from mocapkit.train.trainer import TrainedRun, load_trained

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
}
"""Per (task family, integration): App. C.6's table (explore lambda = ``prior_steps``, c, the
temperature, eps and w; regularize delta, c, w; options k). Options' context 1 and temperature
0 are this implementation's (the option is then a function of the decision alone)."""
INTEGRATION_SETTINGS: dict[str, frozenset[str]] = {
    "none": frozenset(),
    "explore": frozenset({"context", "prior_steps", "anneal", "explore_eps", "prior_temperature"}),
    "regularize": frozenset({"context", "delta", "anneal"}),
    "options": frozenset({"context", "option_length", "prior_temperature"}),
}
"""The settings each integration reads (the others must stay None)."""
ACT_STREAM, REPLAY_STREAM, UPDATE_STREAM, RESET_STREAM = 11, 12, 13, 14
EVAL_CSV = "eval.csv"
CURVES = "curves.png"


@dataclass
class HighLevelTrainConfig(TrainConfig):
    """`train highlevel` (see the module docstring). ``samples``, ``warmup_samples``,
    ``update_every``, ``eval_every`` and ``log_every`` count environment samples; ``steps`` is
    set to the optimiser updates the schedule makes (not a setting); ``checkpoint_every``,
    ``val_clips``, ``num_workers``, ``grad_clip`` and ``warmup_steps`` are not used."""

    task: str = "antmaze-medium"  # antmaze-medium | antmaze-large | kitchen | gym:<id>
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
    warmup_steps: int = 0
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
    observation_dim: int = 0  # O: features per step
    history: int = 1  # H: steps stacked as the policy input
    latent_dim: int = 0  # Z
    sac: SACConfig = field(default_factory=SACConfig)

    kind: typing.ClassVar[str] = "highlevel"
    large_work: typing.ClassVar[bool] = False  # small batches and one environment at a time

    def __post_init__(self) -> None:
        self.steps = max(1, self.planned_updates())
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
        return min(self.replay_size, self.samples)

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
    run) and dimensions (O, H, Z) for the ``train bc`` run ``lowlevel``; UsageError when the
    low level is not one of the task's."""
    from mocapkit.offline.evaluate import env_spec_of
    from mocapkit.offline.models import OfflineBC
    from mocapkit.offline.training import open_offline

    family = task_family(config.task)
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
    model = bc.model
    observation_dim = model.observation_dim + (4 if family == "antmaze" else 0)
    history = 1 if family == "antmaze" else model.history
    for name, value in (("observation_dim", observation_dim), ("history", history),
                        ("latent_dim", model.latent_dim)):
        recorded = getattr(config, name)
        if recorded not in (0, value) and not (name == "history" and recorded == 1):
            raise UsageError(f"the run was made for {name} {recorded}; --lowlevel "
                             f"{lowlevel.run} gives {value}")
    return dataclasses.replace(config, env_id=env_id, env_kwargs=env_kwargs,
                               observation_dim=observation_dim, history=history,
                               latent_dim=model.latent_dim)


def replay_bytes(config: HighLevelTrainConfig) -> int:
    """RAM of the full replay ring of ``config`` (its O and Z resolved)."""
    return config.replay_rows * ReplayBuffer.bytes_per_row(config.observation_dim,
                                                           config.latent_dim)


@dataclass
class HighLevelData:
    """What `fit_highlevel` learns with: the frozen low level (an `OfflineBC`; None for
    ``gym:`` tasks), the prior (a `LatentPrior` on its latents, or None) and the provenance
    recorded in every checkpoint."""

    lowlevel: nn.Module | None = None
    prior: nn.Module | None = None
    provenance: dict[str, str] = field(default_factory=dict)


def build_task(config: HighLevelTrainConfig, data: HighLevelData, envs: int,
               device: torch.device) -> VectorTask:
    low = None if data.lowlevel is None else FrozenLowLevel(data.lowlevel, device)
    return make_task(config.task, envs, config.env_id, config.env_kwargs, low,
                     config.max_episode_steps)


def build_learner(config: HighLevelTrainConfig) -> SACLearner:
    """The (untrained) SAC learner of a resolved config (initialised from ``seed``)."""
    extra = (config.option_length + 1) if config.integration == "options" else 0
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(config.seed)
        return SACLearner(config.history * config.observation_dim, config.latent_dim,
                          config.sac, config.lr, critic_extra=extra)


def build_integration(config: HighLevelTrainConfig, prior: nn.Module | None, envs: int,
                      evaluation: bool = False) -> Plain:
    """The integration acting in ``envs`` environments (evaluation: no exploration)."""
    name = config.integration
    if name != "none" and prior is None:
        raise UsageError(f"--integration {name} needs --prior RUN")
    if name == "explore" and not evaluation:
        return Explore(envs, config.latent_dim, prior, config.explore_eps, config.anneal,
                       config.prior_steps, config.context, config.prior_temperature)
    if name == "regularize" and not evaluation:
        return Regularize(envs, config.latent_dim, prior, config.delta, config.anneal,
                          config.context)
    if name == "options":
        return Options(envs, config.latent_dim, prior, config.option_length, config.context,
                       config.prior_temperature)
    return Plain(envs, config.latent_dim)


# -- evaluation -----------------------------------------------------------------------------------
def evaluate(config: HighLevelTrainConfig, task: VectorTask, learner: SACLearner,
             prior: nn.Module | None, device: torch.device) -> dict[str, float]:
    """``eval_episodes`` episodes with the deterministic policy in the lock-step environments
    of ``task`` (episode i resets with seed i, in waves of ``task.count``): ``success_rate``
    (AntMaze: episodes in which ``success`` was ever reported), ``return_mean``, Kitchen
    ``completed_subtasks_mean`` (at the episode's end), ``episodes``, ``length_mean``."""
    count, episodes = task.count, config.eval_episodes
    returns, lengths, successes, completed = [], [], [], []
    generator = torch.Generator(device).manual_seed(0)  # temperature-0 options draw nothing
    for first in range(0, episodes, count):
        wave = np.arange(min(count, episodes - first))
        task.reset(wave, first + wave)
        integration = build_integration(config, prior, count, evaluation=True)
        active = np.zeros(count, bool)
        active[wave] = True
        total = np.zeros(count)
        steps = np.zeros(count, np.int64)
        success = np.zeros(count, bool)
        while active.any():
            raise_if_pending()
            stacks = torch.as_tensor(task.stacks(), device=device)

            def propose(envs: np.ndarray, stacks: torch.Tensor = stacks) -> np.ndarray:
                return learner.act(stacks[envs], deterministic=True).cpu().numpy()

            acted = integration.act(propose, 0, np.random.default_rng(0), generator)
            result = task.step(acted.executed, active)
            total += np.where(active, result.reward, 0.0)
            steps += active
            success |= active & result.success
            ended = active & (result.terminated | result.truncated)
            for env in np.flatnonzero(ended):
                returns.append(total[env])
                lengths.append(steps[env])
                successes.append(success[env])
                completed.append(result.completed[env])
            active &= ~ended
    out = {"episodes": float(len(returns)), "return_mean": float(np.mean(returns)),
           "length_mean": float(np.mean(lengths))}
    if task.family == "antmaze":
        out["success_rate"] = float(np.mean(successes))
    if task.family == "kitchen":
        out["completed_subtasks_mean"] = float(np.mean(completed))
    return out


class EvalLog:
    """RUN/eval.csv: one row per evaluation; a resumed run first drops rows past its
    checkpoint."""

    COLUMNS = ("samples", "updates", "success_rate", "return_mean", "completed_subtasks_mean",
               "episodes", "length_mean")

    def __init__(self, path: Path, resume_samples: int):
        self.path = path
        self.rows: list[dict[str, Any]] = []
        if path.exists():
            with open(path, newline="") as handle:
                self.rows = [r for r in csv.DictReader(handle)
                             if int(float(r["samples"])) <= resume_samples]
        self._rewrite()

    def _rewrite(self) -> None:
        with atomic_path(self.path) as tmp, open(tmp, "w", newline="") as handle:
            writer = csv.DictWriter(handle, self.columns(), extrasaction="ignore")
            writer.writeheader()
            writer.writerows(self.rows)

    def columns(self) -> list[str]:
        present = {key for row in self.rows for key, value in row.items() if value != ""}
        return [c for c in self.COLUMNS if c in present or c in ("samples", "return_mean")]

    def add(self, row: dict[str, Any]) -> None:
        self.rows.append(row)
        self._rewrite()


def write_curves(path: Path, rows: list[dict[str, Any]], title: str) -> None:
    """Evaluation success rate (AntMaze) or completed subtasks (Kitchen) and return against
    samples, as a PNG (matplotlib's Agg canvas)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    samples = [float(r["samples"]) for r in rows]
    panels = [(name, label) for name, label in (("success_rate", "success rate"),
                                                 ("completed_subtasks_mean",
                                                  "completed subtasks"),
                                                 ("return_mean", "return"))
              if rows and str(rows[0].get(name, "")) != ""]
    figure = Figure(figsize=(4.5 * len(panels), 3.2))
    FigureCanvasAgg(figure)
    for index, (name, label) in enumerate(panels):
        axes = figure.add_subplot(1, len(panels), index + 1)
        axes.plot(samples, [float(r[name]) for r in rows], marker="o")
        axes.set_xlabel("samples")
        axes.set_ylabel(label)
        axes.grid(alpha=0.3)
    figure.suptitle(title)
    figure.tight_layout()
    with atomic_path(path) as tmp:
        figure.savefig(tmp, format="png", dpi=100)


# -- the training run ------------------------------------------------------------------------------
class _Interval:
    """What log.csv's next row averages: loss terms, finished training episodes, time."""

    def __init__(self) -> None:
        self.terms: dict[str, torch.Tensor] = {}
        self.term_count = 0
        self.samples = self.updates = self.prior_steps = 0
        self.returns: list[float] = []
        self.successes: list[bool] = []
        self.completed: list[int] = []
        self.act_s = self.env_s = self.update_s = 0.0
        self.tick = time.perf_counter()

    def add_terms(self, terms: dict[str, torch.Tensor]) -> None:
        for name, value in terms.items():
            self.terms[name] = self.terms.get(name, 0.0) + value
        self.term_count += 1


class HighLevelRun:
    """One `fit_highlevel` run's state and its steps (see the module docstring)."""

    def __init__(self, config: HighLevelTrainConfig, data: HighLevelData, run: RunDir,
                 device: torch.device):
        self.config, self.data, self.run, self.device = config, data, run, device
        if data.prior is not None:
            data.prior.to(device).eval().requires_grad_(False)
        self.task = build_task(config, data, config.envs, device)
        self.learner = build_learner(config).to(device)
        self.integration = build_integration(config, data.prior, config.envs)
        self.replay = ReplayBuffer(config.replay_rows, config.observation_dim, config.latent_dim,
                                   config.envs, self.integration.columns)
        self.samples = self.updates = 0
        self.last_returns: deque[float] = deque(maxlen=10)
        self.episode_return = np.zeros(config.envs)
        self.episode_success = np.zeros(config.envs, bool)
        self.eval_task: VectorTask | None = None
        self.last_terms: dict[str, float] = {}
        self.latest_eval: dict[str, float] = {}

    # -- segments: what restarts at every checkpoint -------------------------------------------
    def start_segment(self) -> None:
        """Random streams from (seed, samples); every training environment reset."""
        seed, samples = self.config.seed, self.samples
        self.rng = np.random.default_rng(np.random.SeedSequence([seed, ACT_STREAM, samples]))
        self.replay_rng = np.random.default_rng(np.random.SeedSequence([seed, REPLAY_STREAM,
                                                                        samples]))
        self.act_generator = torch.Generator(self.device).manual_seed(
            stream_seed(seed, ACT_STREAM, samples))
        self.update_generator = torch.Generator(self.device).manual_seed(
            stream_seed(seed, UPDATE_STREAM, samples))
        self.reset_envs(np.arange(self.config.envs))

    def reset_envs(self, envs: np.ndarray) -> None:
        seeds = [stream_seed(self.config.seed, RESET_STREAM, self.samples, int(e)) % (1 << 31)
                 for e in envs]
        observations = self.task.reset(envs, seeds)
        self.replay.start(envs, observations)
        self.integration.reset(envs)
        self.episode_return[envs] = 0.0
        self.episode_success[envs] = False

    # -- one lock-step ---------------------------------------------------------------------------
    def propose(self, envs: np.ndarray) -> np.ndarray:
        if self.samples < self.config.warmup_samples:
            return self.rng.uniform(-1.0, 1.0, (len(envs), self.config.latent_dim)) \
                .astype(np.float32)
        stacks = torch.as_tensor(self.task.stacks()[envs], device=self.device)
        return self.learner.act(stacks, generator=self.act_generator).cpu().numpy()

    def act_and_step(self, interval: _Interval) -> None:
        tick = time.perf_counter()
        acted = self.integration.act(self.propose, self.samples, self.rng, self.act_generator,
                                     warmup=self.samples < self.config.warmup_samples)
        decided = time.perf_counter()
        result = self.task.step(acted.executed)
        interval.act_s += decided - tick
        interval.env_s += time.perf_counter() - decided
        ended = result.terminated | result.truncated
        self.replay.add(acted.stored, result.reward, result.terminated, ended,
                        result.observation, acted.option_step, acted.row)
        self.samples += self.config.envs
        interval.samples += self.config.envs
        if isinstance(self.integration, Explore):
            interval.prior_steps += int(self.integration.from_prior.sum())
        self.episode_return += result.reward
        self.episode_success |= result.success
        finished = np.flatnonzero(ended)
        for env in finished:
            self.last_returns.append(float(self.episode_return[env]))
            interval.returns.append(float(self.episode_return[env]))
            interval.successes.append(bool(self.episode_success[env]))
            interval.completed.append(int(result.completed[env]))
        if len(finished):
            self.reset_envs(finished)

    # -- learning --------------------------------------------------------------------------------
    def update_burst(self, interval: _Interval) -> None:
        config = self.config
        tick = time.perf_counter()
        self.integration.prepare(self.replay)
        accept = self.integration.accept(self.replay)
        for _ in range(config.updates):
            raise_if_pending()  # a burst can take seconds
            serial = self.replay.sample(config.batch_size, self.replay_rng, config.history,
                                        accept)
            batch = self.integration.batch(self.replay, serial, config.history,
                                           config.sac.gamma, self.samples,
                                           self.update_generator)
            batch = {k: v.to(self.device, non_blocking=True) for k, v in batch.items()}
            interval.add_terms(self.learner.update(batch, self.update_generator))
            self.updates += 1
            interval.updates += 1
        interval.update_s += time.perf_counter() - tick

    # -- logs, evaluation, checkpoints ------------------------------------------------------------
    def log_row(self, log: CsvLog, interval: _Interval) -> None:
        elapsed = time.perf_counter() - interval.tick
        row: dict[str, Any] = {"step": self.samples, "updates": self.updates,
                               "threads": torch.get_num_threads(),
                               "samples_per_s": interval.samples / max(elapsed, 1e-9),
                               "updates_per_s": interval.updates / max(elapsed, 1e-9)}
        if interval.term_count:
            self.last_terms = {k: float(v / interval.term_count)
                               for k, v in interval.terms.items()}
            if not math.isfinite(self.last_terms["critic_loss"]):
                raise MocapkitError(f"training diverged: critic loss "
                                    f"{self.last_terms['critic_loss']} by {self.samples} "
                                    "samples; train again with a lower --lr")
            row.update(self.last_terms)
        if interval.returns:
            row.update(episodes=len(interval.returns),
                       return_mean=float(np.mean(interval.returns)))
            if self.task.family == "antmaze":
                row["success_rate"] = float(np.mean(interval.successes))
            if self.task.family == "kitchen":
                row["completed_subtasks_mean"] = float(np.mean(interval.completed))
        if self.last_returns:
            row["return_last10"] = float(np.mean(self.last_returns))
        if isinstance(self.integration, Explore):
            row["prior_step_fraction"] = interval.prior_steps / max(interval.samples, 1)
        row.update(self.integration.figures(self.samples))
        per_sample = max(interval.samples, 1)
        row.update(act_ms_per_sample=1e3 * interval.act_s / per_sample,
                   env_ms_per_sample=1e3 * interval.env_s / per_sample,
                   update_ms=1e3 * interval.update_s / max(interval.updates, 1))
        log.write(row)

    def evaluate(self) -> dict[str, float]:
        if self.eval_task is None:
            envs = min(self.config.eval_envs, self.config.eval_episodes)
            self.eval_task = build_task(self.config, self.data, envs, self.device)
        self.learner.eval()
        try:
            self.latest_eval = evaluate(self.config, self.eval_task, self.learner,
                                        self.data.prior, self.device)
        finally:
            self.learner.train()
        return self.latest_eval

    def checkpoint(self, final: bool) -> Path:
        state = {"model": self.learner.state_dict(),
                 "optimizer": self.learner.optimizer_state_dict(), "step": self.samples,
                 "updates": self.updates, "config": config_to_dict(self.config),
                 "provenance": dict(self.data.provenance),
                 "last_returns": list(self.last_returns), "eval": dict(self.latest_eval),
                 "last_terms": dict(self.last_terms)}
        if not final:
            state["replay"] = self.replay.state_dict()
        path = self.run.save_checkpoint(state, final=final, keep=1)
        if final:
            for old in self.run.step_checkpoints():
                old.unlink()
        return path

    def restore(self) -> Path | None:
        """Load the latest checkpoint (after checking its provenance); returns it (None when
        there is none)."""
        latest = self.run.latest_checkpoint()
        if latest is None:
            return None
        saved = load_checkpoint(latest, self.device)
        prov.check(saved.get("provenance", {}), self.data.provenance, f"checkpoint {latest}",
                   "the inputs given now")
        self.learner.load_state_dict(saved["model"])
        self.learner.load_optimizer_state_dict(saved["optimizer"])
        self.samples, self.updates = int(saved["step"]), int(saved["updates"])
        self.last_returns.extend(float(r) for r in saved.get("last_returns", []))
        self.latest_eval = dict(saved.get("eval", {}))
        self.last_terms = dict(saved.get("last_terms", {}))
        if "replay" in saved:
            self.replay.load_state_dict(saved["replay"])
            self.integration.restored(self.replay)
        return latest

    def metrics(self) -> dict[str, Any]:
        out: dict[str, Any] = {"samples": self.samples, "updates": self.updates}
        out.update({f"eval_{k}": v for k, v in self.latest_eval.items()})
        if self.last_returns:
            out["train_return_last10"] = float(np.mean(self.last_returns))
        out.update({f"final_train_{k}": v for k, v in self.last_terms.items()})
        return out

    def close(self) -> None:
        self.task.close()
        if self.eval_task is not None:
            self.eval_task.close()


def fit_highlevel(config: HighLevelTrainConfig, data: HighLevelData, run: RunDir,
                  ctx: DistContext) -> dict[str, Any]:
    """Train the high-level policy of ``config`` (resolved: dims, environment; see
    `mocapkit.pipelines.highlevel`) with ``data``'s low level and prior (see the module
    docstring); returns RUN/metrics.json's figures."""
    if ctx.world_size > 1:
        raise UsageError("train highlevel runs in one process (no torchrun)")
    if config.latent_dim < 1 or config.observation_dim < 1:
        raise ValueError("HighLevelTrainConfig needs observation_dim and latent_dim")
    state = HighLevelRun(config, data, run, ctx.device)
    try:
        return _train(state, config, run)
    finally:
        state.close()


def _train(state: HighLevelRun, config: HighLevelTrainConfig, run: RunDir) -> dict[str, Any]:
    state.learner.standardize.set(*state.task.shift_scale(config.observation_dim))
    restored = state.restore()  # the standardisation is in the checkpoint too
    if restored is not None and restored == run.final_checkpoint:
        return state.metrics()  # finished already
    log = CsvLog(run.log_path, resume_step=state.samples)
    evals = EvalLog(run.path / EVAL_CSV, state.samples)
    progress = Progress("highlevel", config.samples, state.samples, unit="samples")
    points = [p for p in config.eval_points() if p > state.samples]
    interval = _Interval()
    state.start_segment()
    try:
        while state.samples < config.samples:
            raise_if_pending()
            before = state.samples
            state.act_and_step(interval)
            after = state.samples
            if after > config.warmup_samples and state.replay.transitions and \
                    after // config.update_every > before // config.update_every:
                state.update_burst(interval)
            progress.update(after, loss=state.last_terms.get("critic_loss", float("nan")))
            point = bool(points) and after >= points[0]
            if point or after // config.log_every > before // config.log_every:
                state.log_row(log, interval)
                interval = _Interval()
            if point:
                while points and points[0] <= after:
                    points.pop(0)
                final = after >= config.samples
                state.replay.end_all()
                state.integration.prepare(state.replay)
                figures = state.evaluate()
                evals.add({"samples": after, "updates": state.updates, **figures})
                write_curves(run.path / CURVES, evals.rows, f"{config.task}: "
                             f"{config.integration} ({config.preset})")
                state.checkpoint(final=final)
                if not final:
                    pause_for_tests("highlevel-checkpointed")
                    state.start_segment()
    finally:
        progress.close()
    return state.metrics()


def load_highlevel(run: str | Path, device: str | torch.device = "cpu") -> TrainedRun:
    """A finished ``train highlevel`` run: its `SACLearner` (eval mode), config, provenance."""
    return load_trained(run, HighLevelTrainConfig, build_learner, device)
