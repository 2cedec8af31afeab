"""`generate`: D4RL-style AntMaze datasets made locally, the way Minari's AntMaze v1 data was.

The procedure (Minari's ``antmaze-*-v1`` script, around any goal-reaching policy):
AntMaze v4 with ``continuing_task=True, reset_target=False`` and 1000-step episodes (reaching
the goal neither ends the episode nor moves the goal), each episode a reset with a new start
and goal drawn by the environment from the maze's cells (`mocapkit.offline.maze`). Every step
the waypoint planner gives the next waypoint (`WaypointFollower`), the policy sees the 27-d
``observation`` and the 2-d vector from the ant to the waypoint, and its action gets
N(0, ``action_noise``^2) noise and is clipped to [-1, 1]. Infos per observation as Minari v1
keeps them: ``success``, ``qpos`` (15: achieved goal XY + ``observation[:13]``), ``qvel`` (14:
``observation[13:]``), ``goal`` (2: the desired goal). The dataset's ``eval_env_spec`` is the
same environment on the maze's evaluation map (one start R, one goal G, as D4RL evaluates).

``split_on_success`` is the older (pre-v1) procedure: AntMaze draws a new goal whenever the
ant reaches one (``reset_target=True``), each success ends an episode (recorded as a
truncation) and the next episode goes on from the same state, and the environment is reset
after ``timeout_steps`` steps without a success.

Reproducibility: episode (v1) or run (split) ``i`` resets with seed ``seed + i``; its action
noise, random actions and waypoint shifts come from its own generator
``default_rng(SeedSequence(seed, spawn_key=(i,)))``. With ``envs`` E the environments step in
lock-step (`AntMazePool`), environment k taking the next episode whenever its last one ended
(v1: episode i on environment i mod E), so a seed and E give identical arrays; v1 episodes
with a random or per-row policy are even the same for every E.

Writing: Minari's own storage (``MinariStorage`` + ``EpisodeBuffer``, metadata from the
function ``create_dataset_from_buffers`` uses, episode statistics as ``DataCollector`` adds
them; no jax), holding the output lock of ``<root>/<dataset id>``, episode by episode into a
hidden staging folder beside it (`mocapkit.outputs.make_staging_dir`), moved there only when
complete: an interrupted run leaves nothing under the id, and a rerun starts over.
"""

from __future__ import annotations

import dataclasses
import time
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Protocol

import numpy as np

from mocapkit import __version__
from mocapkit.errors import InputError, UsageError
from mocapkit.fileio import sha256_bytes
from mocapkit.offline.env_pool import (
    ACHIEVED_GOAL,
    ACTION_SIZE,
    DESIRED_GOAL,
    FRAME_WIDTH,
    OBSERVATION,
    REWARD,
    SUCCESS,
    TERMINATED,
    TRUNCATED,
    AntMazePool,
)
from mocapkit.offline.maze import (
    WAYPOINT_JITTER,
    WAYPOINT_THRESHOLD,
    AntMaze,
    WaypointFollower,
    WaypointPlanner,
    resolve_maze,
)
from mocapkit.offline.minari_io import _requirements, check_dataset_id, minari_root
from mocapkit.outputs import discard_staging, install_staged_dir, make_staging_dir, output_lock

PROCEDURE_V1 = "Minari AntMaze v1 (continuing task, fixed goal, 1000-step episodes)"
PROCEDURE_SPLIT = ("pre-v1 success split (new goal at each success, an episode per success, "
                   "reset after timeout_steps steps without one)")
SHIPPED_POLICY = "shipped"  # the --policy that names the goal-reaching ant mocapkit ships
_CHUNK = 1000  # steps of random numbers drawn at a time per environment

Progress = Callable[[int, int, int], None]  # (samples done, samples in all, successful episodes)


class GoalPolicy(Protocol):
    """A goal-reaching ant policy: (N, 27) float32 observations and (N, 2) float32 vectors
    from the ant to its waypoint -> (N, 8) actions in [-1, 1]."""

    def act(self, observation: np.ndarray, goal_vector: np.ndarray,
            deterministic: bool = True) -> np.ndarray: ...


@dataclass(frozen=True)
class GenerateConfig:
    """`mocapkit d4rl generate antmaze` settings (defaults: Minari's AntMaze v1 procedure)."""

    maze: str  # umaze | medium | large | a maze file
    dataset_id: str  # Minari id to create under $MINARI_DATASETS_PATH
    samples: int  # environment steps in all (v1: ceil(samples / 1000) episodes)
    mode: str = "diverse"  # diverse | play
    policy: str = "shipped"  # shipped (the packaged goal-reaching ant) | random | a policy run
    seed: int = 0
    envs: int = 1  # environments stepped in parallel processes
    action_noise: float = 0.2  # std of the Gaussian added to every action before clipping
    max_episode_steps: int = 1000
    split_on_success: bool = False  # the pre-v1 procedure (see the module docstring)
    timeout_steps: int = 500  # split_on_success: reset after this many steps without success


@dataclass(frozen=True)
class GenerateResult:
    folder: Path  # the Minari dataset folder
    episodes: int
    samples: int
    successful_episodes: int  # episodes in which the ant reached its goal
    collect_seconds: float  # first step to last episode written
    total_seconds: float  # including starting the environments and finishing the dataset

    @property
    def samples_per_s(self) -> float:
        return self.samples / self.collect_seconds if self.collect_seconds > 0 else 0.0


def generate(config: GenerateConfig, progress: Progress | None = None,
             policy: GoalPolicy | None = None) -> GenerateResult:
    """Generate the local Minari dataset ``config.dataset_id`` (see the module docstring).

    ``policy``: a `GoalPolicy` object to use instead of loading ``config.policy`` (the metadata
    then names it by ``config.policy``, or by its class while that is ``random``).
    """
    started = time.perf_counter()
    check_dataset_id(config.dataset_id)
    with output_lock(minari_root() / config.dataset_id):
        return _generate(config, progress, policy, started)


def _generate(config: GenerateConfig, progress: Progress | None, policy: GoalPolicy | None,
              started: float) -> GenerateResult:
    _check(config)
    maze = resolve_maze(config.maze, config.mode)
    if policy is None:
        policy, policy_record = load_policy(config.policy)
    else:
        name = type(policy).__name__ if config.policy == "random" else config.policy
        policy_record = {"policy": name, "policy_sha256": None}
    steps_limit = config.samples + 1 if config.split_on_success else config.max_episode_steps
    env_kwargs = {"id": maze.env_id, "maze_map": maze.maze_map, "continuing_task": True,
                  "reset_target": config.split_on_success, "max_episode_steps": steps_limit}
    staged = None
    with AntMazePool(env_kwargs, config.envs) as pool:
        try:
            staged = _StagedDataset(config.dataset_id, pool)
            collect_start = time.perf_counter()
            collector = _Collector(config, maze, pool, policy, staged, progress)
            collector.run()
            collect_seconds = time.perf_counter() - collect_start
            metadata = _metadata(config, maze, pool.spec, policy_record, collector)
            folder = staged.commit(metadata)
        except BaseException:
            if staged is not None:
                staged.discard()
            raise
    return GenerateResult(folder, collector.episodes_written, collector.samples_done,
                          collector.successes, collect_seconds, time.perf_counter() - started)


def _check(config: GenerateConfig) -> None:
    check_dataset_id(config.dataset_id)
    if config.dataset_id.split("/")[0] == "D4RL":
        raise UsageError(f"--dataset-id {config.dataset_id}: the D4RL namespace holds the "
                         "published datasets (and imports get their licence); generate into "
                         "your own, e.g. local/antmaze-medium-diverse-v1")
    if config.samples < 1:
        raise UsageError("--samples must be at least 1")
    if config.envs < 1:
        raise UsageError("--envs must be at least 1")
    if config.seed < 0:
        raise UsageError("--seed must be 0 or more (episode i resets with seed + i)")
    if config.action_noise < 0:
        raise UsageError("--action-noise must be 0 or more")
    if config.max_episode_steps < 1 or config.timeout_steps < 1:
        raise UsageError("--max-episode-steps and --timeout-steps must be at least 1")
    folder = minari_root() / config.dataset_id
    if folder.exists():
        raise UsageError(f"Minari dataset {config.dataset_id} already exists at {folder}; "
                         f"choose another id or delete it (minari delete {config.dataset_id})")


def load_policy(spec: str) -> tuple[GoalPolicy | None, dict]:
    """``random`` -> (None, record); ``shipped`` (the goal-reaching ant mocapkit ships,
    `mocapkit.rl.goal_policy.shipped_policy_path`) or a policy directory / finished
    ``train antgoal`` run -> (its `GoalReachingPolicy`, record with its path and the sha256 of
    its weights file)."""
    from mocapkit.rl.goal_policy import load_antgoal_policy, shipped_policy_path

    if spec == "random":
        return None, {"policy": "random", "policy_sha256": None}
    path = shipped_policy_path() if spec == SHIPPED_POLICY else Path(spec)
    if not path.exists():
        raise UsageError(f"--policy {spec}: no such file or directory (use shipped, random or "
                         "a goal-reaching policy run)")
    policy = load_antgoal_policy(path)
    name = f"{SHIPPED_POLICY} ({path.resolve()})" if spec == SHIPPED_POLICY else str(
        path.resolve())
    return policy, {"policy": name, "policy_sha256": policy.checkpoint_sha256}


# -- the collection loop ----------------------------------------------------------------------
class _Streams:
    """Per environment: the random numbers of its current episode / run, drawn `_CHUNK` steps
    at a time from that run's own generator (so a run's numbers do not depend on E)."""

    def __init__(self, count: int, seed: int, noise: float):
        self.seed, self.noise_std = seed, noise
        self.generators: list[np.random.Generator | None] = [None] * count
        self.noise = np.zeros((count, _CHUNK, ACTION_SIZE))
        self.uniform = np.zeros((count, _CHUNK, ACTION_SIZE))
        self.jitter = np.zeros((count, _CHUNK, 2))
        self.position = np.zeros(count, dtype=np.int64)
        self._rows = np.arange(count)
        self._until_full = _CHUNK  # advances before any position can reach _CHUNK

    def start(self, row: int, run: int) -> None:
        self.generators[row] = np.random.default_rng(np.random.SeedSequence(
            self.seed, spawn_key=(run,)))
        self._fill(row)

    def _fill(self, row: int) -> None:
        generator = self.generators[row]
        self.noise[row] = generator.normal(0.0, 1.0, (_CHUNK, ACTION_SIZE)) * self.noise_std
        self.uniform[row] = generator.uniform(-1.0, 1.0, (_CHUNK, ACTION_SIZE))
        self.jitter[row] = generator.uniform(0.0, 1.0, (_CHUNK, 2))
        self.position[row] = 0

    def current(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(E, 8) noise, (E, 8) uniform actions, (E, 2) jitter of every environment's step."""
        rows, at = self._rows, self.position
        return self.noise[rows, at], self.uniform[rows, at], self.jitter[rows, at]

    def advance(self, rows: np.ndarray) -> None:
        self.position[rows] += 1
        self._until_full -= 1
        if self._until_full <= 0:  # some environment may have used its whole chunk
            for row in rows[self.position[rows] >= _CHUNK]:
                self._fill(int(row))
            self._until_full = _CHUNK - int(self.position.max())


class _Collector:
    """The lock-step loop over E environments (see the module docstring)."""

    def __init__(self, config: GenerateConfig, maze: AntMaze, pool: AntMazePool,
                 policy: GoalPolicy | None, staged: _StagedDataset,
                 progress: Progress | None):
        self.config, self.pool, self.policy, self.staged = config, pool, policy, staged
        self.progress = progress
        count = config.envs
        self.split = config.split_on_success
        horizon = config.timeout_steps + 1 if self.split else config.max_episode_steps
        self.follower = WaypointFollower(WaypointPlanner(maze.maze_map), count)
        self.streams = _Streams(count, config.seed, config.action_noise)
        # frames[k, t]: environment k's results after step t of its episode (t = 0: its start)
        self.frames = np.zeros((count, horizon + 1, FRAME_WIDTH))
        self.actions = np.zeros((count, horizon, ACTION_SIZE), dtype=np.float32)
        self.run_of = np.full(count, -1, dtype=np.int64)  # run (v1: episode) per environment
        self.steps = np.zeros(count, dtype=np.int64)  # steps in the current episode
        self.limit = np.zeros(count, dtype=np.int64)  # v1: steps of the current episode
        self.since_success = np.zeros(count, dtype=np.int64)
        self.episode_seed: list[int | None] = [None] * count
        self.runs_started = 0
        self.runs_total = None if self.split else -(-config.samples // config.max_episode_steps)
        self.samples_done = self.successes = self.episodes_written = 0
        self.pending: dict[int, object] = {}  # v1: finished episodes waiting for their turn
        self._last_progress = 0.0
        self._active: np.ndarray | None = None  # cache of _active_rows

    # -- runs and episodes
    def _start_runs(self, rows: np.ndarray) -> None:
        """Give each environment in ``rows`` the next run (or leave it idle) and reset it."""
        starting, seeds = [], []
        for row in rows:
            if self.runs_total is not None and self.runs_started >= self.runs_total:
                self.run_of[row] = -1
                self._active = None
                continue
            run = self.runs_started
            self.runs_started += 1
            self.run_of[row] = run
            self._active = None
            if not self.split:
                self.limit[row] = min(self.config.max_episode_steps,
                                      self.config.samples - run * self.config.max_episode_steps)
            self.streams.start(int(row), run)
            self.episode_seed[row] = self.config.seed + run
            starting.append(int(row))
            seeds.append(self.config.seed + run)
        if starting:
            rows = np.array(starting)
            self.pool.reset(rows, np.array(seeds))
            self.follower.goal_xy[rows] = np.inf  # re-plan at the first step
            self.since_success[rows] = 0
            self._begin_episodes(rows)

    def _begin_episodes(self, rows: np.ndarray) -> None:
        """Record the environments' current results as step 0 of new episodes."""
        self.steps[rows] = 0
        self.frames[rows, 0] = self.pool.frames[rows]

    def _finish_episodes(self, rows: np.ndarray, cut: np.ndarray) -> None:
        """Hand the episodes of ``rows`` to the writer (``cut``: mark the last step a
        truncation)."""
        from minari.data_collector import EpisodeBuffer

        for row, is_cut in zip(rows, cut):
            length = int(self.steps[row])
            if length == 0:
                continue
            frames = self.frames[row, :length + 1]
            observation = frames[:, OBSERVATION].copy()
            achieved, desired = frames[:, ACHIEVED_GOAL].copy(), frames[:, DESIRED_GOAL].copy()
            success = frames[:, SUCCESS] > 0.5
            terminations = frames[1:, TERMINATED] > 0.5
            truncations = frames[1:, TRUNCATED] > 0.5
            if is_cut and not terminations[-1]:
                truncations[-1] = True
            buffer = EpisodeBuffer(
                seed=self.episode_seed[row],
                observations={"observation": observation, "achieved_goal": achieved,
                              "desired_goal": desired},
                actions=self.actions[row, :length].copy(), rewards=frames[1:, REWARD].copy(),
                terminations=terminations, truncations=truncations,
                infos={"success": success,
                       "qpos": np.concatenate([achieved, observation[:, :13]], axis=1),
                       "qvel": observation[:, 13:].copy(), "goal": desired.copy()})
            self.episode_seed[row] = None
            self.successes += bool(success[1:].any())
            if self.split:
                self._write(buffer)
            else:
                self.pending[int(self.run_of[row])] = buffer
        while self.episodes_written in self.pending:
            self._write(self.pending.pop(self.episodes_written))

    def _write(self, buffer) -> None:
        self.staged.add(dataclasses.replace(buffer, id=self.episodes_written))
        self.episodes_written += 1

    # -- the loop
    def run(self) -> None:
        pool, config = self.pool, self.config
        self._start_runs(np.arange(config.envs))
        while True:
            rows = self._active_rows()
            if self.split:
                remaining = config.samples - self.samples_done
                if remaining < len(rows):  # the last samples: cut the other episodes now
                    self._finish_episodes(rows[remaining:], np.ones(len(rows) - remaining, bool))
                    self.run_of[rows[remaining:]] = -1
                    self._active = None
                    rows = rows[:remaining]
            if not len(rows):
                break
            noise, uniform, jitter = self.streams.current()
            if self.policy is None:  # uniform random actions need no waypoints
                base = uniform
            else:
                achieved = pool.achieved_goal
                waypoints = self.follower.waypoints(achieved, pool.desired_goal, jitter)
                base = self._act(pool.observation, waypoints - achieved)
            actions = np.clip(base + noise, -1.0, 1.0).astype(np.float32)
            pool.step(actions, rows)
            self.streams.advance(rows)
            self._record(rows, actions)
            self._report()
        self._report(force=True)

    def _active_rows(self) -> np.ndarray:
        """The environments with a run (recomputed after `run_of` changed)."""
        if self._active is None:
            self._active = np.flatnonzero(self.run_of >= 0)
        return self._active

    def _act(self, observation: np.ndarray, goal_vector: np.ndarray) -> np.ndarray:
        actions = np.asarray(self.policy.act(observation.astype(np.float32),
                                             goal_vector.astype(np.float32),
                                             deterministic=True), dtype=np.float64)
        if actions.shape != (self.config.envs, ACTION_SIZE) or not np.isfinite(actions).all():
            raise InputError(self.config.policy, f"the policy returned {actions.shape} actions "
                                                 f"(finite (N, {ACTION_SIZE}) expected)")
        return actions

    def _record(self, rows: np.ndarray, actions: np.ndarray) -> None:
        t = self.steps[rows] + 1
        frames = self.pool.frames[rows]
        self.actions[rows, t - 1] = actions[rows]
        self.frames[rows, t] = frames
        self.steps[rows] = t
        self.samples_done += len(rows)
        if self.split:
            terminated = frames[:, TERMINATED] > 0.5
            ended = terminated | (frames[:, TRUNCATED] > 0.5)
            succeeded = frames[:, SUCCESS] > 0.5
            self.since_success[rows] = np.where(succeeded, 0, self.since_success[rows] + 1)
            run_ends = ended | (self.since_success[rows] > self.config.timeout_steps)
            episode_ends = run_ends | succeeded
            if self.samples_done >= self.config.samples:
                run_ends = episode_ends = np.ones(len(rows), dtype=bool)
            cut = episode_ends & ~terminated
        else:  # the time limit (or the last episode's cut), or a termination
            episode_ends = (t >= self.limit[rows]) | \
                (frames[:, TERMINATED] + frames[:, TRUNCATED] > 0.5)
            if not episode_ends.any():
                return
            run_ends = cut = episode_ends
        if episode_ends.any():
            self._finish_episodes(rows[episode_ends], cut[episode_ends])
            going_on = rows[episode_ends & ~run_ends]
            if len(going_on):  # split: the next episode goes on from the current state
                self._begin_episodes(going_on)
            if run_ends.any():
                finished = rows[run_ends]
                if self.split and self.samples_done >= self.config.samples:
                    self.run_of[finished] = -1
                    self._active = None
                else:
                    self._start_runs(finished)

    def _report(self, force: bool = False) -> None:
        if self.progress is None:
            return
        now = time.perf_counter()
        if force or now - self._last_progress > 0.25:
            self._last_progress = now
            self.progress(self.samples_done, self.config.samples, self.successes)


# -- writing ----------------------------------------------------------------------------------
class _StagedDataset:
    """A Minari dataset written episode by episode in a staging folder beside
    ``<root>/<dataset id>``, moved there by `commit`; `discard` removes it."""

    def __init__(self, dataset_id: str, pool: AntMazePool):
        from minari.dataset.minari_storage import MinariStorage

        self.dataset_id = dataset_id
        self.final = minari_root() / dataset_id
        self.staging = make_staging_dir(self.final)
        (self.staging / "data").mkdir()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            self.storage = MinariStorage.new(
                self.staging / "data", observation_space=pool.observation_space,
                action_space=pool.action_space, env_spec=pool.spec)
        self.episode_metadata: list[dict] = []

    def add(self, buffer) -> None:
        from minari.data_collector.callbacks import EpisodeMetadataCallback

        self.storage.update_episodes([buffer])
        self.episode_metadata.append(EpisodeMetadataCallback()(
            {"rewards": np.asarray(buffer.rewards)}))

    def commit(self, metadata: dict) -> Path:
        from minari.namespace import create_namespace, list_local_namespaces

        self.storage.update_episode_metadata(self.episode_metadata)
        self.storage.update_metadata(metadata)
        if self.final.exists():
            raise UsageError(f"Minari dataset {self.dataset_id} appeared at {self.final} while "
                             "generating; choose another id")
        namespace = self.dataset_id.rsplit("/", 1)[0] if "/" in self.dataset_id else None
        if namespace is not None and namespace not in list_local_namespaces():
            create_namespace(namespace)
        install_staged_dir(self.staging, self.final)
        return self.final

    def discard(self) -> None:
        discard_staging(self.staging)


def _metadata(config: GenerateConfig, maze: AntMaze, env_spec, policy_record: dict,
              collector: _Collector) -> dict:
    """Minari's dataset metadata (its own generator, as ``create_dataset_from_buffers``) and
    ``mocapkit_generate``: the maze, policy, noise, seeds and the mocapkit version."""
    from minari.utils import _generate_dataset_metadata

    eval_spec = dataclasses.replace(
        env_spec, kwargs={**env_spec.kwargs, "maze_map": maze.eval_map, "reset_target": False},
        max_episode_steps=config.max_episode_steps)
    name = policy_record["policy"]
    policy_name = ("uniform random actions" if name == "random" else
                   "mocapkit's shipped goal-reaching ant" if name.startswith(SHIPPED_POLICY)
                   else Path(name).name)
    procedure = PROCEDURE_SPLIT if config.split_on_success else PROCEDURE_V1
    with warnings.catch_warnings():  # Minari nags about unset optional metadata
        warnings.simplefilter("ignore")
        metadata = _generate_dataset_metadata(
            config.dataset_id, env_spec, eval_spec,
            algorithm_name=f"BFS waypoints + {policy_name} + N(0, {config.action_noise}^2) "
                           "action noise",
            author="mocapkit d4rl generate", author_email=None, code_permalink=None,
            ref_min_score=None, ref_max_score=None, expert_policy=None,
            num_episodes_average_score=100,
            description=(f"{collector.samples_done} steps of AntMaze ({maze.name}, "
                         f"{maze.mode}) with {policy_name}, the waypoint planner and action "
                         f"noise {config.action_noise}; procedure: {procedure}; seed "
                         f"{config.seed}, {config.envs} environments (mocapkit {__version__} "
                         "d4rl generate)."),
            requirements=_requirements())
    record = {
        "procedure": procedure, "maze": maze.to_json(),
        "maze_file_sha256": None if maze.text is None else sha256_bytes(maze.text.encode()),
        **policy_record, "action_noise_std": config.action_noise, "action_clip": [-1.0, 1.0],
        "planner": {"paths": "breadth-first over free cells",
                    "waypoint_threshold_m": WAYPOINT_THRESHOLD,
                    "waypoint_jitter_m": WAYPOINT_JITTER},
        "seed": config.seed, "envs": config.envs, "samples": collector.samples_done,
        "episode_seeds": "episode (split: run) i resets with seed + i",
        "max_episode_steps": config.max_episode_steps,
        "successful_episodes": collector.successes, "mocapkit_version": __version__,
    }
    if config.split_on_success:
        record["timeout_steps"] = config.timeout_steps
    metadata["mocapkit_generate"] = record
    return metadata
