"""The trained goal-reaching ant policy, frozen, for AntMaze data collection:
`load_antgoal_policy(path).act(observation, goal_vector)`.

A policy directory (`export_policy`; the shipped one is `shipped_policy_path()`) holds
``policy.pt`` (the normaliser and Gaussian policy weights, weights-only loadable),
``config.json`` (the `train antgoal` config that built them), ``metrics.json`` (its
evaluation) and, for the shipped one, ``command.txt`` (the commands that trained it).
`load_antgoal_policy` also reads a `train antgoal` run directory (its ``checkpoints/final.pt``);
`load_antgoal` is what `mocapkit.runs.load_run` returns for an ``antgoal`` run.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from mocapkit.envs.ant import ACTION_SIZE, OBSERVATION_SIZE
from mocapkit.errors import InputError, UsageError
from mocapkit.fileio import read_json, sha256_file
from mocapkit.rl.antgoal import (
    POLICY_FILE,
    AntGoalTrainConfig,
    GoalActor,
    build_learner,
    export_policy,
    goal_inputs_numpy,
)
from mocapkit.train.config import config_from_dict
from mocapkit.train.run_dir import RunDir, load_checkpoint
from mocapkit.train.trainer import TrainedRun

SHIPPED_DIR = Path(__file__).resolve().parents[1] / "assets" / "antgoal"


def shipped_policy_path() -> Path:
    """The packaged policy directory (``mocapkit/assets/antgoal``)."""
    return SHIPPED_DIR


class NumpyGoalActor:
    """A `GoalActor`'s forward pass in numpy (goal inputs float64, MLP float32 as in torch):
    ``(observation (N, 27), goal_vector (N, 2)) -> (mean (N, 8) float32, std (8,))``. Equal to
    the torch module's to float32 rounding, and ~10x faster for one ant at a time."""

    def __init__(self, actor: GoalActor):
        norm = actor.normalizer
        self.mean = norm.mean.detach().cpu().numpy()
        self.scale = 1.0 / np.sqrt(norm.var.detach().cpu().numpy() + 1e-8)
        self.clip = norm.clip
        linears = [m for m in actor.policy.mean if isinstance(m, torch.nn.Linear)]
        self.layers = [(m.weight.detach().cpu().numpy().T.copy(),
                        m.bias.detach().cpu().numpy().copy()) for m in linears]
        if any(not isinstance(m, (torch.nn.Linear, torch.nn.ELU)) for m in actor.policy.mean):
            raise UsageError("the goal-reaching policy's MLP must be Linear and ELU layers")
        self.std = actor.policy.log_std.detach().cpu().exp().numpy()

    def __call__(self, observation: np.ndarray, goal_vector: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray]:
        inputs = goal_inputs_numpy(observation, goal_vector)
        h = np.clip((inputs - self.mean) * self.scale, -self.clip, self.clip).astype(
            np.float32)
        for index, (weight, bias) in enumerate(self.layers):
            h = h @ weight + bias
            if index < len(self.layers) - 1:
                h = np.where(h > 0, h, np.expm1(np.minimum(h, 0)))  # ELU
        return h, self.std


@dataclass
class GoalReachingPolicy(TrainedRun):
    """A frozen goal-reaching policy (``model``: its `GoalActor`, CPU, eval mode, no
    gradients; ``checkpoint``: the file its weights came from, policy.pt or
    checkpoints/final.pt, and ``checkpoint_sha256`` that file's sha256).

    ``act(observation (N, 27), goal_vector (N, 2))`` -> (N, 8) float32 actions in [-1, 1]:
    the AntMaze ``observation`` and the vector from the torso to the goal (m, world frame);
    the Gaussian's mean, or with ``deterministic=False`` a sample (``rng`` numpy Generator)
    clipped to [-1, 1]."""

    metrics: dict[str, Any]  # its metrics.json ({} when there is none)
    path: Path  # the policy directory or run it was loaded from

    @property
    def actor(self) -> GoalActor:
        return self.model

    def __post_init__(self) -> None:
        self._numpy = NumpyGoalActor(self.model)

    def act(self, observation: np.ndarray, goal_vector: np.ndarray, deterministic: bool = True,
            rng: np.random.Generator | None = None) -> np.ndarray:
        observation = np.asarray(observation, dtype=np.float64)
        goal_vector = np.asarray(goal_vector, dtype=np.float64)
        if observation.ndim != 2 or observation.shape[1] != OBSERVATION_SIZE:
            raise UsageError(f"observation must be (N, {OBSERVATION_SIZE}), got "
                             f"{observation.shape}")
        if goal_vector.shape != (len(observation), 2):
            raise UsageError(f"goal_vector must be ({len(observation)}, 2), got "
                             f"{goal_vector.shape}")
        actions, std = self._numpy(observation, goal_vector)
        if not deterministic:
            rng = rng if rng is not None else np.random.default_rng()
            actions = actions + std * rng.standard_normal(actions.shape)
        return np.clip(actions, -1.0, 1.0).astype(np.float32)

    @property
    def action_size(self) -> int:
        return ACTION_SIZE


def ship_policy(run: str | Path, out: str | Path) -> dict[str, Any]:
    """Write the best evaluated policy of `train antgoal` run ``run`` (RUN/best) as a policy
    directory ``out``: its weights and config, metrics.json with the evaluation without and
    with N(0, 0.2^2) action noise (``noisy_*``), the continuing-episode figures
    (``continuing_*``, `evaluate_continuing`) and the run's sample count, and command.txt with
    the run's commands (RUN/commands.txt). Returns the metrics."""
    from mocapkit.envs.antgoal import evaluate_continuing
    from mocapkit.rl.antgoal import BEST_DIR, NOISY_EVAL_STD, evaluate_actor, numpy_actor

    run = Path(run)
    policy = load_antgoal_policy(run / BEST_DIR)
    commands_path = run / "commands.txt"
    if not commands_path.exists():
        raise InputError(commands_path, "missing: the run's commands are shipped with it")
    noisy = evaluate_actor(policy.actor, policy.config, NOISY_EVAL_STD)
    continuing = evaluate_continuing(numpy_actor(policy.actor), policy.config.eval_goals,
                                     2 * policy.config.eval_steps, NOISY_EVAL_STD,
                                     seed=policy.config.eval_seed)
    metrics = {**evaluate_actor(policy.actor, policy.config),
               **{f"noisy_{k}": v for k, v in noisy.items() if k != "episodes"},
               **{f"continuing_{k}": v for k, v in continuing.items()},
               "noisy_action_std": NOISY_EVAL_STD,
               "step": policy.metrics.get("step"), "env_samples": policy.metrics.get(
                   "env_samples")}
    export_policy(policy.actor, policy.config, out, metrics=metrics,
                  command=commands_path.read_text())
    return metrics


def load_antgoal_policy(path: str | Path | None = None) -> GoalReachingPolicy:
    """The policy of a policy directory (`export_policy`) or of a finished `train antgoal`
    run; None: the shipped one."""
    path = Path(path) if path is not None else shipped_policy_path()
    if (path / POLICY_FILE).exists():
        config_path = path / "config.json"
        if not config_path.exists():
            raise InputError(config_path, "missing: a policy directory needs its config.json")
        config = config_from_dict(read_json(config_path), AntGoalTrainConfig)
        actor = GoalActor(build_learner(config))
        weights = path / POLICY_FILE
        actor.load_state_dict(torch.load(weights, map_location="cpu", weights_only=True))
        metrics_path = path / "metrics.json"
        metrics = read_json(metrics_path) if metrics_path.exists() else {}
        provenance: dict[str, str] = {}
    elif (path / "config.json").exists():
        run = RunDir(path)
        config = run.read_config(AntGoalTrainConfig)
        learner = build_learner(config)
        weights = run.finished_checkpoint()
        state = load_checkpoint(weights)
        learner.load_state_dict(state["model"])
        provenance = dict(state.get("provenance", {}))
        actor = GoalActor(learner)
        metrics = read_json(run.metrics_path) if run.metrics_path.exists() else {}
    else:
        raise InputError(path, f"neither a policy directory ({POLICY_FILE}) nor a train "
                               "antgoal run (config.json)")
    actor.eval().requires_grad_(False)
    return GoalReachingPolicy(actor, config, provenance, weights, sha256_file(weights), metrics,
                              path)


def load_antgoal(run: str | Path, device: str | torch.device = "cpu") -> GoalReachingPolicy:
    """The policy of a finished `train antgoal` run (`mocapkit.runs.load_run`'s loader; the
    policy acts on the CPU whatever ``device``)."""
    return load_antgoal_policy(run)
