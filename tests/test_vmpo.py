"""V-MPO and the low-level policy: the loss pieces on constructed batches (advantage weights,
temperature and KL duals, decoupled KL, bootstrapped value targets), the target policy refresh,
determinism and exact resume, a 2-process gloo run, `train lowlevel` through the CLI with
provenance checks, and `load_lowlevel`."""

from __future__ import annotations

import dataclasses
import json
import os

import numpy as np
import pytest
import torch
import torch.multiprocessing as mp
from typer.testing import CliRunner

from mocapkit.cli.app import app
from mocapkit.data.latents import latent_features, latent_provenance
from mocapkit.envs.tracking import TrackingEnv
from mocapkit.errors import UsageError
from mocapkit.kinematics.motion_arrays import MOTION_ARRAYS
from mocapkit.rl.lowlevel import (
    LowLevelData,
    LowLevelTrainConfig,
    build_learner,
    fit_lowlevel,
    run_vmpo,
)
from mocapkit.rl.policy import load_lowlevel
from mocapkit.rl.rollout import RolloutCollector
from mocapkit.rl.vmpo import (
    Duals,
    VMPOConfig,
    advantage_weights,
    alpha_loss,
    bootstrapped_returns,
    decoupled_gaussian_kl,
    temperature_loss,
)
from mocapkit.shards.dataset import Dataset
from mocapkit.shards.writer import DatasetWriter
from mocapkit.sources.synthetic import synthetic_clip
from mocapkit.train.distributed import setup_distributed, teardown_distributed
from mocapkit.train.run_dir import RunDir, load_checkpoint
from mocapkit.train.trainer import prepare_run, train

from cli_helpers import assert_picture, read_log
from conftest import free_port

LATENT_DIM = 4


@pytest.fixture(scope="module")
def clips():
    return [synthetic_clip("CLIP_A", 50, seed=1), synthetic_clip("CLIP_B", 70, seed=2)]


@pytest.fixture(scope="module")
def latents(clips):
    rng = np.random.default_rng(0)
    return [np.tanh(rng.normal(size=(clip.num_frames, LATENT_DIM))).astype(np.float32)
            for clip in clips]


def tiny_config(**overrides) -> LowLevelTrainConfig:
    base = LowLevelTrainConfig(steps=4, batch_size=3, hidden=16, layers=2, latent_dim=LATENT_DIM,
                               log_every=1, checkpoint_every=2, device="cpu", eval_envs=2,
                               vmpo=VMPOConfig(unroll=6, target_update_period=2))
    return dataclasses.replace(base, **overrides)


def train_lowlevel(config, clips, latents, out, resume=False):
    return train(fit_lowlevel, config, LowLevelData(clips, latents), out, resume=resume)


def model_state(run) -> dict[str, torch.Tensor]:
    return load_checkpoint(os.path.join(run, "checkpoints", "final.pt"))["model"]


# -- the loss pieces ----------------------------------------------------------------------------
def test_weights_cover_the_top_half_and_sum_to_one():
    advantages = torch.tensor([0.3, -1.0, 2.0, 0.1, -0.2, 1.5, 0.0, -3.0])
    weights, mask = advantage_weights(advantages, torch.tensor(0.5), fraction=0.5)
    top = advantages >= 0.1
    assert torch.equal(mask, top)
    assert weights.sum().item() == pytest.approx(1.0, abs=1e-6)
    assert torch.all(weights[~top] == 0) and torch.all(weights[top] > 0)
    expected = torch.softmax(advantages[top] / 0.5, dim=0)
    torch.testing.assert_close(weights[top], expected)
    assert weights.argmax() == advantages.argmax()  # larger advantage, larger weight


def test_temperature_grows_for_peaked_weights_and_shrinks_for_flat_ones():
    epsilon = 0.1
    peaked = torch.tensor([5.0, 0.0, 0.0, 0.0, 0.0, 0.0])  # KL(psi || uniform) >> epsilon
    flat = torch.full((6,), 0.7)  # KL = 0 < epsilon
    for advantages, direction in ((peaked, 1.0), (flat, -1.0)):
        eta = torch.tensor(1.0, requires_grad=True)
        temperature_loss(advantages, eta, epsilon).backward()
        psi = torch.softmax(advantages, 0)
        kl = (psi * torch.log(psi * len(psi))).sum()
        assert eta.grad.item() == pytest.approx(epsilon - kl.item(), abs=1e-5)
        assert -direction * eta.grad.item() > 0  # gradient descent moves eta by -grad
    duals = Duals(eta=1.0, alpha_mu=1.0, alpha_sigma=1.0)
    optimizer = torch.optim.Adam(duals.parameters(), lr=0.05)
    for _ in range(300):  # flat batches push eta down, yet it stays positive
        optimizer.zero_grad()
        temperature_loss(flat, duals()[0], epsilon).backward()
        optimizer.step()
    assert 0 < duals()[0].item() < 0.1


def test_alphas_grow_while_the_kl_exceeds_its_bound_and_shrink_otherwise():
    epsilon_mu, epsilon_sigma = 0.01, 1e-4
    for kl_mean, kl_std, direction in ((0.05, 1e-3, 1.0), (0.001, 1e-6, -1.0)):
        duals = Duals(eta=1.0, alpha_mu=1.0, alpha_sigma=1.0)
        optimizer = torch.optim.SGD(duals.parameters(), lr=10.0)
        before = [a.item() for a in duals()[1:]]
        for _ in range(5):
            optimizer.zero_grad()
            _, alpha_mu, alpha_sigma = duals()
            (alpha_loss(alpha_mu, torch.tensor(kl_mean), epsilon_mu)
             + alpha_loss(alpha_sigma, torch.tensor(kl_std), epsilon_sigma)).backward()
            optimizer.step()
        after = [a.item() for a in duals()[1:]]
        assert all(direction * (a - b) > 0 for a, b in zip(after, before)), (before, after)
        assert all(a > 0 for a in after)
    # the penalty's gradient reaches the policy scaled by alpha, none reaches it via alpha's term
    kl = torch.tensor(0.3, requires_grad=True)
    alpha_loss(torch.tensor(2.0), kl, 0.01).backward()
    assert kl.grad.item() == pytest.approx(2.0)


def test_decoupled_kl_parts_are_gaussian_kls():
    rng = torch.Generator().manual_seed(0)
    mean_old, mean = torch.randn(5, 3, generator=rng), torch.randn(5, 3, generator=rng)
    std_old, std = torch.rand(5, 3, generator=rng) + 0.2, torch.rand(5, 3, generator=rng) + 0.2
    kl_mean, kl_std = decoupled_gaussian_kl(mean_old, std_old, mean, std)
    normal = torch.distributions.Normal
    expected_mean = torch.distributions.kl_divergence(normal(mean_old, std_old),
                                                      normal(mean, std_old)).sum(-1)
    expected_std = torch.distributions.kl_divergence(normal(mean_old, std_old),
                                                     normal(mean_old, std)).sum(-1)
    torch.testing.assert_close(kl_mean, expected_mean)
    torch.testing.assert_close(kl_std, expected_std)
    zero_mean, zero_std = decoupled_gaussian_kl(mean, std, mean, std)
    assert torch.all(zero_mean.abs() < 1e-6) and torch.all(zero_std.abs() < 1e-6)


def test_value_targets_bootstrap_through_truncation_not_termination():
    # 3 steps, 3 trajectories, 2 reward terms: 0 runs on, 1 terminates at t=1, 2 is truncated
    # at t=1 (V(final observation) = 5); V(s_T) = 2; every reward 1; gamma 0.5
    steps, envs, terms, gamma = 3, 3, 2, 0.5
    rewards = torch.ones(steps, envs, terms)
    values = torch.zeros(steps + 1, envs, terms)
    values[-1] = 2.0
    terminated = torch.zeros(steps, envs, dtype=torch.bool)
    truncated = torch.zeros(steps, envs, dtype=torch.bool)
    terminated[1, 1] = truncated[1, 2] = True
    final_values = torch.full((steps, envs, terms), -100.0)  # only read where truncated
    final_values[1, 2] = 5.0
    returns = bootstrapped_returns(rewards, values, terminated, truncated, final_values, gamma)
    expected = torch.tensor([[2.0, 1.5, 2.75], [2.0, 1.0, 3.5], [2.0, 2.0, 2.0]])
    torch.testing.assert_close(returns, expected[..., None].expand(steps, envs, terms))


def test_unrolls_record_truncations_with_their_final_observations(clips, latents):
    config = tiny_config(time_limit=0.12)  # truncate after 4 control steps
    learner, layout = build_learner(config)
    env = TrackingEnv(clips, 3, config.env_config(), latents=latents, seed=1)
    collector = RolloutCollector(env, learner, layout, unroll=10, seed=0)
    batch = collector.collect(0)
    truncated = batch["truncated"].flatten()
    assert truncated.any() and not (truncated & batch["terminated"].flatten()).any()
    assert batch["final_index"].tolist() == torch.nonzero(truncated).flatten().tolist()
    assert batch["final_observations"].shape == (int(truncated.sum()), layout.size)
    # the final observation is the truncated episode's, not the next episode's first one
    t, n = divmod(int(batch["final_index"][0]), 3)
    assert not torch.equal(batch["final_observations"][0], batch["observations"][t + 1, n])
    terms = learner.loss(batch)
    assert all(torch.isfinite(v) for v in terms.values())


def test_environment_state_restores_bit_for_bit(clips, latents):
    """`TrackingEnv.get_state` / `set_state` (what resumed runs restore): the same actions then
    give the same observations and rewards, episode resets included."""
    config = tiny_config().env_config()
    env = TrackingEnv(clips, 3, config, latents=latents, seed=4)
    env.reset()
    rng = np.random.default_rng(0)
    for _ in range(15):
        env.step(rng.uniform(-0.3, 0.3, (3, 56)))
    state = env.get_state()
    actions = [rng.uniform(-0.3, 0.3, (3, 56)) for _ in range(30)]
    expected = [env.step(a) for a in actions]
    restored = TrackingEnv(clips, 3, config, latents=latents, seed=99)
    restored.reset()
    restored.set_state(state)
    ended = 0
    for a, (obs, reward, terminated, truncated, _) in zip(actions, expected):
        obs2, reward2, terminated2, truncated2, _ = restored.step(a)
        assert np.array_equal(reward, reward2) and np.array_equal(terminated, terminated2)
        assert all(np.array_equal(obs[k], obs2[k]) for k in obs)
        ended += int((terminated | truncated).sum())
    assert ended > 0


# -- training: target policy, determinism, resume, DDP -----------------------------------------
def test_target_policy_is_copied_every_k_updates(clips, latents, tmp_path):
    # K = 2: the target is refreshed at the end of updates 2 and 4, so after 3 updates it holds
    # the online policy of 2 updates (which acted in update 3), and after 4 that of 4
    for steps in (2, 3, 4):
        train_lowlevel(tiny_config(steps=steps), clips, latents, tmp_path / f"s{steps}")
    two, three, four = (model_state(tmp_path / f"s{n}") for n in (2, 3, 4))
    online = [k for k in two if k.startswith("policy.")]
    for name in online:
        target = "target_" + name
        assert torch.equal(two[target], two[name]), name
        assert torch.equal(three[target], two[name]), name
        assert torch.equal(four[target], four[name]), name
    assert any(not torch.equal(three[n], three["target_" + n]) for n in online)


def test_same_seed_same_losses_and_exact_resume(clips, latents, tmp_path):
    config = tiny_config()
    train_lowlevel(config, clips, latents, tmp_path / "a")
    train_lowlevel(config, clips, latents, tmp_path / "b")
    train_lowlevel(dataclasses.replace(config, seed=1), clips, latents, tmp_path / "c")
    # interrupted after 3 updates (checkpoint at 2), resumed to 4
    train_lowlevel(dataclasses.replace(config, steps=3), clips, latents, tmp_path / "d")
    (tmp_path / "d" / "checkpoints" / "final.pt").unlink()  # as if it crashed after step 3
    train_lowlevel(config, clips, latents, tmp_path / "d", resume=True)
    a, b, c, d = (read_log(tmp_path / r) for r in "abcd")
    losses = [[row["loss"] for row in rows] for rows in (a, b, c, d)]
    assert losses[0] == losses[1] == losses[3] and losses[0] != losses[2]
    assert [row["step"] for row in d] == ["1", "2", "3", "4"]
    state_a, state_d = model_state(tmp_path / "a"), model_state(tmp_path / "d")
    assert all(torch.equal(state_a[k], state_d[k]) for k in state_a)
    assert {"samples_per_s", "stepping_s", "inference_s", "update_s", "eta",
            "kl_mean"} <= set(a[0])
    assert float(a[0]["samples_per_s"]) > 0


def _ddp_worker(rank: int, world_size: int, port: int, out: str, config, clips, latents,
                results: str) -> None:
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), RANK=str(rank),
                      WORLD_SIZE=str(world_size), LOCAL_RANK=str(rank))
    torch.set_num_threads(1)
    ctx = setup_distributed("cpu")
    run = RunDir(out)
    config = prepare_run(run, config, False, ctx)
    learner, _, _ = run_vmpo(config, LowLevelData(clips, latents), run, ctx)
    torch.save(learner.state_dict(), os.path.join(results, f"rank{rank}.pt"))
    teardown_distributed()  # mp.spawn stops the other rank if this one raised


def test_two_process_gloo_run_keeps_ranks_identical(clips, latents, tmp_path):
    config = tiny_config(steps=3)
    results = tmp_path / "results"
    results.mkdir()
    mp.spawn(_ddp_worker, args=(2, free_port(), str(tmp_path / "ddp"), config, clips, latents,
                                str(results)), nprocs=2, join=True)
    rank0 = torch.load(results / "rank0.pt", weights_only=True)
    rank1 = torch.load(results / "rank1.pt", weights_only=True)
    for name in rank0:
        assert torch.equal(rank0[name], rank1[name]), name
    initial = build_learner(config)[0].state_dict()  # training moved the parameters
    assert not torch.equal(initial["policy.head.mlp.output.weight"],
                           rank0["policy.head.mlp.output.weight"])
    saved = load_checkpoint(tmp_path / "ddp" / "checkpoints" / "final.pt")
    envs = [state["env"]["physics"] for state in saved["rank_states"]]
    assert len(envs) == 2 and not torch.equal(envs[0], envs[1])  # each rank its own envs


# -- the command ---------------------------------------------------------------------------------
def write_datasets(root, clips, latent_source=None):
    """A motion dataset of ``clips`` and a latent dataset claiming to encode ``latent_source``
    (default: that motion dataset)."""
    data = root / "data"
    with DatasetWriter(data, "motion", MOTION_ARRAYS, formats=("h5",)) as writer:
        for clip in clips:
            writer.add(clip)
    source = Dataset.open(latent_source or data)
    rng = np.random.default_rng(0)
    out = root / ("latents" if latent_source is None else "other_latents")
    with DatasetWriter(out, "latent", latent_features(LATENT_DIM), formats=("h5",),
                       provenance=latent_provenance(source, root / "vae", "vae", "e" * 64)
                       ) as writer:
        for clip in clips:
            mean = rng.normal(size=(clip.num_frames, LATENT_DIM)).astype(np.float32)
            writer.add(dataclasses.replace(clip, arrays={
                "mean": mean, "std": np.full_like(mean, 0.1), "latent": np.tanh(mean)}))
    return data, out


def test_train_lowlevel_command_writes_the_run_and_checks_provenance(clips, tmp_path):
    data, latents = write_datasets(tmp_path, clips)
    runner = CliRunner()
    help_text = runner.invoke(app, ["train", "lowlevel", "--help"]).output
    assert "Example: mocapkit train lowlevel" in " ".join(help_text.split())
    run = tmp_path / "run"
    args = ["train", "lowlevel", "--data", str(data), "--latents", str(latents), "--out",
            str(run), "--steps", "2", "--envs", "2", "--unroll", "4", "--hidden", "16",
            "--layers", "2", "--lr", "1e-4", "--seed", "3", "--device", "cpu"]
    result = runner.invoke(app, args)
    assert result.exit_code == 0, result.output
    config = json.loads((run / "config.json").read_text())
    assert (config["kind"], config["batch_size"], config["hidden"], config["latent_dim"],
            config["vmpo"]["unroll"], config["policy"]) == ("lowlevel", 2, 16, LATENT_DIM, 4,
                                                            "vmpo-latent")
    assert (run / "checkpoints" / "final.pt").exists()
    metrics = json.loads((run / "metrics.json").read_text())
    for key in ("eval_reward_per_step", "eval_episode_length", "zero_action_reward_per_step",
                "zero_action_episode_length"):
        assert np.isfinite(metrics[key]), key
    assert metrics["eval_episodes"] == 2 and metrics["steps"] == 2
    assert_picture(run / "curves.png")
    state = load_checkpoint(run / "checkpoints" / "final.pt")
    assert state["provenance"]["data_manifest_sha256"] == Dataset.open(data).manifest_sha256

    # latents of another dataset: a provenance error, exit 1, one line
    other_data, _ = write_datasets(tmp_path / "other", [clips[0]])
    _, foreign = write_datasets(tmp_path / "x", clips, latent_source=other_data)
    result = runner.invoke(app, args[:5] + [str(foreign), "--out", str(tmp_path / "bad")]
                           + args[8:])
    assert result.exit_code == 1 and "different data manifest" in result.output, result.output
    result = runner.invoke(app, args[:5] + [str(latents), "--out", str(tmp_path / "bad"),
                                            "--policy-kind", "bogus"] + args[8:])
    assert result.exit_code == 2 and "--policy-kind" in result.output

    # resume extends the run; the frozen policy acts
    result = runner.invoke(app, ["train", "lowlevel", "--resume", str(run), "--steps", "3"])
    assert result.exit_code == 0, result.output
    assert load_checkpoint(run / "checkpoints" / "final.pt")["step"] == 3
    policy = load_lowlevel(run)
    assert not policy.model.training
    assert all(not p.requires_grad for p in policy.model.parameters())
    assert "reference_latent" not in policy.observation_sizes and policy.latent_size == LATENT_DIM
    env = TrackingEnv(list(Dataset.open(data).iter_clips()), 5,
                      LowLevelTrainConfig(latent_dim=LATENT_DIM).env_config())
    obs = env.reset()
    latent = torch.rand(5, LATENT_DIM) * 2 - 1
    actions = policy.act(obs, latent)
    assert actions.shape == (5, 56) and torch.all(actions.abs() <= 1)
    given = policy.act({**obs, "reference_latent": latent.numpy()})
    torch.testing.assert_close(actions, given)  # the latent replaces reference_latent
    assert not torch.equal(policy.act(obs, -latent), actions)
    assert policy.act(obs, latent, deterministic=False,
                      generator=torch.Generator().manual_seed(0)).shape == (5, 56)


def test_comic_policy_trains_without_latents_and_acts_from_references(clips, tmp_path):
    config = tiny_config(steps=2, policy="comic", latent_dim=None, comic_latent_dim=6)
    metrics = train_lowlevel(config, clips, None, tmp_path / "comic")
    assert metrics["final_train_latent_kl"] > 0 and np.isfinite(metrics["eval_reward_per_step"])
    policy = load_lowlevel(tmp_path / "comic")
    env = TrackingEnv(clips, 4, config.env_config())
    obs = env.reset()
    assert "reference_rel_joints" not in policy.observation_sizes and policy.latent_size == 6
    assert policy.act(obs).shape == (4, 56)  # encodes the reference observations
    assert policy.act(obs, torch.zeros(4, 6)).shape == (4, 56)
    with pytest.raises(UsageError, match="reference_rel_joints"):
        policy.act({k: v for k, v in obs.items() if k != "reference_rel_joints"})


@pytest.mark.slow
@pytest.mark.parametrize("seed", [0, 1])
def test_vmpo_learns_to_track_the_bundled_clip(seed, tmp_path, tmp_path_factory):
    """`train lowlevel` (CoMic-style policy, 2 x 128, 8 envs, lr 3e-4) on 48-frame segments of
    the bundled CMU clip: after 300 updates the policy's reward per step from the segment starts
    beats zero actions by at least 0.05 (zero actions: ~0.17)."""
    import gzip

    from mocapkit.kinematics.motion_arrays import MOTION_ARRAYS
    from mocapkit.shards.writer import DatasetWriter
    from mocapkit.sources.cmu import bundled_clip

    runner = CliRunner()
    work = tmp_path_factory.getbasetemp() / "vmpo_learns"
    segments = work / "segments"
    if not segments.exists():  # the first seed makes them
        amc, asf = bundled_clip()
        work.mkdir(exist_ok=True)
        (work / "01_01.amc").write_bytes(gzip.decompress(amc.read_bytes()))
        (work / "01.asf").write_bytes(gzip.decompress(asf.read_bytes()))
        result = runner.invoke(app, ["convert", str(work / "01_01.amc"), "--out",
                                     str(work / "cmu"), "--format", "h5"])
        assert result.exit_code == 0, result.output
        with DatasetWriter(segments, "motion", MOTION_ARRAYS, formats=("h5",)) as writer:
            for clip in Dataset.open(work / "cmu").iter_clips(full_precision=True):
                for start in range(0, clip.num_frames - 48 + 1, 48):
                    writer.add(dataclasses.replace(
                        clip, clip_id=f"{clip.clip_id}_{start:04d}",
                        arrays={k: v[start:start + 48] for k, v in clip.arrays.items()}))
    run = tmp_path / "lowlevel"
    result = runner.invoke(app, [
        "train", "lowlevel", "--data", str(segments), "--out", str(run), "--policy-kind", "comic",
        "--steps", "300", "--envs", "8", "--lr", "3e-4", "--hidden", "128", "--layers", "2",
        "--target-update-period", "10", "--seed", str(seed), "--device", "cpu"])
    assert result.exit_code == 0, result.output
    metrics = json.loads((run / "metrics.json").read_text())
    assert metrics["eval_reward_per_step"] >= metrics["zero_action_reward_per_step"] + 0.05, metrics
