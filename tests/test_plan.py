"""`mocapkit plan` (App. F): the scoring, the plan's indexing, the task start, and a short
run end to end with quickstart-size models."""

from __future__ import annotations

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from mocapkit.cli.app import app
from mocapkit.envs import observations as obs_lib
from mocapkit.envs.goal_tasks import GOAL_TASKS, GoalTaskEnv, draw_goals
from mocapkit.envs.humanoid_task import FALL_HEIGHT, HumanoidTaskEnv
from mocapkit.kinematics import v2020
from mocapkit.planning.planner import Plan, PlannerConfig, score_paths, tolerance_scores
from mocapkit.shards.dataset import Dataset

runner = CliRunner()


def test_tolerance_is_one_at_the_goal_and_a_tenth_at_the_margin():
    np.testing.assert_allclose(tolerance_scores(np.array([0.0, 3.0, 6.0]), 3.0),
                               [1.0, 0.1, 1 / (1 + 9 * 2)], rtol=1e-6)  # 1 / (1 + 9 d / margin)


def test_scoring_takes_each_candidate_at_its_best_frame_not_its_last():
    goal = np.array([2.0, 0.0])
    t = np.linspace(0.0, 1.0, 11)[:, None]
    passes_through = np.concatenate([4.0 * t, 0 * t], axis=1)  # reaches x = 2, ends at 4
    stops_short = np.concatenate([1.5 * t, 0 * t], axis=1)  # ends 0.5 m short
    wanders = np.concatenate([0 * t, 3.0 * t], axis=1)
    scores = score_paths(np.stack([stops_short, passes_through, wanders]), goal, margin=3.0)
    assert int(np.argmax(scores)) == 1 and scores[1] == pytest.approx(1.0)
    last_frame = np.linalg.norm(np.stack([stops_short, passes_through])[:, -1] - goal, axis=-1)
    assert last_frame[0] < last_frame[1]  # by its last frame the other would have won


def test_the_plan_is_executed_from_its_offset():
    latents = np.arange(2 * 10 * 1, dtype=float).reshape(2, 10, 1)
    paths = np.arange(2 * 11 * 2, dtype=float).reshape(2, 11, 2)
    plan = Plan(now=40, plan_offset=6, latents=latents, paths=paths,
                qpos=np.zeros((11, v2020.NQ)), scores=np.array([0.1, 0.9]), best=1)
    # step 0 after the re-plan is frame 40; latent index 0 is frame 40 - 6 + 1 = 35
    assert plan.latent_for(0, latent_offset=1)[0] == latents[1, 6, 0]  # frame 41
    assert plan.latent_for(2, latent_offset=1)[0] == latents[1, 8, 0]  # frame 43
    np.testing.assert_array_equal(plan.xy_for(0), paths[1, 6])  # frame 40
    with pytest.raises(Exception, match="too short"):
        PlannerConfig(horizon=10, replan_every=8, plan_offset=6).check_executable(1)


def test_goals_follow_the_bisk_tasks():
    rng = np.random.default_rng(0)
    spheres = draw_goals(GOAL_TASKS["gotosphere"], rng, 100)
    np.testing.assert_allclose(np.linalg.norm(spheres, axis=-1), 4.0)
    targets = draw_goals(GOAL_TASKS["gototargets"], rng, 400)
    assert np.abs(targets).max() <= 8.0 and np.abs(targets).max() > 7.5


def test_gototargets_counts_goals_and_shows_the_next_one_at_once():
    env = GoalTaskEnv(GOAL_TASKS["gototargets"], 2, seed=1, episode_steps=3, start_noise=False)
    observed = env.reset()
    assert observed["targets"].shape == (2, 6)
    neck = env.lower_neck[:, :2].copy()
    # facing +x, the torso frame's axes: a goal 1 m ahead reads as 1 m along one axis only
    env.goals[0, 0] = neck[0] + [1.0, 0.0]
    ahead = env.targets()[0, :3]
    assert np.linalg.norm(ahead) == pytest.approx(1.0, abs=1e-6)
    env.goals[1, 0] = neck[1] + [0.1, 0.0]  # within the 0.5 m tolerance
    following = env.goals[1, 1].copy()
    observed, reward, terminated, truncated, info = env.step(np.zeros((2, 56)))
    assert reward.tolist() == [0.0, 1.0] and info["reached"].tolist() == [False, True]
    np.testing.assert_array_equal(env.goals[1, 0], following)  # the next goal moved up
    assert not terminated.any() and env.reached_count.tolist() == [0, 1]
    for _ in range(2):
        observed, reward, terminated, truncated, info = env.step(np.zeros((2, 56)))
    assert truncated.all()  # 3 steps: the episode's end


def test_the_task_start_stands_on_its_feet_and_feeds_the_low_level():
    env = HumanoidTaskEnv(3, seed=0, start_noise=False)
    env.reset()
    assert (env.lower_neck[:, 2] > FALL_HEIGHT + 0.4).all() and not env.fallen.any()
    feet = [data.ncon for data in env.physics.datas]
    assert min(feet) >= 2  # both feet touch the floor
    noisy = HumanoidTaskEnv(3, seed=0)
    noisy.reset()
    spread = noisy.qpos - env.qpos
    assert 0.0 < np.abs(spread[:, 7:]).max() <= 0.1
    observations = env.lowlevel_observations(np.zeros((3, 2)))
    for name, size in obs_lib.PROPRIOCEPTION.items():
        assert observations[name].shape == (3, size)
    ahead = env.xy_offset_to(env.qpos[:, :2] + [[1.0, 0.0]] * 3)  # it faces +x
    np.testing.assert_allclose(ahead, [[1.0, 0.0]] * 3, atol=1e-6)
    for _ in range(40):  # mid-range pose targets: it falls
        env.step(np.zeros((3, 56)))
    assert env.fallen.all()


@pytest.fixture(scope="module")
def models(humanoid_models):
    return humanoid_models


@pytest.mark.slow
def test_plan_runs_end_to_end_and_continues_a_rerun(models, tmp_path):
    out = tmp_path / "plan"
    args = ["plan", "--task", "gototargets", "--prior", str(models / "prior"), "--out",
            str(out), "--episode-steps", "24", "--candidates", "8", "--horizon", "16"]
    result = runner.invoke(app, args + ["--episodes", "1", "--lowlevel",
                                        str(models / "lowlevel")])
    assert result.exit_code == 0, result.output
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["follower"] == "physics" and metrics["episodes"] == 1
    first = np.load(out / "episodes" / "episode-000.npz")
    assert first["qpos"].shape == (25, v2020.NQ) and (out / "plans.png").stat().st_size > 0
    assert Dataset.open(out / "motion").clip_ids == ["plan_000"]

    more = runner.invoke(app, args + ["--episodes", "2", "--lowlevel", str(models / "lowlevel")])
    assert more.exit_code == 0, more.output
    assert "episode 0" not in more.output and "episode 1" in more.output  # the first kept
    np.testing.assert_array_equal(np.load(out / "episodes" / "episode-000.npz")["qpos"],
                                  first["qpos"])
    assert Dataset.open(out / "motion").clip_ids == ["plan_000", "plan_001"]

    other = runner.invoke(app, args + ["--episodes", "2"])  # kinematic: another job
    assert other.exit_code == 2 and "holds another plan job" in other.output


@pytest.mark.slow
def test_the_kinematic_follower_executes_the_decoded_plan(models, tmp_path):
    out = tmp_path / "kinematic"
    result = runner.invoke(app, ["plan", "--task", "gotosphere", "--prior",
                                 str(models / "prior"), "--out", str(out), "--episode-steps", "40",
                                 "--episodes", "2", "--seed", "3"])
    assert result.exit_code == 0, result.output
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["follower"] == "kinematic"
    assert 0.0 < metrics["max_root_speed"] < 5.0
    episode = np.load(out / "episodes" / "episode-001.npz")
    step = np.linalg.norm(np.diff(episode["qpos"][:, :2], axis=0), axis=-1)
    # the root moves at most at the capped speed (plus the re-anchoring at a re-plan)
    assert step.max() <= metrics["max_root_speed"] * v2020.CONTROL_TIMESTEP * 1.5 + 1e-6


@pytest.mark.slow
def test_latent_control_drives_a_goal_task_through_the_low_level(models):
    from mocapkit.envs.humanoid_task import LatentControl
    from mocapkit.runs import load_run

    lowlevel = load_run(models / "lowlevel")
    env = LatentControl(GoalTaskEnv(GOAL_TASKS["gotosphere"], 2, seed=0), lowlevel)
    env.reset()
    latents = np.zeros((2, lowlevel.latent_size), np.float32)
    expected = lowlevel.act(env.env.lowlevel_observations(np.zeros((2, 2))), latents)
    before = env.env.physics.get_state()
    observed, reward, terminated, truncated, info = env.step(latents)
    # the same as stepping the task with the low level's actions by hand
    twin = GoalTaskEnv(GOAL_TASKS["gotosphere"], 2, seed=0)
    twin.reset()
    twin.physics.set_state(before)
    twin.episode_step[:] = 0
    by_hand = twin.step(expected.numpy())[0]
    np.testing.assert_array_equal(observed["targets"], by_hand["targets"])
    assert observed["joints_pos"].shape == (2, 56) and reward.shape == (2,)


def test_shipped_is_a_clear_error_where_nothing_ships(tmp_path, monkeypatch):
    monkeypatch.setenv("MOCAPKIT_SHIPPED_HUMANOID", str(tmp_path / "no-bundle"))
    result = runner.invoke(app, ["plan", "--task", "gotosphere", "--prior", "shipped",
                                 "--out", str(tmp_path / "plan")])
    assert result.exit_code == 2
    assert "--prior shipped: no humanoid prior ships" in " ".join(result.output.split())


@pytest.mark.slow
def test_a_vae_that_did_not_make_the_prior_s_latents_is_refused(models, tmp_path):
    other = tmp_path / "other-vae"
    trained = runner.invoke(app, ["train", "vae", "--data", str(models / "data"), "--out",
                                  str(other), "--steps", "2", "--batch-size", "4", "--window",
                                  "32", "--channels", "16", "--seed", "5", "--device", "cpu"])
    assert trained.exit_code == 0, trained.output
    result = runner.invoke(app, ["plan", "--task", "gotosphere", "--prior",
                                 str(models / "prior"), "--vae", str(other), "--out",
                                 str(tmp_path / "plan"), "--episode-steps", "8"])
    assert result.exit_code == 1 and "VAE" in result.output, result.output
    assert not (tmp_path / "plan").exists()
