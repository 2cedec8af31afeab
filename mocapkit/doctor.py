"""Installation checks behind `mocapkit doctor`.

Each check returns a `CheckResult`; the required ones are the imports and three compatibility
checks that exercise the pinned set for real: dm_control's mocap loader + tracking task on a clip
written here from the V2020 rest pose with dm_control's own `utils.get_features`,
`FrankaKitchen-v1`, and `AntMaze_Medium_Diverse_GR-v4` constructing and stepping.
"""

from __future__ import annotations

import contextlib
import importlib
import io
import os
import platform
import tempfile
import traceback
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from mocapkit.offline.envs import ANTMAZE_ENV, KITCHEN_ENV, make_env

PACKAGES = (
    ("torch", "torch"), ("mujoco", "mujoco"), ("dm_control", "dm_control"),
    ("protobuf", "google.protobuf"), ("h5py", "h5py"), ("mcap", "mcap"),
    ("minari", "minari"), ("gymnasium", "gymnasium"), ("gymnasium-robotics", "gymnasium_robotics"),
    ("numpy", "numpy"), ("scipy", "scipy"),
    ("foxglove-schemas-protobuf", "foxglove_schemas_protobuf"),
    ("matplotlib", "matplotlib"), ("typer", "typer"), ("rich", "rich"),
)
OPTIONAL_PACKAGES = (
    ("tensorboard", "tensorboard", "TensorBoard events in RUN/tensorboard (pip install "
                                   "tensorboard)"),
    ("jax", "jax", "only for the Minari DataCollector oracle test (pip install jax)"),
)
"""(label, module, what it adds): reported, never required."""


@dataclass
class CheckResult:
    name: str
    ok: bool
    detail: str
    required: bool = True


def _version(module_name: str) -> str:
    from importlib import metadata

    module = importlib.import_module(module_name)
    version = getattr(module, "__version__", None)
    if version is None:
        dist = {"google.protobuf": "protobuf", "gymnasium_robotics": "gymnasium-robotics",
                "foxglove_schemas_protobuf": "foxglove-schemas-protobuf"}.get(module_name,
                                                                              module_name)
        version = metadata.version(dist)
    return str(version)


@contextlib.contextmanager
def _quiet():
    """Swallow import-time notices (gymnasium-robotics prints one about Adroit on stderr)."""
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
        yield


def check_imports() -> list[CheckResult]:
    results = [CheckResult("python", True, platform.python_version())]
    for label, module_name in PACKAGES:
        try:
            with _quiet():
                version = _version(module_name)
            results.append(CheckResult(label, True, version))
        except Exception as err:  # any import failure is the finding
            results.append(CheckResult(label, False, f"{type(err).__name__}: {err}"))
    for label, module_name, adds in OPTIONAL_PACKAGES:
        try:
            with _quiet():
                detail = f"{_version(module_name)} (optional: {adds})"
            ok = True
        except Exception:  # absent is fine: optional
            detail, ok = f"not installed (optional: {adds})", False
        results.append(CheckResult(f"{label} (optional)", ok, detail, required=False))
    return results


def check_torch() -> CheckResult:
    import torch

    cuda = torch.cuda.is_available()
    devices = f", {torch.cuda.device_count()} CUDA device(s): {torch.cuda.get_device_name(0)}" \
        if cuda else ", CUDA not visible"
    return CheckResult("torch runtime", True, f"{torch.get_num_threads()} threads{devices}",
                       required=False)


def _guarded(name: str, body: Callable[[], str]) -> CheckResult:
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            return CheckResult(name, True, body())
    except Exception as err:  # report, never raise: that is the point of doctor
        last = traceback.extract_tb(err.__traceback__)[-1]
        where = f" ({Path(last.filename).name}:{last.lineno})" if last else ""
        return CheckResult(name, False, f"FAILED: {type(err).__name__}: {err}{where}")


def _dm_control_tracking() -> str:
    import h5py
    from dm_control import mjcf
    from dm_control.locomotion.mocap import loader
    from dm_control.locomotion.tasks.reference_pose import utils

    from mocapkit.envs.dm_control_tracking import dm_control_tracking_env
    from mocapkit.kinematics import v2020
    from mocapkit.shards import dm_control_h5

    arena, walker = v2020.build_dm_control_scene()
    physics = mjcf.Physics.from_mjcf_model(arena.mjcf_model)
    num_steps, dt = 20, v2020.CONTROL_TIMESTEP
    frames = []
    for step in range(num_steps):  # the rest pose walking slowly forward along +x
        qpos = v2020.rest_qpos()
        qpos[0] = 0.02 * step
        qvel = np.zeros(v2020.NV)
        qvel[0] = 0.02 / dt
        utils.set_walker(physics, walker, qpos, qvel)
        physics.forward()
        frames.append({k: np.ravel(v) for k, v in utils.get_features(physics, walker).items()})
    features = {k: np.stack([f[k] for f in frames]) for k in frames[0]}
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "doctor_clip.h5"
        with h5py.File(path, "w") as h5:
            dm_control_h5.write_clip_group(h5, "DOCTOR_REST", dt, features)
        trajectory = loader.HDF5TrajectoryLoader(str(path)).get_trajectory("DOCTOR_REST")
        env = dm_control_tracking_env(path, ["DOCTOR_REST"], min_steps=1)
        env.reset()
        timestep = env.step(np.zeros(v2020.NU))
    return (f"HDF5TrajectoryLoader read {trajectory.num_steps} steps; MultiClipMocapTracking "
            f"reset + step, reward {float(timestep.reward):.3f}")


def _gym_step(env_id: str) -> str:
    """Build ``env_id`` as mocapkit does (`offline.envs.make_env`), reset and step it."""
    env = make_env(env_id)
    try:
        observation, _ = env.reset(seed=0)
        env.action_space.seed(0)
        for _ in range(3):
            observation, *_ = env.step(env.action_space.sample())
        return f"constructed, reset and stepped; observation {observation['observation'].shape}"
    finally:
        env.close()


def check_dm_control() -> CheckResult:
    return _guarded("dm_control mocap loader + tracking", _dm_control_tracking)


def check_kitchen() -> CheckResult:
    return _guarded(KITCHEN_ENV, lambda: _gym_step(KITCHEN_ENV))


def check_antmaze() -> CheckResult:
    return _guarded(ANTMAZE_ENV, lambda: _gym_step(ANTMAZE_ENV))


def check_minari_datasets() -> CheckResult:
    root = os.environ.get("MINARI_DATASETS_PATH", str(Path.home() / ".minari" / "datasets"))
    try:
        import minari

        local = sorted(minari.list_local_datasets())
        found = ", ".join(local) if local else "none"
    except Exception as err:  # listing is informative only
        found = f"cannot list ({type(err).__name__}: {err})"
    set_by = "MINARI_DATASETS_PATH" if "MINARI_DATASETS_PATH" in os.environ else "default"
    return CheckResult("Minari datasets", True, f"{root} ({set_by}); local: {found}",
                       required=False)


def run_all() -> list[CheckResult]:
    """Every check, in display order."""
    results = check_imports()
    results.append(check_torch())
    if all(r.ok for r in results if r.required):
        results += [check_dm_control(), check_kitchen(), check_antmaze()]
    results.append(check_minari_datasets())
    return results
