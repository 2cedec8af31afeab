"""Butterflies (the paper's humanoid transfer task; the facts of bisk 2.0's
``BiskButterflies``, our own code): N humanoids catch floating spheres with a net held in the
left hand.

- The net (bisk's, scaled 1.3): a 0.65 m handle (radius 0.013 m) fixed to the left hand, ending
  in a flat ellipsoid of radius 0.195 m (1 mm thick); 10 g each. The net touches the body too.
- `BUTTERFLIES` spheres (radius 0.1 m), drawn anew every episode uniformly in x, y in
  [-5.2, 5.2] m and z in [1.43, 2.73] m. They touch nothing but the net, and push nothing (a
  contact gap of 1 m: MuJoCo lists the contact, no force acts).
- Reward: +1 per sphere the net touches (looked for after every physics substep); that sphere
  then disappears (transparent, no more contacts). Each sphere is a static body of its own
  (`task_scene`). Falling does not end an episode (the paper's
  "C" variant; bisk's fall is reported in ``info``).
- Observation ``butterflies`` (N, 100): the untouched spheres seen from the head, in the head's
  frame, on a 10 x 10 grid of 18 deg latitude (from the head's +y axis) x 36 deg longitude
  (atan2(x, z)) bins; each bin holds exp(-distance) of the closest sphere in it, or 0.
"""

from __future__ import annotations

import numpy as np

from mocapkit.envs import task_scene
from mocapkit.envs.humanoid_task import HumanoidTaskEnv
from mocapkit.envs.physics import ContactWatch
from mocapkit.envs.vector import VectorStep
from mocapkit.kinematics import v2020

BUTTERFLIES = 10
RADIUS = 0.1  # m
AREA = 5.2  # m: x, y in [-AREA, AREA]
HEIGHT = (1.43, 2.73)  # m
NET_LENGTH = 0.65  # m: the handle
NET_RADIUS = 0.195  # m
HANDLE_RADIUS = 0.013  # m
NET_MASS = 0.01  # kg, handle and net each
GRID = 10
EPISODE_STEPS = 1000
NET_GEOM = v2020.WALKER_PREFIX + "net_geom"


def _scene(world, walker) -> None:
    hand = walker.find("body", "lhand")
    hand_geom = hand.find("geom", "lhand")
    net = hand.add("body", name="net", pos=hand_geom.pos + np.array([0, 0, -hand_geom.size[0] / 2]),
                   xyaxes=[0, -1, 0, 0, 0, 1])
    net.add("geom", name="net_handle_geom", type="capsule",
            fromto=[0, 0, 0, 0, 0, NET_LENGTH], size=[HANDLE_RADIUS], mass=NET_MASS,
            dclass=hand_geom.dclass)
    net.add("geom", name="net_geom", type="ellipsoid", pos=[0, 0, NET_LENGTH + NET_RADIUS],
            size=[NET_RADIUS, NET_RADIUS, 1e-3], xyaxes=[1, 0, 0, 0, 0, 1], mass=NET_MASS,
            dclass=hand_geom.dclass, contype=3, conaffinity=1, rgba=[0.9, 0.9, 0.9, 0.6])
    for k in range(BUTTERFLIES):
        world.worldbody.add("body", name=f"butterfly-{k}", pos=[k, 0, 2]).add(
            "geom", name=f"butterfly-{k}", type="sphere", size=[RADIUS], contype=0,
            conaffinity=2, gap=1.0, rgba=[1.0, 0.1 * k, 1.0 - 0.1 * k, 1.0])


def view_grid(relative: np.ndarray, visible: np.ndarray) -> np.ndarray:
    """(N, GRID * GRID) float32: the grid observation of spheres at ``relative`` (N, K, 3)
    (head frame, m), ``visible`` (N, K) bool; row-major (latitude bin, longitude bin)."""
    distance = np.linalg.norm(relative, axis=-1)
    unit = relative / np.maximum(distance, 1e-9)[..., None]
    latitude = np.degrees(np.arccos(np.clip(unit[..., 1], -1.0, 1.0)))
    longitude = np.degrees(np.arctan2(unit[..., 0], unit[..., 2]))
    row = np.minimum((latitude / 18.0).astype(np.int64), GRID - 1)
    column = np.minimum(((longitude + 180.0) / 36.0).astype(np.int64), GRID - 1)
    envs = np.broadcast_to(np.arange(len(relative))[:, None], row.shape)
    grid = np.zeros((len(relative), GRID * GRID))
    np.maximum.at(grid, (envs[visible], (row * GRID + column)[visible]),
                  np.exp(-distance)[visible])
    return grid.astype(np.float32)


class ButterfliesEnv(HumanoidTaskEnv):
    """Butterflies on N humanoids (module docstring); ``step`` takes the low level's (N, 56)
    actions and returns (observations, reward, terminated, truncated, info) like
    `goal_tasks.GoalTaskEnv`; info has ``caught`` (N,) spheres caught so far and ``fallen``."""

    task_observation = "butterflies"
    state_fields = HumanoidTaskEnv.state_fields + ("positions", "caught")

    def __init__(self, num_envs: int, seed: int = 0, episode_steps: int = EPISODE_STEPS,
                 start_noise: bool = True):
        model = task_scene.compile_scene(_scene)
        super().__init__(num_envs, seed, start_noise, task_scene.copies(model, num_envs))
        self.episode_steps = episode_steps
        self._spheres = task_scene.geom_ids(model, [f"butterfly-{k}" for k in range(BUTTERFLIES)])
        net = task_scene.geom_ids(model, [NET_GEOM])
        self.physics.watch = ContactWatch(model, net, self._spheres)
        self._head = model.body(v2020.WALKER_PREFIX + "head").id
        self.positions = np.zeros((num_envs, BUTTERFLIES, 3))
        self.caught = np.zeros((num_envs, BUTTERFLIES), dtype=bool)

    def reset(self, env_ids: np.ndarray | None = None) -> dict[str, np.ndarray]:
        ids = self._ids(env_ids)
        low = np.array([-AREA, -AREA, HEIGHT[0]])
        high = np.array([AREA, AREA, HEIGHT[1]])
        for env in ids:
            self.positions[env] = self._rng.uniform(low, high, size=(BUTTERFLIES, 3))
            self._show(env, np.ones(BUTTERFLIES, dtype=bool))
        self.start(ids)
        self.caught[ids] = False
        return self.observe()

    @property
    def score(self) -> np.ndarray:
        return self.caught.sum(axis=1)

    def goal_points(self, env_id: int) -> np.ndarray:
        return self.positions[env_id, ~self.caught[env_id], :2].copy()

    def _show(self, env: int, shown: np.ndarray) -> None:
        """Place humanoid ``env``'s spheres; those not ``shown`` (K,) are hidden and untouchable."""
        model = self.physics.models[env]
        model.body_pos[model.geom_bodyid[self._spheres]] = self.positions[env]
        model.geom_conaffinity[self._spheres] = np.where(shown, 2, 0)
        model.geom_rgba[self._spheres, 3] = np.where(shown, 1.0, 0.0)

    def _restore_scene(self, state: dict) -> None:
        for env in range(self.num_envs):
            self._show(env, ~self.caught[env])

    def observe(self) -> dict[str, np.ndarray]:
        out = self.lowlevel_observations(np.zeros((self.num_envs, 2)))
        state = self.physics.state
        head = state.xpos[:, self._head]
        head_xmat = np.stack([data.xmat[self._head].reshape(3, 3) for data in self.physics.datas])
        relative = np.einsum("nki,nij->nkj", self.positions - head[:, None], head_xmat)
        out[self.task_observation] = view_grid(relative, ~self.caught)
        return out

    def step(self, actions: np.ndarray) -> VectorStep:
        diverged = self.advance(actions)
        new = self.physics.touched & ~self.caught
        reward = new.sum(axis=1).astype(np.float64)
        self.caught |= new
        for env in np.flatnonzero(new.any(axis=1)):
            self._show(env, ~self.caught[env])
        terminated = diverged
        truncated = (self.episode_step >= self.episode_steps) & ~terminated
        info = {"caught": self.caught.sum(axis=1), "fallen": self.fallen, "diverged": diverged}
        return VectorStep(self.observe(), reward, terminated, truncated, info)
