"""Distilling a teacher into the low-level policy (DAgger), resumable.

A `Teacher` labels every state the humanoids of a `TrackingEnv` reach with the controls it would
apply: `ReferenceFollowing` (aim every actuator at the reference pose a few frames ahead; the
`cpu` preset's start) or the planning teacher `mppi.MPPITracker` (1-2 s of compute a label).
Each round (`dagger_rollout`) steps the humanoids ``rollout_steps`` times, acting with the
teacher's label on a share of the steps (DAgger's beta, per humanoid and step) and with the
student's own mean action otherwise, plus a little noise, so that the labelled states become
the ones the student reaches itself; then the student's mean is fitted by MSE to every label so
far (`fit_labels`).

`distil` runs the rounds in a directory and picks up where it stopped: each round's labels are
``labels_RRR.npz`` (observations, labels), and ``state.pt`` holds the student, its optimiser,
the environments, the teacher and every random generator after the last finished round, so a
resumed run gives the numbers an uninterrupted one would. ``rounds.csv`` logs each round: the
teacher's share, labels so far, the fit's loss, the compute, and ``evaluate``'s figures.
"""

from __future__ import annotations

import csv
import io
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol

import numpy as np
import torch
from torch import Tensor

from mocapkit.checks import above, at_least, check_fields
from mocapkit.envs.tracking import TrackingEnv
from mocapkit.errors import UsageError
from mocapkit.fileio import atomic_path
from mocapkit.rl.mppi import MPPIConfig, MPPITracker
from mocapkit.rl.networks import ObservationLayout
from mocapkit.rl.rollout import observation_vector
from mocapkit.rl.tracking_ppo import ResidualGaussianPolicy, TrackingPPOLearner

TEACHERS = ("references", "mppi")


class Teacher(Protocol):
    """What labels the states: ``act()`` -> (N, 56) controls for the current state of every
    humanoid of the environment, ``restart(env_ids)`` after their episodes ended, its state
    (plain data) for a resume, and ``close()`` after (`ReferenceFollowing`; the planning
    teacher `mppi.MPPITracker`)."""

    def act(self) -> np.ndarray: ...

    def restart(self, env_ids: np.ndarray) -> None: ...

    def get_state(self) -> dict: ...

    def set_state(self, state: dict) -> None: ...

    def close(self) -> None: ...


class ReferenceFollowing:
    """The controls that aim every actuator at the reference pose ``lead`` frames ahead of
    each humanoid of ``env`` (they read the reference, so they are labels, not a policy)."""

    def __init__(self, env: TrackingEnv, lead: int):
        self.env, self.lead = env, lead

    def act(self) -> np.ndarray:
        return self.env.reference_controls(self.env.clip_index, self.env.time_step + self.lead)

    def restart(self, env_ids: np.ndarray) -> None:
        pass

    def get_state(self) -> dict:
        return {}

    def set_state(self, state: dict) -> None:
        pass

    def close(self) -> None:
        pass


@dataclass(frozen=True)
class DaggerConfig:
    """`distil`'s rounds. ``shares``: the teacher's share of the acting in each round, the
    last repeated for the rounds after; ``restart_episodes``: every round starts new episodes
    (else the humanoids go on where the last round left them, so the labels reach the states
    late in an episode). ``teacher`` (`train lowlevel`): references | mppi, with ``mppi``'s
    plans; ``lead``: the reference-following teacher's frames ahead."""

    rounds: int = 0  # 0: no distillation
    shares: tuple[float, ...] = (1.0, 0.5, 0.25, 0.0)
    rollout_steps: int = 25  # control steps per round and humanoid
    humanoids: int = 8  # labelled at once
    gradient_steps: int = 1000  # per round, on every label so far
    batch_size: int = 256
    lr: float = 1e-3
    action_noise: float = 0.05  # std added to the executed controls
    restart_episodes: bool = False
    teacher: str = "mppi"
    lead: int = 2
    mppi: MPPIConfig = field(default_factory=MPPIConfig)

    def __post_init__(self) -> None:
        object.__setattr__(self, "shares", tuple(float(s) for s in self.shares))
        check_fields(self, rounds=at_least(0), rollout_steps=at_least(1),
                     humanoids=at_least(1), gradient_steps=at_least(0),
                     batch_size=at_least(1), lr=above(0.0), lead=at_least(1))
        if not self.shares or not all(0.0 <= s <= 1.0 for s in self.shares):
            raise UsageError(f"dagger shares must be numbers in [0, 1], got {self.shares}")
        if self.teacher not in TEACHERS:
            raise UsageError(f"--teacher must be one of {', '.join(TEACHERS)}, not "
                             f"{self.teacher!r}")

    def share(self, round_index: int) -> float:
        return self.shares[min(round_index, len(self.shares) - 1)]

    @property
    def labels_per_round(self) -> int:
        return self.rollout_steps * self.humanoids


def build_teacher(config: DaggerConfig, env: TrackingEnv, seed: int, processes: int = 1
                  ) -> Teacher:
    """``config.teacher`` for ``env``'s humanoids (``seed``: the planner's noise; it plans in
    ``processes`` processes); `close` it after."""
    if config.teacher == "references":
        return ReferenceFollowing(env, config.lead)
    return MPPITracker(env, config.mppi, seed=seed, processes=processes)


def dagger_rollout(env: TrackingEnv, layout: ObservationLayout, steps: int, teacher: Teacher,
                   act: Callable[[Tensor], Tensor], teacher_share: float, noise: float,
                   generator: np.random.Generator, vector: np.ndarray | None = None
                   ) -> tuple[Tensor, Tensor, np.ndarray]:
    """Step ``env`` ``steps`` times from the observation vectors ``vector`` (N, layout.size)
    (None: new episodes, `env.reset`) and return (observations (steps x N, layout.size),
    labels (steps x N, 56), the last observation vectors): each label is ``teacher``'s
    control; the humanoids act with that label (a share ``teacher_share`` of the steps, drawn
    per humanoid and step) or with ``act(observation vectors)``, plus N(0, ``noise``^2)."""
    observations, labels = [], []
    if vector is None:
        vector = observation_vector(env.reset(), layout)
        teacher.restart(np.arange(env.num_envs))
    for _ in range(steps):
        label = teacher.act()
        with torch.no_grad():
            own = act(torch.from_numpy(vector)).numpy().astype(np.float64)
        use_label = generator.random(env.num_envs) < teacher_share
        action = np.where(use_label[:, None], label, own)
        action = action + noise * generator.standard_normal(action.shape)
        observations.append(vector)
        labels.append(label.astype(np.float32))
        observed, _, terminated, truncated, _ = env.step(action.clip(-1.0, 1.0))
        ended = np.flatnonzero(terminated | truncated)
        if len(ended):
            teacher.restart(ended)
        vector = observation_vector(observed, layout)
    return (torch.from_numpy(np.concatenate(observations)),
            torch.from_numpy(np.concatenate(labels)), vector)


def fit_labels(policy: ResidualGaussianPolicy, optimizer: torch.optim.Optimizer,
               observations: Tensor, labels: Tensor, steps: int, batch_size: int,
               generator: torch.Generator) -> list[float]:
    """``steps`` Adam steps of the MSE between ``policy``'s mean on minibatches of raw
    ``observations`` (M, layout.size) and ``labels`` (M, 56); the losses."""
    inputs, offsets = policy.normalise(observations), policy.pose_controls(observations)
    losses = []
    for _ in range(steps):
        rows = torch.randint(len(inputs), (min(batch_size, len(inputs)),), generator=generator)
        mean, _ = policy.head(inputs[rows], offsets[rows])
        loss = (mean - labels[rows]).square().mean()
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        losses.append(loss.item())
    return losses


STATE_FILE = "state.pt"
LOG_FILE = "rounds.csv"


def _labels_file(directory: Path, round_index: int) -> Path:
    return directory / f"labels_{round_index:03d}.npz"


def distil(learner: TrackingPPOLearner, env: TrackingEnv, layout: ObservationLayout,
           teacher: Teacher, config: DaggerConfig, seed: int, directory: str | Path | None = None,
           evaluate: Callable[[TrackingPPOLearner], dict[str, float]] | None = None,
           report: Callable[[str], None] | None = None) -> float:
    """Fit ``learner``'s policy mean to ``teacher``'s labels over ``config.rounds`` DAgger
    rounds on ``env``'s humanoids (module docstring); both normalisers' statistics come from
    the first round's observations. With ``directory`` every finished round is kept there and
    a rerun continues after the last one (same numbers). ``evaluate(learner)`` after each
    round goes to rounds.csv; ``report`` gets a line per round. Returns the mean squared error
    of the last 50 gradient steps (nan when none ran). The std and the value network stay as
    they are."""
    policy = learner.policy
    generator = np.random.default_rng(seed)
    torch_generator = torch.Generator().manual_seed(seed)
    optimizer = torch.optim.Adam(policy.mean.parameters(), lr=config.lr)
    directory = None if directory is None else Path(directory)
    observations, labels, recent, vector, done = [], [], [], None, 0
    if directory is not None and (directory / STATE_FILE).exists():
        state = torch.load(directory / STATE_FILE, weights_only=False)
        learner.load_state_dict(state["learner"])
        optimizer.load_state_dict(state["optimizer"])
        env.set_state(state["env"])
        teacher.set_state(state["teacher"])
        generator.bit_generator.state = state["generator"]
        torch_generator.set_state(state["torch_generator"])
        vector, done, recent = state["vector"], state["rounds"], state["recent"]
        for round_index in range(done):
            with np.load(_labels_file(directory, round_index)) as stored:
                observations.append(torch.from_numpy(stored["observations"]))
                labels.append(torch.from_numpy(stored["labels"]))
    for round_index in range(done, config.rounds):
        began = time.perf_counter()
        share = config.share(round_index)
        observed, label, vector = dagger_rollout(
            env, layout, config.rollout_steps, teacher, learner.act, share,
            config.action_noise, generator, None if config.restart_episodes else vector)
        labelled_s = time.perf_counter() - began
        observations.append(observed)
        labels.append(label)
        if round_index == 0:
            policy.norm.update(observed.index_select(-1, policy.columns))
            learner.value_norm.update(observed)
        losses = fit_labels(policy, optimizer, torch.cat(observations), torch.cat(labels),
                            config.gradient_steps, config.batch_size, torch_generator)
        recent = (recent + losses)[-50:]
        row = {"round": round_index, "teacher_share": share,
               "labels": sum(len(x) for x in labels),
               "fit_mse": float(np.mean(recent)) if recent else float("nan"),
               "label_s": round(labelled_s, 1),
               "fit_s": round(time.perf_counter() - began - labelled_s, 1)}
        if evaluate is not None:
            with torch.no_grad():
                row.update(evaluate(learner))
        if directory is not None:
            _save_round(directory, round_index, observed, label, row, {
                "learner": learner.state_dict(), "optimizer": optimizer.state_dict(),
                "env": env.get_state(), "teacher": teacher.get_state(),
                "generator": generator.bit_generator.state,
                "torch_generator": torch_generator.get_state(), "vector": vector,
                "rounds": round_index + 1, "recent": recent})
        if report is not None:
            report(", ".join(f"{k} {v:.4g}" if isinstance(v, float) else f"{k} {v}"
                             for k, v in row.items()))
    return float(np.mean(recent)) if recent else float("nan")


def _save_round(directory: Path, round_index: int, observations: Tensor, labels: Tensor,
                row: dict, state: dict) -> None:
    """The round's labels, then the log row, then the state that marks the round done (a
    crash between them repeats the round from the state before: same labels)."""
    directory.mkdir(parents=True, exist_ok=True)
    with atomic_path(_labels_file(directory, round_index)) as tmp:
        with open(tmp, "wb") as file:
            np.savez(file, observations=observations.numpy(), labels=labels.numpy())
    log = directory / LOG_FILE
    rows = []
    if log.exists():
        with open(log, newline="") as file:
            rows = [r for r in csv.DictReader(file) if int(r["round"]) < round_index]
    rows.append(row)
    names = list(dict.fromkeys(name for r in rows for name in r))
    text = io.StringIO()
    writer = csv.DictWriter(text, names, restval="")
    writer.writeheader()
    writer.writerows(rows)
    with atomic_path(log) as tmp:
        tmp.write_text(text.getvalue())
    buffer = io.BytesIO()
    torch.save(state, buffer)
    with atomic_path(directory / STATE_FILE) as tmp:
        tmp.write_bytes(buffer.getvalue())


BC_SHARES = (1.0, 0.5)
"""The reference pretraining's rounds: the share of steps acted by the labels in each."""
BC_ROLLOUT_STEPS = 100


def pretrain_on_references(learner: TrackingPPOLearner, env: TrackingEnv,
                           layout: ObservationLayout, steps: int, lead: int, seed: int,
                           batch_size: int = 256, lr: float = 1e-3) -> float:
    """`pretrain_policy` on reference-following labels (`ReferenceFollowing` ``lead`` frames
    ahead): ``train lowlevel --preset cpu``'s start."""
    return pretrain_policy(learner, env, layout, steps, ReferenceFollowing(env, lead), seed,
                           batch_size=batch_size, lr=lr)


def pretrain_policy(learner: TrackingPPOLearner, env: TrackingEnv, layout: ObservationLayout,
                    steps: int, teacher: Teacher, seed: int,
                    shares: Sequence[float] = BC_SHARES, rollout_steps: int = BC_ROLLOUT_STEPS,
                    batch_size: int = 256, lr: float = 1e-3) -> float:
    """`distil` in memory: one round per share of ``shares``, each starting new episodes on
    every humanoid of ``env`` for ``rollout_steps`` steps, ``steps`` gradient steps in all."""
    config = DaggerConfig(rounds=len(shares), shares=tuple(shares),
                          rollout_steps=rollout_steps, humanoids=env.num_envs,
                          gradient_steps=steps // len(shares), batch_size=batch_size, lr=lr,
                          restart_episodes=True)
    return distil(learner, env, layout, teacher, config, seed)
