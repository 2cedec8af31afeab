"""`OfflineSteps`: one training item per environment step of an imported ``offline`` dataset.

For step ``t`` of an episode with T steps (observations ``s_0 .. s_T``, actions ``a_0 ..
a_{T-1}``) an item holds the policy input ``history`` = ``s_{t-H+1} .. s_t`` (indices below 0
repeat ``s_0``), the encoder input ``future`` = ``s_{t+1} .. s_{t+F}`` (indices above T repeat
``s_T``; ``future_mask`` is False there) and the action ``a_t``. Nothing crosses an episode
boundary. Items can be limited to step ranges per episode (a train/validation `Split` of
`mocapkit.train.splits.split_frames`, with steps as frames); history and future observations
are still read from the whole episode.

Observations and actions are decoded once into RAM as float32 (1M steps x 27 observations take
108 MB); a batch is one fancy-index gather. A map-style torch Dataset with
``__getitems__``, so `mocapkit.train.sampling.dataset_batches` draws batches from it in the
shared loop's deterministic order.
"""

from __future__ import annotations

from pathlib import Path
from typing import Mapping, Sequence

import numpy as np
import torch

from mocapkit.shards.dataset import Dataset

OBSERVATION_FEATURE = "observation"
ACTION_FEATURE = "actions"


class OfflineSteps(torch.utils.data.Dataset):
    """The steps of an ``offline`` dataset's episodes: all of them, or ``ranges[clip_id]`` =
    [(start, stop), ...] half-open step ranges of the listed episodes.

    ``history`` H observations feed the policy (1 AntMaze, 4 Kitchen), ``future`` F the
    encoder (5). `batch` gives float32 tensors ``history`` (B, H, D), ``future`` (B, F, D),
    ``actions`` (B, A), bool ``future_mask`` (B, F) and int64 ``clip`` (index into
    ``clip_ids``) and ``step`` (t).
    """

    def __init__(self, dataset: str | Path | Dataset, history: int, future: int,
                 ranges: Mapping[str, Sequence[tuple[int, int]]] | None = None):
        if history < 1 or future < 1:
            raise ValueError("history and future must be at least 1")
        self.dataset = dataset if isinstance(dataset, Dataset) else Dataset.open(dataset)
        self.history, self.future = int(history), int(future)
        self.clip_ids = [c for c in self.dataset.clip_ids if ranges is None or c in ranges]
        if ranges is not None and len(self.clip_ids) != len(ranges):
            raise ValueError(f"ranges name clips the dataset lacks: "
                             f"{sorted(set(ranges) - set(self.clip_ids))}")
        observations, actions = [], []
        for clip in self.dataset.iter_clips([OBSERVATION_FEATURE, ACTION_FEATURE],
                                            clip_ids=self.clip_ids):
            observations.append(np.asarray(clip.arrays[OBSERVATION_FEATURE], np.float32))
            actions.append(np.asarray(clip.arrays[ACTION_FEATURE], np.float32))
        self.observation_dim = int(observations[0].shape[1]) if observations else 0
        self.action_dim = int(actions[0].shape[1]) if actions else 0
        self.steps_per_clip = np.array([len(a) for a in actions], np.int64)
        self.observations = np.concatenate(observations) if observations else \
            np.zeros((0, 0), np.float32)
        self.actions = np.concatenate(actions) if actions else np.zeros((0, 0), np.float32)
        self._obs_start = np.concatenate([[0], np.cumsum(self.steps_per_clip + 1)[:-1]]) \
            .astype(np.int64)
        self._action_start = np.concatenate([[0], np.cumsum(self.steps_per_clip)[:-1]]) \
            .astype(np.int64)
        clips, steps = [], []
        for index, clip_id in enumerate(self.clip_ids):
            count = int(self.steps_per_clip[index])
            for start, stop in (ranges[clip_id] if ranges is not None else [(0, count)]):
                if not 0 <= start <= stop <= count:
                    raise ValueError(f"{clip_id}: step range ({start}, {stop}) outside 0..{count}")
                clips.append(np.full(stop - start, index, np.int64))
                steps.append(np.arange(start, stop, dtype=np.int64))
        self.item_clip = np.concatenate(clips) if clips else np.zeros(0, np.int64)
        self.item_step = np.concatenate(steps) if steps else np.zeros(0, np.int64)

    def __len__(self) -> int:
        return len(self.item_step)

    def batch(self, indices: Sequence[int] | np.ndarray) -> dict[str, torch.Tensor]:
        """Stacked items ``indices`` (one vectorised gather)."""
        indices = np.asarray(indices, np.int64)
        clip, step = self.item_clip[indices], self.item_step[indices]
        return self._gather(clip, step)

    def _gather(self, clip: np.ndarray, step: np.ndarray) -> dict[str, torch.Tensor]:
        last = self.steps_per_clip[clip][:, None]  # index of s_T within the episode
        start = self._obs_start[clip][:, None]
        past = step[:, None] + np.arange(1 - self.history, 1)[None, :]
        ahead = step[:, None] + np.arange(1, self.future + 1)[None, :]
        out = {
            "history": self.observations[start + np.maximum(past, 0)],
            "future": self.observations[start + np.minimum(ahead, last)],
            "future_mask": ahead <= last,
            "actions": self.actions[self._action_start[clip] + step],
            "clip": clip,
            "step": step,
        }
        return {key: torch.from_numpy(np.ascontiguousarray(value)) for key, value in out.items()}

    def __getitem__(self, index: int) -> dict[str, torch.Tensor]:
        return {key: value[0] for key, value in self.batch([index]).items()}

    def __getitems__(self, indices: list[int]) -> dict[str, torch.Tensor]:
        """A whole batch for `torch.utils.data.DataLoader` (collate with `collate_items`)."""
        return self.batch(indices)

    def observation_statistics(self) -> tuple[np.ndarray, np.ndarray]:
        """Per-dimension mean and standard deviation (D,) of the observations s_t at the
        items' steps (float64): the statistics of this split alone."""
        rows = self._obs_start[self.item_clip] + self.item_step
        values = self.observations[rows].astype(np.float64)
        return values.mean(0), values.std(0)

    def episode_futures(self, clip_index: int) -> tuple[torch.Tensor, torch.Tensor]:
        """Encoder inputs for every step of episode ``clip_ids[clip_index]``: futures (T, F, D)
        and their mask (T, F)."""
        count = int(self.steps_per_clip[clip_index])
        items = self._gather(np.full(count, clip_index, np.int64),
                             np.arange(count, dtype=np.int64))
        return items["future"], items["future_mask"]
