"""dm_control's own ``MultiClipMocapTracking`` (CoMic reward) on a dm_control-layout HDF5 file:
the reference that `tracking.TrackingEnv` and every motion shard are checked against, by doctor,
the tests and the benchmark. dm_control is imported on call (it is slow to import)."""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np


def dm_control_tracking_env(ref_path: str | Path, clip_ids: Sequence[str], *, seed: int = 0,
                            ref_steps: tuple[int, ...] = (1, 2, 3, 4, 5), min_steps: int = 10,
                            strip_singleton_obs_buffer_dim: bool = False):
    """A composer Environment of the V2020 position-controlled walker tracking ``clip_ids`` of
    ``ref_path`` on a flat floor (``env.task`` is the task). Its reset raises when a clip's
    initial tracking error exceeds 1e-2."""
    from dm_control import composer
    from dm_control.locomotion.arenas import floors
    from dm_control.locomotion.tasks.reference_pose import tracking, types
    from dm_control.locomotion.walkers import cmu_humanoid

    task = tracking.MultiClipMocapTracking(
        walker=cmu_humanoid.CMUHumanoidPositionControlledV2020, arena=floors.Floor(),
        ref_path=str(ref_path), dataset=types.ClipCollection(ids=tuple(clip_ids)),
        ref_steps=ref_steps, min_steps=min_steps, reward_type="comic")
    return composer.Environment(task=task, random_state=np.random.RandomState(seed),
                                strip_singleton_obs_buffer_dim=strip_singleton_obs_buffer_dim)
