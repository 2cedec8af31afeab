"""The goal-reaching ant: the batched ant against gymnasium-robotics' AntMaze ant (same states,
same actions -> same observations), the goal task (goal law, reward by hand, flips,
truncation), PPO pieces (GAE, running normaliser, yaw-invariant features), exact resume and
`train antgoal` through the CLI, and the shipped policy."""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from mocapkit.cli.app import app
from mocapkit.envs.ant import FRAME_SKIP, AntBatch, ant_xml_path
from mocapkit.envs.antgoal import (
    AntGoalConfig,
    AntGoalEnv,
    evaluate_goal_reaching,
    sample_goal_offsets,
    torso_up_z,
)
from mocapkit.errors import UsageError
from mocapkit.fileio import sha256_file
from mocapkit.offline.envs import make_env
from mocapkit.rl.antgoal import (
    AntGoalData,
    AntGoalTrainConfig,
    goal_inputs,
    goal_inputs_numpy,
    train_antgoal,
)
from mocapkit.rl.goal_policy import load_antgoal_policy, ship_policy, shipped_policy_path
from mocapkit.rl.ppo import PPOConfig, RunningNorm, gae
from mocapkit.runs import load_run
from mocapkit.train.run_dir import RunDir, load_checkpoint

from cli_helpers import read_log

OPEN_MAP = [[0, 0, 0, 0, 0], [0, 0, 0, 0, 0], [0, 0, "r", 0, 0], [0, 0, 0, 0, "g"],
            [0, 0, 0, 0, 0]]
"""An AntMaze map without blocks: gymnasium-robotics' AntMazeEnv in an open arena."""


def yaw_quaternion(angle: float) -> np.ndarray:
    return np.array([math.cos(angle / 2), 0.0, 0.0, math.sin(angle / 2)])


def quaternion_multiply(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    w1, x1, y1, z1 = a
    w2, x2, y2, z2 = b
    return np.array([w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2, w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                     w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2, w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2])


# -- the ant against gymnasium-robotics ------------------------------------------------------------
ANT_REACH = 1.5
"""m: no part of the ant is farther than this from the torso centre in xy (legs 1.2 m)."""


def distance_to_blocks(model, xy: np.ndarray) -> float:
    """m from ``xy`` to the nearest maze block (box geoms ``block_*``) in the plane."""
    nearest = math.inf
    for geom in range(model.ngeom):
        if model.geom(geom).name.startswith("block"):
            gap = np.abs(xy - model.geom_pos[geom][:2]) - model.geom_size[geom][:2]
            nearest = min(nearest, float(np.linalg.norm(np.maximum(gap, 0.0))))
    return nearest


def compare_with_antmaze(env, steps: int, seed: int) -> tuple[float, int]:
    """(max |our observation - AntMaze's|, steps compared) from AntMaze's reset state under
    random actions (some outside [-1, 1]); stops once the ant could touch a maze block."""
    obs, _ = env.reset(seed=seed)
    model = env.unwrapped.ant_env.model
    ants = AntBatch(2)
    ants.reset(np.array([1]), obs["achieved_goal"][None])  # AntMaze's reset, at its xy
    error = float(np.abs(ants.observations()[1] - obs["observation"]).max())
    rng = np.random.default_rng(seed)
    compared = 0
    for _ in range(steps):
        if distance_to_blocks(model, obs["achieved_goal"]) < ANT_REACH:
            break
        action = rng.uniform(-1.3, 1.3, size=8)
        obs, *_ = env.step(action)
        ants.step(np.stack([np.zeros(8), action]))
        error = max(error, float(np.abs(ants.observations()[1] - obs["observation"]).max()),
                    float(np.abs(ants.xy[1] - obs["achieved_goal"]).max()))
        compared += 1
    env.close()
    return error, compared


def test_ant_matches_gymnasium_robotics_antmaze_umaze():
    """Same start state and actions as the real AntMaze_UMaze-v4: the same 27-d observations
    and achieved goals, bit for bit, until the ant touches a wall (our arena has none)."""
    error, compared = compare_with_antmaze(make_env("AntMaze_UMaze-v4"), 100, seed=2)
    assert compared >= 30
    assert error == 0.0


def test_ant_matches_antmaze_in_an_open_arena():
    """AntMazeEnv with a block-free map (its construction, our arena): 400 steps identical."""
    env = make_env("AntMaze_UMaze-v4", maze_map=OPEN_MAP)
    error, compared = compare_with_antmaze(env, 400, seed=5)
    assert compared == 400
    assert error <= 1e-9


def test_ant_model_is_antmaze_s_and_state_round_trips():
    env = make_env("AntMaze_UMaze-v4")
    env.reset(seed=0)
    ant_env = env.unwrapped.ant_env
    ants = AntBatch(3)
    assert ant_env.frame_skip == FRAME_SKIP and ants.control_timestep == pytest.approx(ant_env.dt)
    assert ants.model.opt.timestep == ant_env.model.opt.timestep
    assert ants.model.opt.integrator == ant_env.model.opt.integrator
    np.testing.assert_array_equal(ants.init_qpos[2:], ant_env.init_qpos[2:])
    assert str(ant_xml_path()).endswith("gymnasium/envs/mujoco/assets/ant.xml")
    env.close()
    rng = np.random.default_rng(0)
    ants.reset(np.arange(3), rng.normal(size=(3, 2)))
    for _ in range(5):
        ants.step(rng.uniform(-1, 1, size=(3, 8)))
    saved = ants.get_state()
    actions = rng.uniform(-1, 1, size=(4, 3, 8))
    for a in actions:
        ants.step(a)
    expected = ants.observations()
    ants.set_state(saved)
    for a in actions:
        ants.step(a)
    np.testing.assert_array_equal(ants.observations(), expected)


# -- the goal task ---------------------------------------------------------------------------------
def test_goal_offsets_follow_minari_s_law():
    offsets = sample_goal_offsets(np.random.default_rng(0), 200_000, 10.0)
    distance = np.linalg.norm(offsets, axis=-1)
    angle = np.arctan2(offsets[:, 1], offsets[:, 0])
    # distance / 10 ~ U(0, 1) (uniform in radius, not in area): its deciles are 0.1, 0.2, ...
    np.testing.assert_allclose(np.quantile(distance / 10.0, np.linspace(0.1, 0.9, 9)),
                               np.linspace(0.1, 0.9, 9), atol=5e-3)
    assert distance.max() <= 10.0
    hist, _ = np.histogram(angle, bins=12, range=(-np.pi, np.pi))
    np.testing.assert_allclose(hist / len(angle), 1 / 12, atol=3e-3)
    env = AntGoalEnv(500, seed=1)
    obs = env.reset()
    np.testing.assert_allclose(obs[:, 27:], env.goals - env.ants.xy)
    assert np.linalg.norm(obs[:, 27:], axis=-1).max() <= 10.0
    np.testing.assert_array_equal(AntGoalEnv(4, seed=7).reset(), AntGoalEnv(4, seed=7).reset())


def test_reward_is_ten_times_the_progress_and_a_reached_goal_moves():
    config = AntGoalConfig(success_bonus=2.0)
    env = AntGoalEnv(2, config, seed=0)
    env.reset()
    env.goals[:] = [[3.0, 4.0], [-1.0, 0.0]]  # 5 m and 1 m from the origin
    actions = np.tile(np.linspace(-0.8, 0.8, 8), (2, 1))
    probe = AntBatch(2)  # the same step outside the env, by hand
    probe.reset(np.arange(2))
    probe.step(actions)
    after = np.linalg.norm(env.goals - probe.xy, axis=-1)
    obs, reward, terminated, truncated, info = env.step(actions)
    np.testing.assert_allclose(reward, 10.0 * (np.array([5.0, 1.0]) - after), rtol=1e-12)
    np.testing.assert_allclose(obs[:, :27], probe.observations())
    assert not info["reached"].any() and not terminated.any() and not truncated.any()
    # a goal 0.1 m from where the ant will be: reached, bonus, a new goal from the new xy
    env.reset()
    probe.reset(np.arange(2))
    probe.step(actions)
    env.goals[:] = probe.xy + [[0.1, 0.0], [5.0, 0.0]]
    before = np.linalg.norm(env.goals - env.ants.xy, axis=-1)
    obs, reward, _, _, info = env.step(actions)
    np.testing.assert_array_equal(info["reached"], [True, False])
    np.testing.assert_allclose(reward, 10.0 * (before - [0.1, 5.0]) + [2.0, 0.0], atol=1e-9)
    assert not np.allclose(env.goals[0], probe.xy[0] + [0.1, 0.0])
    assert np.linalg.norm(obs[0, 27:]) <= 10.0
    assert info["episode_goals"][0] == 1


def test_flipped_ants_terminate_and_episodes_truncate():
    env = AntGoalEnv(2, AntGoalConfig(episode_steps=3), seed=0)
    env.reset()
    flipped = env.ants.qpos.copy()
    flipped[0, 3:7] = [0.0, 1.0, 0.0, 0.0]  # upside down (180 deg about x)
    flipped[0, 2] = 0.3
    env.ants.place(np.arange(2), flipped, np.zeros((2, 14)))
    assert torso_up_z(env.ants.qpos[0]) == pytest.approx(-1.0)
    before = np.linalg.norm(env.goals - env.ants.xy, axis=-1)
    obs, reward, terminated, truncated, info = env.step(np.zeros((2, 8)))
    after = np.linalg.norm(info["final_observation"][:, 27:], axis=-1)
    np.testing.assert_allclose(reward, 10.0 * (before - after) - [50.0, 0.0], atol=1e-9)
    np.testing.assert_array_equal(terminated, [True, False])
    assert not truncated.any()
    assert obs[0, 0] == pytest.approx(0.75) and env.steps[0] == 0  # restarted
    for _ in range(2):
        obs, _, terminated, truncated, info = env.step(np.zeros((2, 8)))
    np.testing.assert_array_equal(truncated, [False, True])
    assert info["episode_length"][1] == 3 and env.steps[1] == 0
    assert info["final_observation"][1, 0] != pytest.approx(0.75)  # the last state, not reset


def test_evaluation_counts_steps_to_the_goal():
    """A goal at the start is reached at step 1; a 9 m goal is not reached by zero actions."""
    goals = np.array([[0.1, 0.0], [9.0, 0.0]])
    result = evaluate_goal_reaching(lambda obs, goal: np.zeros((len(obs), 8)), goals, 50)
    assert result["success_rate"] == 0.5 and result["mean_steps_to_goal"] == 1.0
    assert result["mean_final_distance"] == pytest.approx((0.1 + 9.0) / 2, abs=0.1)


# -- PPO pieces --------------------------------------------------------------------------------
def test_gae_by_hand():
    gamma, lam = 0.9, 0.5
    rewards = torch.tensor([[1.0], [2.0], [3.0]])
    values = torch.tensor([[0.5], [1.0], [1.5], [2.0]])
    terminated = torch.tensor([[False], [False], [False]])
    truncated = torch.tensor([[False], [True], [False]])
    final_values = torch.tensor([[0.0], [4.0], [0.0]])
    advantages, returns = gae(rewards, values, terminated, truncated, final_values, gamma, lam)
    d2 = 3.0 + gamma * 2.0 - 1.5
    d1 = 2.0 + gamma * 4.0 - 1.0  # truncated: bootstrap from V(final), no accumulation
    d0 = 1.0 + gamma * 1.0 - 0.5
    np.testing.assert_allclose(advantages[:, 0], [d0 + gamma * lam * d1, d1, d2], rtol=1e-6)
    np.testing.assert_allclose(returns, advantages + values[:-1])
    terminated[1, 0], truncated[1, 0] = True, False
    advantages, _ = gae(rewards, values, terminated, truncated, final_values, gamma, lam)
    assert advantages[1, 0].item() == pytest.approx(2.0 - 1.0)


def test_running_norm_equals_the_statistics_of_everything_seen():
    rng = np.random.default_rng(0)
    batches = [rng.normal(3.0, 2.0, size=(n, 4)) for n in (5, 17, 40)]
    norm = RunningNorm(4)
    for batch in batches:
        norm.update(torch.from_numpy(batch))
    seen = np.concatenate(batches)
    np.testing.assert_allclose(norm.mean.numpy(), seen.mean(0), rtol=1e-12)
    np.testing.assert_allclose(norm.var.numpy(), seen.var(0), rtol=1e-12)
    x = torch.from_numpy(seen[:3])
    np.testing.assert_allclose(norm(x).numpy(), (seen[:3] - seen.mean(0)) / seen.std(0),
                               rtol=1e-5)


def test_goal_features_do_not_depend_on_the_world_yaw():
    """Rotating the whole scene about world z (torso orientation, linear velocity, goal
    vector) leaves the features unchanged."""
    rng = np.random.default_rng(0)
    obs = rng.normal(size=(6, 27))
    obs[:, 1:5] /= np.linalg.norm(obs[:, 1:5], axis=-1, keepdims=True)
    goal = rng.normal(size=(6, 2)) * 3
    angle = 1.1
    c, s = math.cos(angle), math.sin(angle)
    turned = obs.copy()
    turned[:, 1:5] = [quaternion_multiply(yaw_quaternion(angle), q) for q in obs[:, 1:5]]
    turned[:, 13:15] = obs[:, 13:15] @ np.array([[c, s], [-s, c]])
    turned_goal = goal @ np.array([[c, s], [-s, c]])
    features = goal_inputs(torch.from_numpy(obs), torch.from_numpy(goal))
    turned_features = goal_inputs(torch.from_numpy(turned), torch.from_numpy(turned_goal))
    assert features.shape == (6, 35)
    np.testing.assert_allclose(features.numpy(), turned_features.numpy(), atol=1e-12)
    # and they do depend on where the goal is relative to the ant's heading
    other = goal_inputs(torch.from_numpy(obs), torch.from_numpy(goal[:, ::-1].copy()))
    assert not torch.allclose(features, other)


def test_the_numpy_actor_computes_the_torch_actor_s_actions():
    """`GoalReachingPolicy.act` runs `NumpyGoalActor` (numpy features, float32 MLP): the same
    features as `goal_inputs` and the same actions as the torch `GoalActor`, also for a
    torso with a vertical x axis (the heading fallback)."""
    rng = np.random.default_rng(1)
    obs = rng.normal(size=(64, 27))
    obs[:, 1:5] /= np.linalg.norm(obs[:, 1:5], axis=-1, keepdims=True)
    obs[0, 1:5] = [math.cos(math.pi / 4), 0.0, -math.sin(math.pi / 4), 0.0]  # x axis up
    goal = rng.normal(size=(64, 2)) * 4
    torch_features = goal_inputs(torch.from_numpy(obs), torch.from_numpy(goal)).numpy()
    np.testing.assert_allclose(goal_inputs_numpy(obs, goal), torch_features, atol=1e-12)
    policy = load_antgoal_policy()
    with torch.no_grad():
        mean, std = policy.actor(torch.from_numpy(obs), torch.from_numpy(goal))
    np.testing.assert_allclose(policy.act(obs, goal), mean.clamp(-1, 1).numpy(), atol=1e-5)
    noisy = policy.act(obs, goal, deterministic=False, rng=np.random.default_rng(0))
    expected = mean.numpy() + std.numpy() * np.random.default_rng(0).standard_normal((64, 8))
    np.testing.assert_allclose(noisy, np.clip(expected, -1, 1), atol=1e-5)


# -- training ---------------------------------------------------------------------------------
def tiny_config(**overrides) -> AntGoalTrainConfig:
    ppo = PPOConfig(unroll=8, epochs=2, minibatches=2, hidden=16, layers=2)
    per = ppo.steps_per_iteration
    base = AntGoalTrainConfig(steps=3 * per, batch_size=4, ppo=ppo, checkpoint_every=per,
                              log_every=per, eval_every=3 * per, eval_goals=4, eval_steps=20,
                              device="cpu", task=AntGoalConfig(episode_steps=12))
    return dataclasses.replace(base, **overrides)


def test_resume_continues_exactly(tmp_path):
    config = tiny_config()
    straight = train_antgoal(config, tmp_path / "straight")
    per = config.ppo.steps_per_iteration
    train_antgoal(dataclasses.replace(config, steps=per), tmp_path / "parts")
    resumed = train_antgoal(config, tmp_path / "parts", resume=True)
    a = load_checkpoint(RunDir(tmp_path / "straight").final_checkpoint)["model"]
    b = load_checkpoint(RunDir(tmp_path / "parts").final_checkpoint)["model"]
    assert a.keys() == b.keys()
    for name in a:
        torch.testing.assert_close(a[name], b[name], rtol=0, atol=0, msg=name)
    rows_a = read_log(tmp_path / "straight")
    rows_b = read_log(tmp_path / "parts")
    columns = ["step", "loss", "policy_loss", "value_loss", "approx_kl",
               "train_reward_per_step"]
    assert [[r[c] for c in columns] for r in rows_a] == [[r[c] for c in columns] for r in rows_b]
    for key in ("success_rate", "mean_final_distance", "noisy_mean_final_distance"):
        assert straight[key] == resumed[key]


def test_init_from_warm_starts_a_new_run(tmp_path):
    config = tiny_config()
    train_antgoal(config, tmp_path / "first")
    first = load_checkpoint(RunDir(tmp_path / "first").final_checkpoint)
    warm = dataclasses.replace(config, steps=config.ppo.steps_per_iteration,
                               init_from=str(tmp_path / "first"),
                               task=dataclasses.replace(config.task, flip_penalty=500.0))
    start = AntGoalData(init_from=load_run(tmp_path / "first"))
    train_antgoal(warm, tmp_path / "warm", data=start)
    second = load_checkpoint(RunDir(tmp_path / "warm").final_checkpoint)
    assert second["provenance"]["init_from_sha256"] == sha256_file(
        RunDir(tmp_path / "first").final_checkpoint)
    # the normaliser went on from the first run's statistics: one more unroll counted
    assert second["model"]["normalizer.count"] == (first["model"]["normalizer.count"]
                                                   + config.samples_per_iteration)
    with pytest.raises(UsageError, match="do not fit"):
        train_antgoal(dataclasses.replace(warm, ppo=dataclasses.replace(config.ppo, hidden=8)),
                      tmp_path / "misfit", data=start)


def test_train_antgoal_cli_writes_a_loadable_run(tmp_path):
    out = tmp_path / "run"
    result = CliRunner().invoke(app, ["train", "antgoal", "--out", str(out), "--samples", "64",
                                      "--envs", "4", "--unroll", "8", "--epochs", "1",
                                      "--minibatches", "2", "--hidden", "16", "--device", "cpu",
                                      "--eval-every", "32", "--eval-goals", "3",
                                      "--eval-steps", "10"])
    assert result.exit_code == 0, result.output
    metrics = json.loads((out / "metrics.json").read_text())
    assert {"success_rate", "mean_steps_to_goal", "noisy_success_rate"} <= metrics.keys()
    assert metrics["env_samples"] == 64 and metrics["steps"] == 4
    assert (out / "curves.png").stat().st_size > 0
    assert "train antgoal --out" in (out / "commands.txt").read_text()
    loaded = load_run(out)  # the antgoal kind: the frozen policy of checkpoints/final.pt
    assert loaded.checkpoint_sha256 == sha256_file(out / "checkpoints" / "final.pt")
    for path in (out, out / "best"):
        policy = load_antgoal_policy(path)
        actions = policy.act(np.zeros((3, 27)), np.ones((3, 2)))
        assert actions.shape == (3, 8) and actions.dtype == np.float32
        assert np.abs(actions).max() <= 1.0
    shipped = ship_policy(out, tmp_path / "shipped")
    assert {"success_rate", "noisy_success_rate", "env_samples"} <= shipped.keys()
    assert "train antgoal --out" in (tmp_path / "shipped" / "command.txt").read_text()
    assert load_antgoal_policy(tmp_path / "shipped").metrics["success_rate"] == shipped[
        "success_rate"]
    # resuming with a larger total continues the same run; other settings are refused
    again = CliRunner().invoke(app, ["train", "antgoal", "--resume", str(out), "--samples",
                                     "96"])
    assert again.exit_code == 0, again.output
    assert json.loads((out / "metrics.json").read_text())["env_samples"] == 96
    refused = CliRunner().invoke(app, ["train", "antgoal", "--resume", str(out), "--epochs", "3"])
    assert refused.exit_code == 2
    assert "Example:" in CliRunner().invoke(app, ["train", "antgoal", "--help"]).output


@pytest.mark.slow
def test_training_improves_goal_reaching(tmp_path):
    """180 PPO iterations (~0.7M samples, about 6 CPU minutes) of the default settings:
    evaluation success and final distance to the goals beyond the untrained policy's
    (measured: 29 % and 2.6 m after 180 iterations; 16 % and 4.7 m after 120; untrained 4-10 %
    and 5.2 m; 45 % after 250)."""
    ppo = PPOConfig()
    per = ppo.steps_per_iteration
    config = AntGoalTrainConfig(steps=180 * per, checkpoint_every=180 * per,
                                log_every=10 * per, eval_every=180 * per, device="cpu")
    untrained = train_antgoal(dataclasses.replace(config, steps=per), tmp_path / "untrained")
    trained = train_antgoal(config, tmp_path / "trained")
    assert trained["success_rate"] >= untrained["success_rate"] + 0.12
    assert trained["mean_final_distance"] <= untrained["mean_final_distance"] - 1.5


# -- the shipped policy -------------------------------------------------------------------------
def test_shipped_policy_reaches_a_near_goal():
    path = shipped_policy_path()
    assert (path / "policy.pt").stat().st_size < 2 * 1024 * 1024
    assert (path / "command.txt").read_text().strip()
    policy = load_antgoal_policy()
    metrics = json.loads((path / "metrics.json").read_text())
    assert 0.0 <= metrics["success_rate"] <= 1.0
    rng = np.random.default_rng(0)
    angles = rng.uniform(0, 2 * np.pi, size=4)
    goals = 1.5 * np.stack([np.cos(angles), np.sin(angles)], axis=-1)
    result = evaluate_goal_reaching(policy.act, goals, max_steps=200)
    assert result["success_rate"] == 1.0


def test_shipped_policy_reaches_antmaze_s_own_goal_in_gymnasium_robotics():
    """In the real AntMazeEnv (block-free map, D4RL settings), fed AntMaze's observation and
    desired_goal - achieved_goal, the shipped policy reaches AntMaze's own goal (~8-10 m
    away), with Minari's N(0, 0.2^2) action noise, by AntMaze's own success flag."""
    policy = load_antgoal_policy()
    env = make_env("AntMaze_UMaze-v4", maze_map=OPEN_MAP)
    rng = np.random.default_rng(0)
    obs, info = env.reset(seed=1)
    assert np.linalg.norm(obs["desired_goal"] - obs["achieved_goal"]) > 7.0
    for _ in range(400):
        action = policy.act(obs["observation"][None],
                            (obs["desired_goal"] - obs["achieved_goal"])[None])[0]
        obs, _, _, _, info = env.step(np.clip(action + 0.2 * rng.standard_normal(8), -1, 1))
        if info["success"]:
            break
    env.close()
    assert info["success"]
