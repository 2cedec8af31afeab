"""Task scenes: the V2020 walker with a task's own geometry (boxes, spheres, a net), compiled
once with dm_control's MJCF and copied per humanoid, so that each humanoid can have its boxes or
spheres in its own place (`HumanoidBatch(models=...)`).

Each box or sphere is the one geom of a static body of its own, moved by its ``body_pos``:
MuJoCo's midphase prunes a body's geoms with a bounding-volume tree built at compile time, so
geoms moved inside one body (the world) would lose their contacts. A resized geom gets its
bounding sphere and box (``geom_rbound``, ``geom_aabb``) updated with it (`set_boxes_along_x`).
A hundred boxes that can collide double the cost of a physics step, so only those within
`REACH` of the humanoid along x do (`collide_near`); no body part is further from the root, and
no humanoid moves that far in a control step, so no contact is lost.

Example::

    model = compile_scene(lambda world, walker: add_box(world, "step-0", (0.5, 10.4, 0.13),
                                                        (3.5, 0.0, 0.13)))
    models = copies(model, 16)
"""

from __future__ import annotations

import copy
from collections.abc import Callable, Sequence

import mujoco
import numpy as np

from mocapkit.envs.humanoid_task import HumanoidTaskEnv
from mocapkit.kinematics import v2020

REACH = 4.0
"""m: boxes further than this from the root along x do not collide (`collide_near`)."""
FLOOR_GEOM = "groundplane"
"""The name of the floor geom of dm_control's ``Floor`` arena."""


def compile_scene(edit: Callable[[object, object], None],
                  physics_timestep: float = v2020.PHYSICS_TIMESTEP) -> mujoco.MjModel:
    """The V2020 walker on dm_control's floor, after ``edit(arena_mjcf, walker_mjcf)`` added
    the task's elements (dm_control ``mjcf.RootElement``s; the walker's names get the
    ``walker/`` prefix once compiled)."""
    arena, walker = v2020.build_dm_control_scene()
    edit(arena.mjcf_model, walker.mjcf_model)
    model = mujoco.MjModel.from_xml_string(arena.mjcf_model.to_xml_string(),
                                           arena.mjcf_model.get_assets())
    model.opt.timestep = physics_timestep
    return model


def add_box(root, name: str, half_size: Sequence[float], pos: Sequence[float],
            rgba: Sequence[float] = (0.7, 0.75, 0.8, 1.0), **attributes) -> None:
    """A static box geom ``name`` (half sizes, m) in a body of its own centred at ``pos`` (m)."""
    root.worldbody.add("body", name=name, pos=list(pos)).add(
        "geom", name=name, type="box", size=list(half_size), rgba=list(rgba), **attributes)


def copies(model: mujoco.MjModel, count: int) -> list[mujoco.MjModel]:
    """``count`` independent copies of ``model`` (geometry changed in one stays there)."""
    return [copy.copy(model) for _ in range(count)]


def geom_ids(model: mujoco.MjModel, names: Sequence[str]) -> np.ndarray:
    """(K,) ids of the geoms ``names``, in that order."""
    ids = np.array([mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, n) for n in names])
    missing = [n for n, i in zip(names, ids) if i < 0]
    if missing:
        raise KeyError(f"no geoms {missing} in the scene")
    return ids


def walker_geoms(model: mujoco.MjModel) -> np.ndarray:
    """(K,) ids of the walker's geoms (names under ``walker/``)."""
    return np.array([g for g in range(model.ngeom)
                     if (model.geom(g).name or "").startswith(v2020.WALKER_PREFIX)])


def height_under(x: np.ndarray, starts: np.ndarray, ends: np.ndarray, tops: np.ndarray,
                 default: float = 0.0) -> np.ndarray:
    """(N,) m: the highest top of the boxes under each x (N,), the boxes (N, K) spanning
    [starts, ends) along x (infinite in y) with tops ``tops`` (K,) or (N, K); ``default``
    where no box is under it."""
    under = (starts <= x[:, None]) & (x[:, None] < ends)
    return np.where(under, np.broadcast_to(tops, starts.shape), default).max(
        axis=1, initial=default)


def set_boxes_along_x(model: mujoco.MjModel, geoms: np.ndarray, starts: np.ndarray,
                      ends: np.ndarray) -> None:
    """Place `add_box` geoms ``geoms`` (K,) of ``model`` to span [starts, ends) (K,) m along x."""
    model.body_pos[model.geom_bodyid[geoms], 0] = 0.5 * (starts + ends)
    model.geom_size[geoms, 0] = 0.5 * (ends - starts)
    model.geom_rbound[geoms] = np.linalg.norm(model.geom_size[geoms], axis=1)
    model.geom_aabb[geoms, 3:] = model.geom_size[geoms]


def collide_near(model: mujoco.MjModel, geoms: np.ndarray, starts: np.ndarray,
                 ends: np.ndarray, root_x: float) -> None:
    """Let the boxes ``geoms`` (K,) spanning [starts, ends) (K,) collide only within `REACH` of
    ``root_x`` (m): contype and conaffinity 1 there, 0 elsewhere."""
    near = ((ends > root_x - REACH) & (starts < root_x + REACH)).astype(model.geom_contype.dtype)
    model.geom_contype[geoms] = near
    model.geom_conaffinity[geoms] = near


class BoxTerrainEnv(HumanoidTaskEnv):
    """A task whose terrain is box geoms ``box_geoms`` (K,) of ``model`` laid out along x anew
    for every humanoid and episode (`set_boxes`; Gaps, Stairs): each humanoid simulates its own
    copy of ``model``, and only the boxes near a humanoid collide (`collide_near`, updated
    before every step and placement). ``box_starts`` / ``box_ends`` (N, K) m hold the layout."""

    state_fields = HumanoidTaskEnv.state_fields + ("box_starts", "box_ends")

    def __init__(self, num_envs: int, seed: int, start_noise: bool, model: mujoco.MjModel,
                 box_geoms: np.ndarray):
        super().__init__(num_envs, seed, start_noise, copies(model, num_envs))
        self.box_geoms = np.asarray(box_geoms)
        self.box_starts = np.zeros((num_envs, len(self.box_geoms)))
        self.box_ends = np.zeros_like(self.box_starts)

    def set_boxes(self, env_id: int, starts: np.ndarray, ends: np.ndarray) -> None:
        """Lay humanoid ``env_id``'s boxes out to span [starts, ends) (K,) m along x."""
        self.box_starts[env_id], self.box_ends[env_id] = starts, ends
        set_boxes_along_x(self.physics.models[env_id], self.box_geoms, starts, ends)

    def _collide_near(self, env_ids, root_x: np.ndarray) -> None:
        for env, x in zip(env_ids, root_x):
            collide_near(self.physics.models[env], self.box_geoms, self.box_starts[env],
                         self.box_ends[env], x)

    def place(self, env_ids: np.ndarray, qpos: np.ndarray, qvel: np.ndarray) -> None:
        self._collide_near(env_ids, qpos[:, 0])
        super().place(env_ids, qpos, qvel)

    def advance(self, actions: np.ndarray) -> np.ndarray:
        self._collide_near(range(self.num_envs), self.qpos[:, 0])
        return super().advance(actions)

    def _scene_state(self) -> dict:
        return {"box_collide": np.stack([model.geom_contype[self.box_geoms]
                                         for model in self.physics.models])}

    def _restore_scene(self, state: dict) -> None:
        for env, model in enumerate(self.physics.models):
            set_boxes_along_x(model, self.box_geoms, self.box_starts[env], self.box_ends[env])
            model.geom_contype[self.box_geoms] = state["box_collide"][env]
            model.geom_conaffinity[self.box_geoms] = state["box_collide"][env]
