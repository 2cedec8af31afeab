"""Stairs (the paper's humanoid transfer task; the facts of bisk 2.0's ``BiskStairsCont``, our
own code): N humanoids walk along +x up and down 10 flights of 10 steps.

- Geometry (bisk's, scaled 1.3 for this humanoid): steps 0.26 m high, each U(0.65, 1.3) m long,
  drawn anew every episode; the first step starts at x = 3 m. An up flight rises 0.26 m per step
  to 2.6 m; a 6 m landing at 2.6 m follows; the down flight's steps stand at 2.6, 2.34, ...,
  0.26 m; then 12 m of floor to the next up flight. The boxes are 20.8 m wide (bisk's corridor,
  whose walls are left out: nothing reaches them).
- Reward: +1 whenever the lower neck passes the centre of a step not passed before (bisk's
  ``max_steps_cleared``), else 0. Falling does not end an episode (the paper's "C" variant);
  bisk's fall (the lower neck below 0.9 m above the terrain under it) is reported in ``info``.
- Observation ``next_steps`` (N, 3): the x distances from the lower neck to the centres of the
  next two steps (10 and 20 m when there are none), and 1 while the next step has not been
  cleared before (0 once it has). The low level's ``body_height`` is measured from the step
  under the root (`HumanoidTaskEnv`).
- Differences from bisk: bisk's landing box is 7.8 m long and overlaps the steps next to it at
  their height, so its flat top is 6 m as here; bisk's landing and floor spacing is in
  unscaled units (6 and 12 m) while its step lengths are scaled; both are kept.
"""

from __future__ import annotations

import numpy as np

from mocapkit.envs import task_scene
from mocapkit.envs.vector import VectorStep

FLIGHTS = 10
STEPS_PER_FLIGHT = 10
STEP_HEIGHT = 0.26  # m (bisk's 0.2 x 1.3)
STEP_LENGTH = (0.65, 1.3)  # m (bisk's U(0.5, 1.0) x 1.3)
FIRST_STEP_X = 3.0  # m
LANDING_LENGTH = 6.0  # m
FLOOR_BETWEEN_FLIGHTS = 12.0  # m
HALF_WIDTH = 10.4  # m
NUM_STEPS = FLIGHTS * STEPS_PER_FLIGHT
NUM_LANDINGS = (FLIGHTS + 1) // 2
EPISODE_STEPS = 1000


def step_tops() -> np.ndarray:
    """(NUM_STEPS,) m: the top of every step, flight by flight."""
    up = STEP_HEIGHT * np.arange(1, STEPS_PER_FLIGHT + 1)
    flights = [up if flight % 2 == 0 else up[::-1] for flight in range(FLIGHTS)]
    return np.concatenate(flights)


def layout(lengths: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Step starts and ends (NUM_STEPS,) and landing starts and ends (NUM_LANDINGS,) along x, m,
    from the step lengths (NUM_STEPS,)."""
    gaps = np.zeros(NUM_STEPS)  # flat ground before each step
    gaps[0] = FIRST_STEP_X
    for flight in range(1, FLIGHTS):
        gaps[flight * STEPS_PER_FLIGHT] = (LANDING_LENGTH if flight % 2 == 1
                                           else FLOOR_BETWEEN_FLIGHTS)
    ends = np.cumsum(gaps + lengths)
    starts = ends - lengths
    last_up = np.arange(NUM_LANDINGS) * 2 * STEPS_PER_FLIGHT + STEPS_PER_FLIGHT - 1
    landing_starts = ends[last_up]
    return starts, ends, landing_starts, landing_starts + LANDING_LENGTH


def _scene(world, walker) -> None:
    tops = step_tops()
    for k, top in enumerate(tops):
        shade = 0.8 if k % 2 == 0 else 0.6
        task_scene.add_box(world, f"step-{k}", (0.5, HALF_WIDTH, top / 2), (0.0, 0.0, top / 2),
                           rgba=(shade, shade + 0.1, shade, 1.0))
    top = STEP_HEIGHT * STEPS_PER_FLIGHT
    for k in range(NUM_LANDINGS):
        task_scene.add_box(world, f"landing-{k}", (LANDING_LENGTH / 2, HALF_WIDTH, top / 2),
                           (0.0, 0.0, top / 2), rgba=(0.8, 0.9, 0.8, 1.0))


class StairsEnv(task_scene.BoxTerrainEnv):
    """Stairs on N humanoids (module docstring); ``step`` takes the low level's (N, 56)
    actions and returns (observations, reward, terminated, truncated, info) like
    `goal_tasks.GoalTaskEnv`; info has ``cleared`` (N,) steps cleared and ``fallen`` (N,)."""

    task_observation = "next_steps"
    state_fields = task_scene.BoxTerrainEnv.state_fields + ("cleared",)

    def __init__(self, num_envs: int, seed: int = 0, episode_steps: int = EPISODE_STEPS,
                 start_noise: bool = True):
        model = task_scene.compile_scene(_scene)
        names = [f"step-{k}" for k in range(NUM_STEPS)] + [f"landing-{k}"
                                                          for k in range(NUM_LANDINGS)]
        super().__init__(num_envs, seed, start_noise, model, task_scene.geom_ids(model, names))
        self.episode_steps = episode_steps
        self._tops = np.concatenate([step_tops(),
                                     np.full(NUM_LANDINGS, STEP_HEIGHT * STEPS_PER_FLIGHT)])
        self.cleared = np.zeros(num_envs, np.int64)

    @property
    def step_centres(self) -> np.ndarray:
        """(N, NUM_STEPS) m: the x of every step's centre."""
        return 0.5 * (self.box_starts + self.box_ends)[:, :NUM_STEPS]

    def reset(self, env_ids: np.ndarray | None = None) -> dict[str, np.ndarray]:
        ids = self._ids(env_ids)
        for env in ids:
            starts, ends, landing_starts, landing_ends = layout(
                self._rng.uniform(*STEP_LENGTH, size=NUM_STEPS))
            self.set_boxes(env, np.concatenate([starts, landing_starts]),
                           np.concatenate([ends, landing_ends]))
        self.start(ids)
        self.cleared[ids] = 0
        return self.observe()

    @property
    def score(self) -> np.ndarray:
        return self.cleared.copy()

    def terrain_height(self, xy: np.ndarray) -> np.ndarray:
        return task_scene.height_under(xy[:, 0], self.box_starts, self.box_ends, self._tops)

    def _next_step(self) -> np.ndarray:
        """(N,) index of the first step whose centre is not behind the lower neck."""
        return (self.step_centres < self.lower_neck[:, :1]).sum(axis=1)

    def observe(self) -> dict[str, np.ndarray]:
        out = self.lowlevel_observations(np.zeros((self.num_envs, 2)))
        following = self._next_step()
        centres = np.concatenate([self.step_centres, np.full((self.num_envs, 2), np.nan)], 1)
        rows = np.arange(self.num_envs)
        x = self.lower_neck[:, 0]
        first = np.nan_to_num(centres[rows, following] - x, nan=10.0)
        second = centres[rows, following + 1] - x
        second = np.where(np.isnan(second), np.where(following < NUM_STEPS, 10.0, 20.0), second)
        not_cleared = following >= self.cleared
        out[self.task_observation] = np.stack([first, second, not_cleared], 1).astype(np.float32)
        return out

    def step(self, actions: np.ndarray) -> VectorStep:
        diverged = self.advance(actions)
        passed = self._next_step()
        reward = (passed > self.cleared).astype(np.float64)
        self.cleared = np.maximum(self.cleared, passed)
        terminated = diverged
        truncated = (self.episode_step >= self.episode_steps) & ~terminated
        info = {"cleared": self.cleared.copy(), "fallen": self.fallen, "diverged": diverged}
        return VectorStep(self.observe(), reward, terminated, truncated, info)
