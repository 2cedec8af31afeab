"""dm_control's cmu_2020 HDF5 clip layout, as `HDF5TrajectoryLoader` reads it.

One group per clip::

    <clip_id>/            attrs num_steps, dt, year, month, day
      walkers/walker_0/   attrs name, model (CMU_2020 = 4), mass, end_effector_names,
                          appendage_names; subgroups scaling/, markers/
        position (3, T), quaternion (4, T), joints (56, T), center_of_mass (3, T),
        end_effectors (12, T), appendages (15, T), body_positions (93, T),
        body_quaternions (124, T), velocity (3, T), angular_velocity (3, T),
        joints_velocity (56, T)         float64, (dim, T)
      props/

No dates are recorded (year/month/day are 0) so that the same input gives the same bytes.
"""

from __future__ import annotations

import functools
from pathlib import Path
from typing import Iterable

import h5py
import numpy as np

from mocapkit.clip import Clip
from mocapkit.kinematics import v2020
from mocapkit.kinematics.motion_arrays import DM_CONTROL_ARRAYS

CMU_2020_MODEL_ID = 4  # dm_control.locomotion.mocap.mocap_pb2.Walker.CMU_2020
DM_CONTROL_FEATURE_NAMES = tuple(spec.name for spec in DM_CONTROL_ARRAYS)
_CHUNK_BYTES = 256 * 1024


@functools.lru_cache(maxsize=1)
def walker_mass() -> float:
    """V2020 mass (kg) computed as dm_control does when it rescales a walker to a clip's mass,
    so the rescale factor it applies is exactly 1."""
    from dm_control import mjcf
    from dm_control.locomotion.walkers import cmu_humanoid

    walker = cmu_humanoid.CMUHumanoidPositionControlledV2020()
    physics = mjcf.Physics.from_mjcf_model(walker.mjcf_model.root_model)
    return float(physics.bind(walker.root_body).subtreemass)


def dataset_options(shape: tuple[int, ...], itemsize: int, time_axis: int) -> dict:
    """h5py ``create_dataset`` options: chunks of at most 256 KiB that keep every axis but the
    time axis whole, byte shuffle + gzip level 1, no timestamps.

    gzip (deflate) is built into every HDF5 and deterministic. h5py's lzf is faster but not
    reproducible: its compressor's hash table starts uninitialised, so identical arrays can
    compress to different bytes, which would break byte-identical shards.
    """
    opts: dict = {"track_times": False}
    if not shape or min(shape) == 0:
        return opts
    opts.update(shuffle=True, compression="gzip", compression_opts=1)
    per_step = itemsize * int(np.prod([n for i, n in enumerate(shape) if i != time_axis]))
    steps = max(1, min(shape[time_axis], _CHUNK_BYTES // max(per_step, 1)))
    opts["chunks"] = tuple(steps if i == time_axis else n for i, n in enumerate(shape))
    return opts


def write_clip_group(parent: h5py.Group, clip_id: str, dt: float,
                     features: dict[str, np.ndarray]) -> h5py.Group:
    """Write one clip in the cmu_2020 layout under ``parent``.

    ``features`` holds at least `DM_CONTROL_FEATURE_NAMES`, time-major (T, dim); they are stored
    transposed as float64 (dim, T).
    """
    num_steps = len(features["joints"])
    group = parent.create_group(clip_id, track_order=True)
    group.attrs["num_steps"] = np.int64(num_steps)
    group.attrs["dt"] = np.float64(dt)
    for key in ("year", "month", "day"):
        group.attrs[key] = np.int64(0)
    walker = group.create_group("walkers", track_order=True).create_group(
        "walker_0", track_order=True)
    walker.attrs["name"] = np.bytes_(b"walker")
    walker.attrs["model"] = np.int64(CMU_2020_MODEL_ID)
    walker.attrs["mass"] = np.float64(walker_mass())
    walker.attrs["end_effector_names"] = np.array(
        [n.encode() for n in v2020.END_EFFECTOR_BODY_NAMES], dtype="S")
    walker.attrs["appendage_names"] = np.array(
        [n.encode() for n in v2020.APPENDAGE_BODY_NAMES], dtype="S")
    walker.create_group("scaling")
    walker.create_group("markers")
    for name in DM_CONTROL_FEATURE_NAMES:
        values = np.ascontiguousarray(np.asarray(features[name], dtype=np.float64)
                                      .reshape(num_steps, -1).T)
        walker.create_dataset(name, data=values, **dataset_options(values.shape, 8, time_axis=1))
    group.create_group("props")
    return group


def write_clips_file(path: str | Path, clips: Iterable[Clip]) -> None:
    """A plain dm_control mocap file at ``path`` holding ``clips`` (no mocapkit groups)."""
    with h5py.File(path, "w") as h5:
        for clip in clips:
            write_clip_group(h5, clip.clip_id, clip.dt, clip.arrays)


def read_clip_group(group: h5py.Group) -> tuple[float, dict[str, np.ndarray]]:
    """``(dt, features)`` of a cmu_2020-layout clip group: time-major float64 arrays."""
    walker = group["walkers"]["walker_0"]
    features = {name: np.asarray(walker[name], dtype=np.float64).T.copy()
                for name in DM_CONTROL_FEATURE_NAMES if name in walker}
    return float(group.attrs["dt"]), features


def qpos_qvel(features: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """(T, 63) qpos and (T, 62) qvel from time-major dm_control features: position, quaternion,
    joints and velocity, angular_velocity, joints_velocity side by side."""
    return (np.hstack([features["position"], features["quaternion"], features["joints"]]),
            np.hstack([features["velocity"], features["angular_velocity"],
                       features["joints_velocity"]]))
