"""Planning episodes on the goal tasks (`envs.goal_tasks`; `mocapkit plan`): a `LatentPlanner`
steers either the low level in physics or a kinematic follower, the decoded plan itself.
Falling does not end an episode (the paper's "C" variants)."""

from __future__ import annotations

import time
from dataclasses import dataclass

import mujoco
import numpy as np
import torch

from mocapkit.envs.goal_tasks import GoalTask, draw_goals
from mocapkit.envs.humanoid_task import HumanoidTaskEnv, standing_qpos
from mocapkit.kinematics import v2020
from mocapkit.planning.planner import LatentPlanner, Plan


@dataclass
class EpisodeResult:
    """One planning episode: the lower neck's XY (T + 1, 2) and the executed qpos (T + 1, 63)
    at every step, the goals in the order drawn (G, 2), the step at which each goal reached was
    reached, and the first re-plan (its candidates and choice) for the pictures."""

    neck_xy: np.ndarray
    qpos: np.ndarray
    goals: np.ndarray
    reached_at: list[int]
    first_plan: Plan
    seconds: float = 0.0  # wall time the episode took

    def steps_to_first_goal(self) -> int | None:
        return self.reached_at[0] if self.reached_at else None


class _NeckOfPose:
    """The lower neck's world position of V2020 poses (forward kinematics, no physics)."""

    def __init__(self):
        self.model, _ = v2020.shared_model()
        self.data = mujoco.MjData(self.model)
        self.body = self.model.body(v2020.WALKER_PREFIX + "lowerneck").id

    def __call__(self, qpos: np.ndarray) -> np.ndarray:
        self.data.qpos[:] = qpos
        mujoco.mj_kinematics(self.model, self.data)
        return self.data.xpos[self.body].copy()


def run_episode(planner: LatentPlanner, task: GoalTask, steps: int, seed: int,
                lowlevel=None) -> EpisodeResult:
    """One episode of ``steps`` control steps from a standing start (goals and start noise
    from ``seed``). With ``lowlevel`` (a `LowLevelPolicy`) the humanoid is simulated and the
    low level tracks the plans; without, the humanoid follows the decoded plans exactly."""
    tick = time.perf_counter()
    rng = np.random.default_rng(seed)
    planner.reseed(seed)
    config = planner.config
    if lowlevel is not None:
        latent_offset = lowlevel.config.latent_offset
        config.check_executable(latent_offset)
        env = HumanoidTaskEnv(1, seed=seed)
        env.reset()
        qpos, neck = env.qpos[0].copy(), env.lower_neck[0].copy()
    else:
        config.check_executable(0)
        neck_of = _NeckOfPose()
        qpos = standing_qpos()
        neck = neck_of(qpos)
    goals = [draw_goals(task, rng, 1)[0]]
    history, necks, reached_at = [qpos], [neck[:2]], []
    plan = first_plan = None
    since = config.replan_every  # steps since the last re-plan: plan at the first step
    for step in range(steps):
        if since >= config.replan_every:
            plan = planner.plan(np.stack(history[-config.history:]), goals[-1], now=step)
            first_plan, since = first_plan or plan, 0
        if lowlevel is not None:
            offset = env.xy_offset_to(plan.xy_for(since)[None])
            latent = torch.as_tensor(plan.latent_for(since, latent_offset))[None]
            action = lowlevel.act(env.lowlevel_observations(offset), latent)
            env.advance(action.cpu().numpy())
            qpos, neck = env.qpos[0].copy(), env.lower_neck[0].copy()
        else:
            qpos = plan.qpos_for(since + 1).copy()
            neck = neck_of(qpos)
        since += 1
        history.append(qpos)
        necks.append(neck[:2])
        if np.linalg.norm(neck[:2] - goals[-1]) < task.tolerance:
            reached_at.append(step + 1)
            if task.ends_at_goal:
                break
            goals.append(draw_goals(task, rng, 1)[0])
            since = config.replan_every  # re-plan toward the new goal
    return EpisodeResult(np.stack(necks), np.stack(history), np.stack(goals), reached_at,
                         first_plan, time.perf_counter() - tick)

