"""V-MPO (Song et al. 2019): on-policy MPO with a learned state-value function, for a diagonal
Gaussian policy and one value head per reward term.

One update on a batch of unrolls (T steps x N trajectories, acted by the *target* policy):

* value targets G_t per reward term: bootstrapped returns over the unroll,
  G_t = r_t + gamma * (0 if terminated_t; V(final observation_t) if truncated_t; G_{t+1}
  otherwise), G_T = V(s_T) (`bootstrapped_returns`); value loss 0.5 * sum over terms of
  (G - V)^2, mean over samples;
* advantages A = sum over terms of (G - V(s)) (no gradient); the samples with the top
  ``top_fraction`` of advantages get weights psi = softmax(A / eta) among themselves, zero
  elsewhere (`advantage_weights`);
* policy loss -sum psi log pi(a | s), decoupled as in MPO: log N(a; mu_theta, sigma_old) +
  log N(a; mu_old, sigma_theta), so that mean and std are constrained separately;
* temperature dual loss eta * epsilon_eta + eta * log mean_top exp(A / eta) (`temperature_loss`);
* KL(pi_old || pi_theta) decoupled into a mean part (with sigma_old) and a std part (with
  mu_old) (`decoupled_gaussian_kl`), each averaged over all samples, with Lagrange multipliers
  alpha_mu, alpha_sigma and dual losses alpha * (epsilon - sg[KL]) + sg[alpha] * KL
  (`alpha_loss`): alpha grows while the KL exceeds its bound and shrinks otherwise.

eta, alpha_mu and alpha_sigma are softplus(raw) + 1e-8 (`Duals`): positive whatever the
optimiser does; their raw parameters may learn at ``dual_lr_scale`` times the learning rate.
The target policy (pi_old, which acts) is a frozen copy of the online policy, refreshed every
``target_update_period`` updates (`VMPOLearner.sync_target`). `update` is one whole update, in
the order it happens.
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass
from typing import Callable

import torch
from torch import Tensor, nn
from torch.nn import functional as F

from mocapkit.checks import above, at_least, between, check_fields
from mocapkit.models.losses import gaussian_log_prob, inverse_softplus

DUAL_FLOOR = 1e-8


@dataclass
class VMPOConfig:
    """V-MPO settings (paper: gamma 0.95, unroll 32)."""

    gamma: float = 0.95
    unroll: int = 32  # environment steps per trajectory per update
    top_fraction: float = 0.5  # share of the batch with the highest advantages that is fitted
    epsilon_eta: float = 0.1  # bound on KL(psi || uniform over the top samples)
    epsilon_alpha_mu: float = 0.01  # bound on the mean part of KL(pi_old || pi)
    epsilon_alpha_sigma: float = 1e-4  # bound on the std part of KL(pi_old || pi)
    init_eta: float = 1.0
    init_alpha_mu: float = 0.1
    init_alpha_sigma: float = 0.1
    dual_lr_scale: float = 100.0  # learning rate of the duals' raw parameters / lr
    target_update_period: int = 100  # updates between copies of the online to the target policy
    init_std: float = 0.3  # initial action standard deviation
    min_std: float = 1e-3
    latent_kl_weight: float = 5e-4  # comic policy: weight of KL(q(z | refs) || N(0, 1))

    def __post_init__(self) -> None:
        check_fields(self, gamma=between(0.0, 1.0, low_open=True), unroll=at_least(1),
                     top_fraction=between(0.0, 1.0, low_open=True), epsilon_eta=above(0.0),
                     epsilon_alpha_mu=above(0.0), epsilon_alpha_sigma=above(0.0),
                     init_eta=above(0.0), init_alpha_mu=above(0.0), init_alpha_sigma=above(0.0),
                     dual_lr_scale=above(0.0), target_update_period=at_least(1),
                     min_std=above(0.0), init_std=above(self.min_std),
                     latent_kl_weight=at_least(0.0))


# -- the pieces, as functions ----------------------------------------------------------------------
def top_fraction_mask(advantages: Tensor, fraction: float) -> Tensor:
    """(n,) bool: the ceil(fraction * n) largest advantages (n,) (at least one)."""
    count = max(1, math.ceil(fraction * advantages.numel()))
    mask = torch.zeros_like(advantages, dtype=torch.bool)
    mask[torch.topk(advantages, count, sorted=False).indices] = True
    return mask


def advantage_weights(advantages: Tensor, temperature: Tensor, fraction: float
                      ) -> tuple[Tensor, Tensor]:
    """(weights (n,), mask (n,)): softmax(A / eta) over the `top_fraction_mask` samples (sum 1),
    zero elsewhere. No gradient flows into the weights."""
    advantages, temperature = advantages.detach(), temperature.detach()
    mask = top_fraction_mask(advantages, fraction)
    logits = torch.where(mask, advantages / temperature, torch.full_like(advantages, -math.inf))
    return torch.softmax(logits, dim=0), mask


def temperature_loss(top_advantages: Tensor, temperature: Tensor, epsilon: float) -> Tensor:
    """eta * epsilon + eta * log mean exp(A / eta) over the selected advantages (m,) (no
    gradient into A). Its gradient in eta is epsilon - KL(psi || uniform): eta grows when the
    weights are more peaked than the bound allows and shrinks otherwise."""
    top_advantages = top_advantages.detach()
    log_mean_exp = (torch.logsumexp(top_advantages / temperature, dim=0)
                    - math.log(top_advantages.numel()))
    return temperature * epsilon + temperature * log_mean_exp


def decoupled_gaussian_kl(mean_old: Tensor, std_old: Tensor, mean: Tensor, std: Tensor
                          ) -> tuple[Tensor, Tensor]:
    """KL(pi_old || pi) of diagonal Gaussians (..., A) split MPO-style, summed over A:
    (KL(N(mu_old, s_old) || N(mu, s_old)), KL(N(mu_old, s_old) || N(mu_old, s))), each (...,)."""
    kl_mean = 0.5 * ((mean - mean_old) / std_old).square().sum(-1)
    kl_std = (torch.log(std / std_old) + std_old.square() / (2.0 * std.square()) - 0.5).sum(-1)
    return kl_mean, kl_std


def alpha_loss(alpha: Tensor, kl: Tensor, epsilon: float) -> Tensor:
    """alpha * (epsilon - sg[KL]) + sg[alpha] * KL for a KL averaged over samples (scalar):
    the first term trains alpha (up while KL > epsilon), the second penalises the KL."""
    return alpha * (epsilon - kl.detach()) + alpha.detach() * kl


def bootstrapped_returns(rewards: Tensor, values: Tensor, terminated: Tensor, truncated: Tensor,
                         final_values: Tensor, gamma: float) -> Tensor:
    """Value targets (T, N, K) of an unroll.

    rewards (T, N, K); values (T + 1, N, K) with values[T] the bootstrap V(s_T); terminated,
    truncated (T, N) bool (exclusive: a step is one, the other or neither); final_values
    (T, N, K): V(final observation) where truncated (ignored elsewhere). An episode that ends
    inside the unroll does not see the next episode's rewards."""
    keep = (~terminated).to(rewards.dtype)[..., None]
    returns = torch.empty_like(rewards)
    running = values[-1]
    for t in range(rewards.shape[0] - 1, -1, -1):
        following = torch.where(truncated[t, :, None], final_values[t], running)
        running = rewards[t] + gamma * keep[t] * following
        returns[t] = running
    return returns


# -- the learner -------------------------------------------------------------------------------
class Duals(nn.Module):
    """The temperature eta and the KL multipliers alpha_mu, alpha_sigma: softplus(raw) + 1e-8."""

    def __init__(self, eta: float, alpha_mu: float, alpha_sigma: float):
        super().__init__()
        self.raw = nn.Parameter(torch.tensor(
            [inverse_softplus(eta), inverse_softplus(alpha_mu), inverse_softplus(alpha_sigma)]))

    def forward(self) -> tuple[Tensor, Tensor, Tensor]:
        eta, alpha_mu, alpha_sigma = F.softplus(self.raw) + DUAL_FLOOR
        return eta, alpha_mu, alpha_sigma


class VMPOLearner(nn.Module):
    """Online policy and value networks, the duals and the frozen target policy; ``loss(batch)``
    is one V-MPO update's loss (`update` minimizes it through the shared training loop).

    ``batch`` (tensors; T = unroll, N = trajectories, D = observation vector, A = 56):
      observations (T + 1, N, D); actions (T, N, A) as sampled (before clipping to [-1, 1]);
      target_mean, target_std (T, N, A): the target policy that acted; latent_noise (T, N, d)
      (`ComicPolicy` only); reward_terms (T, N, K); terminated, truncated (T, N) bool;
      final_observations (M, D) and final_index (M,) (flat t * N + n) of the truncated steps.
    """

    def __init__(self, policy: nn.Module, value: nn.Module, config: VMPOConfig):
        super().__init__()
        self.config = config
        self.policy = policy
        self.value = value
        self.duals = Duals(config.init_eta, config.init_alpha_mu, config.init_alpha_sigma)
        self.target_policy = copy.deepcopy(policy).requires_grad_(False)

    @torch.no_grad()
    def sync_target(self) -> None:
        """Copy the online policy's parameters into the target policy."""
        for target, online in zip(self.target_policy.parameters(), self.policy.parameters()):
            target.copy_(online)

    def optimizer_groups(self) -> list[dict]:
        """Adam parameter groups: networks at the learning rate, duals at ``dual_lr_scale``x."""
        networks = list(self.policy.parameters()) + list(self.value.parameters())
        return [{"params": networks},
                {"params": list(self.duals.parameters()), "lr_scale": self.config.dual_lr_scale}]

    def advantages(self, batch: dict[str, Tensor]) -> tuple[Tensor, Tensor]:
        """(value errors G - V(s) (T, N, K) with gradient into V, advantages (T N,) = their sum
        over reward terms, detached), G the `bootstrapped_returns`."""
        values = self.value(batch["observations"])  # (T + 1, N, K)
        with torch.no_grad():
            final_values = torch.zeros_like(values[:-1]).flatten(0, 1)
            if len(batch["final_index"]):
                final_values[batch["final_index"]] = self.value(batch["final_observations"])
            returns = bootstrapped_returns(batch["reward_terms"], values.detach(),
                                           batch["terminated"], batch["truncated"],
                                           final_values.view_as(values[:-1]),
                                           self.config.gamma)
        value_error = returns - values[:-1]
        return value_error, value_error.detach().sum(-1).flatten()

    def loss(self, batch: dict[str, Tensor]) -> dict[str, Tensor]:
        """advantages -> policy and value losses -> dual (temperature and KL) losses."""
        config = self.config
        value_error, advantages = self.advantages(batch)
        value_loss = 0.5 * value_error.square().sum(-1).mean()
        eta, alpha_mu, alpha_sigma = self.duals()
        out = self.policy(batch["observations"][:-1], batch.get("latent_noise"))
        mean, std = out.mean.flatten(0, 1), out.std.flatten(0, 1)
        old_mean = batch["target_mean"].flatten(0, 1)
        old_std = batch["target_std"].flatten(0, 1)
        actions = batch["actions"].flatten(0, 1)
        weights, top = advantage_weights(advantages, eta, config.top_fraction)
        log_likelihood = (gaussian_log_prob(actions, mean, old_std)
                          + gaussian_log_prob(actions, old_mean, std))
        policy_loss = -(weights * log_likelihood).sum()

        eta_loss = temperature_loss(advantages[top], eta, config.epsilon_eta)
        kl_mean, kl_std = decoupled_gaussian_kl(old_mean, old_std, mean, std)
        kl_mean, kl_std = kl_mean.mean(), kl_std.mean()
        kl_loss = (alpha_loss(alpha_mu, kl_mean, config.epsilon_alpha_mu)
                   + alpha_loss(alpha_sigma, kl_std, config.epsilon_alpha_sigma))

        loss = policy_loss + eta_loss + kl_loss + value_loss
        terms = {"policy_loss": policy_loss, "temperature_loss": eta_loss, "kl_loss": kl_loss,
                 "value_loss": value_loss, "eta": eta, "alpha_mu": alpha_mu,
                 "alpha_sigma": alpha_sigma, "kl_mean": kl_mean, "kl_std": kl_std,
                 "action_std": std.mean(), "advantage_std": advantages.std(),
                 "reward_per_step": batch["reward_terms"].sum(-1).mean()}
        terms = {name: value.detach() for name, value in terms.items()}
        if out.latent_kl is not None:
            latent_kl = out.latent_kl.mean()
            loss = loss + config.latent_kl_weight * latent_kl
            terms["latent_kl"] = latent_kl.detach()
        terms["loss"] = loss
        return terms


Collect = Callable[[int], dict[str, Tensor]]
"""Update index -> one unroll batch acted by the target policy (`rollout.RolloutCollector`)."""
OptimizerStep = Callable[[dict[str, Tensor]], dict[str, Tensor]]
"""The training loop's step: batch -> the learner's loss terms, after backward and Adam."""


def update(learner: VMPOLearner, collect: Collect, optimizer_step: OptimizerStep, step: int
           ) -> dict[str, Tensor]:
    """V-MPO update number ``step``, in order: collect an unroll with the target policy;
    advantages, policy / value losses and dual losses (`VMPOLearner.loss`, inside the
    optimizer step so that DDP averages the gradients); the optimizer step; and every
    ``target_update_period`` updates the target-policy refresh that the next unrolls act
    with."""
    batch = collect(step)
    terms = optimizer_step(batch)
    if (step + 1) % learner.config.target_update_period == 0:
        learner.sync_target()
    return terms
