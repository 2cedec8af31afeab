"""`train lowlevel --preset cpu|paper`: the presets, the PPO learner (actions relative to the
current pose, normalised inputs, a loss that starts at ratio 1), determinism and exact resume,
held-out clips, and the honest tracking evaluation (random starts, falls counting as zeros)."""

from __future__ import annotations

import dataclasses
import json
import os

import numpy as np
import pytest
import test_vmpo
import torch
import torch.multiprocessing as mp
from test_vmpo import LATENT_DIM, write_datasets

from mocapkit.envs.physics import joint_targets_to_controls
from mocapkit.envs.tracking import TrackingEnv
from mocapkit.errors import UsageError
from mocapkit.pipelines.lowlevel import train_lowlevel_stage
from mocapkit.rl.lowlevel import (
    LOWLEVEL_PRESETS,
    LowLevelData,
    build_learner,
    fit_lowlevel,
    lowlevel_preset,
)
from mocapkit.rl.policy import load_lowlevel
from mocapkit.rl.rollout import evaluate_tracking, observation_vector
from mocapkit.rl.tracking_ppo import TrackingPPOCollector, TrackingPPOLearner
from mocapkit.train.distributed import setup_distributed, teardown_distributed
from mocapkit.train.run_dir import load_checkpoint
from mocapkit.train.trainer import train

from cli_helpers import read_log
from conftest import free_port

clips, latents = test_vmpo.clips, test_vmpo.latents  # the same module-scoped fixtures


def tiny_cpu(**overrides):
    config = lowlevel_preset("cpu", steps=8, batch_size=4, hidden=16, latent_dim=LATENT_DIM,
                             log_every=1, checkpoint_every=4, eval_every=4, device="cpu",
                             eval_envs=4, eval_episodes=4, eval_seconds=0.6,
                             **{"ppo.unroll": 6, "ppo.epochs": 2, "ppo.minibatches": 2})
    return dataclasses.replace(config, **overrides)


def test_presets_are_the_papers_and_the_cpu_recipe():
    paper = lowlevel_preset("paper")
    assert (paper.algorithm, paper.batch_size, paper.hidden, paper.layers) == ("vmpo", 160,
                                                                                1024, 4)
    vmpo = paper.vmpo
    assert (vmpo.epsilon_eta, vmpo.epsilon_alpha_mu, vmpo.epsilon_alpha_sigma) == (0.1, 0.1, 1e-5)
    assert (vmpo.init_eta, vmpo.init_alpha_mu, vmpo.init_alpha_sigma) == (1.0, 1.0, 1.0)
    assert (vmpo.gamma, vmpo.unroll, paper.lr) == (0.95, 32, 1e-4)
    cpu = lowlevel_preset("cpu")
    assert cpu.algorithm == "ppo" and cpu.residual_actions and cpu.preset == "cpu"
    assert set(LOWLEVEL_PRESETS) == {"paper", "cpu"}
    with pytest.raises(UsageError, match="multiple of"):
        lowlevel_preset("cpu", checkpoint_every=7)
    with pytest.raises(UsageError, match="must be one of"):
        lowlevel_preset("fast")


def test_an_untrained_policy_holds_the_current_pose(clips, latents):
    config = tiny_cpu()
    learner, layout = build_learner(config)
    assert isinstance(learner, TrackingPPOLearner)
    env = TrackingEnv(clips, 3, config.env_config(), latents=latents, seed=0)
    observations = env.reset()
    with torch.no_grad():
        mean = learner.policy(torch.from_numpy(observation_vector(observations, layout))).mean
    index = env.physics.index
    joints = env.physics.state.qpos[:, 7:]  # JOINT_NAMES order
    hold = joint_targets_to_controls(joints, index)
    np.testing.assert_allclose(mean.numpy(), hold, atol=0.05)  # the network adds ~0 at init
    without = build_learner(dataclasses.replace(config, residual_actions=False))[0]
    with torch.no_grad():
        plain = without.policy(torch.from_numpy(observation_vector(observations, layout))).mean
    assert plain.abs().max() < 0.05


def test_the_first_minibatch_starts_at_ratio_one(clips, latents):
    config = tiny_cpu()
    learner, layout = build_learner(config)
    env = TrackingEnv(clips, config.batch_size, config.env_config(), latents=latents, seed=0)
    collector = TrackingPPOCollector(env, learner, layout, learner.config, seed=0)
    batch = collector.sample(0)
    assert len(batch["actions"]) == config.batch_size * config.ppo.unroll // 2
    with torch.no_grad():
        terms = learner.loss(batch)
    assert float(terms["approx_kl"]) == pytest.approx(0.0, abs=1e-6)
    assert float(terms["clip_fraction"]) == 0.0
    assert float(learner.policy.norm.count) == config.batch_size * config.ppo.unroll


def test_same_seed_same_numbers_and_exact_resume(clips, latents, tmp_path):
    config = tiny_cpu()

    def run(name, steps=None, resume=False):
        settings = config if steps is None else dataclasses.replace(config, steps=steps)
        return train(fit_lowlevel, settings, LowLevelData(clips, latents), tmp_path / name,
                     resume=resume)

    first = run("a")
    run("b")
    run("c", steps=4)  # stops at an iteration boundary (checkpoint at 4)
    (tmp_path / "c" / "checkpoints" / "final.pt").unlink()
    resumed = run("c", resume=True)
    run("d", steps=4)  # a finished run, extended with more steps (issue 23)
    run("d", resume=True)
    losses = [[row["loss"] for row in read_log(tmp_path / name)] for name in "abcd"]
    assert losses[0] == losses[1] == losses[2] == losses[3]
    assert resumed["eval_tracking_reward_per_step"] == first["eval_tracking_reward_per_step"]
    assert first["env_samples"] == 2 * config.batch_size * config.ppo.unroll
    for key in ("tracking_reward_per_step", "tracking_reward_per_step_full",
                "tracking_completion_rate", "tracking_seconds_to_termination",
                "tracking_mpjpe_cm"):
        assert f"eval_{key}" in first and f"zero_action_{key}" in first
    policy = load_lowlevel(tmp_path / "a")
    observations = TrackingEnv(clips, 2, config.env_config(), latents=latents).reset()
    action = policy.act(observations, latent=np.zeros((2, LATENT_DIM), np.float32))
    assert action.shape == (2, 56) and torch.isfinite(action).all()


def test_held_out_clips_are_not_trained_on(clips, tmp_path):
    data, latents = write_datasets(tmp_path, clips)
    config = tiny_cpu(val_clips="CLIP_B")
    metrics = train_lowlevel_stage(data, latents, tmp_path / "run", config)
    assert metrics["eval_heldout_episodes"] >= 1
    assert metrics["eval_episodes"] == 1  # the clip-start evaluation: CLIP_A only
    for bad, message in (("CLIP_X", "no clip CLIP_X"), ("CLIP_A,CLIP_B", "every clip"),
                         ("CLIP_B:0-10", "whole clips")):
        with pytest.raises(UsageError, match=message):
            train_lowlevel_stage(data, latents, tmp_path / bad.replace(":", "_"),
                                 tiny_cpu(val_clips=bad))


def test_tracking_evaluation_counts_falls_as_missing_reward(clips, latents):
    config = tiny_cpu()
    learner, layout = build_learner(config)
    zeros = lambda vectors: torch.zeros(len(vectors), 56)  # noqa: E731
    figures = evaluate_tracking(zeros, clips, latents, config.env_config(), layout,
                                episodes=4, seconds=1.5, seed=0, max_envs=3)
    assert figures["episodes"] == 4
    assert figures["completion_rate"] < 1.0  # zero actions fall within 1.5 s
    assert figures["reward_per_step_full"] < figures["reward_per_step"]
    assert 0.0 < figures["seconds_to_termination"] < 1.5
    assert figures["mpjpe_cm"] > 0.0
    again = evaluate_tracking(zeros, clips, latents, config.env_config(), layout,
                              episodes=4, seconds=1.5, seed=0, max_envs=4)
    assert again == figures  # batching does not change the figures
    hold = evaluate_tracking(lambda v: learner.act(v), clips, latents, config.env_config(),
                             layout, episodes=4, seconds=1.5, seed=0)
    assert hold["seconds_to_termination"] > figures["seconds_to_termination"]


def test_lowlevel_report_writes_its_figures_pictures_and_motion(clips, tmp_path):
    from typer.testing import CliRunner

    from mocapkit.cli.app import app
    from mocapkit.shards.dataset import Dataset

    from cli_helpers import assert_picture

    data, latents = write_datasets(tmp_path, clips)
    run = tmp_path / "run"
    train_lowlevel_stage(data, latents, run, tiny_cpu())
    out = tmp_path / "report"
    result = CliRunner().invoke(app, ["lowlevel-report", str(run), "--data", str(data),
                                      "--out", str(out), "--episodes", "2"])
    assert result.exit_code == 0, result.output
    report = json.loads((out / "report.json").read_text())
    assert set(report["per_clip"]) == {"CLIP_A", "CLIP_B"}
    for figures in report["per_clip"].values():
        assert figures["episodes"] == 2
        assert figures["reward_per_step_full"] <= figures["reward_per_step"]
        assert 0.0 <= figures["completion_rate"] <= 1.0 and figures["mpjpe_cm"] > 0
    walks = report["random_walks"]["uniform latents"]
    assert walks["episodes"] == 10 and 0.0 <= walks["fall_rate"] <= 1.0
    assert len(report["controllability"]) == 2
    for name in ("tracking.png", "walks.png", "controllability.png"):
        assert_picture(out / name)
    motion = Dataset.open(out / "motion")
    assert len(motion.manifest.clips) == 2 + 10  # each clip tracked, and the walks
    again = CliRunner().invoke(app, ["lowlevel-report", str(run), "--data", str(data),
                                     "--out", str(out)])
    assert again.exit_code == 2 and "exists and is not empty" in again.output


def _ppo_worker(rank: int, world_size: int, port: int, runs: list, clips, latents) -> None:
    """Train each (out, config, resume) of ``runs`` in turn on this rank."""
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), RANK=str(rank),
                      WORLD_SIZE=str(world_size), LOCAL_RANK=str(rank))
    torch.set_num_threads(1)
    ctx = setup_distributed("cpu")
    for out, config, resume in runs:
        train(fit_lowlevel, config, LowLevelData(clips, latents), out, resume=resume, ctx=ctx)
    teardown_distributed()


@pytest.mark.slow
def test_a_resumed_two_process_ppo_run_continues_exactly(clips, latents, tmp_path):
    config = tiny_cpu(eval_every=0)
    straight, parts = str(tmp_path / "straight"), str(tmp_path / "parts")
    first_half = dataclasses.replace(config, steps=4)
    mp.spawn(_ppo_worker, args=(2, free_port(), [(straight, config, False),
                                                 (parts, first_half, False)], clips, latents),
             nprocs=2, join=True)
    (tmp_path / "parts" / "checkpoints" / "final.pt").unlink()  # as if stopped at step 4
    mp.spawn(_ppo_worker, args=(2, free_port(), [(parts, config, True)], clips, latents),
             nprocs=2, join=True)
    a = load_checkpoint(tmp_path / "straight" / "checkpoints" / "final.pt")
    b = load_checkpoint(tmp_path / "parts" / "checkpoints" / "final.pt")
    for name in a["model"]:
        assert torch.equal(a["model"][name], b["model"][name]), name
    envs = [state["env"]["physics"] for state in b["rank_states"]]
    assert len(envs) == 2 and not torch.equal(torch.as_tensor(envs[0]),
                                              torch.as_tensor(envs[1]))
    losses = [[row["loss"] for row in read_log(tmp_path / name)] for name in ("straight",
                                                                           "parts")]
    assert losses[0] == losses[1]


def test_the_root_assist_holds_humanoids_up_and_anneals_to_nothing(clips, latents):
    config = tiny_cpu(assist_iterations=4)
    ended = {}
    for scale in (0.0, 1.0):
        env = TrackingEnv(clips, 6, config.env_config(), latents=latents, seed=0)
        env.reset()
        env.assist = scale
        count, refs = 0, env.references
        for _ in range(60):  # the reference poses as targets: alone they fall within ~1 s
            rows = refs.rows(env.clip_index, np.minimum(env.time_step + 2,
                                                        refs.last_step[env.clip_index]))
            controls = joint_targets_to_controls(refs.get("joints", rows), env.physics.index)
            *_, terminated, _, _ = env.step(controls.clip(-1.0, 1.0))
            count += int(terminated.sum())
        ended[scale] = count
        root = env.physics.index.root_body
        applied = np.abs(env.physics.datas[0].xfrc_applied[root]).sum()
        assert (applied > 0) == (scale > 0)
    assert ended[1.0] < ended[0.0] / 2, ended
    learner, layout = build_learner(config)
    env = TrackingEnv(clips, 2, config.env_config(), latents=latents, seed=0)
    collector = TrackingPPOCollector(env, learner, layout, learner.config, 0,
                                     assist_iterations=4)
    scales = []
    for iteration in (0, 2, 4, 5):
        collector._collect(iteration)
        scales.append(env.assist)
    assert scales == [1.0, 0.5, 0.0, 0.0]
    assert np.abs(env.physics.datas[0].xfrc_applied).sum() == 0  # cleared once it reached 0
