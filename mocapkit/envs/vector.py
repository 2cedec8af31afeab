"""The two shapes of mocapkit's batched MuJoCo environments.

- `PhysicsBatch`: N simulations of one robot and nothing else (`ant.AntBatch`,
  `physics.HumanoidBatch`): ``place`` humanoids or ants in a state, ``step`` every one with its
  controls (which reports MuJoCo's divergence warnings), and the integration states a
  checkpoint keeps (``get_state`` / ``set_state``, an (N, S) array, `mjdata_batch`).
- `VectorEnv`: N episodes of a task on such a batch (`tracking.TrackingEnv`,
  `antgoal.AntGoalEnv`, `humanoid_task.HumanoidTaskEnv` and the transfer tasks):
  ``reset(env_ids)`` starts episodes (all by default) and returns every environment's
  observations; ``step(actions)`` returns a `VectorStep`; ``get_state`` / ``set_state`` (plain
  data) restore everything that decides the future given the actions, so a restored
  environment steps on bit for bit. ``resets_ended`` says whether ``step`` starts the next
  episode of the environments whose episode it ended itself (the tracking and ant-goal
  environments, as gymnasium's vector environments do; its observations are then the new
  episode's, and ``info["final_observation"]`` or the episode figures tell of the old one) or
  leaves that to the caller (the transfer tasks, whose high level resets them with seeds).

The high level's tasks over latents (`highlevel.tasks.VectorTask`) wrap a `VectorEnv` (or, for
AntMaze and Kitchen, gymnasium environments in worker processes) and have a shape of their own.
"""

from __future__ import annotations

from typing import Any, NamedTuple, Protocol, runtime_checkable

import numpy as np


class VectorStep(NamedTuple):
    """What `VectorEnv.step` returns (a tuple, so ``obs, reward, terminated, truncated, info =
    env.step(actions)`` works)."""

    observations: Any  # (N, O) float array, or name -> (N, size) arrays
    reward: np.ndarray  # (N,) float64
    terminated: np.ndarray  # (N,) bool: the episode ended (a fall, a failure, a divergence)
    truncated: np.ndarray  # (N,) bool: the time limit ended it
    info: dict[str, Any]  # (N, ...) arrays


@runtime_checkable
class PhysicsBatch(Protocol):
    """N simulations stepped in lock-step (module docstring)."""

    num_envs: int

    def place(self, env_ids: np.ndarray, qpos: np.ndarray, qvel: np.ndarray) -> None: ...

    def step(self, controls: np.ndarray) -> np.ndarray: ...

    def get_state(self) -> np.ndarray: ...

    def set_state(self, states: np.ndarray) -> None: ...


@runtime_checkable
class VectorEnv(Protocol):
    """N episodes of a task in lock-step (module docstring)."""

    num_envs: int
    action_size: int
    control_timestep: float
    resets_ended: bool

    def reset(self, env_ids: np.ndarray | None = None) -> Any: ...

    def step(self, actions: np.ndarray) -> VectorStep: ...

    def get_state(self) -> dict: ...

    def set_state(self, state: dict) -> None: ...
