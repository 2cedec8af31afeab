"""`AntMazePool`: E AntMaze environments stepped in parallel, one batch of actions per step.

Environment 0 runs in the calling process, environments 1..E-1 each in a worker process
(``spawn``); actions and results travel through shared memory, and a one-byte message per step
and worker says "go" / "done". The caller steps its own environment while the workers step
theirs, so the message latency hides behind a step. While there are at least E usable cores,
both sides poll for up to ``spin_s`` before they block (a blocked process takes longer to
wake than a step of the ant takes); with fewer cores they block at once.

Results per environment (rows = environments, valid after `reset` / `step` for the rows
named): ``observation`` (E, 27), ``achieved_goal`` (E, 2), ``desired_goal`` (E, 2) float64,
``reward`` (E,) float64, ``terminated``, ``truncated``, ``success`` (E,) bool
(``info["success"]``); all of them at once as ``frames`` (E, `FRAME_WIDTH`) float64, columns
`OBSERVATION`, `ACHIEVED_GOAL`, `DESIRED_GOAL`, `REWARD`, `TERMINATED`, `TRUNCATED`,
`SUCCESS` (flags 0 / 1; after a reset: reward 0, flags 0 but success).
"""

from __future__ import annotations

import multiprocessing as mp
import os
import struct
import time
from typing import Any

import numpy as np

from mocapkit.errors import MocapkitError
from mocapkit.workers import Worker, stop

CLOSE_S = 5.0
"""Seconds closed workers have to end by themselves."""
OBSERVATION_SIZE, GOAL_SIZE, ACTION_SIZE = 27, 2, 8
_FIELDS = (("observation", OBSERVATION_SIZE), ("achieved_goal", GOAL_SIZE),
           ("desired_goal", GOAL_SIZE), ("reward", 1), ("terminated", 1), ("truncated", 1),
           ("success", 1))
_WIDTH = sum(size for _, size in _FIELDS)
FRAME_WIDTH = _WIDTH
# columns of a result frame (`AntMazePool.frames`)
OBSERVATION = slice(0, OBSERVATION_SIZE)
ACHIEVED_GOAL = slice(OBSERVATION_SIZE, OBSERVATION_SIZE + GOAL_SIZE)
DESIRED_GOAL = slice(OBSERVATION_SIZE + GOAL_SIZE, OBSERVATION_SIZE + 2 * GOAL_SIZE)
REWARD, TERMINATED, TRUNCATED, SUCCESS = range(OBSERVATION_SIZE + 2 * GOAL_SIZE, _WIDTH)
_STEP, _RESET, _CLOSE, _OK = b"s", b"r", b"q", b"k"
DEFAULT_SPIN_S = 0.002  # s: a few ant steps; the poll yields the core meanwhile


class EnvPoolError(MocapkitError):
    """A worker's environment failed or the worker died."""


class _Results:
    """Views into one (E, _WIDTH) float64 block, one row per environment."""

    def __init__(self, block: np.ndarray):
        self.block = block
        start = 0
        for name, size in _FIELDS:
            setattr(self, f"_{name}", block[:, start:start + size])
            start += size

    def write(self, row: int, observation: dict, reward: float = 0.0, terminated: bool = False,
              truncated: bool = False, success: bool = False) -> None:
        line = self.block[row]
        line[:OBSERVATION_SIZE] = observation["observation"]
        line[OBSERVATION_SIZE:OBSERVATION_SIZE + 2] = observation["achieved_goal"]
        line[OBSERVATION_SIZE + 2:OBSERVATION_SIZE + 4] = observation["desired_goal"]
        line[OBSERVATION_SIZE + 4:] = (reward, terminated, truncated, success)


def _make(env_kwargs: dict[str, Any]):
    from mocapkit.offline.envs import make_env

    kwargs = dict(env_kwargs)
    return make_env(kwargs.pop("id"), **kwargs)


def _worker(conn, env_kwargs: dict[str, Any], actions_buffer, results_buffer, row: int,
            count: int, spin_s: float) -> None:
    """One environment: wait for a command, run it, write the results, answer (a
    `mocapkit.workers.Worker` of the ``"parent"`` kind: the parent handles Ctrl-C and closes
    it)."""
    try:
        env = _make(env_kwargs)
        actions = np.frombuffer(actions_buffer, np.float32).reshape(count, ACTION_SIZE)
        results = _Results(np.frombuffer(results_buffer, np.float64).reshape(count, _WIDTH))
    except Exception as err:  # report any construction failure to the parent
        conn.send_bytes(b"E" + f"{type(err).__name__}: {err}".encode())
        return
    conn.send_bytes(_OK)
    try:
        while True:
            _wait(conn, spin_s)
            command = conn.recv_bytes()
            try:
                if command == _STEP:
                    observation, reward, terminated, truncated, info = env.step(actions[row])
                    results.write(row, observation, reward, terminated, truncated,
                                  info["success"])
                elif command[:1] == _RESET:
                    seed = struct.unpack("<q", command[1:])[0]
                    observation, info = env.reset(seed=seed)
                    results.write(row, observation, success=info["success"])
                else:
                    break
            except Exception as err:  # the parent raises it
                conn.send_bytes(b"E" + f"{type(err).__name__}: {err}".encode())
                continue
            conn.send_bytes(_OK)
    except (EOFError, OSError):  # the parent went away
        pass
    finally:
        env.close()


def _wait(conn, spin_s: float) -> None:
    """Poll ``conn`` for up to ``spin_s`` seconds (then the caller blocks in recv)."""
    if spin_s > 0:
        deadline = time.perf_counter() + spin_s
        while not conn.poll() and time.perf_counter() < deadline:
            os.sched_yield()  # let other runnable processes (a worker among them) have the core


def usable_cores() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


class AntMazePool:
    """``count`` environments ``make_env(**env_kwargs)`` (``env_kwargs["id"]`` the env id).

    ``spin_s``: how long each side polls before blocking (None: `DEFAULT_SPIN_S` when there
    are at least ``count`` usable cores, else 0).
    """

    def __init__(self, env_kwargs: dict[str, Any], count: int, spin_s: float | None = None):
        if count < 1:
            raise ValueError("an environment pool needs at least one environment")
        self.count = count
        self.spin_s = (DEFAULT_SPIN_S if count <= usable_cores() else 0.0) if spin_s is None \
            else float(spin_s)
        context = mp.get_context("spawn")
        self._actions_buffer = context.RawArray("f", count * ACTION_SIZE)
        self._results_buffer = context.RawArray("d", count * _WIDTH)
        self.actions = np.frombuffer(self._actions_buffer, np.float32).reshape(count, ACTION_SIZE)
        self._results = _Results(np.frombuffer(self._results_buffer, np.float64).reshape(
            count, _WIDTH))
        self._conns, self._processes = [], []
        self.env = None
        try:
            for row in range(1, count):
                parent, child = context.Pipe()
                worker = Worker(_worker, (child, env_kwargs, self._actions_buffer,
                                          self._results_buffer, row, count, self.spin_s),
                                name=f"antmaze-env-{row}")
                child.close()
                self._conns.append(parent)
                self._processes.append(worker.process)
            self.env = _make(env_kwargs)
            for conn in self._conns:
                self._answer(conn, blocking=True)
        except BaseException:
            self.close()
            raise

    @property
    def spec(self):
        """The gymnasium ``EnvSpec`` of the environments."""
        return self.env.spec

    @property
    def observation_space(self):
        return self.env.observation_space

    @property
    def action_space(self):
        return self.env.action_space

    @property
    def frames(self) -> np.ndarray:
        """(E, `FRAME_WIDTH`) float64: every environment's latest results (a view)."""
        return self._results.block

    @property
    def observation(self) -> np.ndarray:
        return self._results._observation

    @property
    def achieved_goal(self) -> np.ndarray:
        return self._results._achieved_goal

    @property
    def desired_goal(self) -> np.ndarray:
        return self._results._desired_goal

    @property
    def reward(self) -> np.ndarray:
        return self._results._reward[:, 0]

    @property
    def terminated(self) -> np.ndarray:
        return self._results._terminated[:, 0] > 0.5

    @property
    def truncated(self) -> np.ndarray:
        return self._results._truncated[:, 0] > 0.5

    @property
    def success(self) -> np.ndarray:
        return self._results._success[:, 0] > 0.5

    def reset(self, rows: np.ndarray, seeds: np.ndarray) -> None:
        """Reset environments ``rows`` with ``env.reset(seed=seeds[k])``."""
        seed_of = {int(row): int(seed) for row, seed in zip(rows, seeds)}
        self._run({row: _RESET + struct.pack("<q", seed) for row, seed in seed_of.items()},
                  lambda: self._reset_local(seed_of[0]))

    def step(self, actions: np.ndarray, rows: np.ndarray) -> None:
        """Step environments ``rows`` with ``actions[rows]`` ((E, 8) float32)."""
        self.actions[rows] = actions[rows]
        if len(rows) == 1 and rows[0] == 0:  # only the local environment
            self._step_local()
        else:
            self._run({int(row): _STEP for row in rows}, self._step_local)

    def _reset_local(self, seed: int) -> None:
        observation, info = self.env.reset(seed=seed)
        self._results.write(0, observation, success=info["success"])

    def _step_local(self) -> None:
        observation, reward, terminated, truncated, info = self.env.step(self.actions[0])
        self._results.write(0, observation, reward, terminated, truncated, info["success"])

    def _run(self, messages: dict[int, bytes], local) -> None:
        """Send the workers their messages, run ``local`` for row 0 meanwhile, collect."""
        for row, message in messages.items():
            if row:
                self._conns[row - 1].send_bytes(message)
        if 0 in messages:
            local()
        for row in messages:
            if row:
                self._answer(self._conns[row - 1])

    def _answer(self, conn, blocking: bool = False) -> None:
        if not blocking:
            _wait(conn, self.spin_s)
        try:
            reply = conn.recv_bytes()
        except (EOFError, OSError):
            raise EnvPoolError("an AntMaze worker process died") from None
        if reply != _OK:
            raise EnvPoolError(f"an AntMaze worker failed: {reply[1:].decode()}")

    def close(self) -> None:
        """Stop the workers (a worker that does not stop within 5 s is killed)."""
        for conn in self._conns:
            try:
                conn.send_bytes(_CLOSE)
            except (OSError, ValueError):
                pass
        stop(self._processes, CLOSE_S, terminate_first=False)
        for conn in self._conns:
            conn.close()
        self._conns, self._processes = [], []
        if self.env is not None:
            self.env.close()
            self.env = None

    def __enter__(self) -> AntMazePool:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
