"""Gaps (the paper's humanoid transfer task; the facts of bisk 2.0's ``BiskGaps``, our own
code): N humanoids cross platforms separated by gaps along +x.

- Geometry (bisk's, scaled 1.3): no floor; the start platform spans x in [-10.4, 5.2] m; then
  gap, platform, gap, ...: gaps U(0.26, 0.91) m, platforms U(1.3, 3.25) m, drawn anew every
  episode, the first gap at x = 5.2 m. Platform tops are at z = 0; each gap holds a box whose top
  is 0.065 m lower (bisk's "lava"). `PLATFORMS` platforms (bisk has 200; 50 reach beyond 80 m,
  more than 1,000 steps can walk).
- Reward: +1 whenever the lower neck passes the start of a platform not reached before. Touching
  a gap box with any part of the body (looked for after every physics substep) ends the episode
  with -1. So does a fall (the lower neck below 0.9 m): bisk's Gaps ends on falls, and the
  paper's Gaps curves used it, unlike the other tasks' "C" variants.
- Observation ``next_gap_platform`` (N, 3): the x distances from the lower neck to the start of
  the next gap and of the next platform (1 m when there is none), and 1 while the next platform
  has not been reached (0 once it has).
"""

from __future__ import annotations

import numpy as np

from mocapkit.envs import task_scene
from mocapkit.envs.physics import ContactWatch
from mocapkit.envs.vector import VectorStep

PLATFORMS = 50
GAP_LENGTH = (0.26, 0.91)  # m (bisk's U(0.2, 0.7) x 1.3)
PLATFORM_LENGTH = (1.3, 3.25)  # m (bisk's U(1.0, 2.5) x 1.3)
FIRST_GAP_X = 5.2  # m
START_PLATFORM = (-10.4, 5.2)  # m along x
BOX_HALF_HEIGHT = 0.13  # m
GAP_DROP = 0.065  # m: the gap boxes' tops below the platforms'
HALF_WIDTH = 10.4  # m
EPISODE_STEPS = 1000


def _scene(world, walker) -> None:
    world.find("geom", task_scene.FLOOR_GEOM).remove()
    start, end = START_PLATFORM
    task_scene.add_box(world, "base", ((end - start) / 2, HALF_WIDTH, BOX_HALF_HEIGHT),
                       ((start + end) / 2, 0.0, -BOX_HALF_HEIGHT), rgba=(0.5, 0.55, 0.6, 1))
    for k in range(PLATFORMS):
        shade = 0.1 * (k % 2)
        task_scene.add_box(world, f"platform-{k}", (0.5, HALF_WIDTH, BOX_HALF_HEIGHT),
                           (0.0, 0.0, -BOX_HALF_HEIGHT), rgba=(0.2 + shade, 0.3 + shade,
                                                               0.4 + shade, 1.0))
        task_scene.add_box(world, f"gap-{k}", (0.5, HALF_WIDTH, BOX_HALF_HEIGHT),
                           (0.0, 0.0, -BOX_HALF_HEIGHT - GAP_DROP), rgba=(0.9, 0.3, 0.1, 1.0))


class GapsEnv(task_scene.BoxTerrainEnv):
    """Gaps on N humanoids (module docstring); ``step`` takes the low level's (N, 56) actions
    and returns (observations, reward, terminated, truncated, info) like
    `goal_tasks.GoalTaskEnv`; info has ``reached`` (N,) platforms reached, ``touched_gap`` and
    ``fallen`` (N,) bool."""

    task_observation = "next_gap_platform"
    state_fields = task_scene.BoxTerrainEnv.state_fields + ("reached",)

    def __init__(self, num_envs: int, seed: int = 0, episode_steps: int = EPISODE_STEPS,
                 start_noise: bool = True):
        model = task_scene.compile_scene(_scene)
        gap_geoms = task_scene.geom_ids(model, [f"gap-{k}" for k in range(PLATFORMS)])
        platform_geoms = task_scene.geom_ids(model, [f"platform-{k}" for k in range(PLATFORMS)])
        super().__init__(num_envs, seed, start_noise, model,
                         np.concatenate([gap_geoms, platform_geoms]))
        self.episode_steps = episode_steps
        self.physics.watch = ContactWatch(model, task_scene.walker_geoms(model), gap_geoms)
        self.reached = np.zeros(num_envs, np.int64)

    def reset(self, env_ids: np.ndarray | None = None) -> dict[str, np.ndarray]:
        ids = self._ids(env_ids)
        for env in ids:
            gaps = self._rng.uniform(*GAP_LENGTH, size=PLATFORMS)
            platforms = self._rng.uniform(*PLATFORM_LENGTH, size=PLATFORMS)
            ends = FIRST_GAP_X + np.cumsum(gaps + platforms)  # of the platforms
            self.set_boxes(env, np.concatenate([ends - platforms - gaps, ends - platforms]),
                           np.concatenate([ends - platforms, ends]))
        self.start(ids)
        self.reached[ids] = 0
        return self.observe()

    @property
    def gap_starts(self) -> np.ndarray:
        """(N, PLATFORMS) m: where each gap begins along x."""
        return self.box_starts[:, :PLATFORMS]

    @property
    def platform_starts(self) -> np.ndarray:
        """(N, PLATFORMS) m: where each platform begins (its gap ends) along x."""
        return self.box_starts[:, PLATFORMS:]

    @property
    def score(self) -> np.ndarray:
        return self.reached.copy()

    def _ahead(self, starts: np.ndarray) -> np.ndarray:
        """(N,) index of the first of ``starts`` (N, K) not behind the lower neck."""
        return (starts < self.lower_neck[:, :1]).sum(axis=1)

    def observe(self) -> dict[str, np.ndarray]:
        out = self.lowlevel_observations(np.zeros((self.num_envs, 2)))
        x, rows = self.lower_neck[:, 0], np.arange(self.num_envs)

        def distance(starts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            ahead = self._ahead(starts)
            padded = np.concatenate([starts, np.full((self.num_envs, 1), np.nan)], axis=1)
            return np.nan_to_num(padded[rows, ahead] - x, nan=1.0), ahead

        gap, _ = distance(self.gap_starts)
        platform, ahead = distance(self.platform_starts)
        not_reached = ahead >= self.reached
        out[self.task_observation] = np.stack([gap, platform, not_reached], 1).astype(
            np.float32)
        return out

    def step(self, actions: np.ndarray) -> VectorStep:
        diverged = self.advance(actions)
        passed = self._ahead(self.platform_starts)
        reward = (passed > self.reached).astype(np.float64)
        self.reached = np.maximum(self.reached, passed)
        touched_gap = self.physics.touched.any(axis=1)
        fallen = self.fallen
        failed = touched_gap | fallen
        reward[failed] = -1.0
        terminated = failed | diverged
        truncated = (self.episode_step >= self.episode_steps) & ~terminated
        info = {"reached": self.reached.copy(), "touched_gap": touched_gap, "fallen": fallen,
                "diverged": diverged}
        return VectorStep(self.observe(), reward, terminated, truncated, info)
