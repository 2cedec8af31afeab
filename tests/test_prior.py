"""The mixture prior: densities against torch.distributions, the entropy term, causality,
sampling and the Gaussian baselines."""

from __future__ import annotations

import math

import pytest
import torch
from torch import distributions as D

from mocapkit.models.prior import (
    KVCache,
    LatentPrior,
    PriorConfig,
    TanhGaussianMixture,
    fit_gaussian,
    gaussian_baseline_nll_per_dim,
    offline_prior_config,
)


def random_mixture(batch=(5,), k=8, dim=6, seed=0, dtype=torch.float64):
    g = torch.Generator().manual_seed(seed)
    return TanhGaussianMixture(torch.randn(batch + (k,), generator=g, dtype=dtype),
                               torch.randn(batch + (k, dim), generator=g, dtype=dtype),
                               0.5 * torch.randn(batch + (k, dim), generator=g, dtype=dtype))


def torch_reference(mixture: TanhGaussianMixture) -> D.Distribution:
    components = D.Independent(D.Normal(mixture.means, mixture.log_stds.exp()), 1)
    base = D.MixtureSameFamily(D.Categorical(logits=mixture.logits), components)
    return D.TransformedDistribution(base, [D.TanhTransform()])


def test_log_prob_matches_torch_distributions():
    mixture = random_mixture()
    reference = torch_reference(mixture)
    u = torch.randn(5, 6, dtype=torch.float64) * 1.5
    y = torch.tanh(u)
    torch.testing.assert_close(mixture.log_prob(y), reference.log_prob(y))
    torch.testing.assert_close(mixture.log_prob_pre_tanh(u), reference.log_prob(y))
    # pre-tanh evaluation stays finite where tanh(u) rounds to 1
    saturated = torch.full((5, 6), 30.0, dtype=torch.float64)
    assert torch.isfinite(mixture.log_prob_pre_tanh(saturated)).all()


def test_entropy_estimate_is_unbiased():
    mixture = random_mixture(batch=(3,), k=4, dim=3, seed=1)
    reference = torch_reference(mixture)
    torch.manual_seed(0)
    samples = reference.sample((100_000,))
    monte_carlo = -reference.log_prob(samples).mean(0)
    estimates = torch.stack([mixture.entropy_estimate() for _ in range(4000)]).mean(0)
    torch.testing.assert_close(estimates, monte_carlo, atol=0.05, rtol=0)


def test_entropy_term_gradient_increases_entropy():
    """A gradient step on the prior's loss term -entropy_weight * H raises the entropy."""
    base = random_mixture(batch=(2,), k=4, dim=3, seed=2)
    params = [p.clone().requires_grad_() for p in (base.logits, base.means, base.log_stds)]

    def entropy(ps, samples=4000):
        torch.manual_seed(1)
        m = TanhGaussianMixture(*ps)
        return torch.stack([m.entropy_estimate() for _ in range(samples)]).mean()

    torch.manual_seed(0)
    regulariser = -0.2 * TanhGaussianMixture(*params).entropy_estimate().mean()
    regulariser.backward()
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in params)
    with torch.no_grad():
        before = entropy(params)
        stepped = [p - 0.5 * p.grad for p in params]
        after = entropy(stepped)
    assert after > before + 0.01


def test_prior_loss_combines_nll_and_entropy_with_the_right_sign():
    torch.manual_seed(0)
    config = PriorConfig(latent_dim=4, d_model=32, num_layers=1, num_components=3, seq_len=8,
                         entropy_weight=0.2)
    prior = LatentPrior(config)
    batch = {"mean": torch.randn(2, 9, 4), "std": torch.full((2, 9, 4), 0.1)}
    out = prior.loss(batch)
    torch.testing.assert_close(out["loss"], out["nll"] - 0.2 * out["entropy"])
    # without context noise the NLL is the evaluation NLL per dim
    batch["std"] = torch.zeros(2, 9, 4)
    torch.testing.assert_close(prior.loss(batch)["nll"], prior.nll_per_dim(batch["mean"]).mean())


def test_prior_is_causal():
    torch.manual_seed(0)
    prior = LatentPrior(PriorConfig(latent_dim=4, d_model=32, num_layers=2, num_components=3,
                                    seq_len=10)).eval()
    context = torch.tanh(torch.randn(1, 10, 4))
    changed = context.clone()
    changed[:, 6:] = 0.9
    a, b = prior(context), prior(changed)
    torch.testing.assert_close(a.means[:, :6], b.means[:, :6])
    torch.testing.assert_close(a.logits[:, :6], b.logits[:, :6])
    assert not torch.allclose(a.means[:, 6:], b.means[:, 6:])


def test_masked_frames_are_excluded_from_the_loss():
    torch.manual_seed(0)
    prior = LatentPrior(PriorConfig(latent_dim=4, d_model=32, num_layers=1, num_components=2,
                                    seq_len=8))
    mean = torch.randn(2, 9, 4)
    mask = torch.ones(2, 9, dtype=torch.bool)
    mask[1, 5:] = False
    altered = mean.clone()
    altered[1, 5:] = 3.0  # padding after the valid frames: no target or context of a valid one
    batch = {"std": torch.zeros(2, 9, 4), "mask": mask}
    torch.testing.assert_close(prior.loss({**batch, "mean": mean})["nll"],
                               prior.loss({**batch, "mean": altered})["nll"])


def test_paper_and_offline_configs():
    prior = LatentPrior()
    assert (prior.config.d_model, prior.config.num_layers, prior.config.num_heads,
            prior.config.num_components, prior.config.seq_len) == (256, 4, 1, 8, 64)
    assert prior.config.entropy_weight == 0.2
    offline = offline_prior_config(latent_dim=8)
    assert (offline.num_layers, offline.num_components, offline.entropy_weight) == (2, 4, 0.01)
    mixture = LatentPrior(offline)(torch.zeros(3, 64, 8))
    assert mixture.means.shape == (3, 64, 4, 8)


def test_generate_shapes_range_and_reproducibility():
    torch.manual_seed(0)
    prior = LatentPrior(PriorConfig(latent_dim=4, d_model=32, num_layers=1, num_components=3,
                                    seq_len=8)).eval()
    context = torch.tanh(torch.randn(2, 5, 4))
    a = prior.generate(context, 12, temperature=1.0, generator=torch.Generator().manual_seed(3))
    b = prior.generate(context, 12, temperature=1.0, generator=torch.Generator().manual_seed(3))
    assert a.shape == (2, 12, 4) and (a.abs() < 1).all()
    torch.testing.assert_close(a, b)
    cold = prior.generate(context, 3, temperature=0.0)
    torch.testing.assert_close(cold, prior.generate(context, 3, temperature=0.0))
    mixture = prior(context)
    best = mixture.logits[:, -1].argmax(-1)
    first = torch.tanh(mixture.means[torch.arange(2), -1, best])
    torch.testing.assert_close(cold[:, 0], first)


def test_baselines_are_tanh_transformed_gaussians():
    u = torch.randn(50, 6, dtype=torch.float64)
    y = torch.tanh(u)
    standard = D.TransformedDistribution(D.Independent(D.Normal(torch.zeros(6, dtype=torch.float64),
                                                                1.0), 1), [D.TanhTransform()])
    torch.testing.assert_close(gaussian_baseline_nll_per_dim(u), -standard.log_prob(y) / 6)
    mean, std = fit_gaussian(u * 0.3 + 0.1)
    torch.testing.assert_close(mean, (u * 0.3 + 0.1).mean(0))
    fitted = D.TransformedDistribution(D.Independent(D.Normal(mean, std), 1), [D.TanhTransform()])
    torch.testing.assert_close(gaussian_baseline_nll_per_dim(u, mean, std),
                               -fitted.log_prob(y) / 6)
    assert math.isclose(gaussian_baseline_nll_per_dim(torch.zeros(1, 1)).item(),
                        0.5 * math.log(2 * math.pi), abs_tol=1e-6)


def _random_prior(seq_len: int = 8, heads: int = 2) -> LatentPrior:
    torch.manual_seed(0)
    prior = LatentPrior(PriorConfig(latent_dim=4, d_model=32, num_layers=2, num_heads=heads,
                                    num_components=3, seq_len=seq_len)).eval()
    with torch.no_grad():  # positions far from zero, so a shifted position would show
        prior.position.normal_(0.0, 1.0)
    return prior


def test_cached_steps_give_the_mixtures_of_the_whole_context():
    prior = _random_prior()
    frames = torch.tanh(torch.randn(3, 8, 4))
    whole = prior(frames)
    cache = KVCache([], [])
    first = prior.extend(frames[:, :3], cache)
    parts = [first] + [prior.extend(frames[:, t:t + 1], cache) for t in range(3, 8)]
    assert cache.length == 8
    logits = torch.cat([part.logits for part in parts], dim=1)
    means = torch.cat([part.means for part in parts], dim=1)
    torch.testing.assert_close(logits, whole.logits, atol=1e-6, rtol=1e-5)
    torch.testing.assert_close(means, whole.means, atol=1e-6, rtol=1e-5)
    with pytest.raises(ValueError, match="exceeds seq_len"):
        prior.extend(frames[:, :1], cache)  # a ninth position does not exist


def test_generate_with_the_cache_samples_what_recomputing_samples_also_when_the_window_slides():
    prior = _random_prior(seq_len=8)
    context = torch.tanh(torch.randn(5, 2, 4))
    # 2 context + 14 generated frames: the window of 8 fills, then slides for 8 steps
    cached = prior.generate(context, 14, 1.0, torch.Generator().manual_seed(4), std_scale=2.0,
                            cache=True)
    recomputed = prior.generate(context, 14, 1.0, torch.Generator().manual_seed(4),
                                std_scale=2.0)
    torch.testing.assert_close(cached, recomputed, atol=1e-5, rtol=1e-5)
    assert not torch.equal(cached, prior.generate(context, 14, 1.0,
                                                  torch.Generator().manual_seed(5)))


def test_std_scale_replaces_the_temperature_on_the_stds_only():
    logits = torch.tensor([[0.0, 3.0]])
    means = torch.tensor([[[0.6], [-0.6]]])
    mixture = TanhGaussianMixture(logits, means, torch.log(torch.full((1, 2, 1), 0.1)))
    draws = torch.stack([mixture.sample(9.0, torch.Generator().manual_seed(s), std_scale=3.0)
                         for s in range(2000)]).squeeze()
    pre = torch.atanh(draws)
    # logits / 9: the first component drawn 42 % of the time (not 5 %); stds 0.1 x 3 (not 9)
    assert 0.37 < (pre > 0).float().mean() < 0.47
    assert 0.26 < pre[pre > 0].std() < 0.34
