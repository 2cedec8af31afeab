"""PPO (Schulman et al. 2017) with a clipped surrogate, GAE and a diagonal Gaussian policy, as
a model for `mocapkit.train.loop.train_loop`: one loop step = one minibatch gradient step.

A batch source (`antgoal.GoalRolloutCollector`) collects an unroll of ``unroll`` steps on N
environments with the current policy, computes GAE advantages and returns with the value
network as it was then, and serves ``epochs`` x ``minibatches`` shuffled minibatches of it; so
``epochs * minibatches`` loop steps make one PPO iteration.

Per minibatch (B samples; advantages normalised over the minibatch):
  policy loss  -mean min(rho A, clip(rho, 1 - eps, 1 + eps) A), rho = pi(a|s) / pi_old(a|s)
  value loss   0.5 mean (V(s) - G)^2
  loss         policy loss + value_coef * value loss - entropy_coef * entropy.

Inputs are normalised by a running mean / std of everything collected so far (`RunningNorm`,
buffers of the model, so checkpoints and the shipped policy carry them); the statistics are
updated after each unroll, so an unroll's stored normalised inputs stay those it acted on.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn
from torch.nn import functional as F

from mocapkit.errors import UsageError
from mocapkit.models.losses import gaussian_log_prob
from mocapkit.train.sampling import stream_seed


@dataclass
class PPOConfig:
    """PPO settings (CleanRL's MuJoCo defaults where they fit: clip 0.2, GAE 0.95)."""

    unroll: int = 64  # environment steps per environment per iteration
    epochs: int = 5  # passes over an iteration's samples
    minibatches: int = 4  # minibatches per pass
    gamma: float = 0.99
    gae_lambda: float = 0.95
    clip_ratio: float = 0.2
    value_coef: float = 0.5
    entropy_coef: float = 0.0
    reward_scale: float = 0.1  # rewards are multiplied by this for learning (value scale)
    init_std: float = 0.5  # initial action standard deviation (state-independent)
    hidden: int = 256
    layers: int = 2

    @property
    def steps_per_iteration(self) -> int:
        return self.epochs * self.minibatches


def check_whole_iterations(config, ppo: PPOConfig, envs: int) -> None:
    """`UsageError` unless an iteration's samples (``envs`` x ``ppo.unroll``) split into
    ``ppo.minibatches`` minibatches and ``config``'s ``steps``, ``checkpoint_every`` and
    ``eval_every`` are whole iterations (``ppo.steps_per_iteration`` loop steps each): a
    checkpoint then always lies between iterations, where a run resumes exactly."""
    samples = envs * ppo.unroll
    if samples % ppo.minibatches:
        raise UsageError(f"--envs x --unroll ({envs} x {ppo.unroll}) must split into "
                         f"{ppo.minibatches} minibatches")
    per = ppo.steps_per_iteration
    for name in ("steps", "checkpoint_every", "eval_every"):
        if getattr(config, name) % per:
            raise UsageError(f"{name} ({getattr(config, name)}) must be a multiple of {per}: "
                             f"whole PPO iterations of {per} minibatch steps")


def gae(rewards: Tensor, values: Tensor, terminated: Tensor, truncated: Tensor,
        final_values: Tensor, gamma: float, lam: float) -> tuple[Tensor, Tensor]:
    """(advantages, returns), each (T, N), of an unroll: rewards (T, N); values (T + 1, N) with
    values[T] = V(s_T); terminated, truncated (T, N) bool (a step is at most one); final_values
    (T, N) = V(last observation) where truncated. An episode that ends at t neither bootstraps
    nor accumulates from t + 1 (the next episode); a truncated one bootstraps from its last
    observation."""
    steps = rewards.shape[0]
    advantages = torch.empty_like(rewards)
    running = torch.zeros_like(rewards[0])
    for t in range(steps - 1, -1, -1):
        ended = terminated[t] | truncated[t]
        following = torch.where(truncated[t], final_values[t], values[t + 1])
        following = torch.where(terminated[t], torch.zeros_like(following), following)
        delta = rewards[t] + gamma * following - values[t]
        running = delta + gamma * lam * torch.where(ended, torch.zeros_like(running), running)
        advantages[t] = running
    return advantages, advantages + values[:-1]


class RunningNorm(nn.Module):
    """Running mean / variance of (M, D) samples (Chan's parallel update, float64 buffers);
    ``forward`` -> (x - mean) / sqrt(var + 1e-8) clipped to +-``clip``, float32."""

    def __init__(self, size: int, clip: float = 10.0):
        super().__init__()
        self.clip = clip
        self.register_buffer("count", torch.zeros((), dtype=torch.float64))
        self.register_buffer("mean", torch.zeros(size, dtype=torch.float64))
        self.register_buffer("var", torch.ones(size, dtype=torch.float64))

    @torch.no_grad()
    def update(self, samples: Tensor) -> None:
        samples = samples.reshape(-1, self.mean.numel()).to(torch.float64)
        count = samples.shape[0]
        mean, var = samples.mean(0), samples.var(0, unbiased=False)
        total = self.count + count
        delta = mean - self.mean
        self.mean += delta * count / total
        self.var.copy_((self.var * self.count + var * count
                        + delta.square() * self.count * count / total) / total)
        self.count.copy_(total)

    def forward(self, x: Tensor) -> Tensor:
        scaled = (x.to(torch.float64) - self.mean) / torch.sqrt(self.var + 1e-8)
        return scaled.clamp(-self.clip, self.clip).to(torch.float32)


def mlp(input_size: int, hidden: int, layers: int, output_size: int) -> nn.Sequential:
    """``layers`` ELU layers of ``hidden`` units, then a linear output."""
    modules: list[nn.Module] = []
    width = input_size
    for _ in range(layers):
        modules += [nn.Linear(width, hidden), nn.ELU()]
        width = hidden
    modules.append(nn.Linear(width, output_size))
    return nn.Sequential(*modules)


class GaussianPolicy(nn.Module):
    """Normalised inputs (..., D) -> (mean (..., A), std (A,)): an MLP mean (output layer scaled
    by 0.01 at init) and a learned state-independent log std."""

    def __init__(self, input_size: int, action_size: int, hidden: int, layers: int,
                 init_std: float):
        super().__init__()
        self.mean = mlp(input_size, hidden, layers, action_size)
        with torch.no_grad():
            self.mean[-1].weight.mul_(0.01)
            self.mean[-1].bias.zero_()
        self.log_std = nn.Parameter(torch.full((action_size,), math.log(init_std)))

    def forward(self, inputs: Tensor) -> tuple[Tensor, Tensor]:
        return self.mean(inputs), self.log_std.exp()


class PPOLearner(nn.Module):
    """The input normaliser, the policy and the value network; ``loss(batch)`` is one
    minibatch's PPO loss. ``batch``: inputs (B, D) normalised as when acting, actions (B, A)
    as sampled (before clipping), log_prob (B,) under the acting policy, advantages (B,),
    returns (B,)."""

    def __init__(self, input_size: int, action_size: int, config: PPOConfig):
        super().__init__()
        self.config = config
        self.normalizer = RunningNorm(input_size)
        self.policy = GaussianPolicy(input_size, action_size, config.hidden, config.layers,
                                     config.init_std)
        self.value = mlp(input_size, config.hidden, config.layers, 1)

    def values(self, inputs: Tensor) -> Tensor:
        return self.value(inputs).squeeze(-1)

    def loss(self, batch: dict[str, Tensor]) -> dict[str, Tensor]:
        mean, std = self.policy(batch["inputs"])
        return ppo_loss(mean, std, self.values(batch["inputs"]), batch, self.config)


def ppo_loss(mean: Tensor, std: Tensor, values: Tensor, batch: dict[str, Tensor],
             config: PPOConfig) -> dict[str, Tensor]:
    """The PPO loss of a minibatch (module docstring) from the policy's ``mean`` (B, A) and
    ``std`` (A,) or (B, A) and the ``values`` (B,) of its samples; ``batch`` holds ``actions``,
    ``log_prob`` (acting policy), ``advantages`` and ``returns``. Returns the loss and the
    figures logged."""
    log_prob = gaussian_log_prob(batch["actions"], mean, std)
    log_ratio = log_prob - batch["log_prob"]
    ratio = log_ratio.exp()
    advantages = batch["advantages"]
    advantages = (advantages - advantages.mean()) / (advantages.std() + 1e-8)
    clipped = ratio.clamp(1.0 - config.clip_ratio, 1.0 + config.clip_ratio)
    policy_loss = -torch.minimum(ratio * advantages, clipped * advantages).mean()
    value_loss = 0.5 * F.mse_loss(values, batch["returns"])
    entropy = (torch.log(std) + 0.5 * math.log(2.0 * math.pi * math.e)).sum(-1).mean()
    loss = policy_loss + config.value_coef * value_loss - config.entropy_coef * entropy
    with torch.no_grad():
        approx_kl = ((ratio - 1.0) - log_ratio).mean()
        clip_fraction = ((ratio - 1.0).abs() > config.clip_ratio).float().mean()
    return {"loss": loss, "policy_loss": policy_loss.detach(),
            "value_loss": value_loss.detach(), "entropy": entropy.detach(),
            "approx_kl": approx_kl, "clip_fraction": clip_fraction,
            "action_std": std.detach().mean()}


class IterationMinibatches:
    """What a PPO rollout collector shares: ``sample(step)`` (a `train_loop` batch source
    through `callable_batches`) collects an iteration at its first loop step
    (``_collect(iteration)`` fills ``flat``: (samples_per_iteration, ...) tensors) and serves
    ``epochs x minibatches`` minibatches of it, in an order from (seed, ``shuffle_stream``,
    iteration, epoch, rank). Subclasses set ``ppo``, ``seed``, ``rank``, ``shuffle_stream`` and
    ``samples_per_iteration``."""

    ppo: PPOConfig
    seed: int
    rank: int
    shuffle_stream: int
    samples_per_iteration: int
    flat: dict[str, Tensor]
    order: Tensor

    def _collect(self, iteration: int) -> None:
        raise NotImplementedError

    def sample(self, step: int) -> dict[str, Tensor]:
        iteration, within = divmod(step, self.ppo.steps_per_iteration)
        epoch, minibatch = divmod(within, self.ppo.minibatches)
        if within == 0:
            self._collect(iteration)
        if minibatch == 0:
            generator = torch.Generator().manual_seed(
                stream_seed(self.seed, self.shuffle_stream, iteration, epoch, self.rank))
            self.order = torch.randperm(self.samples_per_iteration, generator=generator)
        size = self.samples_per_iteration // self.ppo.minibatches
        rows = self.order[minibatch * size:(minibatch + 1) * size]
        return {name: value[rows] for name, value in self.flat.items()}


class UnrollCollector(IterationMinibatches):
    """The PPO unroll both collectors share (`antgoal.GoalRolloutCollector`,
    `tracking_ppo.TrackingPPOCollector`): ``_collect`` steps ``env`` ``ppo.unroll`` times with
    the current policy (noise from (seed, ``rollout_stream``, iteration, rank)), bootstraps
    truncated episodes from their final observations, computes GAE, then lets the collector
    update its normalisers. A subclass says how it reads observations:

    - ``_act(observations) -> (stored, mean, std, value)``: the minibatch inputs to keep for
      this step (name -> (N, ...)), the policy's mean (N, A) and std, and the values (N,);
    - ``_values_of(observations, rows)``: values (len(rows),) of raw observations' ``rows``
      (all when None);
    - ``_observe(env_observations)``: the raw observations kept from what ``env`` returns;
    - ``_count(reward, terminated, truncated, info)``: its own logged counters;
    - ``_seen(raw)``: update its normalisers with the unroll's raw observations (T, N, ...).
    It sets ``env``, ``observations`` (raw) and ``rollout_stream`` besides what
    `IterationMinibatches` needs."""

    env: Any
    observations: Any
    rollout_stream: int
    stepping_s: float
    inference_s: float
    reward_sum: float
    steps_seen: int
    iterations: int

    def _act(self, observations) -> tuple[dict[str, Tensor], Tensor, Tensor, Tensor]:
        raise NotImplementedError

    def _values_of(self, observations, rows: np.ndarray | None) -> Tensor:
        raise NotImplementedError

    def _observe(self, env_observations):
        return env_observations

    def _count(self, reward: np.ndarray, terminated: np.ndarray, truncated: np.ndarray,
               info: dict) -> None:
        pass

    def _seen(self, raw: Tensor) -> None:
        pass

    @torch.no_grad()
    def _collect(self, iteration: int) -> None:
        env, ppo = self.env, self.ppo
        steps, envs = ppo.unroll, env.num_envs
        generator = torch.Generator().manual_seed(
            stream_seed(self.seed, self.rollout_stream, iteration, self.rank))
        stored: dict[str, list[Tensor]] = {}
        raw, actions, log_prob, values = [], [], [], torch.empty(steps + 1, envs)
        rewards = torch.empty(steps, envs)
        terminated = torch.empty(steps, envs, dtype=torch.bool)
        truncated = torch.empty(steps, envs, dtype=torch.bool)
        final_values = torch.zeros(steps, envs)
        for t in range(steps):
            tick = time.perf_counter()
            raw.append(torch.from_numpy(self.observations))
            inputs, mean, std, values[t] = self._act(self.observations)
            for name, value in inputs.items():
                stored.setdefault(name, []).append(value)
            actions.append(mean + std * torch.randn(mean.shape, generator=generator))
            log_prob.append(gaussian_log_prob(actions[t], mean, std))
            tock = time.perf_counter()
            next_obs, reward, term, trunc, info = env.step(
                actions[t].clamp(-1.0, 1.0).to(torch.float64).numpy())
            rewards[t] = torch.from_numpy(reward * ppo.reward_scale)
            terminated[t], truncated[t] = torch.from_numpy(term), torch.from_numpy(trunc)
            if trunc.any():
                rows = np.flatnonzero(trunc)
                final_values[t, rows] = self._values_of(info["final_observation"], rows)
            self._count(reward, term, trunc, info)
            self.reward_sum += float(reward.sum())
            self.steps_seen += envs
            self.observations = self._observe(next_obs)
            self.inference_s += tock - tick
            self.stepping_s += time.perf_counter() - tock
        values[steps] = self._values_of(self.observations, None)
        advantages, returns = gae(rewards, values, terminated, truncated, final_values,
                                  ppo.gamma, ppo.gae_lambda)
        self._seen(torch.stack(raw))
        self.flat = {**{name: torch.stack(parts).flatten(0, 1) for name, parts in stored.items()},
                     "actions": torch.stack(actions).flatten(0, 1),
                     "log_prob": torch.stack(log_prob).flatten(),
                     "advantages": advantages.flatten(), "returns": returns.flatten()}
        self.iterations += 1
