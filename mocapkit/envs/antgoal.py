"""Goal reaching with the AntMaze ant in an open arena (`ant.AntBatch`), batched: the task the
goal-reaching policy of Minari's AntMaze data collection is trained on.

* **Observation** (N, 29) float64: AntMaze's 27-d ``observation`` then the goal vector
  (goal - torso xy, m, world frame).
* **Goals**: at distance ``goal_radius`` x U(0, 1) and a uniform angle from the torso's xy
  when drawn (Minari's rule; the distance is uniform, not the area).
* **Reward**: ``progress_scale`` x (distance to the goal before the step - after it), m
  (Minari: forward reward scale 10), plus ``success_bonus`` on a step that ends within
  ``success_distance`` of the goal, minus ``flip_penalty`` on a step that ends flipped. The
  step's reward is measured against the goal it started with; then a reached goal is
  replaced by a new one drawn from the ant's new xy.
* **Episodes**: start at AntMaze's reset state (torso at the origin, 0.75 m, upright, at rest);
  **truncated** after ``episode_steps`` steps. Training-only **termination** when the ant is
  flipped (torso z axis pointing below the horizon: ``flip_termination``) or MuJoCo diverged;
  a flipped ant cannot right itself, so these episodes are restarted instead of wasting
  samples. Losing the rest of an episode's progress alone was too weak a deterrent: without
  the penalty, the faster gaits after 2M samples of training ended 24 % of the evaluation
  episodes flipped. AntMaze itself never terminates, so the policy is evaluated without it.

Finished episodes are reset inside `step`; ``info['final_observation']`` holds the last
observation of a truncated episode (to bootstrap from).

`evaluate_goal_reaching`: the evaluation protocol (fixed-seed goals, AntMaze's 0.45 m success,
no termination).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from mocapkit.envs.ant import ACTION_SIZE, OBSERVATION_SIZE, AntBatch
from mocapkit.envs.vector import VectorStep

GOAL_OBSERVATION_SIZE = OBSERVATION_SIZE + 2
"""27-d AntMaze observation + 2-d goal vector."""
EVAL_SUCCESS_DISTANCE = 0.45
"""AntMaze's success radius (m)."""


@dataclass(frozen=True)
class AntGoalConfig:
    """Task settings (distances in m, lengths in control steps of 0.05 s)."""

    goal_radius: float = 10.0  # goals at goal_radius * U(0, 1) from the ant
    success_distance: float = 0.2  # a goal counts as reached (and is replaced) within this
    progress_scale: float = 10.0  # reward per m of distance to the goal removed
    success_bonus: float = 0.0  # reward added on a step that reaches the goal
    flip_penalty: float = 50.0  # reward subtracted on a step that ends flipped (= 5 m)
    flip_up_z: float = 0.0  # flipped: torso z axis' world z below this (0: past horizontal)
    episode_steps: int = 1000  # truncation
    flip_termination: bool = True  # end (terminate) episodes of a flipped ant

    def __post_init__(self) -> None:
        if self.goal_radius <= 0 or self.success_distance <= 0 or self.episode_steps < 1:
            raise ValueError("goal_radius, success_distance and episode_steps must be positive")


def sample_goal_offsets(rng: np.random.Generator, count: int, radius: float) -> np.ndarray:
    """(count, 2) goal offsets from the ant: distance radius * U(0, 1), angle U(0, 2 pi)."""
    distance = radius * rng.uniform(size=count)
    angle = rng.uniform(0.0, 2.0 * np.pi, size=count)
    return distance[:, None] * np.stack([np.cos(angle), np.sin(angle)], axis=-1)


def torso_up_z(qpos: np.ndarray) -> np.ndarray:
    """(...,) z component of the torso's z axis in world (1 upright, < 0 flipped) from qpos
    (..., 15) (quaternion wxyz at qpos[3:7]): 1 - 2 (x^2 + y^2)."""
    x, y = qpos[..., 4], qpos[..., 5]
    return 1.0 - 2.0 * (x * x + y * y)


def progress_reward(distance_before: np.ndarray, distance_after: np.ndarray,
                    reached: np.ndarray, flipped: np.ndarray, config: AntGoalConfig
                    ) -> np.ndarray:
    """(N,) reward: progress_scale * (before - after) + success_bonus where ``reached`` -
    flip_penalty where ``flipped``."""
    return (config.progress_scale * (distance_before - distance_after)
            + config.success_bonus * reached - config.flip_penalty * flipped)


class AntGoalEnv:
    """N goal-reaching ants (see the module docstring). ``seed`` fixes every goal."""

    action_size = ACTION_SIZE
    observation_size = GOAL_OBSERVATION_SIZE
    resets_ended = True  # `step` starts the next episode of those it ends (`vector.VectorEnv`)

    def __init__(self, num_envs: int, config: AntGoalConfig | None = None, seed: int = 0):
        self.config = config or AntGoalConfig()
        self.num_envs = num_envs
        self.ants = AntBatch(num_envs)
        self.control_timestep = self.ants.control_timestep
        self._rng = np.random.default_rng(seed)
        self.goals = np.zeros((num_envs, 2))
        self.steps = np.zeros(num_envs, dtype=np.int64)
        self.episode_return = np.zeros(num_envs)
        self.goals_reached = np.zeros(num_envs, dtype=np.int64)

    def observations(self) -> np.ndarray:
        """(N, 29) float64: the AntMaze observation and the goal vector."""
        return np.concatenate([self.ants.observations(), self.goals - self.ants.xy], axis=-1)

    def reset(self, env_ids: np.ndarray | None = None) -> np.ndarray:
        """Start the episodes of ants ``env_ids`` (default all); every ant's (N, 29)
        observations."""
        self._start(np.arange(self.num_envs) if env_ids is None else np.asarray(env_ids))
        return self.observations()

    def _start(self, env_ids: np.ndarray) -> None:
        self.ants.reset(env_ids)
        self.goals[env_ids] = self.ants.xy[env_ids] + sample_goal_offsets(
            self._rng, len(env_ids), self.config.goal_radius)
        self.steps[env_ids] = 0
        self.episode_return[env_ids] = 0.0
        self.goals_reached[env_ids] = 0

    def step(self, actions: np.ndarray) -> VectorStep:
        """Actions (N, 8) -> `vector.VectorStep` (observations (N, 29), reward (N,),
        terminated (N,) bool, truncated (N,) bool, info). Info: ``reached`` (N,) bool (a goal
        reached this step), ``final_observation`` (N, 29) (rows of ended episodes
        meaningful), and for the episodes that ended this step ``episode_return``,
        ``episode_length`` and ``episode_goals`` (goals reached) (N,)."""
        config, ants = self.config, self.ants
        before = np.linalg.norm(self.goals - ants.xy, axis=-1)
        diverged = ants.step(actions)
        after = np.linalg.norm(self.goals - ants.xy, axis=-1)
        reached = after <= config.success_distance
        flipped = torso_up_z(ants.qpos) < config.flip_up_z
        reward = progress_reward(before, after, reached, flipped, config)
        finite = np.isfinite(ants.qpos).all(-1) & np.isfinite(ants.qvel).all(-1)
        reward = np.where(diverged | ~finite, 0.0, reward)
        self.steps += 1
        self.episode_return += reward
        self.goals_reached += reached
        if reached.any():
            rows = np.flatnonzero(reached)
            self.goals[rows] = ants.xy[rows] + sample_goal_offsets(
                self._rng, len(rows), config.goal_radius)
        terminated = diverged | ~finite
        if config.flip_termination:
            terminated |= flipped
        truncated = ~terminated & (self.steps >= config.episode_steps)
        final = self.observations()
        ended = terminated | truncated
        info = {"reached": reached, "final_observation": final,
                "episode_return": self.episode_return.copy(),
                "episode_length": self.steps.copy(), "episode_goals": self.goals_reached.copy()}
        if ended.any():
            self._start(np.flatnonzero(ended))
            return VectorStep(self.observations(), reward, terminated, truncated, info)
        return VectorStep(final, reward, terminated, truncated, info)

    # -- checkpointing -----------------------------------------------------------------------------
    def get_state(self) -> dict:
        return {"physics": self.ants.get_state(), "goals": self.goals.copy(),
                "steps": self.steps.copy(), "episode_return": self.episode_return.copy(),
                "goals_reached": self.goals_reached.copy(), "rng": self._rng.bit_generator.state}

    def set_state(self, state: dict) -> None:
        self.ants.set_state(state["physics"])
        self.goals[:] = state["goals"]
        self.steps[:] = state["steps"]
        self.episode_return[:] = state["episode_return"]
        self.goals_reached[:] = state["goals_reached"]
        self._rng.bit_generator.state = state["rng"]


# -- evaluation ---------------------------------------------------------------------------------
GoalActor = Callable[[np.ndarray, np.ndarray], np.ndarray]
"""(observation (N, 27), goal vector (N, 2)) -> actions (N, 8)."""


def evaluation_goals(num_goals: int, seed: int, radius: float = 10.0) -> np.ndarray:
    """(num_goals, 2) goal offsets of the fixed-seed evaluation (`sample_goal_offsets`)."""
    return sample_goal_offsets(np.random.default_rng(seed), num_goals, radius)


def evaluate_goal_reaching(actor: GoalActor, goals: np.ndarray, max_steps: int = 500,
                           success_distance: float = EVAL_SUCCESS_DISTANCE,
                           action_noise: float = 0.0, noise_seed: int = 0) -> dict[str, float]:
    """One episode per goal offset (K, 2) from AntMaze's reset state (all K ants at once, no
    termination): success when the torso comes within ``success_distance`` of the goal within
    ``max_steps`` steps. ``action_noise``: std of Gaussian noise added to the actions before
    clipping to [-1, 1] (Minari's collection uses 0.2).

    Every episode runs ``max_steps`` steps (after a success the ant keeps acting towards its
    goal). Returns ``success_rate``, ``mean_steps_to_goal`` (steps to the first success, over
    the successful episodes; NaN when none), ``mean_final_distance`` (m, at the first success
    or the last step), ``flipped_rate`` (episodes in which the ant was flipped at some step)
    and ``episodes``."""
    count = len(goals)
    ants = AntBatch(count)
    ants.reset(np.arange(count))
    goals = ants.xy + goals
    rng = np.random.default_rng(noise_seed)
    steps_to_goal = np.full(count, -1, dtype=np.int64)
    final_distance = np.linalg.norm(goals - ants.xy, axis=-1)
    flipped = np.zeros(count, dtype=bool)
    for t in range(1, max_steps + 1):
        actions = np.asarray(actor(ants.observations(), goals - ants.xy), dtype=np.float64)
        if action_noise:
            actions = actions + action_noise * rng.standard_normal(actions.shape)
        ants.step(np.clip(actions, -1.0, 1.0))
        distance = np.linalg.norm(goals - ants.xy, axis=-1)
        running = steps_to_goal < 0
        final_distance[running] = distance[running]
        steps_to_goal[running & (distance <= success_distance)] = t
        flipped |= torso_up_z(ants.qpos) < 0.0
    success = steps_to_goal >= 0
    return {"success_rate": float(success.mean()),
            "mean_steps_to_goal": float(steps_to_goal[success].mean()) if success.any()
            else float("nan"),
            "mean_final_distance": float(final_distance.mean()),
            "flipped_rate": float(flipped.mean()),
            "episodes": count}


def evaluate_continuing(actor: GoalActor, num_envs: int = 100, steps: int = 1000,
                        action_noise: float = 0.2, radius: float = 10.0,
                        success_distance: float = EVAL_SUCCESS_DISTANCE, seed: int = 0
                        ) -> dict[str, float]:
    """Episodes as AntMaze data collection runs them: ``num_envs`` ants from AntMaze's reset
    state for ``steps`` steps (1,000: Minari's episode length) with N(0, action_noise^2)
    action noise, a new goal (`sample_goal_offsets`) whenever one is reached within
    ``success_distance``. Returns ``flipped_rate`` (episodes in which the ant was flipped at
    some step: lost for the rest of the episode) and ``goals_per_episode`` (goals reached
    before any flip)."""
    rng = np.random.default_rng(seed)
    ants = AntBatch(num_envs)
    ants.reset(np.arange(num_envs))
    goals = ants.xy + sample_goal_offsets(rng, num_envs, radius)
    flipped = np.zeros(num_envs, dtype=bool)
    reached = np.zeros(num_envs, dtype=np.int64)
    for _ in range(steps):
        actions = np.asarray(actor(ants.observations(), goals - ants.xy), dtype=np.float64)
        actions = actions + action_noise * rng.standard_normal(actions.shape)
        ants.step(np.clip(actions, -1.0, 1.0))
        flipped |= torso_up_z(ants.qpos) < 0.0
        hit = np.linalg.norm(goals - ants.xy, axis=-1) <= success_distance
        reached += hit & ~flipped
        if hit.any():
            goals[hit] = ants.xy[hit] + sample_goal_offsets(rng, int(hit.sum()), radius)
    return {"flipped_rate": float(flipped.mean()),
            "goals_per_episode": float(reached.mean())}
