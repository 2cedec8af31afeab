"""The ways a high-level policy uses a latent prior pi_0(z_t | z_<t) (the paper's §3.1-3.3, the
table of App. C.6), behind one interface the trainer calls.

* `Plain` (``none``): SAC over latents, the paper's "no prior".
* `Explore`: after the trainer's warm-up, per environment, with probability eps (annealed
  linearly to 0 over ``anneal`` samples; never with ``anneal`` 0) the environment starts
  following a sequence sampled from the prior, conditioned on its last ``context`` executed
  latents at ``temperature``, for k = min(Poisson(lambda) + 1, seq_len - context) steps
  (seq_len: the prior's, 64). Steps chosen by the prior are stored and trained on like the
  policy's. An episode's first step has no latent history, so no sequence starts there.
* `Regularize`: adds delta * D(pi_hi(. | s_t) || pi_0(. | z_<t)) to the actor loss, the forward
  KL estimated with one fresh sample z ~ pi_0 per update as -log pi_hi(z | s_t) summed over
  dimensions (the normaliser log pi_0(z) has no gradient and is left out); the context is the
  step's last ``context`` executed latents (none at an episode's first step: no term there);
  delta anneals linearly to 0 over ``anneal`` samples. SAC's entropy term stays; the critic
  target is SAC's. The prior is frozen and a step's context is fixed once the step is taken,
  so pi_0(. | z_<t) (its mixture's logits, means and log-stds) is computed once per stored
  step, for all the steps taken since the last time in one batch, before every update burst
  and checkpoint (`Regularize.prepare`), and kept in the replay (columns ``prior_mixture``,
  ``prior_given``): an update samples from the stored mixtures instead of running the prior
  on its whole batch.
* `Options`: the high level picks z_t; the prior continues it at temperature 0 (the most
  likely component's mean) for z_{t+1..t+k-1}, from the last ``context`` executed latents
  ending with z_t (default 1: the option is a function of z_t alone); the low level follows
  them. Stored steps carry the option's z_t and i, the steps since the decision; the critics
  also see i and k (`Options.option_encoding`: one-hot i over k entries, and k / seq_len)
  (Whitney et al. 2020). A step i into an option is trained towards
  sum_{j < k-i} gamma^j r_{t+j} + gamma^(k-i) V(s_{t+k-i}), V(s) = min_j Q'_j(s, z', x_0) -
  alpha log pi(z' | s) with x_0 the high-level observation of a new decision; an episode end
  inside the option stops the sum there (terminated: no bootstrap; truncated: bootstrap from the
  final observation).

Random numbers: numpy ``rng`` for the Bernoulli and Poisson draws, a torch ``generator`` for
the prior's samples; both are the trainer's (reseeded at every checkpoint).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np
import torch

from mocapkit.errors import UsageError
from mocapkit.highlevel.replay import Columns, ReplayBuffer
from mocapkit.models.prior import LatentPrior, TanhGaussianMixture

Propose = Callable[[np.ndarray], np.ndarray]
"""Environment indices (n,) -> the policy's latents (n, Z) for them (or uniform ones during
the warm-up)."""


def linear_anneal(initial: float, samples: int, over: int) -> float:
    """``initial`` falling linearly to 0 at ``over`` samples (constant with ``over`` 0)."""
    if over <= 0:
        return float(initial)
    return float(initial) * max(0.0, 1.0 - samples / over)


def capped_poisson_lengths(rng: np.random.Generator, rate: float, cap: int, count: int
                           ) -> np.ndarray:
    """(count,) run lengths min(Poisson(rate) + 1, cap)."""
    return np.minimum(rng.poisson(rate, count) + 1, cap).astype(np.int64)


class LatentHistory:
    """Each environment's executed latents of the current episode (the last ``length``)."""

    def __init__(self, envs: int, latent_dim: int, length: int):
        self.latents = np.zeros((envs, length, latent_dim), np.float32)  # oldest first
        self.count = np.zeros(envs, np.int64)

    def reset(self, envs: np.ndarray) -> None:
        self.count[envs] = 0

    def push(self, latents: np.ndarray) -> None:
        self.latents[:, :-1] = self.latents[:, 1:]
        self.latents[:, -1] = latents
        self.count = np.minimum(self.count + 1, self.latents.shape[1])

    def contexts(self, envs: np.ndarray, length: int, then: np.ndarray | None = None
                 ) -> list[tuple[np.ndarray, np.ndarray]]:
        """The last min(count, ``length``) latents of ``envs`` (followed by ``then`` (n, Z)
        where given), grouped by that length: [(indices into ``envs``, (g, L, Z) latents oldest
        first), ...]; environments with no history are left out."""
        latents, count = self.latents[envs], self.count[envs]
        if then is not None:
            latents = np.concatenate([latents[:, 1:], then[:, None]], axis=1)
            count = np.minimum(count + 1, latents.shape[1])
        available = np.minimum(count, length)
        groups = []
        for size in np.unique(available):
            if size > 0:
                members = np.flatnonzero(available == size)
                groups.append((members, latents[members, -size:]))
        return groups


@dataclass
class Acted:
    """What an integration decided for one lock-step of E environments."""

    executed: np.ndarray  # (E, Z) the latents the low level follows
    stored: np.ndarray  # (E, Z) the latents the replay stores (options: the decision)
    option_step: np.ndarray | None = None  # (E,) steps into the option (options)
    row: dict[str, np.ndarray] = field(default_factory=dict)  # extra replay columns


class Plain:
    """``none``: the policy's latents, nothing else. Base class of the others.

    Each integration class is the one place that knows it: ``settings`` (the
    `HighLevelTrainConfig` fields it reads; the others must stay None), ``from_config``,
    ``critic_extra_of`` (extra critic inputs X) and what it logs (``figures``,
    ``prior_steps``). `INTEGRATION_CLASSES` maps ``--integration`` names to them."""

    prior: LatentPrior | None = None
    temperature = 1.0
    critic_extra = 0  # extra critic inputs X
    settings: ClassVar[frozenset[str]] = frozenset()

    @classmethod
    def from_config(cls, config: Any, prior: LatentPrior | None, envs: int) -> "Plain":
        """This integration acting in ``envs`` environments of a resolved config."""
        return cls(envs, config.latent_dim)

    @classmethod
    def critic_extra_of(cls, config: Any) -> int:
        """Extra critic inputs X of a config (0: the critic sees observation and latent)."""
        return 0

    def __init__(self, envs: int, latent_dim: int, history: int = 64):
        self.envs, self.latent_dim = envs, latent_dim
        self.columns: Columns = {}  # extra replay columns
        self.history = LatentHistory(envs, latent_dim, history)

    def reset(self, envs: np.ndarray) -> None:
        """New episodes start in environments ``envs``."""
        self.history.reset(envs)

    def act(self, propose: Propose, samples: int, rng: np.random.Generator,
            generator: torch.Generator, warmup: bool = False) -> Acted:
        """The latents of every environment at ``samples``; ``warmup``: the trainer's uniform
        warm-up (no prior sequences start)."""
        latents = propose(np.arange(self.envs))
        self.history.push(latents)
        return Acted(latents, latents)

    def figures(self, samples: int) -> dict[str, float]:
        """Schedule values logged at ``samples``."""
        return {}

    def prior_steps(self) -> int | None:
        """Environments the prior drove in the last lock-step (None: it never drives)."""
        return None

    def _generate(self, context: np.ndarray, steps: int, generator: torch.Generator
                  ) -> np.ndarray:
        """(g, steps, Z) continuations of (g, L, Z) contexts by the prior."""
        device = next(self.prior.parameters()).device
        with torch.inference_mode():
            return self.prior.generate(torch.from_numpy(context).to(device), steps,
                                       self.temperature, generator).cpu().numpy()

    def batch(self, replay: ReplayBuffer, serial: np.ndarray, history: int, gamma: float,
              samples: int, generator: torch.Generator) -> dict[str, torch.Tensor]:
        """The SAC batch of rows ``serial`` (`mocapkit.highlevel.sac`)."""
        reward, discount, reached, _ = replay.forward(serial, np.ones(len(serial), np.int64),
                                                      gamma)
        return _base_batch(replay, serial, history, reward, discount, reached)

    def accept(self, replay: ReplayBuffer) -> Callable[[np.ndarray], np.ndarray] | None:
        """The sampler's extra test for rows (`ReplayBuffer.sample`)."""
        return None

    def prepare(self, replay: ReplayBuffer) -> None:
        """Fill this integration's replay columns for the steps taken so far (the trainer
        calls it before every update burst and checkpoint)."""

    def restored(self, replay: ReplayBuffer) -> None:
        """``replay`` was loaded from a checkpoint (which `prepare` had completed)."""


def _base_batch(replay: ReplayBuffer, serial: np.ndarray, history: int, reward: np.ndarray,
                discount: np.ndarray, reached: np.ndarray) -> dict[str, torch.Tensor]:
    position = replay.position(serial)
    return {"observation": torch.from_numpy(replay.observations(serial, history)),
            "action": torch.from_numpy(replay.latent[position]),
            "reward": torch.from_numpy(reward), "discount": torch.from_numpy(discount),
            "next_observation": torch.from_numpy(replay.observations(reached, history))}


class Explore(Plain):
    """See the module docstring."""

    settings = frozenset({"context", "prior_steps", "anneal", "explore_eps",
                          "prior_temperature"})

    @classmethod
    def from_config(cls, config, prior, envs):
        return cls(envs, config.latent_dim, prior, config.explore_eps, config.anneal,
                   config.prior_steps, config.context, config.prior_temperature)

    def prior_steps(self) -> int | None:
        return int(self.from_prior.sum())

    def __init__(self, envs: int, latent_dim: int, prior: LatentPrior, eps: float, anneal: int,
                 rate: float, context: int, temperature: float):
        seq_len = prior.config.seq_len
        super().__init__(envs, latent_dim, seq_len)
        if not 1 <= context < seq_len:
            raise UsageError(f"explore's context must be in [1, {seq_len - 1}]")
        self.prior, self.eps, self.anneal, self.rate = prior, eps, anneal, rate
        self.context_length, self.temperature = context, temperature
        self.cap = seq_len - context
        self.queue = np.zeros((envs, self.cap, latent_dim), np.float32)
        self.remaining = np.zeros(envs, np.int64)
        self.position = np.zeros(envs, np.int64)
        self.from_prior = np.zeros(envs, bool)  # which environments the prior drove last step

    def epsilon(self, samples: int) -> float:
        return linear_anneal(self.eps, samples, self.anneal)

    def figures(self, samples: int) -> dict[str, float]:
        return {"explore_eps": self.epsilon(samples)}

    def reset(self, envs: np.ndarray) -> None:
        super().reset(envs)
        self.remaining[envs] = 0

    def act(self, propose, samples, rng, generator, warmup=False):
        everyone = np.arange(self.envs)
        latents = propose(everyone).copy()
        eps = 0.0 if warmup else self.epsilon(samples)
        start = (rng.random(self.envs) < eps) & (self.remaining == 0)
        start &= self.history.count > 0
        starting = everyone[start]
        if len(starting):
            lengths = capped_poisson_lengths(rng, self.rate, self.cap, len(starting))
            self.remaining[starting] = lengths
            self.position[starting] = 0
            for members, context in self.history.contexts(starting, self.context_length):
                envs = starting[members]
                steps = int(self.remaining[envs].max())
                self.queue[envs, :steps] = self._generate(context, steps, generator)
        following = everyone[self.remaining > 0]
        latents[following] = self.queue[following, self.position[following]]
        self.position[following] += 1
        self.remaining[following] -= 1
        self.history.push(latents)
        self.from_prior = np.isin(everyone, following)
        return Acted(latents, latents)


class Regularize(Plain):
    """See the module docstring."""

    settings = frozenset({"context", "delta", "anneal"})

    @classmethod
    def from_config(cls, config, prior, envs):
        return cls(envs, config.latent_dim, prior, config.delta, config.anneal, config.context)

    def __init__(self, envs: int, latent_dim: int, prior: LatentPrior, delta: float,
                 anneal: int, context: int):
        super().__init__(envs, latent_dim, 1)
        if not 1 <= context <= prior.config.seq_len:
            raise UsageError(f"regularize's context must be in [1, {prior.config.seq_len}]")
        self.prior, self.delta, self.anneal, self.context = prior, delta, anneal, context
        self.components = prior.config.num_components
        self.width = self.components * (1 + 2 * latent_dim)
        self.columns = {"prior_mixture": ((self.width,), np.float32), "prior_given": ((), bool)}
        self.prepared = 0  # rows below this serial have their prior mixture

    def weight(self, samples: int) -> float:
        return linear_anneal(self.delta, samples, self.anneal)

    def figures(self, samples: int) -> dict[str, float]:
        return {"prior_delta": self.weight(samples)}

    def prepare(self, replay: ReplayBuffer) -> None:
        """pi_0(. | z_<t) of the rows from the last `prepare` up to the oldest row an
        environment is still acting from (one prior forward per context length)."""
        open_rows = replay.current[replay.current >= 0]
        end = int(open_rows.min()) if len(open_rows) else replay.written
        serial = np.arange(max(self.prepared, replay.written - replay.capacity), end)
        self.prepared = max(self.prepared, end)
        if not len(serial):
            return
        contexts, counts = replay.contexts(serial, self.context)
        mixture = np.zeros((len(serial), self.width), np.float32)
        device = next(self.prior.parameters()).device
        for length in np.unique(counts[counts > 0]):
            rows = np.flatnonzero(counts == length)
            with torch.inference_mode():
                out = self.prior(torch.from_numpy(contexts[rows, :length]).to(device))
                parts = (out.logits[:, -1], out.means[:, -1].flatten(1),
                         out.log_stds[:, -1].flatten(1))
                mixture[rows] = torch.cat(parts, -1).cpu().numpy()
        position = replay.position(serial)
        replay.extra["prior_mixture"][position] = mixture
        replay.extra["prior_given"][position] = counts > 0

    def restored(self, replay: ReplayBuffer) -> None:
        self.prepared = replay.written

    def batch(self, replay, serial, history, gamma, samples, generator):
        out = super().batch(replay, serial, history, gamma, samples, generator)
        position = replay.position(serial)
        device = next(self.prior.parameters()).device
        params = torch.from_numpy(replay.extra["prior_mixture"][position]).to(device)
        k, z = self.components, self.latent_dim
        logits, means, log_stds = params.split((k, k * z, k * z), -1)
        mixture = TanhGaussianMixture(logits, means.reshape(-1, k, z),
                                      log_stds.reshape(-1, k, z))
        out["prior_latent"] = mixture.sample(1.0, generator)
        given = torch.from_numpy(replay.extra["prior_given"][position]).to(device)
        out["prior_weight"] = given.float() * self.weight(samples)
        return out


class Options(Plain):
    """See the module docstring."""

    settings = frozenset({"context", "option_length", "prior_temperature"})

    @classmethod
    def from_config(cls, config, prior, envs):
        return cls(envs, config.latent_dim, prior, config.option_length, config.context,
                   config.prior_temperature)

    @classmethod
    def critic_extra_of(cls, config) -> int:
        return config.option_length + 1  # one-hot steps into the option, and its length

    def __init__(self, envs: int, latent_dim: int, prior: LatentPrior, length: int,
                 context: int = 1, temperature: float = 0.0):
        super().__init__(envs, latent_dim, prior.config.seq_len)
        if not 1 <= length <= prior.config.seq_len:
            raise UsageError(f"the option length must be in [1, {prior.config.seq_len}]")
        if not 1 <= context <= prior.config.seq_len:
            raise UsageError(f"options' context must be in [1, {prior.config.seq_len}]")
        self.prior, self.length, self.context_length = prior, length, context
        self.option_length = length
        self.temperature, self.seq_len = temperature, prior.config.seq_len
        self.critic_extra = self.critic_extra_of(self)  # reads self.option_length
        self.plan = np.zeros((envs, length, latent_dim), np.float32)
        self.step = np.zeros(envs, np.int64)  # steps into each environment's option

    def option_encoding(self, steps: np.ndarray) -> np.ndarray:
        """(N, k + 1) critic inputs of steps i (N,) into an option: one-hot i, k / seq_len."""
        out = np.zeros((len(steps), self.length + 1), np.float32)
        out[np.arange(len(steps)), steps] = 1.0
        out[:, -1] = self.length / self.seq_len
        return out

    def reset(self, envs: np.ndarray) -> None:
        super().reset(envs)
        self.step[envs] = 0

    def act(self, propose, samples, rng, generator, warmup=False):
        everyone = np.arange(self.envs)
        deciding = everyone[self.step == 0]
        if len(deciding):
            decisions = propose(deciding)
            self.plan[deciding, 0] = decisions
            if self.length > 1:  # continued from the history ending with the decision
                for members, context in self.history.contexts(deciding, self.context_length,
                                                              then=decisions):
                    self.plan[deciding[members], 1:] = self._generate(context, self.length - 1,
                                                                      generator)
        steps = self.step.copy()
        executed = self.plan[everyone, steps]
        self.history.push(executed)
        self.step = (self.step + 1) % self.length
        return Acted(executed, self.plan[:, 0].copy(), steps)

    def batch(self, replay, serial, history, gamma, samples, generator):
        steps = replay.option_step[replay.position(serial)].astype(np.int64)
        reward, discount, reached, _ = replay.forward(serial, self.length - steps, gamma)
        out = _base_batch(replay, serial, history, reward, discount, reached)
        out["critic_input"] = torch.from_numpy(self.option_encoding(steps))
        out["decision_input"] = torch.from_numpy(self.option_encoding(np.zeros_like(steps)))
        return out

    def accept(self, replay):
        def complete(serial: np.ndarray) -> np.ndarray:
            steps = replay.option_step[replay.position(serial)].astype(np.int64)
            return replay.forward(serial, self.length - steps, 1.0)[3]
        return complete


INTEGRATION_CLASSES: dict[str, type[Plain]] = {
    "none": Plain, "explore": Explore, "regularize": Regularize, "options": Options}
"""``--integration`` name -> its class: a new integration is a class and a line here."""
INTEGRATIONS = tuple(INTEGRATION_CLASSES)
