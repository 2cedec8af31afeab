"""Goal-reaching tasks for N humanoids from a standing start (`HumanoidTaskEnv`), with the
facts of bisk 2.0's ``BiskGoToTargetEnv`` (our own code):

- **gototargets** (the paper's GoToTargets): goals uniform in [-8, 8]^2 m, two in view (the
  current and the next). A goal counts as reached within 0.5 m of the lower neck's XY: +1, and
  the next goal is already in the observation that the reaching step returns (bisk's
  ``goal_switch_steps=1``). Rewards are sparse and counted.
- **gotosphere** (the planning experiments' GoToSphere): one goal on the circle of radius 4 m
  around the origin, in a uniform direction; reaching it (+1) ends the episode.

Episodes last 1,000 control steps; falling does not end one (the paper's "C" variants).
The task observation ``targets`` is (N, 3 G): each goal in view minus the lower neck, (x, y, 0)
in world axes, turned into the torso's frame.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mocapkit.envs.humanoid_task import HumanoidTaskEnv
from mocapkit.envs.vector import VectorStep
from mocapkit.errors import UsageError

EPISODE_STEPS = 1000


@dataclass(frozen=True)
class GoalTask:
    name: str
    area: float  # m: goals on the circle of this radius, or uniform in [-area, area]^2
    on_circle: bool
    ends_at_goal: bool
    goals_in_view: int
    tolerance: float = 0.5  # m


GOAL_TASKS = {
    "gotosphere": GoalTask("gotosphere", area=4.0, on_circle=True, ends_at_goal=True,
                           goals_in_view=1),
    "gototargets": GoalTask("gototargets", area=8.0, on_circle=False, ends_at_goal=False,
                            goals_in_view=2),
}


def goal_task(name: str) -> GoalTask:
    if name not in GOAL_TASKS:
        raise UsageError(f"--task {name!r}: must be one of {', '.join(GOAL_TASKS)}")
    return GOAL_TASKS[name]


def draw_goals(task: GoalTask, rng: np.random.Generator, count: int) -> np.ndarray:
    """(count, 2) m: goals of ``task`` in world XY."""
    if task.on_circle:
        direction = rng.standard_normal((count, 2))
        norm = np.maximum(np.linalg.norm(direction, axis=-1, keepdims=True), 1e-5)
        return task.area * direction / norm
    return rng.uniform(-task.area, task.area, size=(count, 2))


class GoalTaskEnv(HumanoidTaskEnv):
    """``task`` on N humanoids; ``step`` takes the low level's (N, 56) actions.

    ``step`` returns (observations, reward (N,), terminated (N,), truncated (N,), info):
    observations hold ``targets`` and the low level's proprioception (with a zero XY
    offset); info has ``reached`` (N,) bool and ``distance`` (N,) m to the current goal before
    any switch. Finished humanoids are not reset: call `reset` with their ids."""

    task_observation = "targets"
    state_fields = HumanoidTaskEnv.state_fields + ("goals", "reached_count")

    def __init__(self, task: GoalTask, num_envs: int, seed: int = 0,
                 episode_steps: int = EPISODE_STEPS, start_noise: bool = True):
        super().__init__(num_envs, seed, start_noise)
        self.task, self.episode_steps = task, episode_steps
        self.goals = np.zeros((num_envs, task.goals_in_view, 2))
        self.reached_count = np.zeros(num_envs, np.int64)

    def reset(self, env_ids: np.ndarray | None = None) -> dict[str, np.ndarray]:
        ids = self._ids(env_ids)
        self.start(ids)
        view = self.task.goals_in_view
        self.goals[ids] = draw_goals(self.task, self._rng, len(ids) * view).reshape(-1, view, 2)
        self.reached_count[ids] = 0
        return self.observe()

    @property
    def score(self) -> np.ndarray:
        return self.reached_count.copy()

    def goal_points(self, env_id: int) -> np.ndarray:
        return self.goals[env_id].copy()

    def observe(self) -> dict[str, np.ndarray]:
        out = self.lowlevel_observations(np.zeros((self.num_envs, 2)))
        out[self.task_observation] = self.targets()
        return out

    def targets(self) -> np.ndarray:
        """(N, 3 G) float32: the goals in view in the torso frame (module docstring)."""
        offsets = np.zeros(self.goals.shape[:2] + (3,))
        offsets[..., :2] = self.goals - self.lower_neck[:, None, :2]
        return np.einsum("ngi,nij->ngj", offsets, self.torso_xmat).reshape(
            self.num_envs, -1).astype(np.float32)

    def step(self, actions: np.ndarray) -> VectorStep:
        diverged = self.advance(actions)
        distance = np.linalg.norm(self.goals[:, 0] - self.lower_neck[:, :2], axis=-1)
        reached = distance < self.task.tolerance
        reward = reached.astype(np.float64)
        self.reached_count += reached
        terminated = diverged | (reached & self.task.ends_at_goal)
        switch = np.flatnonzero(reached & ~self.task.ends_at_goal)
        if len(switch):  # the next goal moves up and a new one is drawn behind it
            self.goals[switch] = np.roll(self.goals[switch], -1, axis=1)
            self.goals[switch, -1] = draw_goals(self.task, self._rng, len(switch))
        truncated = (self.episode_step >= self.episode_steps) & ~terminated
        info = {"reached": reached, "distance": distance, "diverged": diverged}
        return VectorStep(self.observe(), reward, terminated, truncated, info)
