"""The high-level replay: a ring of observation rows, each observation stored once.

A row holds one environment step's observation (O,) float32 and, once the step was taken, the
latent acted with (Z,) float32, the reward, whether the episode terminated there, and (options)
the step in the option. Rows are numbered by a global ``serial`` (the ring position is
``serial % capacity``); each row links to its episode's previous and next rows by serial, so
the next observation is found by index, observation stacks by following the links back, and
n-step sums by following them forward. An episode's last observation is a row of its own marked
``final`` (it has no step). Environments write in lock-step, so an
environment's rows are interleaved with the others'.

The arrays start small and double until they reach ``capacity`` rows (the trainer's replay
size); after that the oldest rows are overwritten. A row is a *valid*
transition when it is present, not final, and its next row exists (not the row an environment
is still acting from); rows whose history or look-ahead reaches past the oldest present row,
or past the newest written one, are refused by the sampler and redrawn.

An integration may add columns of its own (``columns``: name -> (shape, dtype); regularize
stores the prior's mixture for the row's context), written with each step (`add`'s ``row``).

Per row: O x 4 + Z x 4 + 4 (reward) + 2 (option step) + 2 x 8 (links) + 2 (flags) bytes and
the extra columns (`bytes_per_row`).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
import torch

Columns = dict[str, tuple[tuple[int, ...], Any]]
"""Extra per-row columns: name -> (shape of one row's value, numpy dtype)."""
INITIAL_ROWS = 1 << 16
MAX_DRAWS = 1000  # rounds of rejection sampling before giving up
NONE = -1


class ReplayBuffer:
    """See the module docstring. ``envs`` environments write rows in lock-step."""

    def __init__(self, capacity: int, observation_dim: int, latent_dim: int, envs: int,
                 columns: Columns | None = None):
        if capacity < 1 or envs < 1:
            raise ValueError("capacity and envs must be at least 1")
        self.capacity, self.observation_dim, self.latent_dim = capacity, observation_dim, \
            latent_dim
        self.envs = envs
        self.columns = dict(columns or {})
        self.extra: dict[str, np.ndarray] = {}
        self.written = 0  # rows written so far (the next row's serial)
        self.current = np.full(envs, NONE, np.int64)  # each env's open row (its observation)
        self.transitions = 0  # valid-to-be transitions written (rows with a step taken)
        self._allocate(min(capacity, INITIAL_ROWS))

    @staticmethod
    def bytes_per_row(observation_dim: int, latent_dim: int, columns: Columns | None = None
                      ) -> int:
        extra = sum(int(np.prod(shape)) * np.dtype(dtype).itemsize
                    for shape, dtype in (columns or {}).values())
        return 4 * observation_dim + 4 * latent_dim + 4 + 2 + 16 + 2 + extra

    def _allocate(self, rows: int) -> None:
        self.observation = np.zeros((rows, self.observation_dim), np.float32)
        self.latent = np.zeros((rows, self.latent_dim), np.float32)
        self.reward = np.zeros(rows, np.float32)
        self.option_step = np.zeros(rows, np.int16)
        self.terminated = np.zeros(rows, bool)
        self.final = np.zeros(rows, bool)
        self.prev = np.full(rows, NONE, np.int64)
        self.next = np.full(rows, NONE, np.int64)
        self.extra = {name: np.zeros((rows, *shape), dtype)
                      for name, (shape, dtype) in self.columns.items()}

    @property
    def allocated(self) -> int:
        return len(self.reward)

    def _grow(self, needed: int) -> None:
        needed = min(needed, self.capacity)
        if needed <= self.allocated:
            return
        rows = self.allocated
        while rows < needed:
            rows = min(2 * rows, self.capacity)
        for name in _ARRAYS:
            setattr(self, name, _grown(getattr(self, name), rows,
                                       NONE if name in ("prev", "next") else 0))
        self.extra = {name: _grown(array, rows, 0) for name, array in self.extra.items()}

    def position(self, serial: np.ndarray) -> np.ndarray:
        return serial % self.capacity

    def present(self, serial: np.ndarray) -> np.ndarray:
        """Whether rows ``serial`` are still in the ring (False for NONE)."""
        return (serial >= max(0, self.written - self.capacity)) & (serial < self.written)

    def _write(self, observations: np.ndarray, final: np.ndarray, prev: np.ndarray
               ) -> np.ndarray:
        count = len(observations)
        serial = np.arange(self.written, self.written + count, dtype=np.int64)
        self._grow(self.written + count)
        if self.written + count > self.capacity:  # overwriting: the old rows lose their links
            self.transitions -= int(np.count_nonzero(self.present(
                serial - self.capacity) & (self.next[self.position(serial)] != NONE)))
        pos = self.position(serial)
        self.observation[pos] = observations
        self.latent[pos] = 0.0
        self.reward[pos] = 0.0
        self.option_step[pos] = 0
        self.terminated[pos] = False
        self.final[pos] = final
        self.prev[pos] = prev
        self.next[pos] = NONE
        for array in self.extra.values():
            array[pos] = 0
        self.written += count
        return serial

    # -- writing --------------------------------------------------------------------------------
    def start(self, envs: np.ndarray, observations: np.ndarray) -> None:
        """First observations (len(envs), O) of new episodes of environments ``envs``."""
        envs = np.asarray(envs, np.int64)
        if len(envs):
            self.current[envs] = self._write(observations, np.zeros(len(envs), bool),
                                             np.full(len(envs), NONE, np.int64))

    def add(self, latents: np.ndarray, rewards: np.ndarray, terminated: np.ndarray,
            ended: np.ndarray, next_observations: np.ndarray,
            option_steps: np.ndarray | None = None,
            row: dict[str, np.ndarray] | None = None) -> None:
        """One lock-step of all environments: the latent (E, Z) each acted with, the reward,
        ``terminated`` and ``ended`` (terminated or truncated) (E,) bool, and the observation
        each reached (E, O) (an ended episode's final observation); ``option_steps`` (E,) and
        the extra ``columns``' values (E, ...) of the step. Environments whose episode ended
        must be given a new one with `start` before the next `add`."""
        if (self.current == NONE).any():
            raise ValueError("every environment needs an episode (start) before add")
        rows = self.position(self.current)
        self.latent[rows] = latents
        self.reward[rows] = rewards
        self.terminated[rows] = terminated
        if option_steps is not None:
            self.option_step[rows] = option_steps
        for name, values in (row or {}).items():
            self.extra[name][rows] = values
        serial = self._write(next_observations, np.asarray(ended, bool), self.current.copy())
        self.next[self.position(self.current)] = serial  # after the write: rows may have moved
        self.transitions += self.envs
        self.current = np.where(ended, NONE, serial)

    def end_all(self) -> None:
        """Truncate every open episode at its current observation (that row becomes final):
        what the trainer does before it resets all environments at a checkpoint."""
        open_rows = self.current != NONE
        self.final[self.position(self.current[open_rows])] = True
        self.current[:] = NONE

    # -- reading --------------------------------------------------------------------------------
    def valid(self, serial: np.ndarray) -> np.ndarray:
        """Whether rows ``serial`` are transitions that can be trained on."""
        pos = self.position(serial)
        return self.present(serial) & ~self.final[pos] & (self.next[pos] != NONE)

    def sample(self, count: int, rng: np.random.Generator, history: int = 1,
               accept: Callable[[np.ndarray], np.ndarray] | None = None) -> np.ndarray:
        """(count,) serials of valid transitions drawn uniformly, with their ``history`` - 1
        previous observations present (or the episode's start before them) and, where
        ``accept(serials) -> (N,) bool`` is given, accepted by it (options: the look-ahead is
        written)."""
        if self.transitions <= 0:
            raise ValueError("the replay holds no transitions yet")
        low = max(0, self.written - self.capacity)
        chosen = np.empty(0, np.int64)
        for _ in range(MAX_DRAWS):
            if len(chosen) >= count:
                break
            draw = rng.integers(low, self.written, size=2 * (count - len(chosen)) + 8)
            keep = self.valid(draw) & self._past_present(draw, history - 1)
            if accept is not None:
                keep &= accept(draw)
            chosen = np.concatenate([chosen, draw[keep]])
        else:
            raise ValueError(f"no sampleable transitions among the replay's {self.written} rows "
                             "(too few samples before the first update?)")
        return chosen[:count]

    def _past_present(self, serial: np.ndarray, steps: int) -> np.ndarray:
        ok = np.ones(len(serial), bool)
        row = serial
        for _ in range(steps):
            prev = self.prev[self.position(row)]
            ok &= (prev == NONE) | self.present(prev)
            row = np.where(prev == NONE, row, prev)
        return ok

    def back(self, serial: np.ndarray, steps: int) -> tuple[np.ndarray, np.ndarray]:
        """Rows 1..steps back in each row's episode: (serials (N, steps), exists (N, steps)),
        newest first; where the episode starts earlier, the earliest row and False."""
        rows, exists = np.empty((len(serial), steps), np.int64), np.empty((len(serial), steps),
                                                                          bool)
        row = serial
        for j in range(steps):
            prev = self.prev[self.position(row)]
            has = prev != NONE
            row = np.where(has, prev, row)
            rows[:, j], exists[:, j] = row, has
            if j:
                exists[:, j] &= exists[:, j - 1]
        return rows, exists

    def observations(self, serial: np.ndarray, history: int = 1) -> np.ndarray:
        """(N, history * O) stacks of each row's last ``history`` observations, oldest first (at
        an episode's start its first observation repeats)."""
        if history == 1:
            return self.observation[self.position(serial)]
        rows, _ = self.back(serial, history - 1)
        stack = np.concatenate([rows[:, ::-1], serial[:, None]], axis=1)
        return self.observation[self.position(stack)].reshape(len(serial), -1)

    def contexts(self, serial: np.ndarray, length: int) -> tuple[np.ndarray, np.ndarray]:
        """The latents of each row's last ``length`` steps before it, left-aligned oldest
        first: (N, length, Z) and how many exist (N,) (0 at an episode's first step; the rest
        of a row is padding)."""
        rows, exists = self.back(serial, length)
        count = exists.sum(1)
        order = np.clip(count[:, None] - 1 - np.arange(length)[None, :], 0, None)
        picked = np.take_along_axis(rows, order, axis=1)
        return self.latent[self.position(picked)], count

    def forward(self, serial: np.ndarray, steps: np.ndarray, gamma: float
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """n-step look-ahead from each row for up to ``steps`` (N,) >= 1 steps, stopping at its
        episode's end: (discounted reward sums (N,), discount gamma^n, 0 after a termination
        (N,), the rows reached (N,), complete (N,) bool: False where a row on the way has not
        been acted from yet)."""
        total = np.zeros(len(serial), np.float64)
        discount = np.ones(len(serial), np.float64)
        row = serial.copy()
        going = np.ones(len(serial), bool)
        complete = np.ones(len(serial), bool)
        for j in range(int(np.max(steps))):
            going &= j < steps
            pos = self.position(row)
            acted = self.next[pos] != NONE
            complete &= ~going | acted
            going &= acted
            total += np.where(going, discount * self.reward[pos], 0.0)
            discount = np.where(going, discount * gamma, discount)
            stop = going & self.terminated[pos]
            discount = np.where(stop, 0.0, discount)
            row = np.where(going, self.next[pos], row)
            going &= ~stop & ~self.final[self.position(row)]
        return total.astype(np.float32), discount.astype(np.float32), row, complete

    # -- checkpoints ----------------------------------------------------------------------------
    def state_dict(self) -> dict[str, Any]:
        """The rows written (up to the allocation) as tensors, and the counters."""
        used = min(self.written, self.allocated)
        state = {name: torch.from_numpy(np.ascontiguousarray(getattr(self, name)[:used]))
                 for name in _ARRAYS}
        state.update({f"extra/{name}": torch.from_numpy(np.ascontiguousarray(array[:used]))
                      for name, array in self.extra.items()})
        state.update(written=self.written, transitions=self.transitions,
                     current=torch.from_numpy(self.current.copy()), capacity=self.capacity)
        return state

    def load_state_dict(self, state: dict[str, Any]) -> None:
        stored = int(state["capacity"])
        # a smaller ring that never wrapped (runs once sized it min(replay, samples)) holds its
        # rows where this one would
        if stored != self.capacity and not (stored < self.capacity
                                            and int(state["written"]) <= stored):
            raise ValueError(f"replay of capacity {stored}, expected {self.capacity}")
        used = len(state["reward"])
        self._allocate(min(self.capacity, max(INITIAL_ROWS, used)))
        self._grow(used)
        for name in _ARRAYS:
            getattr(self, name)[:used] = state[name].numpy()
        for name, array in self.extra.items():
            array[:used] = state[f"extra/{name}"].numpy()
        self.written, self.transitions = int(state["written"]), int(state["transitions"])
        self.current = state["current"].numpy().astype(np.int64).copy()


_ARRAYS = ("observation", "latent", "reward", "option_step", "terminated", "final", "prev",
           "next")


def _grown(array: np.ndarray, rows: int, fill: Any) -> np.ndarray:
    new = np.full((rows,) + array.shape[1:], fill, array.dtype)
    new[:len(array)] = array
    return new
