"""Distilling a teacher (`mocapkit.rl.dagger`): what the rounds label, that a rerun continues
them to the same numbers, and `train lowlevel --dagger-rounds` in a run folder."""

from __future__ import annotations

import csv
import dataclasses

import numpy as np
import pytest
import test_vmpo
import torch
from test_lowlevel_cpu import tiny_cpu

from mocapkit.envs.tracking import TrackingEnv, TrackingEnvConfig
from mocapkit.errors import UsageError
from mocapkit.rl.dagger import (
    DaggerConfig,
    ReferenceFollowing,
    build_teacher,
    distil,
    pretrain_policy,
)
from mocapkit.rl.lowlevel import LowLevelData, build_learner, fit_lowlevel, observation_layout
from mocapkit.rl.mppi import MPPIConfig
from mocapkit.sources.synthetic import standing_clip
from mocapkit.train.trainer import train

clips, latents = test_vmpo.clips, test_vmpo.latents  # the same module-scoped fixtures

TINY = DaggerConfig(rounds=3, shares=(1.0, 0.5, 0.0), rollout_steps=4, humanoids=2,
                    gradient_steps=6, batch_size=8, teacher="mppi",
                    mppi=MPPIConfig(candidates=3, horizon=3))


def _student(config=TINY, seed=0):
    """A tiny learner, two standing humanoids and the teacher of ``config``."""
    run_config = tiny_cpu(latent_dim=4)
    torch.manual_seed(seed)  # the network's initial weights
    learner, layout = build_learner(run_config)
    env = TrackingEnv([standing_clip(120)], config.humanoids, run_config.env_config(),
                      latents=[np.zeros((120, 4), np.float32)], seed=seed)
    return learner, env, layout, build_teacher(config, env, seed)


def _parameters(learner):
    return {name: value.clone() for name, value in learner.state_dict().items()}


def test_shares_repeat_the_last_and_bad_settings_are_refused():
    config = DaggerConfig(rounds=6, shares=(1.0, 0.5))
    assert [config.share(k) for k in range(4)] == [1.0, 0.5, 0.5, 0.5]
    assert DaggerConfig(shares=[1, 0]).shares == (1.0, 0.0)  # JSON lists read back as tuples
    with pytest.raises(UsageError, match="shares"):
        DaggerConfig(shares=(1.5,))
    with pytest.raises(UsageError, match="--teacher"):
        DaggerConfig(teacher="oracle")
    with pytest.raises(UsageError, match="--dagger-rounds needs the PPO"):
        dataclasses.replace(tiny_cpu(), algorithm="vmpo", dagger=DaggerConfig(rounds=1))


def test_a_rerun_continues_the_rounds_to_the_same_numbers(tmp_path):
    """Three rounds at once, or two and then a rerun asking for three: the same labels, the
    same student, the same log (teacher plans, environments and generators all restored)."""
    whole = _student()
    error = distil(*whole, TINY, seed=1, directory=tmp_path / "whole")
    part = _student()
    distil(*part, dataclasses.replace(TINY, rounds=2), seed=1, directory=tmp_path / "part")
    again = _student()  # a new process: nothing carried over but the folder
    assert distil(*again, TINY, seed=1, directory=tmp_path / "part") == error
    for k in range(3):
        with np.load(tmp_path / "whole" / f"labels_{k:03d}.npz") as a, \
                np.load(tmp_path / "part" / f"labels_{k:03d}.npz") as b:
            assert a["labels"].shape == (8, 56) and np.array_equal(a["labels"], b["labels"])
            assert np.array_equal(a["observations"], b["observations"])
    for name, value in _parameters(whole[0]).items():
        assert torch.equal(value, again[0].state_dict()[name]), name
    rows = [list(csv.DictReader(open(tmp_path / run / "rounds.csv"))) for run in
            ("whole", "part")]
    assert [r["labels"] for r in rows[0]] == ["8", "16", "24"]
    assert [r["fit_mse"] for r in rows[0]] == [r["fit_mse"] for r in rows[1]]
    # a finished folder reruns nothing
    done = _student()
    assert distil(*done, TINY, seed=1, directory=tmp_path / "whole") == error


def test_episodes_go_on_across_rounds_unless_restarted():
    """Continuing rounds label states later in each episode; restarting ones start anew."""
    for restart, expected in ((False, 12), (True, 4)):
        config = dataclasses.replace(TINY, teacher="references", restart_episodes=restart,
                                     shares=(1.0,))
        learner, env, layout, teacher = _student(config)
        distil(learner, env, layout, teacher, config, seed=0)
        assert env.episode_step.tolist() == [expected] * 2  # nobody fell holding the pose


def test_the_student_fits_the_labels():
    """The mean squared error to reference-following labels falls well below the untrained
    policy's (which holds the current pose: its error is the pose change the labels ask for)."""
    config = dataclasses.replace(TINY, teacher="references", rounds=2, gradient_steps=0)
    untrained = distil(*_student(config), config, seed=0)
    assert np.isnan(untrained)  # no gradient steps, no loss
    learner, env, layout, teacher = _student(config)
    env_config = TrackingEnvConfig(latent_dim=4)
    assert observation_layout(env_config).size == layout.size
    first = pretrain_policy(learner, env, layout, 2, ReferenceFollowing(env, 2), seed=0,
                            rollout_steps=20, batch_size=64)
    fitted = pretrain_policy(learner, env, layout, 600, ReferenceFollowing(env, 2), seed=0,
                             rollout_steps=20, batch_size=64)
    assert fitted < 0.3 * first


def test_train_lowlevel_distils_in_the_run_and_a_rerun_continues(clips, latents, tmp_path):
    """The rounds land in RUN/dagger/ with the run's evaluation after each; a run stopped
    before its first RL checkpoint reruns no round and ends with the uninterrupted numbers."""
    config = tiny_cpu(steps=4, dagger=dataclasses.replace(TINY, teacher="references",
                                                           rounds=2))
    whole = train(fit_lowlevel, config, LowLevelData(clips, latents), tmp_path / "whole")
    train(fit_lowlevel, config, LowLevelData(clips, latents), tmp_path / "part")
    rounds = tmp_path / "part" / "dagger"
    for path in (tmp_path / "part" / "checkpoints").iterdir():
        path.unlink()  # stopped after the rounds, before the RL's first checkpoint
    stamps = {path.name: path.stat().st_mtime_ns for path in rounds.iterdir()}
    resumed = train(fit_lowlevel, config, LowLevelData(clips, latents), tmp_path / "part",
                    resume=True)
    assert {path.name: path.stat().st_mtime_ns for path in rounds.iterdir()} == stamps
    rows = list(csv.DictReader(open(rounds / "rounds.csv")))
    assert [r["round"] for r in rows] == ["0", "1"]
    assert float(rows[-1]["tracking_episodes"]) == config.eval_episodes  # evaluated per round
    assert resumed["eval_tracking_reward_per_step"] == whole["eval_tracking_reward_per_step"]
    assert whole["eval_tracking_reward_per_step"] > 0
