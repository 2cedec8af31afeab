"""Acting in the tracking environment: unrolls for V-MPO (`RolloutCollector`) and the
evaluation from clip starts (`evaluate_from_clip_starts`).

Observations travel as one float32 vector per humanoid, the environment's value observations
concatenated in `ObservationLayout` order (the policy picks its columns).
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Sequence

import numpy as np
import torch
from torch import Tensor

from mocapkit.clip import Clip
from mocapkit.envs.tracking import TrackingEnv, TrackingEnvConfig
from mocapkit.rl.env_state import EnvStateCheckpoint
from mocapkit.rl.networks import ObservationLayout
from mocapkit.rl.vmpo import VMPOLearner
from mocapkit.train.sampling import stream_seed

ROLLOUT_STREAM = 1
"""Key that separates the rollout's random numbers (action noise) from the loop's."""


def observation_vector(observations: dict[str, np.ndarray], layout: ObservationLayout
                       ) -> np.ndarray:
    """(N, layout.size) float32: the named observations concatenated in layout order."""
    return np.concatenate([observations[name] for name in layout.names], axis=-1,
                          dtype=np.float32)


class RolloutCollector(EnvStateCheckpoint):
    """Steps one process's environments with the learner's target policy and returns one
    unroll per `collect` call as a `VMPOLearner` batch (CPU tensors).

    The action noise of update ``step`` comes from a generator seeded by (seed, step, rank), and
    `state_dict` holds the environments' state and the pending observations, so a run resumed
    from a checkpoint collects exactly the unrolls an uninterrupted run would.
    """

    def __init__(self, env: TrackingEnv, learner: VMPOLearner, layout: ObservationLayout,
                 unroll: int, seed: int, rank: int = 0,
                 device: torch.device = torch.device("cpu")):
        self.env, self.learner, self.layout = env, learner, layout
        self.unroll, self.seed, self.rank, self.device = unroll, seed, rank, device
        self.observations = observation_vector(env.reset(), layout)
        self._reset_counters()

    def _reset_counters(self) -> None:
        self.stepping_s = self.inference_s = 0.0
        self.unrolls = self.episodes = 0
        self.episode_steps = 0
        self.episode_return = 0.0

    @torch.no_grad()
    def collect(self, step: int) -> dict[str, Tensor]:
        env, policy, layout = self.env, self.learner.target_policy, self.layout
        steps, envs, actions_size = self.unroll, env.num_envs, env.action_size
        generator = torch.Generator().manual_seed(
            stream_seed(self.seed, ROLLOUT_STREAM, step, self.rank))
        noise_size = policy.latent_noise_size
        observations = torch.empty(steps + 1, envs, layout.size)
        actions = torch.empty(steps, envs, actions_size)
        target_mean, target_std = torch.empty_like(actions), torch.empty_like(actions)
        latent_noise = torch.empty(steps, envs, noise_size)
        reward_terms = torch.empty(steps, envs, len(env.reward_terms))
        terminated = torch.empty(steps, envs, dtype=torch.bool)
        truncated = torch.empty(steps, envs, dtype=torch.bool)
        final_observations, final_index = [], []
        for t in range(steps):
            tick = time.perf_counter()
            observations[t] = torch.from_numpy(self.observations)
            action_noise = torch.randn(envs, actions_size, generator=generator)
            latent_noise[t] = torch.randn(envs, noise_size, generator=generator)
            out = policy(observations[t].to(self.device),
                         latent_noise[t].to(self.device) if noise_size else None)
            target_mean[t], target_std[t] = out.mean.cpu(), out.std.cpu()
            actions[t] = target_mean[t] + target_std[t] * action_noise
            tock = time.perf_counter()
            next_obs, _, term, trunc, info = env.step(actions[t].clamp(-1.0, 1.0).numpy())
            reward_terms[t] = torch.from_numpy(info["reward_terms"])
            terminated[t], truncated[t] = torch.from_numpy(term), torch.from_numpy(trunc)
            if trunc.any():
                rows = np.flatnonzero(trunc)
                final = observation_vector(info["final_observation"], layout)[rows]
                final_observations.append(torch.from_numpy(final))
                final_index.append(torch.from_numpy(t * envs + rows))
            done = term | trunc
            self.episodes += int(done.sum())
            self.episode_steps += int(info["episode_length"].sum())
            self.episode_return += float(info["episode_return"].sum())
            self.observations = observation_vector(next_obs, layout)
            self.inference_s += tock - tick
            self.stepping_s += time.perf_counter() - tock
        observations[steps] = torch.from_numpy(self.observations)
        self.unrolls += 1
        batch = {"observations": observations, "actions": actions, "target_mean": target_mean,
                 "target_std": target_std, "reward_terms": reward_terms,
                 "terminated": terminated, "truncated": truncated,
                 "final_observations": (torch.cat(final_observations) if final_observations
                                        else torch.empty(0, layout.size)),
                 "final_index": (torch.cat(final_index) if final_index
                                 else torch.empty(0, dtype=torch.long))}
        if noise_size:
            batch["latent_noise"] = latent_noise
        return batch

    def log_extras(self) -> dict[str, float]:
        """Since the last call: seconds per unroll spent stepping the environments and in
        policy inference, and the mean length (control steps) and return of the episodes that
        ended (NaN when none did)."""
        unrolls = max(self.unrolls, 1)
        episodes = self.episodes or float("nan")
        out = {"stepping_s": self.stepping_s / unrolls, "inference_s": self.inference_s / unrolls,
               "train_episode_length": self.episode_steps / episodes,
               "train_episode_return": self.episode_return / episodes}
        self._reset_counters()
        return out


# -- evaluation -----------------------------------------------------------------------------------
Actor = Callable[[Tensor], Tensor]
"""(N, layout.size) float32 observation vectors -> (N, 56) actions."""


def evaluate_from_clip_starts(actor: Actor, clips: Sequence[Clip],
                              latents: Sequence[np.ndarray] | None, config: TrackingEnvConfig,
                              layout: ObservationLayout, max_envs: int = 64) -> dict[str, float]:
    """One episode from the first frame of every clip, ``max_envs`` humanoids at a time, acting
    with ``actor`` until the episode terminates or is truncated (clip end, time limit).

    Returns ``reward_per_step`` (all rewards / all steps), ``episode_length`` (mean control
    steps), ``episode_return`` (mean) and ``episodes``."""
    config = dataclasses.replace(config, init_at_clip_start=True)
    num_envs = min(len(clips), max_envs)
    env = TrackingEnv(clips, num_envs, config, latents=latents, seed=0)
    returns, lengths = np.zeros(len(clips)), np.zeros(len(clips), dtype=np.int64)
    for first in range(0, len(clips), num_envs):
        chunk = np.arange(first, min(first + num_envs, len(clips)))
        clip_index = np.resize(chunk, num_envs)  # the last chunk repeats clips; counted once
        obs = env.reset_at(clip_index, np.zeros(num_envs, dtype=np.int64))
        running = np.ones(num_envs, dtype=bool)
        running[len(chunk):] = False
        while running.any():
            vector = torch.from_numpy(observation_vector(obs, layout))
            actions = actor(vector).clamp(-1.0, 1.0).cpu().numpy().astype(np.float64)
            obs, _, terminated, truncated, info = env.step(actions)
            ended = running & (terminated | truncated)
            returns[clip_index[ended]] = info["episode_return"][ended]
            lengths[clip_index[ended]] = info["episode_length"][ended]
            running &= ~ended
    return {"reward_per_step": float(returns.sum() / max(lengths.sum(), 1)),
            "episode_length": float(lengths.mean()), "episode_return": float(returns.mean()),
            "episodes": len(clips)}


@torch.no_grad()
def evaluate_tracking(actor: Actor, clips: Sequence[Clip], latents: Sequence[np.ndarray] | None,
                      config: TrackingEnvConfig, layout: ObservationLayout, episodes: int = 64,
                      seconds: float = 10.0, seed: int = 0, max_envs: int = 64
                      ) -> dict[str, float]:
    """Honest tracking figures: ``episodes`` episodes, clip ``k mod len(clips)`` for episode k,
    each started at a reference frame drawn uniformly (from ``seed``) where ``seconds`` of the
    clip remain (its first frame when the clip is shorter) and lasting ``seconds`` or to the
    clip's end (its full length), unless it terminates first.

    Returns ``reward_per_step`` (over the frames played), ``reward_per_step_full`` (over the
    full lengths: a fall counts the missing steps as 0), ``completion_rate`` (episodes that
    reach their full length), ``seconds_to_termination`` (mean seconds played, a completed
    episode counting its full length), ``mpjpe_cm`` (mean body position error over the frames
    played) and ``episodes``."""
    config = dataclasses.replace(config, init_at_clip_start=False, time_limit=None)
    env = TrackingEnv(clips, min(episodes, max_envs), config, latents=latents, seed=seed)
    dt = env.control_timestep
    horizon = int(round(seconds / dt))
    clip_index = np.arange(episodes) % len(clips)
    last = env.references.last_step[clip_index]
    latest_start = np.maximum(last - horizon, 0)
    start = np.floor(np.random.default_rng(seed).random(episodes) * (latest_start + 1))
    start = np.minimum(start.astype(np.int64), latest_start)
    full = np.minimum(horizon, last - start)
    returns, errors = np.zeros(episodes), np.zeros(episodes)
    played = np.zeros(episodes, np.int64)
    terminated_any = np.zeros(episodes, dtype=bool)
    num_envs = env.num_envs
    for first in range(0, episodes, num_envs):
        chunk = np.arange(first, min(first + num_envs, episodes))
        rows = np.resize(chunk, num_envs)  # the last chunk repeats episodes; counted once
        obs = env.reset_at(clip_index[rows], start[rows])
        running = np.zeros(num_envs, dtype=bool)
        running[:len(chunk)] = True
        while running.any():
            vector = torch.from_numpy(observation_vector(obs, layout))
            actions = actor(vector).clamp(-1.0, 1.0).cpu().numpy().astype(np.float64)
            obs, reward, terminated, truncated, info = env.step(actions)
            live = rows[running]
            returns[live] += reward[running]
            errors[live] += info["mpjpe"][running]
            played[live] += 1
            terminated_any[live] |= terminated[running]
            running &= ~(terminated | truncated) & (played[rows] < full[rows])
    completed = ~terminated_any
    return {"reward_per_step": float(returns.sum() / max(played.sum(), 1)),
            "reward_per_step_full": float(returns.sum() / max(full.sum(), 1)),
            "completion_rate": float(completed.mean()),
            "seconds_to_termination": float(np.where(completed, full, played).mean() * dt),
            "mpjpe_cm": float(100.0 * errors.sum() / max(played.sum(), 1)),
            "episodes": int(episodes)}
