"""`mocapkit d4rl generate antmaze`: mazes, the waypoint planner, the Minari-v1 collector.

Real gymnasium-robotics AntMaze v4 environments and real Minari on small sizes; Minari's own
``DataCollector`` (which needs jax) is the oracle of the dataset format where jax is present.
"""

from __future__ import annotations

import json
import multiprocessing
import textwrap
from collections import deque

import numpy as np
import pytest
from typer.testing import CliRunner

from mocapkit import outputs
from mocapkit.cli.app import app
from mocapkit.errors import InputError, UsageError
from mocapkit.fileio import sha256_file
from mocapkit.offline.envs import make_env, make_env_from_spec
from mocapkit.offline.generate import GenerateConfig, generate
from mocapkit.offline.maze import (
    BUILTIN_MAZES,
    MazeGrid,
    WaypointFollower,
    WaypointPlanner,
    builtin_maze,
    parse_maze_text,
    start_and_goal_cells,
)
from mocapkit.offline.minari_io import import_minari
from mocapkit.rl.goal_policy import shipped_policy_path
from mocapkit.shards.dataset import Dataset

runner = CliRunner()
T = 30  # steps per episode in these tests (D4RL: 1000)
V1_INFO_KEYS = {"success": ((), "bool"), "qpos": ((15,), "float64"), "qvel": ((14,), "float64"),
                "goal": ((2,), "float64")}
GOOD_MAZE = """\
#######
#c..#g#
#.#.#.#
#R..r.#
###G###
#######
"""


def _config(dataset_id: str, **overrides) -> GenerateConfig:
    settings = dict(maze="medium", mode="diverse", samples=2 * T + 7, seed=11, envs=2,
                    max_episode_steps=T, policy="random")
    settings.update(overrides)
    return GenerateConfig(dataset_id=dataset_id, **settings)


@pytest.fixture(scope="module")
def medium(minari_root):
    """2 full episodes of T steps and one cut at 7, medium diverse maze, random policy, E = 2."""
    result = generate(_config("test/medium-diverse-v1"))
    import minari

    return result, minari.load_dataset("test/medium-diverse-v1")


def _cells(maze_map, code) -> set[tuple[int, int]]:
    return {(i, j) for i, row in enumerate(maze_map) for j, c in enumerate(row) if c == code}


def _bfs_distance(walls: np.ndarray, start, goal) -> int:
    """The oracle: a plain queue breadth-first search over 4-neighbours."""
    seen, queue = {tuple(start): 0}, deque([tuple(start)])
    while queue:
        cell = queue.popleft()
        if cell == tuple(goal):
            return seen[cell]
        for di, dj in ((-1, 0), (1, 0), (0, -1), (0, 1)):
            nxt = (cell[0] + di, cell[1] + dj)
            if not walls[nxt] and nxt not in seen:
                seen[nxt] = seen[cell] + 1
                queue.append(nxt)
    return -1


# -- mazes ------------------------------------------------------------------------------------
@pytest.mark.parametrize("name", BUILTIN_MAZES)
@pytest.mark.parametrize("mode", ["diverse", "play"])
def test_builtin_mazes_are_the_environments_own(name, mode):
    maze = builtin_maze(name, mode)
    env = make_env(maze.env_id, maze_map=maze.maze_map)
    unwrapped = env.unwrapped
    registered = make_env(maze.env_id).unwrapped.maze.maze_map
    if not (name == "umaze" and mode == "play"):  # Minari's umaze-v1 map moves the markers
        assert maze.maze_map == registered  # gymnasium-robotics' own map for that id
    grid = MazeGrid(maze.maze_map)
    gym_maze = unwrapped.maze
    assert gym_maze.maze_size_scaling == grid.cell_size == 4
    cells = np.argwhere(np.ones_like(grid.walls))
    np.testing.assert_allclose(grid.cell_to_xy(cells),
                               np.stack([gym_maze.cell_rowcol_to_xy(c) for c in cells]))
    points = np.random.default_rng(0).uniform(-1, 1, (200, 2)) * [grid.width * 2, grid.height * 2]
    np.testing.assert_array_equal(grid.xy_to_cell(points),
                                  np.stack([gym_maze.cell_xy_to_rowcol(p) for p in points]))
    # the cells AntMaze draws from are the ones start_and_goal_cells names
    resets, goals = start_and_goal_cells(maze.maze_map)
    assert {tuple(p) for p in np.round(gym_maze.unique_reset_locations, 6).tolist()} == \
        {tuple(p) for p in np.round(grid.cell_to_xy(np.array(resets)), 6).tolist()}
    assert {tuple(p) for p in np.round(gym_maze.unique_goal_locations, 6).tolist()} == \
        {tuple(p) for p in np.round(grid.cell_to_xy(np.array(goals)), 6).tolist()}
    # evaluation: one start R and one goal G (Minari v1's cells), walls as the generation map
    (r,), (g,) = _cells(maze.eval_map, "r"), _cells(maze.eval_map, "g")
    assert (r, g) == {"umaze": ((1, 3), (3, 3)), "medium": ((1, 1), (6, 6)),
                      "large": ((1, 1), (7, 9))}[name]
    np.testing.assert_array_equal(MazeGrid(maze.eval_map).walls, grid.walls)
    env.close()


def test_diverse_and_play_draw_from_minaris_cells():
    medium = builtin_maze("medium", "diverse")
    assert _cells(medium.maze_map, "c") == {(1, 1), (2, 6), (5, 1), (6, 5)}
    assert medium.env_id == "AntMaze_Medium_Diverse_GR-v4"
    play = builtin_maze("large", "play")
    assert play.env_id == "AntMaze_Large-v4"
    resets, goals = start_and_goal_cells(play.maze_map)  # no markers: every free cell
    assert set(resets) == set(goals) == {tuple(c) for c in np.argwhere(~MazeGrid(
        play.maze_map).walls)}
    umaze_play = builtin_maze("umaze", "play")
    assert start_and_goal_cells(umaze_play.maze_map) == ([(3, 1)], [(1, 1)])


@pytest.mark.parametrize("name", BUILTIN_MAZES)
def test_planner_paths_are_shortest_through_free_cells(name):
    maze = builtin_maze(name, "diverse")
    planner = WaypointPlanner(maze.maze_map)
    walls = planner.grid.walls
    free = [tuple(c) for c in np.argwhere(~walls)]
    for start in free:
        for goal in free:
            path = planner.path(start, goal)
            assert tuple(path[0]) == start and tuple(path[-1]) == goal
            assert not walls[path[:, 0], path[:, 1]].any()  # only free cells
            steps = np.abs(np.diff(path, axis=0)).sum(axis=1)
            assert (steps == 1).all()  # one neighbouring cell at a time
            assert len(path) - 1 == _bfs_distance(walls, start, goal)
    with pytest.raises(ValueError, match="no path"):
        planner.path((0, 0), free[0])
    if name == "medium":  # D4RL's medium evaluation route, R (1, 1) to G (6, 6)
        assert len(planner.path((1, 1), (6, 6))) == 11


def test_follower_steers_a_point_through_the_maze_to_its_goal():
    """A point that moves 0.3 m straight towards its waypoint each step reaches every goal from
    every start of the large maze without entering a wall cell."""
    maze = builtin_maze("large", "play")
    planner = WaypointPlanner(maze.maze_map)
    grid = planner.grid
    free = np.argwhere(~grid.walls)
    rng = np.random.default_rng(1)
    pairs = [(free[i], free[j]) for i, j in rng.integers(0, len(free), (40, 2)) if i != j]
    n = len(pairs)
    noise = rng.uniform(-1, 1, (n, 2, 2))  # AntMaze's +-1 m position noise
    position = grid.cell_to_xy(np.array([p[0] for p in pairs])) + noise[:, 0]
    goal = grid.cell_to_xy(np.array([p[1] for p in pairs])) + noise[:, 1]
    follower = WaypointFollower(planner, n)
    first = follower.waypoints(position, goal, rng.uniform(0, 1, (n, 2)))
    # the first waypoint: the next cell's centre (no shift), or the goal in the goal's cell
    for k, (start, end) in enumerate(pairs):
        nxt = planner.path(tuple(start), tuple(end))[1]
        expected = goal[k] if tuple(nxt) == tuple(end) else grid.cell_to_xy(nxt)
        np.testing.assert_allclose(first[k], expected)
    for _ in range(600):
        waypoint = follower.waypoints(position, goal, rng.uniform(0, 1, (n, 2)))
        offset = waypoint - position
        step = np.minimum(np.linalg.norm(offset, axis=1, keepdims=True), 0.3)
        position = position + offset / np.maximum(np.linalg.norm(offset, axis=1,
                                                                 keepdims=True), 1e-9) * step
        cells = grid.xy_to_cell(position)
        assert not grid.walls[cells[:, 0], cells[:, 1]].any()
    np.testing.assert_allclose(position, goal, atol=1e-6)


def test_good_maze_file(tmp_path):
    diverse = parse_maze_text(GOOD_MAZE, "diverse", source="good.txt")
    assert diverse.maze_map[1][1] == "c" and diverse.maze_map[1][5] == "g"
    assert diverse.maze_map[3][4] == "r" and diverse.maze_map[3][1] == 0  # R: free here
    assert start_and_goal_cells(diverse.maze_map) == ([(3, 4), (1, 1)], [(1, 5), (1, 1)])
    assert _cells(diverse.eval_map, "r") == {(3, 1)} and _cells(diverse.eval_map, "g") == {(4, 3)}
    play = parse_maze_text(GOOD_MAZE, "play", source="good.txt")
    resets, goals = start_and_goal_cells(play.maze_map)
    assert goals == [(1, 1), (1, 5)] and (1, 1) not in resets and (3, 4) in resets
    # gym.make builds exactly this maze from the map
    env = make_env(diverse.env_id, maze_map=diverse.maze_map)
    gym_maze = env.unwrapped.maze
    grid = MazeGrid(diverse.maze_map)
    assert {tuple(gym_maze.cell_xy_to_rowcol(p)) for p in gym_maze.unique_goal_locations} == \
        {(1, 5), (1, 1)}
    np.testing.assert_array_equal(grid.walls, [[c == "#" for c in row]
                                               for row in GOOD_MAZE.splitlines()])
    env.close()
    path = tmp_path / "maze.txt"
    path.write_text(GOOD_MAZE.replace("\n", "\r\n") + "\n\n")  # CRLF and trailing blank lines
    result = runner.invoke(app, ["d4rl", "generate", "antmaze", "--maze", str(tmp_path / "x"),
                                 "--samples", "5", "--dataset-id", "test/x-v0"])
    assert result.exit_code == 2 and "neither umaze, medium, large nor a maze file" in \
        " ".join(result.output.split())
    from mocapkit.offline.maze import resolve_maze

    assert resolve_maze(str(path), "diverse").maze_map == diverse.maze_map


@pytest.mark.parametrize("text,mode,message", [
    ("#####\n#R#G#\n#####\n", "diverse", r"line 2, column 4: this G cell cannot be reached"),
    ("#####\n#RG.#\n####\n", "diverse", r"line 3: 4 cells, line 1 has 5"),
    ("#####\n#...#\n#.G.#\n#####\n", "diverse", r"lines 1-4: no R cell"),
    ("#####\n#.R.#\n#...#\n#####\n", "diverse", r"lines 1-4: no G cell"),
    ("#####\n#RRG#\n#####\n", "diverse", r"line 2, column 3: a second R cell"),
    ("#####\n#####\n#####\n", "diverse", r"lines 1-3: no free cell"),
    ("#####\n#R.x#\n#G..#\n#####\n", "diverse", r"line 2, column 4: 'x' is not a cell"),
    ("#####\n#R.G.\n#####\n", "diverse", r"line 2, column 5: the outer border must be walls"),
    ("#####\n#R.G#\n\n#####\n", "diverse", r"line 4: a blank line inside the maze"),
    ("#####\n#R.G#\n#####\n", "play", r"lines 1-3: --mode play needs goal cells"),
    ("######\n#R#g.#\n#G#..#\n######\n", "diverse", r"line 2, column 4: this goal cell"),
    ("#####\n#Rc.#\n#G..#\n#####\n", "diverse", r"line 2, column 3: the only start cell is"),
    ("", "diverse", r"line 1: no maze rows"),
])
def test_bad_maze_files_name_the_line(text, mode, message, tmp_path):
    path = tmp_path / "bad.txt"
    path.write_text(text)
    from mocapkit.offline.maze import resolve_maze

    with pytest.raises(InputError, match=message) as info:
        resolve_maze(str(path), mode)
    assert str(info.value).startswith(f"{path}: ") and "\n" not in str(info.value)


# -- the collector ----------------------------------------------------------------------------
def test_episodes_infos_and_specs_follow_minaris_antmaze_v1_schema(medium):
    result, dataset = medium
    assert (result.episodes, result.samples) == (3, 2 * T + 7)
    assert dataset.total_episodes == 3 and dataset.total_steps == 2 * T + 7
    maze = builtin_maze("medium", "diverse")
    starts, goals = start_and_goal_cells(maze.maze_map)
    grid = MazeGrid(maze.maze_map)
    episodes = list(dataset.iterate_episodes())
    assert [len(e) for e in episodes] == [T, T, 7]
    seeds = [m["seed"] for m in dataset.storage.get_episode_metadata(range(3))]
    assert seeds == [11, 12, 13]  # episode i resets with seed + i
    for episode in episodes:
        steps = len(episode)
        assert set(episode.observations) == {"observation", "achieved_goal", "desired_goal"}
        assert episode.observations["observation"].shape == (steps + 1, 27)
        assert episode.actions.dtype == np.float32 and episode.actions.shape == (steps, 8)
        assert np.abs(episode.actions).max() <= 1.0
        assert episode.rewards.dtype == np.float64
        assert not episode.terminations.any()
        assert episode.truncations.tolist() == [False] * (steps - 1) + [True]
        assert set(episode.infos) == set(V1_INFO_KEYS)
        for key, (shape, dtype) in V1_INFO_KEYS.items():
            assert episode.infos[key].shape == (steps + 1, *shape), key
            assert episode.infos[key].dtype == dtype, key
        obs = episode.observations
        np.testing.assert_array_equal(episode.infos["qpos"], np.concatenate(
            [obs["achieved_goal"], obs["observation"][:, :13]], axis=1))
        np.testing.assert_array_equal(episode.infos["qvel"], obs["observation"][:, 13:])
        np.testing.assert_array_equal(episode.infos["goal"], obs["desired_goal"])
        # reset_target=False: one goal per episode, in a goal cell with AntMaze's +-1 m noise
        assert (obs["desired_goal"] == obs["desired_goal"][0]).all()
        assert tuple(grid.xy_to_cell(obs["desired_goal"][0])) in goals
        assert tuple(grid.xy_to_cell(obs["achieved_goal"][0])) in starts
        np.testing.assert_array_equal(episode.rewards, (np.linalg.norm(
            obs["achieved_goal"][1:] - obs["desired_goal"][1:], axis=1) <= 0.45).astype(float))
    spec = dataset.env_spec
    assert spec.id == "AntMaze_Medium_Diverse_GR-v4" and spec.max_episode_steps == T
    assert spec.kwargs["continuing_task"] is True and spec.kwargs["reset_target"] is False
    assert spec.kwargs["maze_map"] == maze.maze_map
    raw = dataset.storage.metadata
    eval_spec = json.loads(raw["eval_env_spec"])
    assert eval_spec["id"] == spec.id and eval_spec["kwargs"]["maze_map"] == maze.eval_map
    assert eval_spec["max_episode_steps"] == T
    # the specs rebuild the mazes with gym.make
    env = dataset.recover_environment(eval_env=True)
    gym_maze = env.unwrapped.maze
    assert [tuple(gym_maze.cell_xy_to_rowcol(p)) for p in gym_maze.unique_reset_locations] == \
        [(1, 1)]
    assert [tuple(gym_maze.cell_xy_to_rowcol(p)) for p in gym_maze.unique_goal_locations] == \
        [(6, 6)]
    env.close()
    record = raw["mocapkit_generate"]
    assert record["policy"] == "random" and record["action_noise_std"] == 0.2
    assert (record["seed"], record["envs"], record["samples"]) == (11, 2, 2 * T + 7)
    assert record["maze"]["maze_map"] == maze.maze_map and record["mocapkit_version"]
    episode_metadata = next(iter(dataset.storage.get_episode_metadata([0])))
    assert episode_metadata["rewards_sum"] == pytest.approx(float(episodes[0].rewards.sum()))


class _V1StepData:
    """Minari's AntMaze v1 step-data callback: infos reduced to ``success``, plus ``qpos``,
    ``qvel`` and ``goal`` from the observation."""

    def __new__(cls):
        from minari import StepDataCallback

        class Callback(StepDataCallback):
            def __call__(self, env, obs, info, action=None, rew=None, terminated=None,
                         truncated=None):
                data = super().__call__(env, obs, info, action, rew, terminated, truncated)
                data["info"] = {"success": data["info"]["success"],
                                "qpos": np.concatenate([obs["achieved_goal"],
                                                        obs["observation"][:13]]),
                                "qvel": obs["observation"][13:], "goal": obs["desired_goal"]}
                return data

        return Callback


def test_dataset_equals_one_minaris_data_collector_makes(medium, minari_root):
    """Replay every episode's actions through Minari's own DataCollector (v1 callback, the
    dataset's env spec) and compare everything it writes."""
    pytest.importorskip("jax", reason="Minari's DataCollector needs jax (pip install jax)")
    import minari
    from minari import DataCollector

    _, dataset = medium
    raw = dataset.storage.metadata
    env = make_env_from_spec(dataset.env_spec)
    collector = DataCollector(env, step_data_callback=_V1StepData(), record_infos=True)
    ours = list(dataset.iterate_episodes())
    seeds = [m["seed"] for m in dataset.storage.get_episode_metadata(range(len(ours)))]
    for episode, seed in zip(ours, seeds):
        collector.reset(seed=seed)
        for action in episode.actions:
            collector.step(action)
    eval_spec = dataset.recover_environment(eval_env=True).spec
    oracle = collector.create_dataset(
        "test/oracle-v1", eval_env=eval_spec, algorithm_name=raw["algorithm_name"],
        author=raw["author"], description=raw["description"],
        requirements=raw["requirements"])
    collector.close()
    theirs = list(oracle.iterate_episodes())
    assert len(theirs) == len(ours)
    for mine, other in zip(ours, theirs):
        assert mine.id == other.id and len(mine) == len(other)
        for name in ("actions", "rewards", "terminations", "truncations"):
            a, b = getattr(mine, name), getattr(other, name)
            assert a.dtype == b.dtype, name
            np.testing.assert_array_equal(a, b, err_msg=name)
        for group in ("observations", "infos"):
            a, b = getattr(mine, group), getattr(other, group)
            assert list(a) == list(b), group  # same keys, same order
            for key in a:
                assert a[key].dtype == b[key].dtype and a[key].shape == b[key].shape, key
                np.testing.assert_array_equal(a[key], b[key], err_msg=f"{group}.{key}")
    assert list(dataset.storage.get_episode_metadata(range(len(ours)))) == \
        list(oracle.storage.get_episode_metadata(range(len(ours))))
    mine_raw = minari.dataset.minari_storage.MinariStorage.read_raw_metadata(
        dataset.storage.data_path)
    their_raw = minari.dataset.minari_storage.MinariStorage.read_raw_metadata(
        oracle.storage.data_path)
    ignore = {"dataset_id", "dataset_size", "mocapkit_generate"}
    assert set(mine_raw) - ignore == set(their_raw) - ignore
    for key in set(their_raw) - ignore:
        assert mine_raw[key] == their_raw[key], key


def test_same_seed_same_arrays_for_any_envs(medium, minari_root):
    _, dataset = medium
    generate(_config("test/medium-e1-v1", envs=1))
    generate(_config("test/medium-seed-v1", envs=1, seed=12, samples=T))
    import minari

    one = list(minari.load_dataset("test/medium-e1-v1").iterate_episodes())
    for a, b in zip(dataset.iterate_episodes(), one, strict=True):
        np.testing.assert_array_equal(a.actions, b.actions)
        np.testing.assert_array_equal(a.observations["observation"],
                                      b.observations["observation"])
        np.testing.assert_array_equal(a.infos["qpos"], b.infos["qpos"])
    # seed 12's episode 0 resets as seed 11's episode 1, but draws its own noise
    other = next(minari.load_dataset("test/medium-seed-v1").iterate_episodes())
    np.testing.assert_array_equal(other.observations["observation"][0],
                                  one[1].observations["observation"][0])
    assert not np.array_equal(other.actions, one[1].actions)


class _RecordingPolicy:
    """A scripted 'goal-reaching' policy: a fixed small linear map of [observation, goal
    vector], recording what it was given."""

    def __init__(self):
        self.weights = np.random.default_rng(5).normal(0, 0.02, (29, 8))
        self.calls: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []

    def act(self, observation, goal_vector, deterministic=True):
        assert deterministic and observation.dtype == goal_vector.dtype == np.float32
        out = np.tanh(np.concatenate([observation, goal_vector], axis=1) @ self.weights)
        self.calls.append((observation.copy(), goal_vector.copy(), out))
        return out.astype(np.float32)


def test_the_policy_sees_the_observation_and_the_vector_to_its_waypoint(minari_root):
    policy = _RecordingPolicy()
    generate(_config("test/policy-v1", envs=1, samples=2 * T, maze="large"), policy=policy)
    import minari

    maze = builtin_maze("large", "diverse")
    planner = WaypointPlanner(maze.maze_map)
    grid = planner.grid
    episodes = list(minari.load_dataset("test/policy-v1").iterate_episodes())
    noise = []
    for k, episode in enumerate(episodes):
        for t in range(T):
            observation, goal_vector, out = policy.calls[k * T + t]
            obs = episode.observations
            np.testing.assert_array_equal(observation[0],
                                          obs["observation"][t].astype(np.float32))
            waypoint = goal_vector[0] + obs["achieved_goal"][t]
            here = tuple(grid.xy_to_cell(obs["achieved_goal"][t]))
            goal = tuple(grid.xy_to_cell(obs["desired_goal"][t]))
            path = [tuple(c) for c in planner.path(here, goal)]
            if np.allclose(waypoint, obs["desired_goal"][t], atol=1e-5):
                continue  # heading for the goal itself
            centre = grid.cell_to_xy(grid.xy_to_cell(waypoint + 0.1))
            assert tuple(grid.xy_to_cell(centre)) in path[:2]  # this cell or the next
            shift = centre - waypoint
            assert (shift >= -1e-5).all() and (shift <= 0.2 + 1e-5).all()
            noise.append(episode.actions[t] - out[0])
    assert minari.load_dataset("test/policy-v1").storage.metadata["mocapkit_generate"][
        "policy"] == "_RecordingPolicy"
    noise = np.concatenate(noise)
    assert abs(noise.mean()) < 0.03 and 0.17 < noise.std() < 0.23  # N(0, 0.2^2), little clipped


def test_the_shipped_policy_is_the_default_and_recorded_by_its_sha256(minari_root):
    """GenerateConfig's default policy is the goal-reaching ant mocapkit ships: the metadata
    names it with its weights' sha256, and it walks (a random ant stays within ~0.5 m)."""
    config = GenerateConfig(maze="umaze", dataset_id="test/shipped-v1", samples=150,
                            max_episode_steps=150, seed=3)
    generate(config)
    import minari

    dataset = minari.load_dataset("test/shipped-v1")
    record = dataset.storage.metadata["mocapkit_generate"]
    assert record["policy"].startswith("shipped")
    assert record["policy_sha256"] == sha256_file(shipped_policy_path() / "policy.pt")
    xy = next(dataset.iterate_episodes()).observations["achieved_goal"]
    assert np.linalg.norm(np.diff(xy, axis=0), axis=-1).sum() > 2.0


def test_a_relative_minari_datasets_path_works(minari_root, monkeypatch):
    """`MINARI_DATASETS_PATH=runs/minari`: Minari's storage, given the relative staging path,
    looked for its file at the path twice over (FileNotFoundError after the first episode)."""
    monkeypatch.chdir(minari_root.parent)
    monkeypatch.setenv("MINARI_DATASETS_PATH", minari_root.name)
    result = generate(_config("test/relative-v1", envs=1, samples=T + 5))
    assert result.samples == T + 5
    assert (minari_root / "test" / "relative-v1" / "data" / "main_data.hdf5").is_file()


def test_split_on_success_procedure(minari_root):
    config = _config("test/split-v0", envs=1, samples=50, split_on_success=True,
                     timeout_steps=9)
    result = generate(config)
    import minari

    dataset = minari.load_dataset("test/split-v0")
    assert dataset.total_steps == 50 and result.samples == 50
    # the random ant never succeeds: a reset after 9 + 1 steps without success, the last cut
    assert [len(e) for e in dataset.iterate_episodes()] == [10] * 5
    assert dataset.env_spec.kwargs["reset_target"] is True
    assert json.loads(dataset.storage.metadata["eval_env_spec"])["kwargs"]["reset_target"] \
        is False
    assert [m["seed"] for m in dataset.storage.get_episode_metadata(range(5))] == \
        [11, 12, 13, 14, 15]
    assert "pre-v1" in dataset.storage.metadata["mocapkit_generate"]["procedure"]


def test_interrupted_generation_leaves_nothing_and_a_rerun_restarts(minari_root):
    def interrupt(done, total, successes):
        if done == total:  # every episode written to the staging dataset, not yet moved
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        generate(_config("test/interrupted-v1"), progress=interrupt)
    assert not (minari_root / "test" / "interrupted-v1").exists()
    assert outputs.leftovers(minari_root / "test" / "interrupted-v1") == ([], [])
    assert not multiprocessing.active_children()  # the worker processes are gone
    import minari

    assert "test/interrupted-v1" not in minari.list_local_datasets()
    killed = outputs.make_staging_dir(minari_root / "test" / "interrupted-v1")  # as if killed
    outputs._staging.discard(killed)  # (owned by a process that is gone)
    result = generate(_config("test/interrupted-v1", envs=1))
    assert result.episodes == 3 and not killed.exists()
    assert outputs.leftovers(minari_root / "test" / "interrupted-v1") == ([], [])
    with pytest.raises(UsageError, match="already exists"):
        generate(_config("test/interrupted-v1"))


def test_round_trip_through_import_and_plot(medium, minari_root, tmp_path):
    import_minari("test/medium-diverse-v1", tmp_path / "data")
    imported = Dataset.open(tmp_path / "data")
    assert imported.kind == "offline" and len(imported.clip_ids) == 3
    assert imported.manifest.config["env_family"] == "antmaze"
    assert imported.manifest.config["minari_metadata"]["mocapkit_generate"]["envs"] == 2
    from mocapkit.offline.evaluate import env_spec_of

    env_id, kwargs = env_spec_of(imported)  # what `d4rl eval` rolls out in: R -> G
    assert (env_id, kwargs["max_episode_steps"]) == ("AntMaze_Medium_Diverse_GR-v4", T)
    env = make_env(env_id, **kwargs)
    observation, _ = env.reset(seed=0)
    grid = MazeGrid(kwargs["maze_map"])
    assert tuple(grid.xy_to_cell(observation["achieved_goal"])) == (1, 1)
    assert tuple(grid.xy_to_cell(observation["desired_goal"])) == (6, 6)
    env.close()
    clip = imported.read_clip("episode_2")
    assert clip.arrays["infos.qpos"].shape == (8, 15) and clip.arrays["actions"].shape == (7, 8)
    png = tmp_path / "maze.png"
    result = runner.invoke(app, ["plot", str(tmp_path / "data"), "--out", str(png)])
    assert result.exit_code == 0, result.output
    from PIL import Image

    image = np.asarray(Image.open(png).convert("RGB"))
    assert image.shape[0] > 300 and image.shape[1] > 400
    assert image.std() > 20 and len(np.unique(image.reshape(-1, 3), axis=0)) > 50  # not blank
    again = runner.invoke(app, ["plot", str(tmp_path / "data"), "--out", str(png)])
    assert again.exit_code == 2 and "already exists" in again.output


def test_plot_rejects_other_datasets(tmp_path, minari_root):
    from mocapkit.offline.minari_io import collect

    collect("FrankaKitchen-v1", episodes=1, max_steps=3, dataset_id="test/kitchen-v0")
    import_minari("test/kitchen-v0", tmp_path / "kitchen")
    result = runner.invoke(app, ["plot", str(tmp_path / "kitchen"), "--out",
                                 str(tmp_path / "k.png")])
    assert result.exit_code == 2 and "offline kitchen dataset" in " ".join(result.output.split())
    assert not (tmp_path / "k.png").exists()


def test_cli_generate(minari_root, tmp_path):
    help_text = runner.invoke(app, ["d4rl", "generate", "--help"])
    assert help_text.exit_code == 0
    assert "Example: mocapkit d4rl generate antmaze" in " ".join(help_text.output.split())
    maze = tmp_path / "maze.txt"
    maze.write_text(GOOD_MAZE)
    result = runner.invoke(app, ["d4rl", "generate", "antmaze", "--maze", str(maze), "--mode",
                                 "play", "--samples", "12", "--dataset-id", "cli/file-v0",
                                 "--seed", "4"])
    assert result.exit_code == 0, result.output
    output = " ".join(result.output.split())
    assert "generated 1 episodes, 12 steps" in output and "mocapkit d4rl import cli/file-v0" \
        in output
    import minari

    dataset = minari.load_dataset("cli/file-v0")
    assert dataset.storage.metadata["mocapkit_generate"]["maze"]["text"] == GOOD_MAZE
    episode = next(dataset.iterate_episodes())
    goal_cell = tuple(MazeGrid(dataset.env_spec.kwargs["maze_map"]).xy_to_cell(
        episode.observations["desired_goal"][0]))
    assert goal_cell in {(1, 1), (1, 5)}  # play: the file's g / c cells
    for args, message in [
        (["kitchen", "--maze", "medium"], "cannot be regenerated"),
        (["antmaze", "--maze", "medium", "--mode", "open"], "--mode must be one of"),
        (["antmaze", "--maze", "medium", "--policy", str(tmp_path / "none")],
         "no such file or directory"),
        (["antmaze", "--maze", "medium", "--dataset-id", "cli/file-v0"], "already exists"),
        (["antmaze", "--maze", "medium", "--dataset-id", "D4RL/antmaze/medium-diverse-v1"],
         "the D4RL namespace holds the published datasets"),
    ]:
        argv = ["d4rl", "generate", *args, "--samples", "5"]
        if "--dataset-id" not in args:
            argv += ["--dataset-id", "cli/bad-v0"]
        bad = runner.invoke(app, argv)
        assert bad.exit_code == 2 and message in " ".join(bad.output.split()), bad.output
    not_a_run = tmp_path / "run"
    not_a_run.mkdir()
    bad = runner.invoke(app, ["d4rl", "generate", "antmaze", "--maze", "umaze", "--samples",
                              "5", "--dataset-id", "cli/bad-v0", "--policy", str(not_a_run)])
    assert bad.exit_code == 1 and "nor a train antgoal run" in " ".join(bad.output.split())
    bad_file = tmp_path / "bad.txt"
    bad_file.write_text(textwrap.dedent("""\
        #####
        #R.G#
        ####
        """))
    bad = runner.invoke(app, ["d4rl", "generate", "antmaze", "--maze", str(bad_file),
                              "--samples", "5", "--dataset-id", "cli/bad-v0"])
    assert bad.exit_code == 1 and "line 3: 4 cells" in " ".join(bad.output.split())
