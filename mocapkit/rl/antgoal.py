"""The goal-reaching ant trainer (`train antgoal`): PPO (`ppo`) on the batched open-arena
AntMaze ant (`mocapkit.envs.antgoal.AntGoalEnv`), through the shared training loop;
`fit_antgoal` is the trainer (``fit(config, data, run, ctx)``, run by
`mocapkit.train.trainer.train`; `train_antgoal` does that).

What the networks see (`goal_inputs`, 35 values from the 27-d AntMaze observation and the
2-d goal vector, computed inside the policy so that it still reads exactly those 29 numbers):
the torso height, the torso orientation relative to its heading frame (yaw removed; 3 x 3),
the 8 hinge angles and velocities, the torso's linear velocity and the goal vector rotated
into the heading frame (yaw about world z of the torso's x axis), its body-frame angular
velocity and the goal distance. Nothing depends on the ant's world yaw or position, so one
skill (walk towards a point at some bearing) serves every direction.

One PPO iteration = one unroll of ``ppo.unroll`` steps on ``batch_size`` ants, then
``ppo.epochs x ppo.minibatches`` loop steps on it; ``steps``, ``checkpoint_every`` and
``eval_every`` are whole iterations (`steps_for_samples`), so every checkpoint lies between
iterations and holds the environments (`GoalRolloutCollector.state_dict`): a resumed run
continues exactly. ``init_from`` warm-starts a new run (new settings, e.g. the task's) from the
networks of a finished one (its checkpoint's sha256 is the new run's provenance).

Evaluation (log.csv's ``val_*`` every ``eval_every`` steps, RUN/metrics.json at the end):
`evaluate_goal_reaching` on ``eval_goals`` fixed-seed goals (AntMaze's reset state, success
within 0.45 m within ``eval_steps`` steps, no termination), with the mean action; the final
metrics add the same with N(0, 0.2^2) action noise (what Minari's collection applies) and
``continuing_*``: ``eval_goals`` episodes of 2 x ``eval_steps`` (1,000) steps with that noise
and a new goal on each success (`evaluate_continuing`: how many collection episodes a flip
would spoil). The best policy by evaluation success (then fewest flips) is kept in RUN/best/
(`export_policy`).
"""

from __future__ import annotations

import math
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from mocapkit.checks import at_least, check_fields
from mocapkit.envs.ant import ACTION_SIZE, OBSERVATION_SIZE
from mocapkit.envs.antgoal import (
    AntGoalConfig,
    AntGoalEnv,
    evaluate_continuing,
    evaluate_goal_reaching,
    evaluation_goals,
)
from mocapkit.errors import UsageError
from mocapkit.fileio import read_json, write_json_atomic
from mocapkit.rl.env_state import EnvStateCheckpoint
from mocapkit.rl.ppo import PPOConfig, PPOLearner, UnrollCollector, check_whole_iterations
from mocapkit.train.config import TrainConfig, config_to_dict
from mocapkit.train.curves import Panel, plot_panels, read_log
from mocapkit.train.distributed import DistContext
from mocapkit.train.loop import train_loop
from mocapkit.train.run_dir import RunDir, load_checkpoint
from mocapkit.train.sampling import callable_batches, stream_seed
from mocapkit.train.trainer import TrainedRun, train

FEATURE_SIZE = 35
ENV_STREAM, ROLLOUT_STREAM, SHUFFLE_STREAM = 2, 3, 4
"""`stream_seed` keys: goals, action noise, minibatch order."""
BEST_DIR = "best"
"""RUN/best/: the best evaluated policy so far (`export_policy` layout)."""
POLICY_FILE = "policy.pt"
"""A policy directory's weights (`export_policy`; `goal_policy` loads them)."""
NOISY_EVAL_STD = 0.2
"""Action noise of the final noisy evaluation (Minari's collection)."""


# -- what the networks see ----------------------------------------------------------------------
def goal_inputs(observation: Tensor, goal_vector: Tensor) -> Tensor:
    """(..., 35) heading-frame goal inputs (module docstring) from AntMaze observations
    (..., 27) and goal vectors (..., 2) (world frame, m); in their dtype."""
    z = observation[..., 0:1]
    w, x, y, q = observation[..., 1], observation[..., 2], observation[..., 3], observation[..., 4]
    joints, linear, angular = observation[..., 5:13], observation[..., 13:16], \
        observation[..., 16:19]
    joint_velocity = observation[..., 19:27]
    # rotation matrix rows of the torso (body -> world)
    r0 = torch.stack([1 - 2 * (y * y + q * q), 2 * (x * y - w * q), 2 * (x * q + w * y)], -1)
    r1 = torch.stack([2 * (x * y + w * q), 1 - 2 * (x * x + q * q), 2 * (y * q - w * x)], -1)
    r2 = torch.stack([2 * (x * q - w * y), 2 * (y * q + w * x), 1 - 2 * (x * x + y * y)], -1)
    heading = torch.stack([r0[..., 0], r1[..., 0]], -1)  # torso x axis, horizontal part
    norm = heading.norm(dim=-1, keepdim=True)
    heading = torch.where(norm > 1e-6, heading / norm.clamp_min(1e-6),
                          torch.tensor([1.0, 0.0], dtype=heading.dtype, device=heading.device))
    c, s = heading[..., 0:1], heading[..., 1:2]
    tilt = torch.cat([c * r0 + s * r1, c * r1 - s * r0, r2], -1)  # Rz(-yaw) R, rows
    linear_h = torch.cat([c * linear[..., 0:1] + s * linear[..., 1:2],
                          c * linear[..., 1:2] - s * linear[..., 0:1], linear[..., 2:3]], -1)
    goal_h = torch.cat([c * goal_vector[..., 0:1] + s * goal_vector[..., 1:2],
                        c * goal_vector[..., 1:2] - s * goal_vector[..., 0:1]], -1)
    distance = goal_vector.norm(dim=-1, keepdim=True)
    return torch.cat([z, tilt, joints, joint_velocity, linear_h, angular, goal_h, distance], -1)


def goal_inputs_numpy(observation: np.ndarray, goal_vector: np.ndarray) -> np.ndarray:
    """`goal_inputs` in numpy, float64 (N, 35) from (N, 27) and (N, 2): the same numbers
    without torch's per-operation overhead (acting one ant at a time, as AntMaze data
    collection does)."""
    o = np.asarray(observation, dtype=np.float64)
    goal_vector = np.asarray(goal_vector, dtype=np.float64)
    w, x, y, q = o[:, 1], o[:, 2], o[:, 3], o[:, 4]
    r0 = np.stack([1 - 2 * (y * y + q * q), 2 * (x * y - w * q), 2 * (x * q + w * y)], -1)
    r1 = np.stack([2 * (x * y + w * q), 1 - 2 * (x * x + q * q), 2 * (y * q - w * x)], -1)
    r2 = np.stack([2 * (x * q - w * y), 2 * (y * q + w * x), 1 - 2 * (x * x + y * y)], -1)
    heading = np.stack([r0[:, 0], r1[:, 0]], -1)
    norm = np.linalg.norm(heading, axis=-1, keepdims=True)
    heading = np.where(norm > 1e-6, heading / np.maximum(norm, 1e-6), np.array([1.0, 0.0]))
    c, s = heading[:, 0:1], heading[:, 1:2]
    linear, g = o[:, 13:16], goal_vector
    return np.concatenate([
        o[:, 0:1], c * r0 + s * r1, c * r1 - s * r0, r2, o[:, 5:13], o[:, 19:27],
        c * linear[:, 0:1] + s * linear[:, 1:2], c * linear[:, 1:2] - s * linear[:, 0:1],
        linear[:, 2:3], o[:, 16:19], c * g[:, 0:1] + s * g[:, 1:2], c * g[:, 1:2] - s * g[:, 0:1],
        np.linalg.norm(g, axis=-1, keepdims=True)], -1)


class GoalActor(nn.Module):
    """The deployable policy: (observation (N, 27), goal vector (N, 2)) -> (mean (N, 8),
    std (8,)) through `goal_inputs`, the running normaliser and the Gaussian policy."""

    def __init__(self, learner: PPOLearner):
        super().__init__()
        self.normalizer = learner.normalizer
        self.policy = learner.policy

    def forward(self, observation: Tensor, goal_vector: Tensor) -> tuple[Tensor, Tensor]:
        inputs = goal_inputs(observation.to(torch.float64), goal_vector.to(torch.float64))
        return self.policy(self.normalizer(inputs))


# -- configuration ----------------------------------------------------------------------------
@dataclass
class AntGoalTrainConfig(TrainConfig):
    """`train antgoal`. steps: loop steps = PPO iterations x ppo.epochs x ppo.minibatches
    (a whole number of iterations, like checkpoint_every and eval_every). batch_size: ants
    per process. log.csv's samples_per_s counts environment steps."""

    steps: int = 20 * 250 * 6
    batch_size: int = 64
    lr: float = 3e-4
    warmup_steps: int = 0
    grad_clip: float | None = 0.5
    checkpoint_every: int = 20 * 50
    log_every: int = 20 * 5
    eval_every: int = 20 * 250
    eval_goals: int = 100  # 0: no evaluation
    eval_seed: int = 1_000_003  # the evaluation's goals (fixed for every run)
    eval_steps: int = 500
    threads: int = 1  # small-batch acting and updates: one thread (0: the thread rule)
    init_from: str | None = None  # a finished train antgoal run whose networks start this one
    ppo: PPOConfig = field(default_factory=PPOConfig)
    task: AntGoalConfig = field(default_factory=AntGoalConfig)

    kind: typing.ClassVar[str] = "antgoal"
    large_work: typing.ClassVar[bool] = False  # 64 ants, small minibatches
    step_unit: typing.ClassVar[str] = "PPO minibatch steps"
    draws_own_curves: typing.ClassVar[bool] = True  # `write_curves`: success vs env samples

    def __post_init__(self) -> None:
        super().__post_init__()
        check_fields(self, eval_goals=at_least(0), eval_steps=at_least(1))
        check_whole_iterations(self, self.ppo, self.batch_size)

    @property
    def samples_per_iteration(self) -> int:
        return self.batch_size * self.ppo.unroll

    @property
    def samples_per_step(self) -> float:  # type: ignore[override]
        return self.samples_per_iteration / self.ppo.steps_per_iteration

    def steps_for_samples(self, samples: int) -> int:
        """Loop steps of the fewest whole iterations with at least ``samples`` env steps."""
        return math.ceil(samples / self.samples_per_iteration) * self.ppo.steps_per_iteration


def build_learner(config: AntGoalTrainConfig) -> PPOLearner:
    return PPOLearner(FEATURE_SIZE, ACTION_SIZE, config.ppo)


# -- rollouts -----------------------------------------------------------------------------------
class GoalRolloutCollector(EnvStateCheckpoint, UnrollCollector):
    """Serves `PPOLearner` minibatches (`IterationMinibatches.sample`): at the first loop step
    of every iteration it steps the ants ``unroll`` times with the current policy
    (`UnrollCollector`), then updates the input normaliser with the goal inputs seen; the
    iteration's minibatches follow in an order from (seed, iteration, epoch, rank)."""

    shuffle_stream = SHUFFLE_STREAM
    rollout_stream = ROLLOUT_STREAM

    def __init__(self, env: AntGoalEnv, learner: PPOLearner, config: AntGoalTrainConfig,
                 rank: int = 0, device: torch.device | None = None):
        self.env, self.learner, self.config = env, learner, config
        self.ppo, self.seed, self.samples_per_iteration = (config.ppo, config.seed,
                                                           config.samples_per_iteration)
        self.rank, self.device = rank, device or torch.device("cpu")
        self.observations = env.reset()
        self.flat: dict[str, Tensor] = {}
        self.order = torch.empty(0, dtype=torch.long)
        self._reset_counters()

    def _reset_counters(self) -> None:
        self.stepping_s = self.inference_s = 0.0
        self.iterations = self.episodes = self.goals = self.steps_seen = 0
        self.episode_return = self.reward_sum = 0.0

    def _inputs(self, observations: np.ndarray) -> Tensor:
        obs = torch.from_numpy(observations).to(self.device)
        return self.learner.normalizer(goal_inputs(obs[:, :OBSERVATION_SIZE],
                                                     obs[:, OBSERVATION_SIZE:])).cpu()

    def _act(self, observations: np.ndarray):
        inputs = self._inputs(observations)
        mean, std = self.learner.policy(inputs.to(self.device))
        value = self.learner.values(inputs.to(self.device)).cpu()
        return {"inputs": inputs}, mean.cpu(), std.cpu(), value

    def _values_of(self, observations: np.ndarray, rows: np.ndarray | None) -> Tensor:
        inputs = self._inputs(observations if rows is None else observations[rows])
        return self.learner.values(inputs.to(self.device)).cpu()

    def _count(self, reward, terminated, truncated, info) -> None:
        ended = terminated | truncated
        self.episodes += int(ended.sum())
        self.episode_return += float(info["episode_return"][ended].sum())
        self.goals += int(info["reached"].sum())

    def _seen(self, raw: Tensor) -> None:
        observed = raw.to(self.device)
        self.learner.normalizer.update(goal_inputs(observed[..., :OBSERVATION_SIZE],
                                                     observed[..., OBSERVATION_SIZE:]))

    def log_extras(self) -> dict[str, float]:
        """Since the last call: seconds per iteration stepping the ants and in inference,
        reward per step, goals reached per 1,000 steps, mean return of the episodes that
        ended (NaN when none did)."""
        iterations, steps = max(self.iterations, 1), max(self.steps_seen, 1)
        out = {"stepping_s": self.stepping_s / iterations,
               "inference_s": self.inference_s / iterations,
               "train_reward_per_step": self.reward_sum / steps,
               "train_goals_per_1000_steps": 1000.0 * self.goals / steps,
               "train_episode_return": (self.episode_return / self.episodes if self.episodes
                                        else float("nan"))}
        self._reset_counters()
        return out


# -- evaluation ---------------------------------------------------------------------------------
def numpy_actor(actor: GoalActor, device: torch.device | None = None):
    """(observation (N, 27), goal vector (N, 2)) numpy -> mean actions (N, 8) in [-1, 1]."""
    device = device or torch.device("cpu")

    def act(observation: np.ndarray, goal_vector: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            mean, _ = actor(torch.from_numpy(observation).to(device),
                            torch.from_numpy(goal_vector).to(device))
        return mean.clamp(-1.0, 1.0).cpu().numpy()
    return act


def evaluate_actor(actor: GoalActor, config: AntGoalTrainConfig, action_noise: float = 0.0,
                   device: torch.device | None = None) -> dict[str, float]:
    """`evaluate_goal_reaching` on the config's fixed-seed goals."""
    goals = evaluation_goals(config.eval_goals, config.eval_seed, config.task.goal_radius)
    return evaluate_goal_reaching(numpy_actor(actor, device), goals, config.eval_steps,
                                  action_noise=action_noise, noise_seed=config.eval_seed)


def export_policy(actor: GoalActor, config: AntGoalTrainConfig, out: str | Path,
                  metrics: dict[str, Any] | None = None, command: str | None = None) -> Path:
    """Write a policy directory (`goal_policy` module docstring: policy.pt, config.json,
    metrics.json, command.txt) for ``actor``; returns it."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    state = {name: value.detach().cpu().clone() for name, value in actor.state_dict().items()}
    torch.save(state, out / POLICY_FILE)
    write_json_atomic(out / "config.json", config_to_dict(config))
    if metrics is not None:
        write_json_atomic(out / "metrics.json", metrics)
    if command is not None:
        (out / "command.txt").write_text(command.rstrip() + "\n")
    return out


# -- training -----------------------------------------------------------------------------------
@dataclass
class AntGoalData:
    """What `fit_antgoal` starts from: the finished run whose networks (policy, value and
    normaliser: its checkpoints/final.pt) warm-start this one (``--init-from``; None: fresh
    networks; that checkpoint's sha256 is the new run's provenance) and the command to
    append to RUN/commands.txt."""

    init_from: TrainedRun | None = None
    command: str | None = None


def fit_antgoal(config: AntGoalTrainConfig, data: AntGoalData, run: RunDir, ctx: DistContext
                ) -> dict[str, Any]:
    """Train (or continue) a goal-reaching policy in ``run`` (module docstring). Returns the
    metrics (rank 0; {} elsewhere): the final policy's success_rate, mean_steps_to_goal, ...,
    their ``noisy_`` versions under N(0, 0.2^2) action noise, ``continuing_*`` and the best
    evaluated policy's as ``best_*``; writes RUN/best/ and RUN/curves.png."""
    if ctx.is_main and data.command:
        with open(run.path / "commands.txt", "a") as handle:
            handle.write(data.command.rstrip() + "\n")
    torch.manual_seed(config.seed)
    learner = build_learner(config)
    provenance = {}
    if data.init_from is not None:
        try:
            learner.load_state_dict(load_checkpoint(data.init_from.checkpoint)["model"])
        except RuntimeError as err:
            raise UsageError(f"--init-from {data.init_from.run}: its networks do not fit this "
                             f"config ({str(err).splitlines()[0]})") from None
        provenance = {"init_from_sha256": data.init_from.checkpoint_sha256}
    env = AntGoalEnv(config.batch_size, config.task,
                     seed=stream_seed(config.seed, ENV_STREAM, ctx.rank))
    collector = GoalRolloutCollector(env, learner, config, ctx.rank, ctx.device)
    best_dir = run.path / BEST_DIR
    best = {"success_rate": -1.0}
    if (best_dir / "metrics.json").exists():
        best = read_json(best_dir / "metrics.json")

    latest: dict[str, Any] = {}
    model_step = {"step": 0}

    def validate(model: PPOLearner) -> dict[str, float]:
        figures = evaluate_actor(GoalActor(model), config, device=ctx.device)
        latest["eval"], latest["step"] = figures, model_step["step"]
        if (figures["success_rate"], -figures["flipped_rate"]) > (
                best["success_rate"], -best.get("flipped_rate", 1.0)):
            best.clear()
            best.update(figures, step=model_step["step"],
                        env_samples=int(model_step["step"] * config.samples_per_step))
            export_policy(GoalActor(model), config, best_dir, metrics=dict(best))
        return figures

    def sample(step: int) -> dict[str, Tensor]:
        model_step["step"] = step + 1  # the step a validation after this batch's update sees
        return collector.sample(step)

    result = train_loop(learner, callable_batches(sample), config, run, ctx,
                        provenance=provenance,
                        validate=validate if config.eval_goals else None,
                        state=collector, log_extras=collector.log_extras)
    if not ctx.is_main:
        return {}
    learner.eval()
    metrics: dict[str, Any] = {**result.summary(),
                               "env_samples": int(result.step * config.samples_per_step)}
    if config.eval_goals:
        actor = GoalActor(learner)
        final = latest["eval"] if latest.get("step") == result.step else evaluate_actor(
            actor, config, device=ctx.device)
        noisy = evaluate_actor(actor, config, NOISY_EVAL_STD, device=ctx.device)
        continuing = evaluate_continuing(numpy_actor(actor, ctx.device), config.eval_goals,
                                         2 * config.eval_steps, NOISY_EVAL_STD,
                                         seed=config.eval_seed)
        metrics.update(**final, **{f"noisy_{k}": v for k, v in noisy.items() if k != "episodes"},
                       **{f"continuing_{k}": v for k, v in continuing.items()},
                       **{f"best_{k}": v for k, v in best.items()})
    write_curves(run, config)
    return metrics


def train_antgoal(config: AntGoalTrainConfig, out: str | Path, *, resume: bool = False,
                  data: AntGoalData | None = None, ctx: DistContext | None = None
                  ) -> dict[str, Any]:
    """`fit_antgoal` through `mocapkit.train.trainer.train` into run directory ``out``."""
    return train(fit_antgoal, config, data or AntGoalData(), out, resume=resume, ctx=ctx)


# -- learning curves ----------------------------------------------------------------------------
def write_curves(run: RunDir, config: AntGoalTrainConfig) -> Path:
    """RUN/curves.png: evaluation success rate and training reward per step against env
    samples (`train.curves.plot_panels`)."""
    columns = read_log(run.log_path) if run.log_path.exists() else {}
    per_step = config.samples_per_step / 1e6

    def line(name: str, scale: float = 1.0, style: str = "-"):
        points = columns.get(name, [])
        steps, values = zip(*points) if points else ((), ())
        return [("", [s * per_step for s in steps], [scale * v for v in values], style)]

    panels = [Panel("eval success", f"% of {config.eval_goals} goals, 0.45 m, "
                    f"{config.eval_steps} steps", line("val_success_rate", 100.0, "o-"),
                    reference=80.0, y_limits=(0.0, 100.0)),
              Panel("training reward per step", "reward", line("train_reward_per_step"))]
    return plot_panels(panels, run.path / "curves.png", "environment samples (millions)",
                       f"train antgoal: {run.path.name}", columns=1)
