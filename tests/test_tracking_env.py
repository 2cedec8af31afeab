"""The batched V2020 tracking environment: oracle comparison with dm_control's
MultiClipMocapTracking (reward_type='comic'), API, episode logic and determinism."""

from __future__ import annotations

import numpy as np
import pytest

from mocapkit.envs import observations as obs_lib
from mocapkit.envs.physics import PhysicsState, joint_targets_to_controls
from mocapkit.envs.tracking import TrackingEnv, TrackingEnvConfig
from mocapkit.errors import UsageError
from mocapkit.sources.synthetic import synthetic_clip

ALL_REFERENCE_OBSERVATIONS = tuple(obs_lib.REFERENCE_OBSERVATIONS)


@pytest.fixture(scope="module")
def clips():
    return [synthetic_clip("CLIP_A", 60, seed=1), synthetic_clip("CLIP_B", 90, seed=2),
            synthetic_clip("CLIP_C", 45, seed=3, speed=0.5)]


def make_dm_control_env(clips, h5_path, seed):
    """dm_control's own tracking task on the same clips, read back through its HDF5 loader."""
    from mocapkit.envs.dm_control_tracking import dm_control_tracking_env
    from mocapkit.shards.dm_control_h5 import write_clips_file

    write_clips_file(h5_path, clips)
    env = dm_control_tracking_env(h5_path, [clip.clip_id for clip in clips], seed=seed,
                                  strip_singleton_obs_buffer_dim=True)
    return env, env.task


def test_oracle_matches_dm_control(clips, tmp_path):
    """Same starts and actions: rewards, reward terms, tracking error, episode ends and every
    shared observation equal dm_control's over several episodes stepped side by side."""
    dm_env, task = make_dm_control_env(clips, tmp_path / "clips.h5", seed=3)
    config = TrackingEnvConfig(observation_dtype="float64",
                               reference_observations=ALL_REFERENCE_OBSERVATIONS)
    env = TrackingEnv(clips, 1, config)
    index = env.physics.index
    rng = np.random.default_rng(0)
    worst: dict[str, float] = {}

    def record(name, ours, theirs):
        diff = float(np.max(np.abs(np.ravel(ours) - np.ravel(theirs))))
        worst[name] = max(worst.get(name, 0.0), diff)

    def compare_observations(ours, timestep):
        for name in env.observation_sizes:
            key = "walker/" + name
            if key in timestep.observation:
                record(name, ours[name][0], timestep.observation[key])

    steps, endings = 0, {"terminated": 0, "truncated": 0}
    for episode in range(6):
        timestep = dm_env.reset()
        obs = env.reset_at([task._current_clip_index], [task._time_step])
        compare_observations(obs, timestep)
        # Odd episodes aim the actuators at the next reference pose (long episodes that can
        # reach the clip end); even ones act at random (early terminations).
        while True:
            if episode % 2:
                target = task._clip_reference_features["joints"][task._time_step + 1]
                action = np.clip(joint_targets_to_controls(target, index), -1, 1)
                action = action + rng.normal(0.0, 0.05, 56)
            else:
                action = rng.uniform(-1.0, 1.0, 56)
            timestep = dm_env.step(action)
            obs, reward, terminated, truncated, info = env.step(action[None])
            steps += 1
            channels = task.last_reward_channels
            record("reward", reward[0], timestep.reward)
            for k, term in enumerate(env.reward_terms):
                record(term, info["reward_terms"][0, k], channels[term])
            record("tracking_error", info["tracking_error"][0], task._termination_error)
            compare_observations(info["final_observation"], timestep)
            assert info["time_step"][0] == task._time_step
            dm_terminated = timestep.last() and timestep.discount == 0.0
            dm_truncated = timestep.last() and timestep.discount == 1.0
            assert (terminated[0], truncated[0]) == (dm_terminated, dm_truncated), steps
            if timestep.last():
                endings["terminated" if terminated[0] else "truncated"] += 1
                break
    assert endings["terminated"] > 0 and endings["truncated"] > 0, endings
    assert steps > 60
    print("oracle max |ours - dm_control| over", steps, "steps:", worst)
    for name, diff in worst.items():
        assert diff <= 1e-6, (name, diff)
    shared = {name for name in env.observation_sizes if name in worst}
    assert shared >= set(obs_lib.PROPRIOCEPTION) | set(ALL_REFERENCE_OBSERVATIONS)


def test_controls_map_like_the_v2020_walker(rng):
    from dm_control.locomotion.walkers import cmu_humanoid

    walker = cmu_humanoid.CMUHumanoidPositionControlledV2020()
    env_index = TrackingEnv([synthetic_clip("A", 40)], 1, TrackingEnvConfig()).physics.index
    low, high = env_index.joint_range.T
    pose = rng.uniform(low, high)
    np.testing.assert_allclose(joint_targets_to_controls(pose, env_index),
                               walker.cmu_pose_to_actuation(pose), atol=1e-12)


def run(env, actions):
    """All step outputs for a fixed action sequence."""
    out = [env.reset()]
    for action in actions:
        out.append(env.step(action))
    return out


def test_same_seed_same_numbers_and_another_seed_differs(clips):
    config = TrackingEnvConfig()
    actions = np.random.default_rng(5).uniform(-1, 1, (25, 4, 56))
    first = run(TrackingEnv(clips, 4, config, seed=7), actions)
    second = run(TrackingEnv(clips, 4, config, seed=7), actions)
    for a, b in zip(first[1:], second[1:]):
        np.testing.assert_array_equal(a[1], b[1])
        np.testing.assert_array_equal(a[4]["reward_terms"], b[4]["reward_terms"])
        for name in a[0]:
            np.testing.assert_array_equal(a[0][name], b[0][name])
    other = TrackingEnv(clips, 4, config, seed=8)
    other.reset()
    seven = TrackingEnv(clips, 4, config, seed=7)
    seven.reset()
    assert (other.time_step != seven.time_step).any()


def test_float32_clips_track_like_float64_clips():
    """The dataset reader gives float32 arrays: the table keeps them (half the memory) and the
    reward math runs in float64. Lifted 2 cm so no foot contact switches on float32 rounding."""
    from mocapkit.clip import Clip
    from mocapkit.kinematics import motion_arrays
    from mocapkit.sources.synthetic import synthetic_qpos

    qpos = synthetic_qpos(60, seed=1)
    qpos[:, 2] += 0.02
    arrays = motion_arrays.motion_arrays(qpos, 0.03)
    envs = [TrackingEnv([Clip("A", 0.03, {k: v.astype(dtype) for k, v in arrays.items()})], 2,
                        TrackingEnvConfig(), seed=4) for dtype in ("float32", "float64")]
    assert envs[0].references.tables["joints"].dtype == np.float32
    action = np.random.default_rng(2).uniform(-0.2, 0.2, (2, 56))
    low, high = ([env.reset(), env.step(action)][1] for env in envs)
    assert low[1].dtype == np.float64
    np.testing.assert_allclose(low[4]["reward_terms"], high[4]["reward_terms"], atol=1e-6)
    np.testing.assert_allclose(low[4]["tracking_error"], high[4]["tracking_error"], atol=1e-6)


def test_observation_names_shapes_and_dtypes(clips):
    config = TrackingEnvConfig(reference_observations=("reference_rel_joints",), ref_steps=(1, 3))
    env = TrackingEnv(clips, 3, config)
    obs = env.reset()
    assert list(obs) == list(env.observation_sizes)
    for name, size in env.observation_sizes.items():
        assert obs[name].shape == (3, size) and obs[name].dtype == np.float32, name
    assert env.observation_sizes["reference_rel_joints"] == 2 * 56
    assert env.observation_sizes["reference_rel_root_pos_local"] == 2 * 3
    assert "reference_rel_root_pos_local" not in env.policy_observations
    assert env.value_observations[-1] == "reference_rel_root_pos_local"
    assert set(env.value_observations) == set(obs)
    # At a reference state the walker is on its reference: zero offset and relative joints.
    np.testing.assert_allclose(obs["reference_xy_offset"], 0.0, atol=1e-6)
    np.testing.assert_allclose(obs["reference_latent"], 0.0)
    np.testing.assert_allclose(obs["world_zaxis"][:, 1], 1.0, atol=0.1)  # body y is up
    assert obs["joints_pos"].dtype == np.float32


def test_auto_reset_returns_final_observation(clips):
    env = TrackingEnv(clips, 6, TrackingEnvConfig(), seed=1)
    env.reset()
    rng = np.random.default_rng(0)
    seen_done = False
    for _ in range(30):
        before = env.time_step.copy()
        obs, reward, terminated, truncated, info = env.step(rng.uniform(-1, 1, (6, 56)))
        assert not (terminated & truncated).any()
        np.testing.assert_array_equal(info["time_step"], before + 1)
        np.testing.assert_allclose(reward, info["reward_terms"].sum(axis=1))
        done = terminated | truncated
        final = info["final_observation"]
        for name in obs:
            np.testing.assert_array_equal(obs[name][~done], final[name][~done])
        if done.any():
            seen_done = True
            np.testing.assert_array_equal(env.episode_step[done], 0)
            assert (info["episode_length"][done] > 0).all()
            # Fresh episodes start on their reference, the finished ones had drifted away.
            np.testing.assert_allclose(obs["reference_xy_offset"][done], 0.0, atol=1e-6)
            assert not np.allclose(obs["joints_pos"][done], final["joints_pos"][done])
            assert (info["tracking_error"][terminated] > 0.3).all()
    assert seen_done


def test_clip_end_and_time_limit_truncate(clips):
    never_fail = 1e9
    config = TrackingEnvConfig(termination_threshold=never_fail, init_at_clip_start=True)
    env = TrackingEnv(clips[2:], 2, config)  # CLIP_C: 45 frames, episode ends at frame 39
    env.reset()
    assert (env.time_step == 0).all()
    zeros = np.zeros((2, 56))
    for step in range(1, 40):
        _, _, terminated, truncated, info = env.step(zeros)
        assert not terminated.any()
        assert truncated.all() == (step == 39) and info["clip_end"].all() == (step == 39)
    assert (info["episode_length"] == 39).all()

    limited = TrackingEnv(clips, 2, TrackingEnvConfig(termination_threshold=never_fail,
                                                      time_limit=0.3, init_at_clip_start=True))
    limited.reset()
    truncations = [limited.step(zeros)[3].all() for _ in range(10)]
    assert truncations == [False] * 9 + [True]


def test_episode_starts_follow_dm_control_distribution(clips):
    env = TrackingEnv(clips, 1, TrackingEnvConfig(), clip_weights=[1.0, 2.0, 0.0])
    refs = env.references
    counts = np.array([60, 90, 45]) - 5 - 10  # frames - lookahead - min_steps
    assert refs.num_starts == counts.sum()
    clip, start = refs.sample_starts(np.random.default_rng(0), 20000)
    assert (clip != 2).all()
    expected = counts[1] * 2.0 / (counts[0] + counts[1] * 2.0)
    assert np.mean(clip == 1) == pytest.approx(expected, abs=0.02)
    assert start[clip == 0].max() == counts[0] - 1 and start.min() == 0


def test_latents_are_read_at_t_plus_k(clips):
    latents = [np.arange(len(c.arrays["joints"]))[:, None] * np.ones(4) + 1000 * i
               for i, c in enumerate(clips)]
    env = TrackingEnv(clips, 3, TrackingEnvConfig(latent_dim=4, latent_offset=2),
                      latents=latents)
    obs = env.reset_at([0, 1, 2], [0, 7, 3])
    np.testing.assert_array_equal(obs["reference_latent"][:, 0], [2, 1009, 2005])
    obs = env.step(np.zeros((3, 56)))[0]
    np.testing.assert_array_equal(obs["reference_latent"][:, 0], [3, 1010, 2006])
    with pytest.raises(UsageError, match="latent_dim"):
        TrackingEnv(clips, 1, TrackingEnvConfig(latent_dim=8), latents=latents)


def test_xy_offset_is_in_the_heading_frame():
    state = PhysicsState.zeros(TrackingEnv([synthetic_clip("A", 40)], 1,
                                           TrackingEnvConfig()).physics.model, 1)
    # Root body axes in world: x (left) = -X, y (up) = +Z, z (forward) = +Y: facing +Y.
    state.root_xmat[0] = np.array([[-1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, 1.0, 0.0]])
    state.qpos[0, :3] = (1.0, 1.0, 1.0)
    offset = obs_lib.xy_offset_in_heading_frame(state, np.array([[0.0, 3.0, 1.0]]))
    np.testing.assert_allclose(offset, [[2.0, 1.0]])  # 2 m ahead, 1 m to the left


def test_bad_inputs_raise_usage_errors(clips):
    env = TrackingEnv(clips, 2, TrackingEnvConfig())
    env.reset()
    with pytest.raises(UsageError, match="actions"):
        env.step(np.zeros((3, 56)))
    with pytest.raises(UsageError, match="long enough"):
        TrackingEnv([synthetic_clip("short", 12)], 1, TrackingEnvConfig())
    odd = synthetic_clip("odd", 40, dt=0.0333)
    with pytest.raises(UsageError, match="multiple"):
        TrackingEnv([odd], 1, TrackingEnvConfig())
    with pytest.raises(UsageError, match="unknown reference"):
        TrackingEnv(clips, 1, TrackingEnvConfig(reference_observations=("nope",)))
