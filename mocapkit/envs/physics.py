"""N V2020 humanoids simulated side by side with plain `mujoco` (one MjData each, one shared
MjModel, or one model each where a task's geometry differs between humanoids), stepped and read
out exactly as dm_control's composer environment does.

Stepping follows dm_control's ``legacy_step``: each physics substep is ``mj_step2`` then
``mj_step1``, so after a control step every position/velocity quantity (xpos, sensors such as
the gyro) belongs to the new state; see `HumanoidBatch.step` for the acceleration sensors.
Resets run ``mj_resetData``, set qpos and qvel, then ``mj_forward`` with actuation disabled
(dm_control's ``reset_context``). Trajectories are bit-identical to dm_control's.

Stepping is a serial loop over the MjData instances: a thread pool over them and
`mujoco.rollout` (restarted from copied states every control step) were no faster on a 2-core
machine (`benchmarks/tracking_env.py` times this loop), so there is no threading; scale out
with processes.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, fields

import mujoco
import numpy as np

from mocapkit.envs.mjdata_batch import get_states, reset_datas, set_states
from mocapkit.kinematics import v2020

TOUCH_THRESHOLD = 1e-3
"""dm_control's touch observable: 1.0 where the sensor reads more than this (N)."""
TORQUE_SCALE = 60.0
"""V2020 ``sensors_torque`` observable: tanh(2 * torque / 60)."""


def joint_targets_to_controls(joints: np.ndarray, index: v2020.ModelIndex) -> np.ndarray:
    """Controls (..., 56) in actuator order that make the position actuators aim at hinge
    angles ``joints`` (..., 56) in `v2020.JOINT_NAMES` order (rad); dm_control's
    ``cmu_pose_to_actuation``. Targets outside the joint ranges map outside [-1, 1]."""
    low, high = index.joint_range[index.actuator_joint].T
    return (2.0 * joints[..., index.actuator_joint] - (high + low)) / (high - low)


@dataclass(frozen=True)
class SensorSlices:
    """Where each V2020 sensor group lies in ``sensordata`` (37 values)."""

    velocimeter: slice
    gyro: slice
    accelerometer: slice
    touch: slice
    torque: slice
    end_effectors: slice

    @staticmethod
    def of(model: mujoco.MjModel) -> "SensorSlices":
        groups: dict[str, list[int]] = {}
        kinds = {mujoco.mjtSensor.mjSENS_VELOCIMETER: "velocimeter",
                 mujoco.mjtSensor.mjSENS_GYRO: "gyro",
                 mujoco.mjtSensor.mjSENS_ACCELEROMETER: "accelerometer",
                 mujoco.mjtSensor.mjSENS_TOUCH: "touch",
                 mujoco.mjtSensor.mjSENS_TORQUE: "torque",
                 mujoco.mjtSensor.mjSENS_FRAMEPOS: "end_effectors"}
        for sensor in range(model.nsensor):
            kind = kinds[mujoco.mjtSensor(model.sensor_type[sensor])]
            start = int(model.sensor_adr[sensor])
            groups.setdefault(kind, []).extend(range(start, start + int(model.sensor_dim[sensor])))
        slices = {}
        for kind, addresses in groups.items():
            if addresses != list(range(addresses[0], addresses[-1] + 1)):
                raise ValueError(f"V2020 {kind} sensors are not contiguous")
            slices[kind] = slice(addresses[0], addresses[-1] + 1)
        return SensorSlices(**slices)


@dataclass(frozen=True)
class PhysicsState:
    """Batch arrays of N humanoids' simulation state (float64).

    qpos (N, 63), qvel (N, 62), act (N, 56) actuator activations, xpos (N, nbody, 3) m world,
    xquat (N, nbody, 4) wxyz world, root_xmat (N, 3, 3) (columns = root body axes in world),
    center_of_mass (N, 3) m world (walker subtree), sensordata (N, 37).
    """

    qpos: np.ndarray
    qvel: np.ndarray
    act: np.ndarray
    xpos: np.ndarray
    xquat: np.ndarray
    root_xmat: np.ndarray
    center_of_mass: np.ndarray
    sensordata: np.ndarray

    @staticmethod
    def zeros(model: mujoco.MjModel, num_envs: int) -> "PhysicsState":
        return PhysicsState(
            qpos=np.zeros((num_envs, model.nq)), qvel=np.zeros((num_envs, model.nv)),
            act=np.zeros((num_envs, model.na)), xpos=np.zeros((num_envs, model.nbody, 3)),
            xquat=np.zeros((num_envs, model.nbody, 4)), root_xmat=np.zeros((num_envs, 3, 3)),
            center_of_mass=np.zeros((num_envs, 3)),
            sensordata=np.zeros((num_envs, model.nsensordata)))

    @property
    def num_envs(self) -> int:
        return len(self.qpos)

    def take(self, rows: np.ndarray) -> "PhysicsState":
        """The state of humanoids ``rows`` (K,) only (copies)."""
        return PhysicsState(**{f.name: getattr(self, f.name)[rows] for f in fields(self)})


class ContactWatch:
    """Which of the geoms ``second`` (K,) touched any of the geoms ``first`` during a control
    step, looked for after every physics substep (as bipedal-skills' tasks do): set it as
    `HumanoidBatch.watch`, read `HumanoidBatch.touched` (N, K) bool after each step. A contact
    counts once MuJoCo lists it, force or not (geoms with a large ``gap`` are detected without
    pushing)."""

    def __init__(self, model: mujoco.MjModel, first: Sequence[int], second: Sequence[int]):
        self.first = np.zeros(model.ngeom, dtype=bool)
        self.first[list(first)] = True
        self.second = np.full(model.ngeom, -1, dtype=np.int64)  # geom id -> its index in second
        self.second[list(second)] = np.arange(len(second))
        self.size = len(second)

    def record(self, data: mujoco.MjData, touched: np.ndarray) -> None:
        """Mark in ``touched`` (K,) the ``second`` geoms in contact with a ``first`` one now."""
        if data.ncon == 0:
            return
        geoms = data.contact.geom
        for this, other in ((geoms[:, 0], geoms[:, 1]), (geoms[:, 1], geoms[:, 0])):
            index = self.second[other]
            touched[index[self.first[this] & (index >= 0)]] = True


class HumanoidBatch:
    """N V2020 humanoids on a floor (a `vector.PhysicsBatch`); ``state`` (`PhysicsState`) is
    refreshed by every `place`, `step` and `set_state`.

    ``models`` (N models of one layout, e.g. `task_scene` models whose boxes each humanoid has
    in its own place) replaces the one shared floor model; ``model`` is then the first, for
    the layout (`index`, `sensors`)."""

    def __init__(self, num_envs: int, physics_timestep: float = v2020.PHYSICS_TIMESTEP,
                 models: Sequence[mujoco.MjModel] | None = None, substeps: int | None = None):
        if models is None:
            models = (v2020.load_model(physics_timestep),) * num_envs
        if len(models) != num_envs:
            raise ValueError(f"{len(models)} models for {num_envs} humanoids")
        self.models = tuple(models)
        self.model = self.models[0]
        self._distinct_models = tuple({id(m): m for m in self.models}.values())
        self.watch: ContactWatch | None = None
        self.touched = np.zeros((num_envs, 0), dtype=bool)
        self.index = v2020.ModelIndex.of(self.model)
        self.sensors = SensorSlices.of(self.model)
        self.datas = tuple(mujoco.MjData(model) for model in self.models)
        self.num_envs = num_envs
        self._walker_frame = int(self.model.body_parentid[self.index.root_body])
        self.state = PhysicsState.zeros(self.model, num_envs)
        self._warnings = np.zeros(num_envs, dtype=np.int64)
        self.substeps = substeps or max(1, int(round(v2020.CONTROL_TIMESTEP
                                                     / self.model.opt.timestep)))

    def place(self, env_ids: np.ndarray, qpos: np.ndarray, qvel: np.ndarray) -> None:
        """Reset humanoids ``env_ids`` (K,) to qpos (K, 63) / qvel (K, 62), then `read` them."""
        flags = self.model.opt.disableflags
        for model in self._distinct_models:
            model.opt.disableflags = flags | mujoco.mjtDisableBit.mjDSBL_ACTUATION
        try:
            reset_datas(self.models, self.datas, env_ids, qpos, qvel, self._warnings)
        finally:
            for model in self._distinct_models:
                model.opt.disableflags = flags
        self.read(env_ids)

    def step(self, controls: np.ndarray, substeps: int | None = None,
             acceleration_at_new_state: bool = True) -> np.ndarray:
        """Apply controls (N, 56) in [-1, 1] (actuator order) for ``substeps`` physics steps
        (default ``self.substeps``: a 0.03 s control step) on every humanoid, then `read`.
        Returns (N,) bool: MuJoCo raised a warning (divergence, e.g. a bad acceleration after
        which it resets the data itself).

        ``acceleration_at_new_state`` ends with ``mj_forward`` instead of the last
        ``mj_step1``, so the acceleration sensors (accelerometer, touch, torque) are those of
        the new state under the current controls, as dm_control reports them (its control
        write marks the physics dirty and its first read after the step runs ``mj_forward``);
        one extra constraint solve per control step (about +10 %). The trajectory is the same
        either way.

        With a `watch`, `touched` gets the step's contacts (`ContactWatch`)."""
        step1, step2, forward = mujoco.mj_step1, mujoco.mj_step2, mujoco.mj_forward
        substeps = substeps or self.substeps
        last = forward if acceleration_at_new_state else step1
        diverged = np.zeros(self.num_envs, dtype=bool)
        watch = self.watch
        if watch is not None:
            self.touched = np.zeros((self.num_envs, watch.size), dtype=bool)
        for env, (model, data) in enumerate(zip(self.models, self.datas)):
            data.ctrl[:] = controls[env]
            for _ in range(substeps - 1):
                step2(model, data)
                step1(model, data)  # collisions of the new state
                if watch is not None:
                    watch.record(data, self.touched[env])
            step2(model, data)
            last(model, data)
            if watch is not None:
                watch.record(data, self.touched[env])
            warnings = data.warning.number.sum()
            diverged[env] = warnings != self._warnings[env]  # MuJoCo's auto-reset lowers it
            self._warnings[env] = warnings
        self.read()
        return diverged

    def get_state(self) -> np.ndarray:
        """(N, S) float64: every humanoid's full integration state (``mj_getState`` with
        ``mjSTATE_INTEGRATION``: time, qpos, qvel, act, warm start, controls, applied forces),
        enough to continue the simulation bit for bit (`set_state`)."""
        return get_states(self.models, self.datas)

    def set_state(self, states: np.ndarray) -> None:
        """Restore `get_state`'s (N, S) states (then ``mj_forward`` and `read`); stepping on
        from here gives the trajectory the saved humanoids would have had."""
        set_states(self.models, self.datas, states, self._warnings, "humanoid")
        self.read()

    def read(self, env_ids: np.ndarray | None = None) -> None:
        """Copy the simulation state of humanoids ``env_ids`` (default all) into ``state``."""
        root, frame, state = self.index.root_body, self._walker_frame, self.state
        ids = range(self.num_envs) if env_ids is None else env_ids
        for env in ids:
            data = self.datas[env]
            state.qpos[env] = data.qpos
            state.qvel[env] = data.qvel
            state.act[env] = data.act
            state.xpos[env] = data.xpos
            state.xquat[env] = data.xquat
            state.root_xmat[env] = data.xmat[root].reshape(3, 3)
            state.center_of_mass[env] = data.subtree_com[frame]
            state.sensordata[env] = data.sensordata
