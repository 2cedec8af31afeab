"""Offline D4RL data and models: real gymnasium-robotics envs, real Minari, tiny datasets."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from mocapkit.cli.app import app
from mocapkit.errors import InputError, UsageError
from mocapkit.fileio import sha256_file
from mocapkit.offline.minari_io import collect, import_minari, kitchen_tasks_completed
from mocapkit.offline.models import (
    BCTrainConfig,
    OfflineBC,
    action_errors,
    bc_config,
    build_bc_model,
    resolve_bc_config,
)
from mocapkit.offline.rollout import ReenactmentLatents, numpy_policy, rollout
from mocapkit.offline.steps import OfflineSteps
from mocapkit.shards.dataset import Dataset
from mocapkit.shards.validate import validate
from mocapkit.train.config import config_from_dict, config_to_dict
from mocapkit.train.sampling import dataset_batches
from mocapkit.train.splits import split_frames

from conftest import collect_and_import

ANTMAZE = "AntMaze_Medium_Diverse_GR-v4"
KITCHEN = "FrankaKitchen-v1"
runner = CliRunner()


@pytest.fixture(scope="module")
def antmaze(minari_root, tmp_path_factory):
    """3 random-policy AntMaze episodes of 30 steps, collected and imported."""
    return Dataset.open(collect_and_import(
        ANTMAZE, "test/antmaze-random-v0", tmp_path_factory.mktemp("offline") / "antmaze",
        episodes=3, max_steps=30, seed=3))


@pytest.fixture(scope="module")
def kitchen(minari_root, tmp_path_factory):
    """2 random-policy Kitchen episodes of 12 steps, collected and imported."""
    return Dataset.open(collect_and_import(
        KITCHEN, "test/kitchen-random-v0", tmp_path_factory.mktemp("offline") / "kitchen",
        episodes=2, max_steps=12, seed=5))


def _minari_leaves(tree, prefix=""):
    if isinstance(tree, dict):
        for key, value in tree.items():
            yield from _minari_leaves(value, f"{prefix}{key}.")
    else:
        yield prefix[:-1], tree


# -- collect / import -----------------------------------------------------------------------
def test_collect_writes_a_real_minari_dataset_deterministically(antmaze, minari_root):
    import minari

    dataset = minari.load_dataset("test/antmaze-random-v0")
    assert dataset.total_episodes == 3 and dataset.total_steps == 90
    assert dataset.env_spec.id == ANTMAZE
    assert dataset.env_spec.kwargs["continuing_task"] is True
    assert dataset.env_spec.kwargs["reset_target"] is False
    episodes = list(dataset.iterate_episodes())
    for episode in episodes:  # the random ant never terminates: every episode cut at 30 steps
        assert len(episode) == 30 and episode.truncations[-1] and not episode.truncations[:-1].any()
        assert episode.observations["observation"].shape == (31, 27)
        # infos recorded as D4RL does: qpos = (achieved_goal XY, observation[:13])
        np.testing.assert_array_equal(episode.infos["qpos"][:, :2],
                                      episode.observations["achieved_goal"])
        np.testing.assert_array_equal(episode.infos["qpos"][:, 2:],
                                      episode.observations["observation"][:, :13])
    seeds = [m["seed"] for m in dataset.storage.get_episode_metadata([0, 1, 2])]
    assert seeds == [3, 4, 5]
    collect(ANTMAZE, episodes=1, max_steps=30, dataset_id="test/antmaze-again-v0", seed=3)
    again = next(minari.load_dataset("test/antmaze-again-v0").iterate_episodes())
    np.testing.assert_array_equal(again.actions, episodes[0].actions)
    np.testing.assert_array_equal(again.observations["observation"],
                                  episodes[0].observations["observation"])
    with pytest.raises(UsageError, match="already exists"):
        collect(ANTMAZE, episodes=1, max_steps=5, dataset_id="test/antmaze-again-v0")
    for bad in ("no version", "badid", "t/one-letter-namespace-v0"):  # Minari's rule too
        with pytest.raises(UsageError, match="namespace/name-vN"):
            collect(ANTMAZE, episodes=1, max_steps=5, dataset_id=bad)


@pytest.mark.parametrize("name,dataset_id", [("antmaze", "test/antmaze-random-v0"),
                                             ("kitchen", "test/kitchen-random-v0")])
def test_import_equals_minaris_arrays_dtypes_included(name, dataset_id, request, minari_root):
    import minari

    imported = request.getfixturevalue(name)
    source = minari.load_dataset(dataset_id)
    assert imported.kind == "offline" and imported.manifest.formats == ["h5"]
    assert imported.clip_ids == [f"episode_{i}" for i in range(source.total_episodes)]
    for episode in source.iterate_episodes():
        clip = imported.read_clip(f"episode_{episode.id}")
        expected = dict(_minari_leaves(episode.observations))
        expected.update(actions=episode.actions, rewards=episode.rewards,
                        terminations=episode.terminations, truncations=episode.truncations)
        expected.update({f"infos.{k}": v for k, v in _minari_leaves(episode.infos)})
        assert set(expected) <= set(clip.arrays)
        for key, values in expected.items():
            assert clip.arrays[key].dtype == values.dtype, key
            np.testing.assert_array_equal(clip.arrays[key], values, err_msg=key)
        assert clip.num_frames == len(episode)
        assert clip.source["episode_id"] == episode.id
    config = imported.manifest.config
    main_data = minari_root / dataset_id / "data" / "main_data.hdf5"
    assert config["minari_dataset_id"] == dataset_id
    assert config["content_sha256"] == sha256_file(main_data)
    assert config["minari_metadata"]["total_steps"] == source.total_steps
    assert config["minari_metadata"]["env_spec"]["id"] == source.env_spec.id
    assert validate(imported.root).ok
    observation = imported.stats("observation")
    assert observation.count == source.total_steps + source.total_episodes  # T + 1 per episode


def test_feature_names_dtypes_and_dt(antmaze, kitchen):
    specs = {s.name: s for s in antmaze.features}
    assert [s.name for s in antmaze.features][:3] == ["observation", "achieved_goal",
                                                      "desired_goal"]
    assert (specs["observation"].shape, specs["observation"].dtype) == ((27,), "float64")
    assert (specs["actions"].shape, specs["actions"].dtype) == ((8,), "float32")
    assert specs["infos.success"].dtype == "bool" and specs["infos.success"].extra_frames == 1
    assert specs["rewards"].extra_frames == 0 and specs["terminations"].dtype == "bool"
    assert antmaze.clips[0].dt == pytest.approx(0.05)  # ant frame skip 5 x 0.01 s
    specs = {s.name: s for s in kitchen.features}
    assert (specs["observation"].shape, specs["actions"].dtype) == ((59,), "float64")
    assert specs["achieved_goal.kettle"].shape == (7,)
    assert kitchen.clips[0].dt == pytest.approx(0.08)  # 40 x 0.002 s
    assert kitchen.manifest.config["kitchen_tasks"] == ["bottom burner", "kettle",
                                                        "light switch", "microwave"]
    assert kitchen.clips[0].license == ""  # not a D4RL dataset


def test_kitchen_task_completions(kitchen):
    clip = kitchen.read_clip("episode_0")
    done = clip.arrays["tasks_completed"]
    assert done.shape == (13, 4) and done.dtype == bool
    # the random arm completes nothing; the env's own cumulative record agrees
    np.testing.assert_array_equal(np.maximum.accumulate(done, axis=0),
                                  clip.arrays["infos.episode_task_completions"])
    # FrankaKitchen's test: ||achieved - desired|| < 0.3 per task, tasks in sorted order
    observations = {
        "achieved_goal": {"microwave": np.array([[0.0], [-0.5]]),
                          "kettle": np.array([[0.0] * 7, [-0.1] * 7])},
        "desired_goal": {"microwave": np.array([[-0.75], [-0.75]]),
                         "kettle": np.full((2, 7), 0.1)}}
    # kettle distances sqrt(7) * 0.1 = 0.26, sqrt(7) * 0.2 = 0.53; microwave 0.75, 0.25
    np.testing.assert_array_equal(kitchen_tasks_completed(observations),
                                  [[True, False], [False, True]])


def test_missing_dataset_names_the_folder_and_the_fetch_command(minari_root, tmp_path):
    with pytest.raises(InputError) as info:
        import_minari("D4RL/antmaze/medium-diverse-v1", tmp_path / "out")
    message = str(info.value)
    assert str(minari_root / "D4RL" / "antmaze" / "medium-diverse-v1") in message
    assert "minari download D4RL/antmaze/medium-diverse-v1" in message
    assert not (tmp_path / "out").exists()
    result = runner.invoke(app, ["d4rl", "import", "D4RL/kitchen/mixed-v2", "--out",
                                 str(tmp_path / "out")])
    assert result.exit_code == 1
    assert "minari download D4RL/kitchen/mixed-v2" in " ".join(result.output.split())
    (tmp_path / "not-minari").mkdir()
    with pytest.raises(InputError, match="not a Minari dataset folder"):
        import_minari(tmp_path / "not-minari", tmp_path / "out")


def test_cli_collect_and_import(minari_root, tmp_path):
    for command in ("collect", "import"):
        sub = runner.invoke(app, ["d4rl", command, "--help"])
        assert sub.exit_code == 0
        assert f"Example: mocapkit d4rl {command}" in " ".join(sub.output.split())
    result = runner.invoke(app, ["d4rl", "collect", ANTMAZE, "--episodes", "2", "--max-steps",
                                 "7", "--dataset-id", "cli/antmaze-v0", "--seed", "1"])
    assert result.exit_code == 0, result.output
    again = runner.invoke(app, ["d4rl", "collect", ANTMAZE, "--episodes", "1", "-T", "3",
                                "--dataset-id", "cli/antmaze-v0"])
    assert again.exit_code == 2 and "already exists" in again.output
    bad = runner.invoke(app, ["d4rl", "collect", "CartPole-v1", "--episodes", "1", "-T", "3",
                              "--dataset-id", "cli/cartpole-v0"])
    assert bad.exit_code == 2 and "unsupported environment" in bad.output
    # a dataset folder works as SOURCE as well as an id
    result = runner.invoke(app, ["d4rl", "import", str(minari_root / "cli" / "antmaze-v0"),
                                 "--out", str(tmp_path / "ds")])
    assert result.exit_code == 0, result.output
    dataset = Dataset.open(tmp_path / "ds")
    assert dataset.manifest.total_frames == 14 and dataset.manifest.config[
        "minari_dataset_id"] == "cli/antmaze-v0"
    exists = runner.invoke(app, ["d4rl", "import", "cli/antmaze-v0", "--out",
                                 str(tmp_path / "ds")])
    assert exists.exit_code == 2 and "already exists" in exists.output


# -- batch sampler ----------------------------------------------------------------------------
def test_offline_steps_respect_episode_boundaries(kitchen):
    steps = OfflineSteps(kitchen, history=4, future=5)
    assert len(steps) == 24 and steps.observation_dim == 59 and steps.action_dim == 9
    batch = steps.batch(np.arange(len(steps)))
    assert batch["history"].shape == (24, 4, 59) and batch["future"].shape == (24, 5, 59)
    row = 0
    for index, clip_id in enumerate(kitchen.clip_ids):
        clip = kitchen.read_clip(clip_id)
        obs = clip.arrays["observation"].astype(np.float32)  # (13, 59)
        for t in range(clip.num_frames):
            past = [obs[max(t - k, 0)] for k in (3, 2, 1, 0)]
            ahead = [obs[min(t + k, 12)] for k in range(1, 6)]
            np.testing.assert_array_equal(batch["history"][row].numpy(), np.stack(past))
            np.testing.assert_array_equal(batch["future"][row].numpy(), np.stack(ahead))
            assert batch["future_mask"][row].tolist() == [t + k <= 12 for k in range(1, 6)]
            np.testing.assert_array_equal(batch["actions"][row].numpy(),
                                          clip.arrays["actions"][t].astype(np.float32))
            assert (batch["clip"][row], batch["step"][row]) == (index, t)
            row += 1
    futures, mask = steps.episode_futures(1)
    torch.testing.assert_close(futures, batch["future"][12:], rtol=0, atol=0)
    torch.testing.assert_close(mask, batch["future_mask"][12:], rtol=0, atol=0)


def test_split_steps_and_the_shared_batch_source(antmaze):
    lengths = [(entry.id, entry.frames) for entry in antmaze.clips]
    split = split_frames(lengths)  # < 10 episodes: the last 10 % of every episode
    train = OfflineSteps(antmaze, history=1, future=5, ranges=split.train)
    val = OfflineSteps(antmaze, history=1, future=5, ranges=split.val)
    assert (len(train), len(val)) == (81, 9)
    assert val.item_step.tolist() == [27, 28, 29] * 3
    # a validation step's future still comes from its episode (s_28 .. s_30, then s_30 held)
    item = val.batch([0])
    episode = antmaze.read_clip("episode_0").arrays["observation"].astype(np.float32)
    np.testing.assert_array_equal(item["future"][0].numpy(), episode[[28, 29, 30, 30, 30]])
    assert item["future_mask"][0].tolist() == [True, True, True, False, False]
    source = dataset_batches(train, 32, seed=1)
    run = list(source(0, 4))  # 4 steps x 32 crosses into a second epoch of 81 items
    resumed = list(source(2, 4))
    for expected, again in zip(run[2:], resumed):
        torch.testing.assert_close(again["step"], expected["step"])
        torch.testing.assert_close(again["history"], expected["history"])
    assert run[0]["history"].shape == (32, 1, 27)
    with pytest.raises(ValueError, match="outside"):
        OfflineSteps(antmaze, 1, 5, ranges={"episode_0": [(0, 31)]})


# -- encoder + BC -----------------------------------------------------------------------------
def test_encode_shapes_determinism_and_rebuild(kitchen):
    config = bc_config("kitchen")
    assert (config.model.latent_dim, config.model.history, config.model.future) == (10, 4, 5)
    assert (config.steps, config.batch_size, config.lr, config.model.kl_weight) == (
        200_000, 256, 3e-4, 1e-3)
    assert (bc_config("antmaze").model.latent_dim, bc_config("antmaze").model.history) == (8, 1)
    model = build_bc_model(config, kitchen)
    batch = OfflineSteps(kitchen, 4, 5).batch(np.arange(6))
    mean, std = model.encode(batch["future"], batch["future_mask"])
    assert mean.shape == std.shape == (6, 10) and bool((std > 0).all())
    torch.testing.assert_close(model.encode(batch["future"], batch["future_mask"])[0], mean,
                               rtol=0, atol=0)
    latent = torch.tanh(mean)
    assert model.act(batch["history"], latent).shape == (6, 9)
    twin = build_bc_model(config, kitchen)  # same seed, same weights
    torch.testing.assert_close(twin.encode(batch["future"], batch["future_mask"])[0], mean,
                               rtol=0, atol=0)
    # the resolved config survives config.json; with the state dict it rebuilds the model
    resolved = resolve_bc_config(config, kitchen)
    assert (resolved.model.observation_dim, resolved.model.action_dim) == (59, 9)
    stored = config_from_dict(json.loads(json.dumps(config_to_dict(resolved))), BCTrainConfig)
    assert config_to_dict(stored) == config_to_dict(resolved) and type(stored).kind == "bc"
    rebuilt = OfflineBC(stored.model)
    rebuilt.load_state_dict(model.state_dict())
    torch.testing.assert_close(rebuilt.act(batch["history"], latent),
                               model.act(batch["history"], latent), rtol=0, atol=0)
    other = build_bc_model(bc_config("kitchen", seed=1), kitchen)
    assert not torch.equal(other.encode(batch["future"], batch["future_mask"])[0], mean)
    # the inputs are the observation field only (59 per frame), no goals; the encoder also
    # sees which of the 5 future observations are real (padding repeats the last one)
    assert model.policy.hidden[0].in_features == 4 * 59 + 10
    assert model.encoder.hidden[0].in_features == 5 * 59 + 5
    padded = batch["future_mask"].clone()
    padded[:, -2:] = False
    assert not torch.equal(model.encode(batch["future"], padded)[0],
                           model.encode(batch["future"], batch["future_mask"])[0])
    legacy = OfflineBC(dataclasses.replace(resolve_bc_config(config, kitchen).model,
                                           future_mask=False))
    assert legacy.encoder.hidden[0].in_features == 5 * 59  # runs made before the mask input
    assert torch.equal(legacy.encode(batch["future"], padded)[0],
                       legacy.encode(batch["future"])[0])
    with pytest.raises(UsageError):
        bc_config("hopper")


def test_bc_loss_decreases_and_validation_errors(antmaze):
    config = bc_config("antmaze")
    split = split_frames([(entry.id, entry.frames) for entry in antmaze.clips])
    train = OfflineSteps(antmaze, 1, 5, ranges=split.train)
    val = OfflineSteps(antmaze, 1, 5, ranges=split.val)
    model = build_bc_model(config, antmaze)
    optimizer = torch.optim.Adam(model.parameters(), lr=config.lr)
    torch.manual_seed(0)
    losses = []
    for batch in dataset_batches(train, 60, seed=0)(0, 40):
        terms = model.loss(batch)
        optimizer.zero_grad()
        terms["loss"].backward()
        optimizer.step()
        losses.append(terms["loss"].item())
        assert terms["loss"].item() == pytest.approx(
            terms["bc"].item() + 1e-3 * terms["kl"].item(), rel=1e-5)
    assert np.mean(losses[-5:]) < 0.7 * np.mean(losses[:5])
    errors = action_errors(model, val, batch_size=4)
    actions = val.batch(np.arange(len(val)))
    assert errors["action_error_zero"] == pytest.approx(
        float(np.linalg.norm(actions["actions"].numpy(), axis=1).mean()), rel=1e-5)
    with torch.no_grad():
        mean, _ = model.encode(actions["future"], actions["future_mask"])
        predicted = model.act(actions["history"], torch.tanh(mean)).numpy()
    assert errors["action_error"] == pytest.approx(
        float(np.linalg.norm(predicted - actions["actions"].numpy(), axis=1).mean()), rel=1e-5)


def test_the_shared_train_loop_trains_bc(antmaze, tmp_path):
    from mocapkit.train.distributed import DistContext
    from mocapkit.train.loop import train_loop
    from mocapkit.train.run_dir import RunDir
    from mocapkit.train.trainer import prepare_run

    config = resolve_bc_config(bc_config("antmaze", steps=12, batch_size=16, log_every=6,
                                         checkpoint_every=6), antmaze)
    split = split_frames([(entry.id, entry.frames) for entry in antmaze.clips])
    train = OfflineSteps(antmaze, 1, 5, ranges=split.train)
    val = OfflineSteps(antmaze, 1, 5, ranges=split.val)
    ctx, run = DistContext(), RunDir(tmp_path / "run")
    prepare_run(run, config, resume=False, ctx=ctx)
    model = build_bc_model(config, antmaze)
    result = train_loop(model, dataset_batches(train, config.batch_size, config.seed), config,
                        run, ctx, validate=lambda m: action_errors(m, val))
    assert result.step == 12 and result.final_checkpoint.exists()
    header = run.log_path.read_text().splitlines()[0].split(",")
    assert {"bc", "kl", "val_action_error", "val_action_error_zero"} <= set(header)


@pytest.mark.slow
def test_encoder_lets_bc_beat_predicting_zeros_on_held_out_episodes(minari_root, tmp_path):
    """Random actions are unpredictable from the state alone; the encoder sees the next 5
    observations, so pi(s, z) recovers them on episodes it never saw."""
    dataset = Dataset.open(collect_and_import(ANTMAZE, "test/antmaze-slow-v0", tmp_path / "ds",
                                              episodes=12, max_steps=100, seed=0))
    config = bc_config("antmaze", lr=1e-3)
    split = split_frames([(entry.id, entry.frames) for entry in dataset.clips])
    assert len(split.val) == 2  # >= 10 episodes: whole episodes (10 % of the steps) held out
    train = OfflineSteps(dataset, 1, 5, ranges=split.train)
    val = OfflineSteps(dataset, 1, 5, ranges=split.val)
    model = build_bc_model(config, dataset)
    optimizer = torch.optim.Adam(model.parameters(), lr=config.lr)
    torch.manual_seed(0)
    for batch in dataset_batches(train, config.batch_size, seed=0)(0, 400):
        terms = model.loss(batch)
        optimizer.zero_grad()
        terms["loss"].backward()
        optimizer.step()
    errors = action_errors(model, val)
    assert errors["action_error"] < 0.9 * errors["action_error_zero"], errors


# -- rollout ----------------------------------------------------------------------------------
def test_rollout_in_the_real_antmaze(antmaze):
    model = build_bc_model(bc_config("antmaze"), antmaze)
    steps = OfflineSteps(antmaze, 1, 5)
    latents = ReenactmentLatents(model, steps, clips=[2])
    with torch.no_grad():
        expected = torch.tanh(model.encode(*steps.episode_futures(2))[0]).numpy()
    np.testing.assert_array_equal(latents(0, 3, None), expected[3])
    np.testing.assert_array_equal(latents(1, 99, None), expected[29])  # held after the end
    policy = numpy_policy(model)
    result = rollout(ANTMAZE, policy, latents, episodes=2, seed=4, max_steps=15)
    assert result.episodes == 2 and [r["steps"] for r in result.per_episode] == [15, 15]
    assert [r["seed"] for r in result.per_episode] == [4, 5]
    assert result.success_rate == 0.0 and result.completed_subtasks_mean is None
    assert set(result.to_json()) == {"env_id", "episodes", "return_mean", "success_rate",
                                     "per_episode"}
    again = rollout(ANTMAZE, policy, latents, episodes=2, seed=4, max_steps=15)
    assert again.per_episode == result.per_episode
    # success is read from the env: an ant reset in its goal's cell (each position jittered
    # by up to +-1 m) starts within the 0.45 m success radius in some episodes and collects
    # the sparse reward of 1 per step there
    same_cell = rollout(ANTMAZE, lambda stack, z: np.zeros(8), latents, episodes=8, seed=0,
                        max_steps=3, reset_options=lambda i: {"goal_cell": (1, 1),
                                                              "reset_cell": (1, 1)})
    successes = [r["success"] for r in same_cell.per_episode]
    assert 0 < sum(successes) < 8 and same_cell.success_rate == sum(successes) / 8
    assert [r["return"] for r in same_cell.per_episode] == [3.0 * s for s in successes]


def test_rollout_in_the_real_kitchen(kitchen):
    model = build_bc_model(bc_config("kitchen"), kitchen)
    seen = []

    def zeros(episode, step, stack):
        seen.append((episode, step, stack.copy()))
        return np.zeros(10)

    result = rollout(KITCHEN, numpy_policy(model), zeros, episodes=1, seed=0, history=4,
                     max_steps=6)
    assert result.completed_subtasks_mean == 0.0 and result.success_rate is None
    assert result.return_mean == 0.0 and result.per_episode[0]["steps"] == 6
    assert [(e, t, stack.shape) for e, t, stack in seen] == [(0, t, (4, 59)) for t in range(6)]
    first, second = seen[0][2], seen[1][2]  # the start repeats s_0; then the stack shifts
    assert (first == first[0]).all() and (second[:3] == first[0]).all()
    assert not np.array_equal(second[3], first[0])
    np.testing.assert_array_equal(seen[5][2][:3], seen[4][2][1:])
