"""High-level SAC over latents (issue 16): the replay ring, the three prior integrations, the
tasks, exact resume, provenance and usage errors, `train highlevel` end to end on AntMaze and
Kitchen, and SAC learning Pendulum-v1 (slow). Real environments and real (tiny) BC and prior
runs made from random-policy Minari data."""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from scipy import stats

from mocapkit import provenance
from mocapkit.errors import UsageError
from mocapkit.highlevel.config import highlevel_config
from mocapkit.highlevel.integrations import (
    Explore,
    Options,
    Regularize,
    capped_poisson_lengths,
    linear_anneal,
)
from mocapkit.highlevel.replay import ReplayBuffer
from mocapkit.highlevel.sac import SACConfig, SACLearner
from mocapkit.highlevel.trainer import HighLevelData, fit_highlevel
from mocapkit.models.prior import LatentPrior, PriorConfig
from mocapkit.pipelines.highlevel import train_highlevel_runs, train_highlevel_stage
from mocapkit.runs import load_run
from mocapkit.train.run_dir import RunDir, load_checkpoint
from mocapkit.train.trainer import train

from cli_helpers import assert_picture, invoke, one_line, read_log
from conftest import REPO, collect_and_import

ANTMAZE = "AntMaze_Medium_Diverse_GR-v4"
KITCHEN = "FrankaKitchen-v1"
TINY_SAC = SACConfig(hidden=32, layers=2)


def tiny_prior(latent_dim: int = 3, seed: int = 0, seq_len: int = 64) -> LatentPrior:
    torch.manual_seed(seed)
    return LatentPrior(PriorConfig(latent_dim=latent_dim, d_model=16, num_layers=1,
                                   num_components=2, seq_len=seq_len)).eval()


def read_csv(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as handle:
        return list(csv.DictReader(handle))


# -- fixtures: tiny low levels and priors on random-policy data ----------------------------------
@pytest.fixture(scope="module")
def work(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("highlevel")


@pytest.fixture(scope="module")
def antmaze(minari_root, work):
    """(bc run, prior run) on 3 random AntMaze episodes of 30 steps."""
    data = collect_and_import(ANTMAZE, "hl/antmaze-random-v0", work / "antmaze", episodes=3,
                              max_steps=30, seed=7)
    invoke("train", "bc", "--data", data, "--out", work / "bc", "--steps", 30, "--batch-size",
           32, "--lr", 1e-3, "--device", "cpu")
    invoke("encode", "--model", work / "bc", "--data", data, "--out", work / "latents")
    invoke("train", "prior", "--latents", work / "latents", "--out", work / "prior", "--steps",
           3, "--batch-size", 4, "--device", "cpu")
    return work / "bc", work / "prior"


@pytest.fixture(scope="module")
def kitchen(minari_root, work):
    """(bc run, prior run) on 2 random Kitchen episodes of 12 steps."""
    data = collect_and_import(KITCHEN, "hl/kitchen-random-v0", work / "kitchen", episodes=2,
                              max_steps=12, seed=2)
    invoke("train", "bc", "--data", data, "--out", work / "kbc", "--steps", 4, "--batch-size",
           8, "--device", "cpu")
    invoke("encode", "--model", work / "kbc", "--data", data, "--out", work / "klatents",
           "--format", "h5")
    invoke("train", "prior", "--latents", work / "klatents", "--out", work / "kprior",
           "--steps", 2, "--batch-size", 2, "--device", "cpu")
    return work / "kbc", work / "kprior"


def small(task: str, integration: str = "none", **overrides):
    """A schedule that updates within a few hundred samples (tiny networks)."""
    settings = {"samples": 120, "warmup_samples": 30, "update_every": 10, "updates": 2,
                "batch_size": 16, "eval_every": 60, "eval_episodes": 2, "eval_envs": 2,
                "max_episode_steps": 25, "log_every": 20, "sac": TINY_SAC}
    return highlevel_config(task, "cpu", integration, **{**settings, **overrides})


# -- the replay ---------------------------------------------------------------------------------
def fill(replay: ReplayBuffer, episodes: list[int], latent_dim: int = 1, env: int = 0,
         first: int = 0, truncate_last: bool = True) -> list[int]:
    """Episodes of the given lengths in one environment: observation t = [first + t], reward
    = the observation's value, latent = -value; returns each row's value in write order."""
    values = []
    value = first
    for length in episodes:
        replay.start(np.array([env]), np.array([[value]], np.float32))
        values.append(value)
        for t in range(length):
            ended = t == length - 1
            value += 1
            replay.add(np.full((1, latent_dim), -(value - 1), np.float32),
                       np.array([value - 1], np.float32), np.array([False]),
                       np.array([ended and truncate_last]), np.array([[value]], np.float32))
            values.append(value)
        value += 100
    return values


def test_a_highlevel_config_has_only_its_own_settings_and_reads_old_runs_the_same():
    """The high level's config no longer carries the optimizer-step trainer's settings; a
    config.json written while it did (they are in it) still reads, and keys (pipeline stages,
    resume checks) as it did."""
    from mocapkit.highlevel.config import HighLevelTrainConfig
    from mocapkit.train.config import TrainConfig, config_from_dict, config_to_dict, key_dict

    config = highlevel_config("antmaze-medium", "cpu", "options", samples=200_000)
    names = {f.name for f in dataclasses.fields(config)}
    assert not names & {"steps", "warmup_steps", "checkpoint_every", "val_clips", "grad_clip"}
    assert not isinstance(config, TrainConfig)
    old = {**config_to_dict(config), "steps": config.planned_updates(), "warmup_steps": 0,
           "lr_schedule": "constant", "lr_final_fraction": 0.1, "grad_clip": None,
           "val_clips": None, "checkpoint_every": 1000, "num_workers": 0}
    assert config_from_dict(old, HighLevelTrainConfig) == config
    assert json.dumps(key_dict(config), sort_keys=True) == json.dumps(old, sort_keys=True)
    assert config.planned_updates() == (200_000 // 50 - 5_000 // 50) * 8


def test_replay_stores_each_observation_once_and_links_the_steps():
    replay = ReplayBuffer(capacity=100, observation_dim=1, latent_dim=1, envs=1)
    values = fill(replay, [3, 2])  # rows: 0 1 2 3(final) | 103 104 105(final)
    assert replay.written == len(values) == 7 and replay.transitions == 5
    np.testing.assert_array_equal(replay.observation[:7, 0], [0, 1, 2, 3, 103, 104, 105])
    np.testing.assert_array_equal(replay.final[:7], [0, 0, 0, 1, 0, 0, 1])
    serial = np.arange(7)
    np.testing.assert_array_equal(replay.valid(serial), [1, 1, 1, 0, 1, 1, 0])
    # next observation by index, stacks repeat an episode's first observation
    np.testing.assert_array_equal(replay.observations(replay.next[[0, 2, 5]])[:, 0], [1, 3, 105])
    np.testing.assert_array_equal(replay.observations(np.array([2, 4, 5]), history=3),
                                  [[0, 1, 2], [103, 103, 103], [103, 103, 104]])
    # n-step sums stop at an episode's end
    total, discount, reached, complete = replay.forward(np.array([0, 1, 4]),
                                                        np.array([2, 5, 5]), 0.5)
    np.testing.assert_allclose(total, [0 + 0.5 * 1, 1 + 0.5 * 2, 103 + 0.5 * 104])
    np.testing.assert_allclose(discount, [0.25, 0.25, 0.25])
    np.testing.assert_array_equal(replay.observation[reached, 0], [2, 3, 105])
    assert complete.all()
    # sampling only draws valid transitions, uniformly
    drawn = replay.sample(5000, np.random.default_rng(0))
    assert set(np.unique(drawn)) == {0, 1, 2, 4, 5}
    assert stats.chisquare(np.bincount(drawn)[[0, 1, 2, 4, 5]]).pvalue > 1e-3


def test_replay_ring_grows_wraps_and_round_trips(monkeypatch):
    from mocapkit.highlevel import replay as replay_module

    monkeypatch.setattr(replay_module, "INITIAL_ROWS", 4)
    replay = ReplayBuffer(capacity=10, observation_dim=1, latent_dim=1, envs=1)
    assert replay.allocated == 4
    fill(replay, [5])
    assert replay.allocated == 8  # doubled
    fill(replay, [6], first=1000)
    assert replay.allocated == 10 and replay.written == 13  # capped, wrapped
    assert not replay.present(np.array([2])).any() and replay.present(np.array([3])).all()
    # row 3 (observation 3) is present but its history is not: refused by the sampler
    drawn = replay.sample(2000, np.random.default_rng(1), history=3)
    assert 3 not in drawn and 4 not in drawn and 5 not in drawn  # 5 is final
    assert replay.transitions == 11 - 3  # 11 steps written, those of rows 0-2 overwritten
    copy = ReplayBuffer(capacity=10, observation_dim=1, latent_dim=1, envs=1)
    copy.load_state_dict(replay.state_dict())
    for name in ("observation", "latent", "reward", "prev", "next", "final"):
        np.testing.assert_array_equal(getattr(copy, name), getattr(replay, name), err_msg=name)
    assert (copy.written, copy.transitions) == (replay.written, replay.transitions)
    np.testing.assert_array_equal(copy.sample(50, np.random.default_rng(2)),
                                  replay.sample(50, np.random.default_rng(2)))


# -- explore --------------------------------------------------------------------------------------
def assert_capped_poisson(lengths: np.ndarray, rate: float, cap: int) -> None:
    """Chi-square test of lengths against min(Poisson(rate) + 1, cap) (bins with >= 5
    expected counts, the rest pooled)."""
    pmf = stats.poisson(rate).pmf(np.arange(cap - 1))  # P(length = j + 1), j < cap - 1
    expected = np.concatenate([pmf, [1.0 - pmf.sum()]]) * len(lengths)
    observed = np.bincount(lengths - 1, minlength=cap)[:cap].astype(float)
    small_bins = expected < 5
    observed = np.concatenate([observed[~small_bins], [observed[small_bins].sum()]])
    expected = np.concatenate([expected[~small_bins], [expected[small_bins].sum()]])
    keep = expected > 0
    assert stats.chisquare(observed[keep], expected[keep]).pvalue > 1e-3


def test_explore_run_lengths_follow_the_capped_poisson_law_and_eps_anneals():
    rng = np.random.default_rng(0)
    lengths = capped_poisson_lengths(rng, 16.0, 60, 20000)
    assert_capped_poisson(lengths, 16.0, 60)
    assert lengths.min() >= 1 and lengths.max() <= 60
    assert (capped_poisson_lengths(rng, 100.0, 60, 1000) == 60).all()  # the cap 64 - c
    assert [linear_anneal(0.5, s, 2_000) for s in (0, 500, 2_000, 9_000)] == \
        [0.5, 0.375, 0.0, 0.0]

    prior = tiny_prior(latent_dim=2)
    explore = Explore(envs=4, latent_dim=2, prior=prior, eps=0.05, anneal=10_000, rate=3.0,
                      context=4, temperature=1.0)
    assert [explore.epsilon(s) for s in (0, 5_000, 10_000, 20_000)] == \
        [0.05, pytest.approx(0.025), 0.0, 0.0]
    assert Explore(1, 2, prior, 0.01, 0, 5.0, 4, 0.0).epsilon(10**9) == 0.01  # never annealed
    # the prior-driven runs as the environments execute them
    explore = Explore(envs=4, latent_dim=2, prior=prior, eps=0.05, anneal=0, rate=3.0,
                      context=4, temperature=1.0)
    explore.reset(np.arange(4))
    rng, generator = np.random.default_rng(3), torch.Generator().manual_seed(3)
    policy = np.full((4, 2), 0.5, np.float32)
    runs, current, starts, free = [], np.zeros(4, int), 0, 0
    for step in range(6000):
        before = explore.remaining.copy()
        acted = explore.act(lambda envs: policy[envs], 0, rng, generator)
        latents = acted.executed
        np.testing.assert_array_equal(latents, acted.stored)
        following = explore.from_prior
        assert (latents[~following] == 0.5).all() and (latents[following] != 0.5).all()
        new = (before == 0) & following
        free += int((before == 0).sum()) if step else 0  # step 0: no history to continue
        starts += int(new.sum())
        for env in np.flatnonzero((new | ~following) & (current > 0)):
            runs.append(current[env])
            current[env] = 0
        current[following] += 1
    assert_capped_poisson(np.array(runs), 3.0, 60)
    assert abs(starts / free - 0.05) < 0.01  # a start with probability eps when free


def test_explore_sequences_are_the_prior_continuing_the_executed_latents():
    prior = tiny_prior(latent_dim=2, seed=1)
    explore = Explore(envs=1, latent_dim=2, prior=prior, eps=1.0, anneal=0, rate=2.0, context=2,
                      temperature=0.0)
    explore.reset(np.arange(1))
    rng, generator = np.random.default_rng(0), torch.Generator().manual_seed(0)
    first = explore.act(lambda envs: np.array([[0.3, -0.2]], np.float32), 0, rng,
                        generator).executed
    assert not explore.from_prior[0]  # no history at an episode's first step
    second = explore.act(lambda envs: np.array([[0.9, 0.9]], np.float32), 0, rng,
                         generator).executed
    length = int(explore.remaining[0]) + 1
    expected = prior.generate(torch.from_numpy(first[None]), length, 0.0)[0].numpy()
    np.testing.assert_allclose(second[0], expected[0], rtol=0, atol=1e-6)
    rest = [explore.act(lambda envs: np.zeros((1, 2), np.float32), 0, rng, generator)
            .executed[0] for _ in range(length - 1)]
    np.testing.assert_allclose(np.stack([second[0], *rest]), expected, rtol=0, atol=1e-6)


# -- regularize -----------------------------------------------------------------------------------
def test_regularize_kl_gradient_moves_the_policy_toward_a_fixed_prior():
    torch.manual_seed(0)
    prior = tiny_prior(latent_dim=2, seed=4)
    with torch.no_grad():  # a prior concentrated at tanh(u) = (0.6, -0.4), whatever the context
        prior.head.weight.zero_()
        k, d = 2, 2
        bias = torch.zeros(k * (1 + 2 * d))
        bias[k:k + k * d] = torch.tensor([0.6, -0.4] * k).atanh()
        bias[k + k * d:] = math.log(0.05)
        prior.head.bias.copy_(bias)
    target = torch.tensor([0.6, -0.4])

    def trained(delta: float) -> tuple[torch.Tensor, float]:
        regularize = Regularize(1, 2, prior, delta=delta, anneal=0, context=1)
        replay = ReplayBuffer(capacity=200, observation_dim=1, latent_dim=2, envs=1,
                              columns=regularize.columns)
        rng = np.random.default_rng(0)
        generator = torch.Generator().manual_seed(0)
        replay.start(np.array([0]), np.zeros((1, 1), np.float32))
        regularize.reset(np.arange(1))
        for t in range(150):
            acted = regularize.act(lambda envs: rng.uniform(-1, 1, (1, 2)).astype(np.float32),
                                   0, rng, generator)
            replay.add(acted.stored, np.zeros(1, np.float32), np.array([False]),
                       np.array([t == 149]), rng.normal(size=(1, 1)).astype(np.float32),
                       row=acted.row)
            if t == 70:  # the trainer prepares before every burst: up to the open row
                regularize.prepare(replay)
                assert regularize.prepared == 71 and not replay.extra["prior_given"][71:].any()
        regularize.prepare(replay)
        assert regularize.prepared == replay.written == 151
        # each step has pi_0(. | the latent before it); none at the episode's first step
        assert not replay.extra["prior_given"][0] and replay.extra["prior_given"][1:150].all()
        with torch.no_grad():
            mixture = prior(torch.from_numpy(replay.latent[9:10])[None])
        np.testing.assert_allclose(replay.extra["prior_mixture"][10, :2],
                                   mixture.logits[0, -1].numpy(), rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(replay.extra["prior_mixture"][10, 2:6],
                                   mixture.means[0, -1].flatten().numpy(), rtol=1e-5)
        learner = SACLearner(1, 2, TINY_SAC, lr=3e-3)
        for _ in range(150):
            serial = replay.sample(64, rng)
            batch = regularize.batch(replay, serial, 1, 0.99, 0, generator)
            assert (batch["prior_weight"] == delta * (serial > 0)).all()
            learner.update(batch, generator)
        observation = torch.zeros(1, 1)
        with torch.no_grad():
            mode = learner.policy(observation).mode()[0]
            log_p = learner.policy(observation.expand(256, 1)).log_prob(target.expand(256, 2))
        return mode, float(log_p.mean())

    regularized, log_p = trained(5.0)
    plain, log_p_plain = trained(0.0)
    assert (regularized - target).norm() < 0.15 < (plain - target).norm(), (regularized, plain)
    assert log_p > log_p_plain + 1.0  # pi_hi puts more density on the prior's latents


# -- options --------------------------------------------------------------------------------------
def option_replay(gamma: float = 0.9) -> tuple[ReplayBuffer, Options]:
    """One env, options of k = 3: episode A of 8 steps (truncated), episode B terminated at
    its 5th step (inside its second option). Observations 0.., rewards = observation + 1."""
    prior = tiny_prior(latent_dim=1)
    options = Options(1, 1, prior, length=3)
    replay = ReplayBuffer(capacity=100, observation_dim=1, latent_dim=1, envs=1)
    for base, length, terminated in ((0, 8, False), (100, 5, True)):
        replay.start(np.array([0]), np.array([[base]], np.float32))
        for t in range(length):
            ended = t == length - 1
            replay.add(np.array([[0.1 * (t // 3)]], np.float32),
                       np.array([base + t + 1], np.float32), np.array([ended and terminated]),
                       np.array([ended]), np.array([[base + t + 1]], np.float32),
                       option_steps=np.array([t % 3]))
    return replay, options


def test_options_critic_target_is_the_hand_computed_sum():
    gamma = 0.9
    replay, options = option_replay(gamma)
    # rows: A 0..8 (8 final), B 9..14 (14 final); option steps 0 1 2 0 1 2 0 1 | 0 1 2 0 1
    serial = np.array([0, 1, 2, 3, 6, 7, 9, 11, 12, 13])
    batch = options.batch(replay, serial, 1, gamma, 0, torch.Generator())
    r = {s: float(replay.reward[s]) for s in range(15)}
    expected = [
        (r[0] + gamma * r[1] + gamma ** 2 * r[2], gamma ** 3, 3),  # i = 0: k steps
        (r[1] + gamma * r[2], gamma ** 2, 3),  # i = 1: k - i steps
        (r[2], gamma, 3),  # i = 2
        (r[3] + gamma * r[4] + gamma ** 2 * r[5], gamma ** 3, 6),
        (r[6] + gamma * r[7], gamma ** 2, 8),  # truncated inside the option: the final row
        (r[7], gamma, 8),
        (r[9] + gamma * r[10] + gamma ** 2 * r[11], gamma ** 3, 103),
        (r[11], gamma, 103),  # B's i = 2
        (r[12] + gamma * r[13], 0.0, None),  # terminated inside the option: no bootstrap
        (r[13], 0.0, None),
    ]
    torch.testing.assert_close(batch["reward"], torch.tensor([e[0] for e in expected]))
    torch.testing.assert_close(batch["discount"], torch.tensor([e[1] for e in expected]))
    reached = [e[2] for e in expected if e[2] is not None]
    np.testing.assert_array_equal(batch["next_observation"][:8, 0].numpy(), reached)
    steps = [0, 1, 2, 0, 0, 1, 0, 2, 0, 1]
    np.testing.assert_array_equal(batch["critic_input"][:, :3].argmax(1).numpy(), steps)
    assert (batch["decision_input"][:, 0] == 1).all()
    np.testing.assert_allclose(batch["critic_input"][:, 3].numpy(), 3 / 64)
    np.testing.assert_allclose(batch["action"][:, 0].numpy(),
                               [0, 0, 0, 0.1, 0.2, 0.2, 0, 0, 0.1, 0.1], atol=1e-7)
    # the learner's target: that sum plus gamma^(k-i) V(s_{t+k-i}) with V at a new decision
    learner = SACLearner(1, 1, TINY_SAC, lr=1e-3, critic_extra=options.critic_extra)
    target = learner.critic_target(batch, torch.Generator().manual_seed(5))
    with torch.no_grad():
        policy = learner.policy(batch["next_observation"])
        z, log_p = policy.rsample(torch.Generator().manual_seed(5))
        inputs = torch.cat([learner.standardize(batch["next_observation"]), z,
                            batch["decision_input"]], -1)
        value = learner.target_critic(inputs).min(0).values - learner.log_alpha.exp() * log_p
    torch.testing.assert_close(target, batch["reward"] + batch["discount"] * value)
    # the newest rows of an open option are refused until its look-ahead is written
    replay.start(np.array([0]), np.array([[500]], np.float32))
    replay.add(np.zeros((1, 1), np.float32), np.ones(1, np.float32), np.array([False]),
               np.array([False]), np.array([[501]], np.float32), option_steps=np.array([0]))
    accept = options.accept(replay)
    np.testing.assert_array_equal(accept(np.array([0, 15])), [True, False])


def test_options_follow_the_prior_expansion_of_each_decision():
    prior = tiny_prior(latent_dim=2, seed=2)
    options = Options(2, 2, prior, length=4)
    options.reset(np.arange(2))
    generator = torch.Generator().manual_seed(0)
    asked = []

    def propose(envs):
        asked.append(envs.tolist())
        return np.tile(np.array([[0.2, -0.5]], np.float32), (len(envs), 1)) * (len(asked))

    executed, stored, steps = [], [], []
    for _ in range(6):
        acted = options.act(propose, 0, np.random.default_rng(0), generator)
        executed.append(acted.executed)
        stored.append(acted.stored)
        steps.append(acted.option_step)
    assert asked == [[0, 1], [0, 1]]  # decisions at steps 0 and 4 only
    np.testing.assert_array_equal(np.stack(steps)[:, 0], [0, 1, 2, 3, 0, 1])
    decision = np.array([[0.2, -0.5]], np.float32)
    expansion = prior.generate(torch.from_numpy(decision[None]), 3, 0.0)[0].numpy()
    np.testing.assert_allclose(np.stack(executed)[:4, 0], np.concatenate([decision, expansion]),
                               atol=1e-6)
    np.testing.assert_array_equal(np.stack(stored)[:4, 0], np.repeat(decision, 4, 0))
    np.testing.assert_array_equal(np.stack(stored)[4:, 1], np.repeat(2 * decision, 2, 0))


# -- the tasks ------------------------------------------------------------------------------------
def test_antmaze_and_kitchen_tasks_see_and_reward_what_they_should(antmaze, kitchen):
    from mocapkit.highlevel.config import resolve_highlevel_config
    from mocapkit.highlevel.tasks import FrozenLowLevel, make_task

    low = load_run(antmaze[0])
    config = resolve_highlevel_config(highlevel_config("antmaze-medium"), low)
    assert (config.env_id, config.observation_dim, config.history, config.latent_dim) == \
        (ANTMAZE, 31, 1, 8)
    task = make_task(config.task, 2, config.env_id, config.env_kwargs, FrozenLowLevel(low.model),
                     max_episode_steps=5)
    features = task.reset(np.arange(2), [3, 4])
    step = task.step(np.zeros((2, 8), np.float32))
    distance = np.linalg.norm(step.observation[:, 29:31] - step.observation[:, 27:29], axis=1)
    np.testing.assert_allclose(step.reward, -distance, rtol=1e-6)
    assert features.shape == (2, 31) and not np.array_equal(features[0], features[1])
    for _ in range(4):
        step = task.step(np.zeros((2, 8), np.float32))
    assert step.truncated.all() and not step.terminated.any()
    task.close()

    klow = load_run(kitchen[0])
    kconfig = resolve_highlevel_config(highlevel_config("kitchen"), klow)
    assert (kconfig.env_id, kconfig.observation_dim, kconfig.history, kconfig.latent_dim) == \
        (KITCHEN, 59, 4, 10)
    ktask = make_task("kitchen", 1, kconfig.env_id, kconfig.env_kwargs,
                      FrozenLowLevel(klow.model))
    first = ktask.reset(np.arange(1), [0])
    np.testing.assert_array_equal(ktask.stacks(), np.tile(first, (1, 4)))
    step = ktask.step(np.zeros((1, 10), np.float32))
    np.testing.assert_array_equal(ktask.stacks()[0, -59:], step.observation[0])
    np.testing.assert_array_equal(ktask.stacks()[0, :59 * 3], np.tile(first[0], 3))
    assert step.reward[0] == step.completed[0] == 0
    ktask.close()
    with pytest.raises(Exception, match="kitchen policy"):
        resolve_highlevel_config(highlevel_config("antmaze-medium"), klow)
    with pytest.raises(Exception, match="9 x 12 maze"):
        resolve_highlevel_config(highlevel_config("antmaze-large"), low)


# -- train highlevel end to end ------------------------------------------------------------------
def test_train_highlevel_on_antmaze_end_to_end(antmaze, tmp_path):
    bc, prior = antmaze
    run = tmp_path / "options"
    result = invoke("train", "highlevel", "--task", "antmaze-medium", "--lowlevel", bc,
                    "--prior", prior, "--integration", "options", "--preset", "cpu",
                    "--samples", 60, "--eval-every", 30, "--eval-episodes", 3,
                    "--max-steps", 20, "--out", run, "--seed", 1)
    assert "eval_success_rate" in one_line(result)
    config = json.loads((run / "config.json").read_text())
    assert (config["kind"], config["integration"], config["option_length"], config["context"],
            config["updates"], config["update_every"], config["replay_size"]) == \
        ("highlevel", "options", 10, 1, 8, 50, 1_000_000)
    assert config["lowlevel"] == str(bc.resolve()) and config["prior"] == str(prior.resolve())
    rows = read_csv(run / "eval.csv")
    assert [r["samples"] for r in rows] == ["30", "60"]
    assert set(rows[0]) == {"samples", "updates", "success_rate", "return_mean", "episodes",
                            "length_mean"}
    assert rows[0]["episodes"] == "3.0" and float(rows[0]["return_mean"]) < 0
    assert float(rows[0]["length_mean"]) == 20.0
    assert rows[0] == {**rows[1], "samples": "30"}  # no updates in the warm-up: same policy
    metrics = json.loads((run / "metrics.json").read_text())
    assert metrics["samples"] == 60 and metrics["updates"] == 0
    assert metrics["eval_success_rate"] == float(rows[1]["success_rate"])
    # the last step checkpoint (with the replay) stays so that --samples can extend the run
    assert sorted(p.name for p in (run / "checkpoints").iterdir()) == ["final.pt",
                                                                       "step_00000060.pt"]
    assert (run / "curves.png").read_bytes()[:4] == b"\x89PNG"
    log = read_log(run)
    assert [r["step"] for r in log] == ["30", "60"] and log[-1]["return_mean"]
    trained = load_run(run)
    assert type(trained.config).kind == "highlevel" and not trained.model.training
    assert trained.provenance[provenance.ENCODER_CHECKPOINT] == load_run(bc).checkpoint_sha256
    assert trained.provenance[provenance.PRIOR_CHECKPOINT] == load_run(prior).checkpoint_sha256
    again = invoke("train", "highlevel", "--resume", run)  # finished: nothing to do
    assert json.loads((run / "metrics.json").read_text()) == metrics, one_line(again)


def test_train_highlevel_on_kitchen_learns_through_the_pipeline(kitchen, tmp_path):
    bc, prior = kitchen
    run = tmp_path / "kitchen"
    invoke("train", "highlevel", "--task", "kitchen", "--lowlevel", bc, "--prior", prior,
           "--integration", "explore", "--samples", 20, "--eval-every", 0, "--eval-episodes",
           1, "--max-steps", 10, "--out", run)
    rows = read_csv(run / "eval.csv")
    assert [r["samples"] for r in rows] == ["20"]
    assert rows[0]["completed_subtasks_mean"] == "0.0" and "success_rate" not in rows[0]
    config = json.loads((run / "config.json").read_text())
    assert (config["context"], config["prior_steps"], config["prior_temperature"],
            config["explore_eps"], config["anneal"], config["history"]) == \
        (4, 5.0, 0.0, 0.01, 1_000_000, 4)
    # the pipeline with a schedule that updates: regularize over 4 latents of context
    metrics = train_highlevel_stage(small("kitchen", "regularize", samples=60,
                                          max_episode_steps=15), bc, prior, tmp_path / "reg")
    assert metrics["updates"] == 6 and math.isfinite(metrics["final_train_critic_loss"])
    assert metrics["final_train_prior_cross_entropy"] != 0.0
    assert "eval_completed_subtasks_mean" in metrics
    log = read_log(tmp_path / "reg")
    assert float(log[-1]["prior_delta"]) == pytest.approx(0.01 * (1 - 60 / 500_000))


# -- runs in worker processes (`run antmaze --highlevel-workers`) --------------------------------
def test_a_failing_worker_run_stops_the_others_and_its_error_is_raised_whole(antmaze, tmp_path):
    bc, prior = antmaze
    long_run = small("antmaze-medium", "explore", samples=1_000_000, eval_every=0)
    jobs = [(small("antmaze-medium"), tmp_path / "no-such-run", None, tmp_path / "bad", False),
            (long_run, bc, prior, tmp_path / "long", False)]
    started = time.monotonic()
    with pytest.raises(UsageError, match="no-such-run: not a run directory"):
        train_highlevel_runs(jobs, workers=2)
    assert time.monotonic() - started < 60  # the long run (hours) was stopped
    assert not (tmp_path / "bad").exists()
    assert not RunDir(tmp_path / "long").final_checkpoint.exists()


# -- exact resume --------------------------------------------------------------------------------
KILLED_RUN = """
import sys
from mocapkit.pipelines.highlevel import train_highlevel_stage
from test_highlevel import small
train_highlevel_stage(small("antmaze-medium", "{integration}", **{overrides}), sys.argv[1],
                      sys.argv[2], sys.argv[3])
"""


@pytest.mark.parametrize("integration, overrides", [("explore", {"explore_eps": 0.3}),
                                                    ("regularize", {}), ("options", {})])
def test_resume_after_a_checkpoint_continues_exactly(antmaze, tmp_path, integration,
                                                     overrides):
    bc, prior = antmaze
    whole = tmp_path / "whole"
    train_highlevel_stage(small("antmaze-medium", integration, **overrides), bc, prior, whole)
    killed = tmp_path / "killed"
    marker = tmp_path / "paused"
    env = {**os.environ, "PYTHONPATH": str(REPO / "tests"), "MOCAPKIT_TEST_PAUSE":
           "highlevel-checkpointed", "MOCAPKIT_TEST_PAUSE_FILE": str(marker)}
    script = KILLED_RUN.format(integration=integration, overrides=overrides)
    process = subprocess.Popen([sys.executable, "-c", script, bc, prior, killed], env=env,
                               stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 120
    while not marker.exists():
        assert process.poll() is None, process.stderr.read()
        assert time.monotonic() < deadline, "no checkpoint"
        time.sleep(0.05)
    process.send_signal(signal.SIGKILL)
    process.wait()
    assert [p.name for p in (killed / "checkpoints").iterdir()] == ["step_00000060.pt"]
    assert [r["samples"] for r in read_csv(killed / "eval.csv")] == ["60"]
    invoke("train", "highlevel", "--resume", killed)
    assert read_csv(killed / "eval.csv") == read_csv(whole / "eval.csv")
    columns = ("step", "updates", "critic_loss", "actor_loss", "alpha", "return_mean",
               "return_last10")
    assert [[r.get(c) for c in columns] for r in read_log(killed)] == \
        [[r.get(c) for c in columns] for r in read_log(whole)]
    expected = load_checkpoint(whole / "checkpoints" / "final.pt")
    resumed = load_checkpoint(killed / "checkpoints" / "final.pt")
    for name, tensor in expected["model"].items():
        torch.testing.assert_close(resumed["model"][name], tensor, rtol=0, atol=0, msg=name)
    assert resumed["updates"] == expected["updates"] == 18  # (120 - 30) / 10 bursts x 2
    assert "replay" not in resumed
    if integration == "explore":  # the prior drove some steps on both sides of the checkpoint
        fractions = [float(r["prior_step_fraction"]) for r in read_log(whole)]
        assert fractions[0] == 0 and max(fractions[1:3]) > 0 and max(fractions[3:]) > 0


def test_resume_with_more_samples_extends_a_finished_run_exactly(antmaze, tmp_path):
    """Issue 23: the replay's size does not depend on --samples and the finished run keeps its
    replay, so a 60-sample run extended to 120 is the 120-sample run (the number used to be
    refused: 'different settings ['samples'])."""
    bc, prior = antmaze
    whole, extended = tmp_path / "whole", tmp_path / "extended"
    train_highlevel_stage(small("antmaze-medium", "options"), bc, prior, whole)
    train_highlevel_stage(small("antmaze-medium", "options", samples=60), bc, prior, extended)
    assert load_checkpoint(extended / "checkpoints" / "final.pt")["step"] == 60
    invoke("train", "highlevel", "--resume", extended, "--samples", 120)
    assert read_csv(extended / "eval.csv") == read_csv(whole / "eval.csv")
    expected = load_checkpoint(whole / "checkpoints" / "final.pt")
    resumed = load_checkpoint(extended / "checkpoints" / "final.pt")
    for name, tensor in expected["model"].items():
        torch.testing.assert_close(resumed["model"][name], tensor, rtol=0, atol=0, msg=name)
    assert resumed["updates"] == expected["updates"]


# -- errors ---------------------------------------------------------------------------------------
def test_provenance_and_usage_errors(antmaze, kitchen, tmp_path):
    bc, prior = antmaze
    kbc, kprior = kitchen
    base = ("train", "highlevel", "--samples", 10, "--eval-episodes", 1,
            "--max-steps", 5)
    no_prior = invoke(*base, "--task", "antmaze-medium", "--lowlevel", bc, "--integration",
                      "regularize", "--out", tmp_path / "a", code=2)
    assert "--integration regularize needs --prior" in one_line(no_prior)
    other = invoke(*base, "--task", "kitchen", "--lowlevel", kbc, "--prior", prior,
                   "--integration", "options", "--out", tmp_path / "b", code=1)
    assert "different encoder checkpoint" in one_line(other) and str(prior) in one_line(other)
    wrong_task = invoke(*base, "--task", "antmaze-medium", "--lowlevel", kbc, "--out",
                        tmp_path / "c", code=2)
    assert "kitchen policy" in one_line(wrong_task)
    swapped = invoke(*base, "--task", "antmaze-medium", "--lowlevel", prior, "--out",
                     tmp_path / "d", code=2)
    assert "is a prior run; expected a train bc run" in one_line(swapped)
    bad = invoke(*base, "--task", "antmaze-huge", "--lowlevel", bc, "--out", tmp_path / "e",
                 code=2)
    assert "--task must be one of" in one_line(bad)
    assert "--task and --samples" in one_line(invoke("train", "highlevel", "--out",
                                                     tmp_path / "f", code=2))
    unused = invoke(*base, "--task", "antmaze-medium", "--lowlevel", bc, "--prior", prior,
                    "--integration", "options", "--delta", 0.1, "--out", tmp_path / "g", code=2)
    assert "delta = 0.1 does not apply to --integration options" in one_line(unused)
    too_long = invoke(*base, "--task", "antmaze-medium", "--lowlevel", bc, "--prior", prior,
                      "--integration", "explore", "--context", 64, "--out", tmp_path / "h",
                      code=2)
    assert "explore's context must be in [1, 63]" in one_line(too_long)
    for path in "abcdefgh":
        assert not (tmp_path / path / "config.json").exists()
    run = tmp_path / "run"
    invoke(*base, "--task", "antmaze-medium", "--lowlevel", bc, "--out", run)
    changed = invoke("train", "highlevel", "--resume", run, "--seed", 3, code=2)
    assert "different settings ['seed'" in one_line(changed)
    exists = invoke(*base, "--task", "antmaze-medium", "--lowlevel", bc, "--out", run, code=2)
    assert "exists and is not empty" in one_line(exists)


# -- rollout and compare (issue 17) -----------------------------------------------------------
def test_rollout_replays_the_final_evaluation_and_draws_the_paths(antmaze, tmp_path):
    bc, prior = antmaze
    run = tmp_path / "options"
    train_highlevel_stage(small("antmaze-medium", "options"), bc, prior, run)
    out = tmp_path / "rollout"
    result = invoke("rollout", run, "--episodes", 2, "--out", out, "--device", "cpu")
    assert "options: 2 episodes" in one_line(result)
    report = json.loads((out / "eval.json").read_text())
    last = read_csv(run / "eval.csv")[-1]  # the same episodes, seeds and policy as the run's
    assert report["return_mean"] == pytest.approx(float(last["return_mean"]), rel=1e-12)
    assert report["success_rate"] == float(last["success_rate"])
    assert report["checkpoint_sha256"] == load_run(run).checkpoint_sha256
    episodes = report["per_episode"]
    assert [e["episode"] for e in episodes] == [0, 1] and {e["steps"] for e in episodes} == {25}
    assert np.mean([e["return"] for e in episodes]) == pytest.approx(report["return_mean"])
    assert_picture(out / "paths.png")
    # a shorter cap: 10 steps per episode, 11 points per path (the start included)
    records: list = []
    from mocapkit.highlevel.evaluation import evaluate
    from mocapkit.highlevel.tasks import ANTMAZE_XY
    from mocapkit.highlevel.trainer import build_integration, build_task

    trained = load_run(run)
    config = dataclasses.replace(trained.config, eval_episodes=1, max_episode_steps=10)
    data = HighLevelData(load_run(bc).model, load_run(prior).model)
    task = build_task(config, data, 1, torch.device("cpu"))
    try:
        evaluate(config, task, trained.model,
                 lambda envs: build_integration(config, data.prior, envs, True),
                 torch.device("cpu"), records)
        start = task.reset([0], [0])[0, ANTMAZE_XY]  # episode 0 resets with seed 0
    finally:
        task.close()
    (record,) = records
    assert record["xy"].shape == (11, 2) and record["steps"] == 10
    np.testing.assert_array_equal(record["xy"][0], start)  # the start, not where it ended
    steps = np.linalg.norm(np.diff(record["xy"], axis=0), axis=1)
    assert 0 < steps.max() < 0.5  # the ant moves, by less than 0.5 m per 0.05 s step
    assert np.linalg.norm(record["goal"]) > 0 and np.all(np.abs(record["goal"]) < 20)
    assert "exists and is not empty" in one_line(
        invoke("rollout", run, "--episodes", 1, "--out", out, code=2))


def test_compare_groups_runs_by_integration_and_summarises_the_last_evaluations(tmp_path):
    from mocapkit.plots.compare import format_summary, read_curve, summary

    runs = []
    for integration, seed, returns in (("options", 0, [-9, -8, -6, -5]),
                                       ("none", 0, [-9, -9, -9, -8]),
                                       ("options", 1, [-9, -7, -7, -4]),
                                       ("none", 1, [-9, -9, -8, -9])):
        run = tmp_path / f"{integration}-{seed}"
        config = highlevel_config("antmaze-medium", "cpu", integration, seed=seed)
        RunDir(run).write_config(config)
        with open(run / "eval.csv", "w") as handle:
            handle.write("samples,updates,success_rate,return_mean,episodes,length_mean\n")
            for k, value in enumerate(returns):
                handle.write(f"{(k + 1) * 1000},{k * 10},{0.5 if value > -6 else 0.0},"
                             f"{value},10.0,1000.0\n")
        runs.append(run)
    rows = summary([read_curve(run) for run in runs])
    assert [r["integration"] for r in rows] == ["none", "options"]  # the paper's order
    none, options = rows
    assert none["seeds"] == [0, 1] and none["samples"] == 4000
    assert none["return_last3_per_seed"] == [pytest.approx(-26 / 3), pytest.approx(-26 / 3)]
    assert options["return_last3"] == pytest.approx((-19 / 3 + -18 / 3) / 2)
    assert options["score_name"] == "success_rate"
    assert options["score_last3"] == pytest.approx((0.5 / 3 + 0.5 / 3) / 2)
    table = format_summary(rows)
    assert table.splitlines()[2].split()[:2] == ["options", "0,1"]
    out = tmp_path / "compare.png"
    result = one_line(invoke("compare", *runs, "--out", out))
    assert "options" in result and "-6.2" in result  # the table: options' mean last-3 return
    assert_picture(out)
    assert "already exists" in one_line(invoke("compare", *runs, "--out", out, code=2))
    fresh = tmp_path / "fresh"
    RunDir(fresh).write_config(highlevel_config("antmaze-medium"))
    assert "no evaluations yet" in one_line(invoke("compare", fresh, "--out", tmp_path / "x.png",
                                                   code=1))


# -- SAC itself -----------------------------------------------------------------------------------
@pytest.mark.slow
def test_sac_learns_pendulum_within_10k_samples(tmp_path):
    """Plain SAC over a Box action (the latent is the action): 2 x 64 networks, batch 128, one
    update per sample after 1,000 random ones; the last 10 training episodes average > -400
    (random actions: about -1,200)."""
    config = highlevel_config("gym:Pendulum-v1", samples=10_000, warmup_samples=1_000,
                              batch_size=128, eval_every=0, eval_episodes=5, log_every=1_000,
                              observation_dim=3, latent_dim=1, sac=SACConfig(hidden=64,
                                                                              layers=2))
    start = time.perf_counter()
    metrics = train(fit_highlevel, config, HighLevelData(), tmp_path / "pendulum")
    seconds = time.perf_counter() - start
    print(f"Pendulum: last-10 return {metrics['train_return_last10']:.1f}, eval "
          f"{metrics['eval_return_mean']:.1f}, {seconds:.0f} s")
    assert metrics["train_return_last10"] > -400, metrics
    assert metrics["eval_return_mean"] > -400, metrics
    first = read_log(tmp_path / "pendulum")[0]
    assert float(first["return_mean"]) < -800  # the random warm-up


def test_the_umaze_task_goes_round_the_u():
    """Issue 28: antmaze-umaze starts at cell (3, 1) and aims at (1, 1), whatever the U-maze
    data's own evaluation cells (a straight line from (1, 3) to (3, 3))."""
    from mocapkit.highlevel.tasks import antmaze_task, maze_shape, task_env_kwargs, task_family
    from mocapkit.offline.maze import builtin_maze

    maze = builtin_maze("umaze", "diverse")
    assert maze_shape(maze.env_id, {}) == (5, 5) and task_family("antmaze-umaze") == "antmaze"
    assert antmaze_task(maze.env_id, {"maze_map": maze.eval_map}) == "antmaze-umaze"
    kwargs = task_env_kwargs("antmaze-umaze", maze.env_id, {"maze_map": maze.eval_map})
    cells = {cell: (r, c) for r, row in enumerate(kwargs["maze_map"])
             for c, cell in enumerate(row) if cell in ("r", "g")}
    assert cells == {"r": (3, 1), "g": (1, 1)}
    walls = [[cell == 1 for cell in row] for row in kwargs["maze_map"]]
    assert walls == [[cell == 1 for cell in row] for row in maze.eval_map]
    medium = builtin_maze("medium", "diverse")
    assert task_env_kwargs("antmaze-medium", medium.env_id, {"x": 1}) == {"x": 1}
