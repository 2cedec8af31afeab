"""One shape for the batched environments (`mocapkit.envs.vector`): every episodic environment
is a `VectorEnv` whose step is a `VectorStep` and whose state restores bit for bit, every
simulator batch a `PhysicsBatch`."""

from __future__ import annotations

import numpy as np
import pytest

from mocapkit.envs.ant import AntBatch
from mocapkit.envs.antgoal import AntGoalEnv
from mocapkit.envs.humanoid_task import HumanoidTaskEnv, standing_qpos
from mocapkit.envs.physics import HumanoidBatch
from mocapkit.envs.tracking import TrackingEnv, TrackingEnvConfig
from mocapkit.envs.transfer_tasks import TRANSFER_TASKS, make_transfer_task
from mocapkit.envs.vector import PhysicsBatch, VectorEnv, VectorStep
from mocapkit.kinematics import v2020
from mocapkit.sources.synthetic import synthetic_clip

ENVS = ("tracking", "antgoal", "humanoid", *TRANSFER_TASKS)


def make(name: str, num_envs: int = 2):
    if name == "tracking":
        clips = [synthetic_clip("CLIP_A", 60, seed=1), synthetic_clip("CLIP_B", 90, seed=2)]
        return TrackingEnv(clips, num_envs, TrackingEnvConfig(), seed=3)
    if name == "antgoal":
        return AntGoalEnv(num_envs, seed=3)
    if name == "humanoid":
        return HumanoidTaskEnv(num_envs, seed=3)
    return make_transfer_task(name, num_envs, seed=3)


def observations_equal(first, second) -> bool:
    if isinstance(first, dict):
        return first.keys() == second.keys() and all(np.array_equal(first[k], second[k])
                                                    for k in first)
    return np.array_equal(first, second)


@pytest.mark.parametrize("name", ENVS)
def test_every_environment_has_the_one_shape_and_restores_its_state(name):
    env = make(name)
    assert isinstance(env, VectorEnv)
    rng = np.random.default_rng(0)
    actions = 0.3 * rng.uniform(-1, 1, size=(8, env.num_envs, env.action_size))
    env.reset()
    for action in actions[:3]:
        step = env.step(action)
    assert isinstance(step, VectorStep)
    assert step.reward.shape == step.terminated.shape == step.truncated.shape == (env.num_envs,)
    assert step.terminated.dtype == bool and step.truncated.dtype == bool
    saved = env.get_state()
    later = [env.step(action) for action in actions[3:]]
    env.reset()  # new goals, layouts, spheres, starts: the restore must bring the old back
    env.step(actions[0])
    env.set_state(saved)
    again = [env.step(action) for action in actions[3:]]
    for first, second in zip(later, again):
        assert observations_equal(first.observations, second.observations)
        np.testing.assert_array_equal(first.reward, second.reward)
        np.testing.assert_array_equal(first.terminated, second.terminated)


@pytest.mark.parametrize("name", ("tracking", "antgoal", "humanoid", "gototargets"))
def test_reset_of_some_environments_leaves_the_others(name):
    env = make(name, num_envs=3)
    env.reset()
    for _ in range(2):
        env.step(np.zeros((3, env.action_size)))
    qpos = (env.ants.qpos if name == "antgoal" else env.physics.state.qpos).copy()
    env.reset(np.array([1]))
    after = env.ants.qpos if name == "antgoal" else env.physics.state.qpos
    np.testing.assert_array_equal(after[[0, 2]], qpos[[0, 2]])
    assert not np.array_equal(after[1], qpos[1])


def test_the_simulator_batches_have_the_one_shape():
    for batch, qpos, qvel in ((AntBatch(2), None, None),
                              (HumanoidBatch(2), standing_qpos(), np.zeros(v2020.NV))):
        assert isinstance(batch, PhysicsBatch)
        if qpos is None:
            qpos, qvel = batch.init_qpos, np.zeros(batch.model.nv)
        batch.place(np.arange(2), np.stack([qpos, qpos]), np.stack([qvel, qvel]))
        saved = batch.get_state()
        controls = np.full((2, batch.model.nu), 0.2)
        diverged = batch.step(controls)
        assert diverged.shape == (2,) and not diverged.any()
        stepped = batch.get_state()
        batch.set_state(saved)
        batch.step(controls)
        np.testing.assert_array_equal(batch.get_state(), stepped)
