"""The planning teacher (`mocapkit.rl.mppi`): its costs, its seeds, and that it balances."""

from __future__ import annotations

import numpy as np
import pytest

from mocapkit.envs.tracking import TrackingEnv, TrackingEnvConfig
from mocapkit.rl.mppi import MPPIConfig, MPPITracker
from mocapkit.sources.synthetic import standing_clip


def _standing(frames: int = 200, num_envs: int = 1, seed: int = 0) -> TrackingEnv:
    env = TrackingEnv([standing_clip(frames)], num_envs,
                      TrackingEnvConfig(latent_dim=4, init_at_clip_start=True), seed=seed)
    env.reset()
    return env


def test_a_plan_that_falls_costs_more_than_one_that_holds_the_pose():
    """Zero controls (every target at mid-range) fall within 0.3 s; aiming at the reference
    pose holds it for about a second: over 0.6 s the first must cost more, failed frames
    included."""
    env = _standing()
    config = MPPIConfig(candidates=2, horizon=20)
    tracker = MPPITracker(env, config)
    holding = tracker.following(0, 0, config.horizon)
    falling = np.zeros_like(holding)
    costs = tracker.plan_costs(tracker.state_of(0), np.stack([holding, falling]),
                               tracker.reference(0, 0))
    assert costs[1] > costs[0] + config.fail_penalty  # at least one failed frame more
    assert costs[0] < 0.1 * config.horizon  # holding the pose tracks it within 0.1 a frame


def test_the_control_weight_charges_controls_away_from_the_reference_following_ones():
    """With ``control_weight`` w a plan pays w x its controls' mean squared distance from the
    reference-following controls, summed over its frames, on top of the tracking costs."""
    env = _standing()
    plain, weighted = MPPIConfig(candidates=2, horizon=5), MPPIConfig(candidates=2, horizon=5,
                                                                      control_weight=2.0)
    holding = MPPITracker(env, plain).following(0, 0, plain.horizon)
    shifted = (holding + 0.1).clip(-1.0, 1.0)
    candidates = np.stack([holding, shifted])
    costs = {}
    for config in (plain, weighted):
        tracker = MPPITracker(env, config)
        costs[config.control_weight] = tracker.plan_costs(tracker.state_of(0), candidates,
                                                          tracker.reference(0, 0))
    extra = costs[2.0] - costs[0.0]
    assert extra[0] == pytest.approx(0.0, abs=1e-12)
    assert extra[1] == pytest.approx(2.0 * np.square(shifted - holding).mean(axis=1).sum())


def test_same_seed_same_controls():
    first, second, other = (MPPITracker(_standing(), MPPIConfig(candidates=4, horizon=5),
                                        seed=seed) for seed in (3, 3, 4))
    one, two, three = first.act(), second.act(), other.act()
    assert one.shape == (1, 56) and np.array_equal(one, two)
    assert not np.array_equal(one, three)


def test_worker_processes_plan_the_same_controls():
    """Each humanoid's noise is its own: two processes give the controls one does."""
    config = MPPIConfig(candidates=4, horizon=5)
    alone = MPPITracker(_standing(num_envs=3), config, seed=2)
    pooled = MPPITracker(_standing(num_envs=3), config, seed=2, processes=2)
    try:
        for _ in range(2):
            one, two = alone.act(), pooled.act()
            assert np.array_equal(one, two)
            alone.env.step(one)
            pooled.env.step(two)
    finally:
        pooled.close()
    assert pooled._pool is None


def test_a_coarser_rollout_simulation_plans_close_controls():
    """Plans simulated at 0.01 s steps (half the physics) aim at the same pose."""
    fine = MPPITracker(_standing(), MPPIConfig(candidates=8, horizon=10), seed=0)
    coarse = MPPITracker(_standing(), MPPIConfig(candidates=8, horizon=10,
                                                 rollout_timestep=0.01), seed=0)
    assert coarse.rollouts.substeps == 3 and fine.rollouts.substeps == 6
    assert np.abs(fine.act() - coarse.act()).mean() < 0.05


def test_act_plans_for_every_humanoid_and_restart_resets_the_plan():
    env = _standing(num_envs=2)
    tracker = MPPITracker(env, MPPIConfig(candidates=3, horizon=4))
    controls = tracker.act()
    assert controls.shape == (2, 56) and np.all(np.abs(controls) <= 1.0)
    env.step(controls)
    tracker.restart(np.array([1]))
    assert np.allclose(tracker.plans[1], tracker.following(1, int(env.time_step[1]), 4))


@pytest.mark.slow
def test_the_teacher_keeps_the_balanced_stand_up_where_holding_the_pose_falls():
    """Holding the standing pose terminates after about 52 control steps; 32 x 15-step plans
    keep the humanoid within the termination threshold for 100 (3 s)."""
    env = _standing(frames=300)
    tracker = MPPITracker(env, MPPIConfig(candidates=32, horizon=15))
    holding = _standing(frames=300)
    fell_at = None
    for step in range(100):
        _, _, terminated, _, _ = env.step(tracker.act())
        assert not terminated[0], f"terminated at step {step + 1}"
        if fell_at is None:
            pose = tracker.following(0, int(holding.time_step[0]), 1)
            _, _, fell, _, _ = holding.step(pose)
            fell_at = step + 1 if fell[0] else None
    assert fell_at is not None and fell_at < 80
