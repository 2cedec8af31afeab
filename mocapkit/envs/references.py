"""Reference motion for the tracking environment: every clip's arrays concatenated into one
table per feature, indexed by (clip, frame), plus dm_control's distribution of episode starts.

Episode bounds follow `MultiClipMocapTracking` for a clip of T frames and a lookahead of L
frames (the largest reference step the observations read): an episode may start at frames
0 .. T - L - min_steps - 1 (uniformly; clips weighted by ``weights``), and it ends when the
reference frame reaches T - L - 1, so every lookahead frame exists.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from mocapkit.clip import Clip
from mocapkit.errors import UsageError

REFERENCE_ARRAYS: tuple[str, ...] = (
    "position", "quaternion", "joints", "center_of_mass", "appendages", "body_positions",
    "body_quaternions", "velocity", "angular_velocity", "joints_velocity",
)
"""The `motion_arrays.DM_CONTROL_ARRAYS` the environment reads (rewards, resets, observations)."""


def _num_frames(clip: Clip) -> int:
    """Frames of a clip whose `REFERENCE_ARRAYS` all exist with one frame count."""
    missing = [name for name in REFERENCE_ARRAYS if name not in clip.arrays]
    if missing:
        raise UsageError(f"clip {clip.clip_id} lacks reference arrays {missing}")
    counts = {len(clip.arrays[name]) for name in REFERENCE_ARRAYS}
    if len(counts) != 1:
        raise UsageError(f"clip {clip.clip_id} has reference arrays of different lengths "
                         f"{sorted(counts)}")
    return counts.pop()


class ReferenceClips:
    """Clips concatenated frame-wise: ``tables[name]`` is (F, dim) in the clips' own dtype.

    Attributes: ``clip_ids`` (C,), ``dt`` (s), ``clip_offset`` (C,) first row of each clip,
    ``clip_frames`` (C,), ``last_step`` (C,) the reference frame that ends an episode,
    ``latents`` (F, d) or None.
    """

    def __init__(self, clips: Sequence[Clip], lookahead: int, min_steps: int,
                 init_at_clip_start: bool = False, weights: Sequence[float] | None = None,
                 latents: Sequence[np.ndarray] | None = None):
        if not clips:
            raise UsageError("the tracking environment needs at least one clip")
        dts = {round(clip.dt, 9) for clip in clips}
        if len(dts) != 1:
            raise UsageError(f"clips must share one dt, got {sorted(dts)}")
        self.dt = float(clips[0].dt)
        self.clip_ids = tuple(clip.clip_id for clip in clips)
        frames = np.array([_num_frames(clip) for clip in clips])
        self.clip_frames = frames
        self.clip_offset = np.concatenate([[0], np.cumsum(frames)[:-1]])
        self.last_step = frames - lookahead - 1
        self.tables = {name: np.concatenate([np.asarray(clip.arrays[name]).reshape(n, -1)
                                             for clip, n in zip(clips, frames)])
                       for name in REFERENCE_ARRAYS}
        self.latents = None if latents is None else self._stack_latents(latents, frames)

        weights = np.ones(len(clips)) if weights is None else np.asarray(weights, dtype=float)
        if weights.shape != (len(clips),) or (weights < 0).any():
            raise UsageError(f"need one non-negative weight per clip, got shape {weights.shape}")
        num_starts = 1 if init_at_clip_start else frames - lookahead - min_steps
        num_starts = np.where(frames - lookahead - 1 > 0, np.maximum(num_starts, 0), 0)
        if (num_starts * weights).sum() <= 0:
            raise UsageError(f"no clip is long enough to start an episode (lookahead {lookahead}"
                             f" + min_steps {min_steps} frames); longest has {frames.max()}")
        self._start_clip = np.repeat(np.arange(len(clips)), num_starts)
        self._start_step = np.concatenate([np.arange(n) for n in num_starts])
        probabilities = np.repeat(weights, num_starts)
        self._start_cdf = np.cumsum(probabilities / probabilities.sum())

    @staticmethod
    def _stack_latents(latents: Sequence[np.ndarray], frames: np.ndarray) -> np.ndarray:
        if len(latents) != len(frames):
            raise UsageError(f"got latents for {len(latents)} clips, expected {len(frames)}")
        arrays = [np.asarray(z) for z in latents]
        for c, (z, n) in enumerate(zip(arrays, frames)):
            if z.ndim != 2 or len(z) != n or z.shape[1] != arrays[0].shape[1]:
                raise UsageError(f"latents of clip {c} have shape {z.shape}, expected "
                                 f"({n}, {arrays[0].shape[1]})")
        return np.concatenate(arrays)

    @property
    def num_clips(self) -> int:
        return len(self.clip_ids)

    @property
    def num_starts(self) -> int:
        """Number of possible (clip, start frame) pairs."""
        return len(self._start_clip)

    def sample_starts(self, rng: np.random.Generator, count: int) -> tuple[np.ndarray, np.ndarray]:
        """``count`` episode starts drawn like dm_control's: (clip index (K,), start frame (K,))."""
        picks = np.searchsorted(self._start_cdf, rng.random(count), side="right")
        picks = np.minimum(picks, self.num_starts - 1)
        return self._start_clip[picks], self._start_step[picks]

    def rows(self, clip_index: np.ndarray, frame: np.ndarray) -> np.ndarray:
        """Table rows of frames ``frame`` (..., any shape broadcasting with clip_index)."""
        return self.clip_offset[clip_index] + frame

    def get(self, name: str, rows: np.ndarray) -> np.ndarray:
        """``tables[name][rows]`` as float64 (rows.shape + (dim,))."""
        return self.tables[name][rows].astype(np.float64, copy=False)
