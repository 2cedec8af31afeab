"""DirectedLocomotion(angle) (the paper's App. D; the facts of bisk 2.0's ``BiskRunDir``, our own
code): N humanoids move in a direction, for a dense reward.

- Reward per control step: the lower neck's world displacement over the step, dotted with
  ``xmat^T d``, where d = (sin a, cos a, 0) for the angle a (degrees) and xmat is the torso's
  body-to-world rotation after the step: bisk's definition, which reads d through the torso's
  orientation ("torso orientation: X/Y are switched", as its source says). The only dense
  reward of the transfer tasks.
- Falling does not end an episode (the paper's "C" variant; bisk's fall is in ``info``).
- No task observation: the high level sees the low level's proprioception alone, as in bisk.
"""

from __future__ import annotations

import numpy as np

from mocapkit.envs.humanoid_task import HumanoidTaskEnv
from mocapkit.envs.vector import VectorStep

EPISODE_STEPS = 1000


class DirectedLocomotionEnv(HumanoidTaskEnv):
    """DirectedLocomotion at ``angle`` degrees on N humanoids (module docstring); ``step`` takes
    the low level's (N, 56) actions and returns (observations, reward, terminated, truncated,
    info) like `goal_tasks.GoalTaskEnv`; info has ``displacement`` (N, 3) m and ``fallen``."""

    task_observation = ""

    def __init__(self, num_envs: int, angle: float = 0.0, seed: int = 0,
                 episode_steps: int = EPISODE_STEPS, start_noise: bool = True):
        super().__init__(num_envs, seed, start_noise)
        self.angle, self.episode_steps = float(angle), episode_steps
        heading = np.radians(self.angle)
        self.direction = np.array([np.sin(heading), np.cos(heading), 0.0])

    def step(self, actions: np.ndarray) -> VectorStep:
        before = self.lower_neck.copy()
        diverged = self.advance(actions)
        displacement = self.lower_neck - before
        along = np.einsum("i,nij->nj", self.direction, self.torso_xmat)
        reward = np.einsum("nj,nj->n", along, displacement)
        terminated = diverged
        truncated = (self.episode_step >= self.episode_steps) & ~terminated
        info = {"displacement": displacement, "fallen": self.fallen, "diverged": diverged}
        return VectorStep(self.observe(), reward, terminated, truncated, info)
