"""Roll a latent-conditioned policy out in the real environment and score it.

A *policy* maps the (H, D) stack of the last H ``observation`` vectors (oldest first; at an
episode's start the first observation is repeated) and a (Z,) latent in tanh space to an
action; a *latent source* gives the latent for (episode index, step, observation stack):
re-enactment from a dataset episode's futures (`ReenactmentLatents`) or samples from a prior
(`PriorLatents`).
Episode ``i`` resets with seed ``seed + i``; actions are clipped to the action space. Scores:
``return_mean`` (sum of rewards), AntMaze ``success_rate`` (episodes in which
``info["success"]`` was ever true), Kitchen ``completed_subtasks_mean`` (tasks in
``info["episode_task_completions"]`` at the end).
Environments are built as `mocapkit.offline.envs.make_env` does: AntMaze keeps running after a
success (``continuing_task=True``) until its 1000-step limit; Kitchen uses FrankaKitchen's own
defaults (a completed task is removed and rewarded once; the episode ends when all four are
done or after 280 steps), so its return counts completed subtasks.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any, Callable, Sequence

import numpy as np
import torch

from mocapkit import provenance as prov
from mocapkit.errors import ProvenanceError, UsageError
from mocapkit.offline.envs import env_family, make_env

Policy = Callable[[np.ndarray, np.ndarray], np.ndarray]
LatentSource = Callable[[int, int, np.ndarray], np.ndarray]


def check_prior_for(prior, policy) -> None:
    """`ProvenanceError` unless the prior run was trained on latents of this policy's encoder
    (its checkpoints record the encoder checkpoint's sha256); UsageError for a non-prior run."""
    from mocapkit.models.prior import LatentPrior

    prior_run, policy_run = prior.run, policy.run
    if not isinstance(prior.model, LatentPrior):
        raise UsageError(f"--prior {prior_run} is a {type(prior.config).kind} run, not a prior")
    recorded = prior.provenance.get(prov.ENCODER_CHECKPOINT)
    if not recorded:
        raise ProvenanceError(f"prior {prior_run} records no encoder checkpoint: cannot tell "
                              f"whether it models the latents of {policy_run}")
    prov.check({prov.ENCODER_CHECKPOINT: recorded},
               {prov.ENCODER_CHECKPOINT: policy.checkpoint_sha256},
               f"prior {prior_run}", f"policy {policy_run} (train the prior on "
               f"`mocapkit encode --model {policy_run}` latents)")
    if prior.model.config.latent_dim != policy.model.config.latent_dim:
        raise ProvenanceError(f"prior {prior_run} models {prior.model.config.latent_dim}-d "
                              f"latents, policy {policy_run} uses "
                              f"{policy.model.config.latent_dim}-d ones")


@dataclass
class RolloutResult:
    env_id: str
    episodes: int
    return_mean: float
    success_rate: float | None = None  # AntMaze
    completed_subtasks_mean: float | None = None  # Kitchen
    per_episode: list[dict[str, Any]] = field(default_factory=list)

    def to_json(self) -> dict[str, Any]:
        return {key: value for key, value in asdict(self).items() if value is not None}


StartState = Callable[[Any, int], dict]
"""(environment after its reset, episode index) -> the observation after putting the
environment in that episode's start state (`AntMazeStarts`)."""


def rollout(env_id: str, policy: Policy, latents: LatentSource, episodes: int, seed: int = 0,
            history: int = 1, max_steps: int | None = None,
            env_kwargs: dict[str, Any] | None = None,
            reset_options: Callable[[int], dict | None] | None = None,
            start: StartState | None = None) -> RolloutResult:
    """Run ``episodes`` episodes of ``env_id`` (built with the D4RL arguments of its family,
    ``env_kwargs`` overriding them), each until it terminates, its time limit truncates it, or
    ``max_steps`` steps. ``reset_options(i)`` gives episode i's ``env.reset`` options (AntMaze:
    ``{"goal_cell": (row, col), "reset_cell": (row, col)}``); ``start`` then puts the
    environment in episode i's start state (a demonstration's: `AntMazeStarts`)."""
    family = env_family(env_id)
    env = make_env(env_id, **(env_kwargs or {}))
    low, high = env.action_space.low, env.action_space.high
    records = []
    try:
        for episode in range(episodes):
            options = reset_options(episode) if reset_options else None
            observation, info = env.reset(seed=seed + episode, options=options)
            success = bool(info.get("success", False))
            if start is not None:
                observation = start(env, episode)
                success = family == "antmaze" and bool(np.linalg.norm(
                    observation["achieved_goal"] - observation["desired_goal"]) <= SUCCESS_M)
            stack = np.repeat(observation["observation"][None], history, axis=0)
            total, steps = 0.0, 0
            while max_steps is None or steps < max_steps:
                action = policy(stack, latents(episode, steps, stack))
                action = np.clip(action, low, high).astype(env.action_space.dtype)
                observation, reward, terminated, truncated, info = env.step(action)
                stack = np.concatenate([stack[1:], observation["observation"][None]])
                total += float(reward)
                success |= bool(info.get("success", False))
                steps += 1
                if terminated or truncated:
                    break
            record = {"episode": episode, "seed": seed + episode, "steps": steps,
                      "return": total}
            if family == "antmaze":
                record["success"] = success
            else:
                record["completed_subtasks"] = len(info.get("episode_task_completions", []))
            records.append(record)
    finally:
        env.close()
    result = RolloutResult(env_id, episodes,
                           float(np.mean([r["return"] for r in records])) if records else 0.0,
                           per_episode=records)
    if family == "antmaze":
        result.success_rate = float(np.mean([r["success"] for r in records])) if records else 0.0
    else:
        result.completed_subtasks_mean = float(
            np.mean([r["completed_subtasks"] for r in records])) if records else 0.0
    return result


SUCCESS_M = 0.45
"""AntMaze's success distance (m)."""


class AntMazeStarts:
    """Rollout episode i starts where dataset episode ``clips[i % len(clips)]`` started: the
    ant's stored ``qpos`` (15) and ``qvel`` (14) and the episode's goal (2), put into the
    environment after its reset (a `StartState`)."""

    def __init__(self, steps, clips: Sequence[int]):
        self.clips = list(clips)
        self.states = {}
        for clip in dict.fromkeys(self.clips):
            arrays = steps.dataset.read_clip(steps.clip_ids[clip], list(STATE_INFOS)).arrays
            self.states[clip] = tuple(np.asarray(arrays[name][0], np.float64)
                                      for name in STATE_INFOS)

    def __call__(self, env, episode: int) -> dict:
        qpos, qvel, goal = self.states[self.clips[episode % len(self.clips)]]
        maze = env.unwrapped
        maze.goal = goal.copy()
        maze.update_target_site_pos()
        maze.ant_env.set_state(qpos, qvel)
        return maze._get_obs(maze.ant_env._get_obs())


STATE_INFOS = ("infos.qpos", "infos.qvel", "infos.goal")
"""What an AntMaze dataset records of each episode's state (Minari v1 and `d4rl collect`)."""


def numpy_policy(model, device: str | torch.device = "cpu") -> Policy:
    """An `OfflineBC` as a `Policy` (no gradients, float32; moves the model to ``device``)."""
    model = model.to(device)

    @torch.no_grad()
    def act(stack: np.ndarray, z: np.ndarray) -> np.ndarray:
        stack_t = torch.as_tensor(stack, dtype=torch.float32, device=device)[None]
        z_t = torch.as_tensor(z, dtype=torch.float32, device=device)[None]
        return model.act(stack_t, z_t)[0].cpu().numpy()

    return act


class ReenactmentLatents:
    """Latents of dataset episodes: rollout episode ``i`` replays tanh(encoder mean) of the
    steps of episode ``clips[i % len(clips)]`` (indices into an `OfflineSteps`' ``clip_ids``),
    step by step; after its last step the last latent is held."""

    def __init__(self, model, steps, clips: Sequence[int] | None = None,
                 device: str | torch.device = "cpu"):
        self.clips = list(clips) if clips is not None else list(range(len(steps.clip_ids)))
        self.latents: dict[int, np.ndarray] = {}
        model = model.to(device)
        with torch.no_grad():
            for clip in dict.fromkeys(self.clips):
                futures, mask = steps.episode_futures(clip)
                mean, _ = model.encode(futures.to(device), mask.to(device))
                self.latents[clip] = torch.tanh(mean).cpu().numpy()

    def __call__(self, episode: int, step: int, stack: np.ndarray) -> np.ndarray:
        latents = self.latents[self.clips[episode % len(self.clips)]]
        if not len(latents):
            raise ValueError(f"dataset episode {self.clips[episode % len(self.clips)]} has no "
                             "steps to re-enact")
        return latents[min(step, len(latents) - 1)]


class PriorLatents:
    """Latents sampled autoregressively from a `LatentPrior` over the policy's own latent
    history: rollout episode ``i`` starts from ``first_latents[i % len(first_latents)]`` (Z,)
    (e.g. the first re-enactment latent of a dataset episode; the prior predicts a next latent
    and has no distribution for the first), then step t > 0 samples z_t ~ p(. | z_{<t}) over
    the last ``seq_len`` latents handed out. Episode i draws from a generator seeded with
    ``seed + i``; steps must be asked for in order."""

    def __init__(self, prior, first_latents: Sequence[np.ndarray], seed: int = 0,
                 temperature: float = 1.0, device: str | torch.device = "cpu"):
        if not len(first_latents):
            raise ValueError("PriorLatents needs at least one first latent")
        self.prior = prior.to(device).eval()
        self.first = [torch.as_tensor(z, dtype=torch.float32, device=device)
                      for z in first_latents]
        self.seed, self.temperature, self.device = seed, temperature, torch.device(device)
        self._context: torch.Tensor | None = None
        self._generator: torch.Generator | None = None

    def __call__(self, episode: int, step: int, stack: np.ndarray) -> np.ndarray:
        if step == 0:
            self._context = self.first[episode % len(self.first)][None, None]
            self._generator = torch.Generator(self.device).manual_seed(self.seed + episode)
        else:
            if self._context is None or step != self._context.shape[1]:
                raise ValueError("PriorLatents: steps must be asked for in order from 0")
            window = self._context[:, -self.prior.config.seq_len:]
            latent = self.prior.generate(window, 1, self.temperature, self._generator)
            self._context = torch.cat([self._context, latent], dim=1)
        return self._context[0, -1].cpu().numpy()


class TrainedActor:
    """A ``train bc`` run acting in an environment one observation at a time (for `collect`):
    it keeps the observation stack and asks a latent source per step. Without a prior, episode
    i holds one latent tanh(z), z ~ N(0, I) seeded with ``seed + i`` (a random skill per
    episode); with a prior (trained on this policy's latents), that latent starts an
    autoregressive `PriorLatents` sequence."""

    def __init__(self, policy, prior=None, seed: int = 0, temperature: float = 1.0,
                 max_episodes: int = 1, device: str | torch.device = "cpu"):
        config = policy.model.config
        self.history = config.history
        self.policy = numpy_policy(policy.model, device)
        first = [np.tanh(np.random.default_rng(seed + i).standard_normal(config.latent_dim))
                 .astype(np.float32) for i in range(max_episodes)]
        if prior is not None:
            check_prior_for(prior, policy)
            self.latents: LatentSource = PriorLatents(prior.model, first, seed, temperature,
                                                      device)
        else:
            self.latents = lambda episode, step, stack: first[episode % len(first)]
        self.stack: np.ndarray | None = None

    def __call__(self, observation: dict, episode: int, step: int) -> np.ndarray:
        current = np.asarray(observation["observation"])[None]
        self.stack = np.repeat(current, self.history, axis=0) if step == 0 else \
            np.concatenate([self.stack[1:], current])
        return self.policy(self.stack, self.latents(episode, step, self.stack))
