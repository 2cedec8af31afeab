"""Soft actor-critic (Haarnoja et al. 2018) over latents: the high-level policy pi_hi(z | s).

The actor maps an observation to a diagonal Gaussian over pre-tanh u (mean, log-std clamped to
[-5, 2]); the latent is z = tanh(u) in (-1, 1)^Z, the range of the encoder and the prior (for a
plain gymnasium task, z is the action scaled to its box). Twin critics Q_1, Q_2(s, z, x) see
extra inputs x where an integration has them (options: the step in the option and its length).
All networks are the project's D2RL MLP (`mocapkit.models.mlp.D2RLMLP`, ReLU, no LayerNorm);
observations are standardised inside the learner with a fixed shift and scale that the task
gives (buffers of the state dict). Target critics are Polyak averages (``polyak`` 0.995); the
temperature alpha = exp(log_alpha) starts at 1 and is tuned towards the target entropy -Z.

One `SACLearner.update` on a batch (B rows; float32 tensors unless noted):

* ``observation`` (B, O), ``action`` (B, Z), ``reward`` (B,) (an n-step discounted sum for
  options), ``discount`` (B,) = gamma^n (0 where the episode terminated), ``next_observation``
  (B, O); optionally ``critic_input`` (B, X) (x of the stored step), ``decision_input`` (B, X)
  (x of a new decision, used for the bootstrap and the actor), ``prior_latent`` (B, Z) and
  ``prior_weight`` (B,) (regularize: weight delta where a prior sample exists, else 0);
* critic step: y = reward + discount * (min_j Q'_j(s', z', x_0) - alpha log pi(z' | s')),
  z' ~ pi(. | s'); loss = mean over the batch of sum_j (Q_j(s, z, x) - y)^2;
* actor step, through the just-updated critics (their weights frozen): mean of
  alpha log pi(z~ | s) - min_j Q_j(s, z~, x_0) + prior_weight * (-log pi(prior_latent | s)),
  z~ ~ pi(. | s) by reparameterisation; the last term is the Monte-Carlo forward KL to the
  prior without its normaliser (`mocapkit.highlevel.integrations.Regularize`);
* temperature step: -log_alpha * (log pi(z~ | s) + target entropy), mean over the batch;
* Polyak update of the target critics.

Random numbers come from the ``generator`` handed to `update` / `act`, so the caller decides
the streams (reproducible, resumable).
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass

import torch
from torch import Tensor, nn

from mocapkit.checks import Rule, above, at_least, between, check_fields, optional
from mocapkit.models.mlp import D2RLMLP
from mocapkit.models.prior import safe_atanh, tanh_gaussian_log_prob

LOG_STD_RANGE = (-5.0, 2.0)
FINITE = Rule(lambda v: isinstance(v, (int, float)) and math.isfinite(v), "a finite number")


@dataclass
class SACConfig:
    """SAC settings (the paper's high level, App. C.4 / C.6; hucc's values)."""

    hidden: int = 256
    layers: int = 4
    gamma: float = 0.99
    polyak: float = 0.995  # target <- polyak * target + (1 - polyak) * online, per update
    init_temperature: float = 1.0
    temperature_lr: float = 1e-4  # Adam learning rate of log_alpha (hucc)
    target_entropy: float | None = None  # None: -Z

    def __post_init__(self) -> None:
        check_fields(self, hidden=at_least(1), layers=at_least(1),
                     gamma=between(0.0, 1.0), polyak=between(0.0, 1.0),
                     init_temperature=above(0.0), temperature_lr=above(0.0),
                     target_entropy=optional(FINITE))


class TanhGaussian:
    """A diagonal Gaussian over pre-tanh u (``mean``, ``log_std`` (..., Z)) pushed through
    tanh."""

    def __init__(self, mean: Tensor, log_std: Tensor):
        self.mean, self.log_std = mean, log_std

    def rsample(self, generator: torch.Generator | None = None) -> tuple[Tensor, Tensor]:
        """(z (..., Z) in (-1, 1), log pi(z) (...,)) by reparameterisation."""
        noise = torch.randn(self.mean.shape, generator=generator, dtype=self.mean.dtype,
                            device=self.mean.device)
        u = self.mean + self.log_std.exp() * noise
        return torch.tanh(u), self.log_prob_pre_tanh(u)

    def log_prob_pre_tanh(self, u: Tensor) -> Tensor:
        """(...,) log-density of z = tanh(u), tanh Jacobian included."""
        return tanh_gaussian_log_prob(u, self.mean, self.log_std.exp()).sum(-1)

    def log_prob(self, z: Tensor) -> Tensor:
        """(...,) log-density of latents (..., Z) in (-1, 1) (clamped before atanh)."""
        return self.log_prob_pre_tanh(safe_atanh(z))

    def mode(self) -> Tensor:
        """tanh(mean): the deterministic latent (evaluation)."""
        return torch.tanh(self.mean)


class Standardize(nn.Module):
    """(x - shift) / scale with fixed (O,) buffers."""

    def __init__(self, size: int):
        super().__init__()
        self.register_buffer("shift", torch.zeros(size))
        self.register_buffer("scale", torch.ones(size))

    def set(self, shift, scale) -> None:
        self.shift.copy_(torch.as_tensor(shift, dtype=torch.float32))
        self.scale.copy_(torch.as_tensor(scale, dtype=torch.float32))

    def forward(self, x: Tensor) -> Tensor:
        return (x - self.shift) / self.scale


class Actor(nn.Module):
    def __init__(self, observation_dim: int, latent_dim: int, hidden: int, layers: int):
        super().__init__()
        self.net = D2RLMLP(observation_dim, hidden, layers, 2 * latent_dim, activation="relu",
                           input_norm=False)

    def forward(self, observation: Tensor) -> TanhGaussian:
        mean, log_std = self.net(observation).chunk(2, -1)
        return TanhGaussian(mean, log_std.clamp(*LOG_STD_RANGE))


class TwinCritic(nn.Module):
    """Q_1, Q_2(s, z, x): two D2RL MLPs; ``forward`` -> (2, B)."""

    def __init__(self, input_dim: int, hidden: int, layers: int):
        super().__init__()
        self.q1 = D2RLMLP(input_dim, hidden, layers, 1, activation="relu", input_norm=False)
        self.q2 = D2RLMLP(input_dim, hidden, layers, 1, activation="relu", input_norm=False)

    def forward(self, inputs: Tensor) -> Tensor:
        return torch.stack([self.q1(inputs)[..., 0], self.q2(inputs)[..., 0]])


class SACLearner(nn.Module):
    """Actor, twin critics, target critics, the temperature and their Adam optimisers (see the
    module docstring). ``observation_dim`` O: the flattened policy input; ``critic_extra`` X:
    extra critic inputs."""

    def __init__(self, observation_dim: int, latent_dim: int, config: SACConfig, lr: float,
                 critic_extra: int = 0):
        super().__init__()
        self.config, self.latent_dim, self.critic_extra = config, latent_dim, critic_extra
        self.target_entropy = (-float(latent_dim) if config.target_entropy is None
                               else float(config.target_entropy))
        self.standardize = Standardize(observation_dim)
        self.actor = Actor(observation_dim, latent_dim, config.hidden, config.layers)
        self.critic = TwinCritic(observation_dim + latent_dim + critic_extra, config.hidden,
                                 config.layers)
        self.target_critic = copy.deepcopy(self.critic).requires_grad_(False)
        self.log_alpha = nn.Parameter(torch.tensor(math.log(config.init_temperature)))
        self.optimizers = {
            "actor": torch.optim.Adam(self.actor.parameters(), lr=lr),
            "critic": torch.optim.Adam(self.critic.parameters(), lr=lr),
            "temperature": torch.optim.Adam([self.log_alpha], lr=config.temperature_lr),
        }

    # -- acting ---------------------------------------------------------------------------------
    def policy(self, observation: Tensor) -> TanhGaussian:
        """pi_hi(. | s) for raw (B, O) observations."""
        return self.actor(self.standardize(observation))

    @torch.inference_mode()
    def act(self, observation: Tensor, deterministic: bool = False,
            generator: torch.Generator | None = None) -> Tensor:
        """(B, Z) latents for raw (B, O) observations: samples, or tanh(mean)."""
        distribution = self.policy(observation)
        if deterministic:
            return distribution.mode()
        noise = torch.randn(distribution.mean.shape, generator=generator,
                            device=distribution.mean.device)
        return torch.tanh(distribution.mean + distribution.log_std.exp() * noise)

    # -- learning -------------------------------------------------------------------------------
    def _q(self, critic: TwinCritic, observation: Tensor, latent: Tensor,
           extra: Tensor | None) -> Tensor:
        parts = [observation, latent] + ([extra] if extra is not None else [])
        return critic(torch.cat(parts, -1))

    @torch.no_grad()
    def critic_target(self, batch: dict[str, Tensor], generator: torch.Generator | None = None
                      ) -> Tensor:
        """(B,) y = reward + discount * (min_j Q'_j(s', z', x_0) - alpha log pi(z' | s')),
        z' ~ pi(. | s') drawn from ``generator``."""
        next_observation = self.standardize(batch["next_observation"])
        next_latent, next_log_prob = self.actor(next_observation).rsample(generator)
        next_q = self._q(self.target_critic, next_observation, next_latent,
                         batch.get("decision_input")).min(0).values
        value = next_q - self.log_alpha.exp() * next_log_prob
        return batch["reward"] + batch["discount"] * value

    def update(self, batch: dict[str, Tensor], generator: torch.Generator | None = None
               ) -> dict[str, Tensor]:
        """One critic, actor and temperature step and the Polyak update on ``batch`` (see the
        module docstring); returns the detached loss terms."""
        observation = self.standardize(batch["observation"])
        decision = batch.get("decision_input")
        alpha = self.log_alpha.exp().detach()

        target = self.critic_target(batch, generator)
        q = self._q(self.critic, observation, batch["action"], batch.get("critic_input"))
        critic_loss = (q - target).square().sum(0).mean()
        self._step("critic", critic_loss)

        distribution = self.actor(observation)
        latent, log_prob = distribution.rsample(generator)
        self._critic_grads(False)
        try:
            q_pi = self._q(self.critic, observation, latent, decision).min(0).values
        finally:
            self._critic_grads(True)
        actor_loss = (alpha * log_prob - q_pi).mean()
        terms = {}
        if "prior_latent" in batch:
            cross_entropy = -distribution.log_prob(batch["prior_latent"])
            weight = batch["prior_weight"]
            prior_term = (weight * cross_entropy).mean()
            actor_loss = actor_loss + prior_term
            used = weight > 0
            terms["prior_cross_entropy"] = (cross_entropy[used].mean() if used.any()
                                            else torch.zeros(()))
        self._step("actor", actor_loss)

        temperature_loss = -(self.log_alpha * (log_prob.detach() + self.target_entropy)).mean()
        self._step("temperature", temperature_loss)
        self.update_targets()
        terms.update(critic_loss=critic_loss, actor_loss=actor_loss, alpha=alpha,
                     entropy=-log_prob.mean(), q_mean=q.mean(), target_mean=target.mean())
        return {name: value.detach() for name, value in terms.items()}

    def _critic_grads(self, enabled: bool) -> None:
        for parameter in self.optimizers["critic"].param_groups[0]["params"]:
            parameter.requires_grad_(enabled)

    def _step(self, name: str, loss: Tensor) -> None:
        optimizer = self.optimizers[name]
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()

    @torch.no_grad()
    def update_targets(self) -> None:
        """target <- polyak * target + (1 - polyak) * online."""
        torch._foreach_lerp_(list(self.target_critic.parameters()),
                             list(self.critic.parameters()), 1.0 - self.config.polyak)

    # -- checkpoints ----------------------------------------------------------------------------
    def optimizer_state_dict(self) -> dict[str, dict]:
        return {name: optimizer.state_dict() for name, optimizer in self.optimizers.items()}

    def load_optimizer_state_dict(self, state: dict[str, dict]) -> None:
        for name, optimizer in self.optimizers.items():
            optimizer.load_state_dict(state[name])
