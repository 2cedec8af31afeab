"""PPO for the low-level tracking policy (`train lowlevel --preset cpu`): the same task, the same
act(proprioception, z, XY offset) interface as the V-MPO policy, and what made it learn on a CPU.

- **Inputs normalised** by running statistics (`ppo.RunningNorm`): the policy's own columns
  (proprioception, the reference latent, the XY offset) and, for the value function, every
  value observation (the policy's plus the privileged reference root positions).
- **Actions relative to the current pose** (``residual``): the policy's mean is the control
  that holds the current joint angles plus the network's output, so an untrained policy stands
  still instead of driving every joint to the middle of its range (and falling in 0.3 s).
- **Pretrained on the references** (`dagger.pretrain_on_references`, before the first
  iteration; `dagger.distil` takes any teacher, e.g. the planning teacher `mppi.MPPITracker`):
  the policy's mean is fitted to the controls that aim every actuator at the reference pose
  ``bc_lead`` frames ahead, on the states that following those controls (then a half-and-half
  mix with the policy's own actions: DAgger) leads to. In about a CPU-minute it learns to read
  the pose from the latent and follows the reference for about a second before it falls, as
  those controls themselves do; RL then has to learn the balance.
- A state-independent log std, ELU MLPs, GAE; one loop step = one minibatch gradient step, so
  ``ppo.epochs x ppo.minibatches`` steps make one iteration (`ppo` module docstring).

Resumes exactly at iteration boundaries (checkpoints hold the environments, `EnvStateCheckpoint`,
and the normalisers are buffers of the model).
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import Tensor, nn

from mocapkit.envs.tracking import TrackingEnv
from mocapkit.kinematics import v2020
from mocapkit.rl.env_state import EnvStateCheckpoint
from mocapkit.rl.networks import LatentPolicy, ObservationLayout, PolicyOutput
from mocapkit.rl.ppo import PPOConfig, RunningNorm, UnrollCollector, mlp, ppo_loss
from mocapkit.rl.rollout import observation_vector

ROLLOUT_STREAM = 1
SHUFFLE_STREAM = 3


class ResidualGaussianPolicy(nn.Module):
    """The deployed policy: raw observation vectors (..., layout.size) -> `PolicyOutput` (mean,
    state-independent std) over the 56 controls, reading `LatentPolicy.inputs` normalised by
    running statistics, the mean offset by `pose_controls` (with ``residual``). Like
    `LatentPolicy`, ``decode`` takes a latent in place of the observed one."""

    inputs = LatentPolicy.inputs
    latent_noise_size = 0

    def __init__(self, layout: ObservationLayout, hidden: int, layers: int, init_std: float,
                 residual: bool):
        super().__init__()
        self.residual = residual
        self.latent_size = layout.sizes[layout.names.index("reference_latent")]
        for name, names in (("columns", self.inputs), ("joint_columns", ("joints_pos",)),
                            ("latent_columns", ("reference_latent",))):
            self.register_buffer(name, torch.tensor(layout.columns(names), dtype=torch.long),
                                 persistent=False)
        _, index = v2020.shared_model()
        low, high = index.joint_range[index.actuator_joint].T  # joints_pos is in actuator order
        self.register_buffer("joint_centre", torch.tensor((high + low) / 2, dtype=torch.float32),
                             persistent=False)
        self.register_buffer("joint_half_range",
                             torch.tensor((high - low) / 2, dtype=torch.float32),
                             persistent=False)
        self.norm = RunningNorm(len(self.columns))
        self.mean = mlp(len(self.columns), hidden, layers, v2020.NU)
        with torch.no_grad():
            self.mean[-1].weight.mul_(0.01)
            self.mean[-1].bias.zero_()
        self.log_std = nn.Parameter(torch.full((v2020.NU,), math.log(init_std)))

    def normalise(self, observations: Tensor) -> Tensor:
        return self.norm(observations.index_select(-1, self.columns))

    def pose_controls(self, observations: Tensor) -> Tensor:
        """(..., 56) the controls that aim every actuator at its joint's current angle (zeros
        without ``residual``)."""
        if not self.residual:
            return observations.new_zeros(observations.shape[:-1] + (v2020.NU,))
        joints = observations.index_select(-1, self.joint_columns)
        return (joints - self.joint_centre) / self.joint_half_range

    def head(self, normalised: Tensor, offset: Tensor) -> tuple[Tensor, Tensor]:
        """(mean, std) from normalised inputs and the pose offset."""
        return self.mean(normalised) + offset, self.log_std.exp()

    def forward(self, observations: Tensor, latent_noise: Tensor | None = None) -> PolicyOutput:
        mean, std = self.head(self.normalise(observations), self.pose_controls(observations))
        return PolicyOutput(mean, std.expand_as(mean))

    def decode(self, observations: Tensor, latent: Tensor) -> PolicyOutput:
        """The action distribution with ``latent`` (..., d) in place of the observed one."""
        observations = observations.clone()
        observations[..., self.latent_columns] = latent
        return self(observations)


class TrackingPPOLearner(nn.Module):
    """The policy (`ResidualGaussianPolicy`) and the value network on every value observation,
    normalised by its own running statistics; ``loss(batch)`` is a minibatch's PPO loss on the
    inputs stored when acting (``policy_inputs``, ``value_inputs``, ``offset``)."""

    def __init__(self, layout: ObservationLayout, config: PPOConfig, residual: bool = True):
        super().__init__()
        self.config = config
        self.policy = ResidualGaussianPolicy(layout, config.hidden, config.layers,
                                             config.init_std, residual)
        self.value_norm = RunningNorm(layout.size)
        self.value = mlp(layout.size, config.hidden, config.layers, 1)

    def values(self, value_inputs: Tensor) -> Tensor:
        return self.value(value_inputs).squeeze(-1)

    def act(self, observations: Tensor) -> Tensor:
        """Mean actions (N, 56) in [-1, 1] of raw observation vectors (N, layout.size)."""
        return self.policy(observations).mean.clamp(-1.0, 1.0)

    def loss(self, batch: dict[str, Tensor]) -> dict[str, Tensor]:
        mean, std = self.policy.head(batch["policy_inputs"], batch["offset"])
        return ppo_loss(mean, std, self.values(batch["value_inputs"]), batch, self.config)


class TrackingPPOCollector(EnvStateCheckpoint, UnrollCollector):
    """Serves `TrackingPPOLearner` minibatches (`IterationMinibatches.sample`): at the first
    loop step of every iteration it steps the humanoids ``ppo.unroll`` times with the current
    policy (`UnrollCollector`, GAE on the summed reward), then updates the normalisers; the
    iteration's minibatches follow in an order from (seed, iteration, epoch, rank)."""

    shuffle_stream = SHUFFLE_STREAM
    rollout_stream = ROLLOUT_STREAM

    def __init__(self, env: TrackingEnv, learner: TrackingPPOLearner, layout: ObservationLayout,
                 config: PPOConfig, seed: int, rank: int = 0,
                 device: torch.device = torch.device("cpu"), assist_iterations: int = 0):
        self.env, self.learner, self.layout, self.ppo = env, learner, layout, config
        self.seed, self.rank, self.device = seed, rank, device
        self.assist_iterations = assist_iterations
        self.samples_per_iteration = env.num_envs * config.unroll
        self.observations = observation_vector(env.reset(), layout)
        self.flat: dict[str, Tensor] = {}
        self.order = torch.empty(0, dtype=torch.long)
        self._reset_counters()

    def _reset_counters(self) -> None:
        self.stepping_s = self.inference_s = 0.0
        self.iterations = self.episodes = self.episode_steps = self.steps_seen = 0
        self.episode_return = self.reward_sum = 0.0

    def _collect(self, iteration: int) -> None:
        """`UnrollCollector._collect`, with the balance curriculum's root wrench (`envs.assist`)
        annealed linearly from 1 to 0 over the first ``assist_iterations`` iterations."""
        if self.assist_iterations:
            self.env.assist = max(0.0, 1.0 - iteration / self.assist_iterations)
        super()._collect(iteration)

    def _act(self, observations: np.ndarray):
        learner = self.learner
        observed = torch.from_numpy(observations).to(self.device)
        inputs, value_input = learner.policy.normalise(observed), learner.value_norm(observed)
        offset = learner.policy.pose_controls(observed)
        mean, std = learner.policy.head(inputs, offset)
        value = learner.values(value_input).cpu()
        stored = {"policy_inputs": inputs.cpu(), "value_inputs": value_input.cpu(),
                  "offset": offset.cpu()}
        return stored, mean.cpu(), std.cpu(), value

    def _values_of(self, observations, rows: np.ndarray | None) -> Tensor:
        if rows is not None:  # a final observation (a dict): the truncated rows
            observations = observation_vector(observations, self.layout)[rows]
        observed = torch.from_numpy(observations).to(self.device)
        return self.learner.values(self.learner.value_norm(observed)).cpu()

    def _observe(self, env_observations: dict) -> np.ndarray:
        return observation_vector(env_observations, self.layout)

    def _count(self, reward, terminated, truncated, info) -> None:
        self.episodes += int((terminated | truncated).sum())
        self.episode_steps += int(info["episode_length"].sum())
        self.episode_return += float(info["episode_return"].sum())

    def _seen(self, raw: Tensor) -> None:
        seen = raw.to(self.device)
        self.learner.policy.norm.update(seen.index_select(-1, self.learner.policy.columns))
        self.learner.value_norm.update(seen)

    def log_extras(self) -> dict[str, float]:
        """Since the last call: seconds per iteration stepping the humanoids and in inference,
        the reward per step, and the mean length (control steps) and return of the episodes
        that ended (NaN when none did)."""
        iterations, episodes = max(self.iterations, 1), self.episodes or float("nan")
        out = {"stepping_s": self.stepping_s / iterations,
               "inference_s": self.inference_s / iterations,
               "reward_per_step": self.reward_sum / max(self.steps_seen, 1),
               "train_episode_length": self.episode_steps / episodes,
               "train_episode_return": self.episode_return / episodes}
        self._reset_counters()
        return out
