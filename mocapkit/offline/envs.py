"""The two offline-RL environment families and how mocapkit builds them.

``antmaze``: gymnasium-robotics AntMaze v4 in the D4RL settings (``continuing_task=True,
reset_target=False``: reaching the goal neither ends the episode nor moves the goal).
``kitchen``: ``FrankaKitchen-v1`` with D4RL's "mixed" tasks (microwave, kettle, bottom burner,
light switch). Both run on the pinned mujoco 3.3.7.
"""

from __future__ import annotations

import contextlib
import io
import warnings
from typing import Any

from mocapkit.errors import UsageError

FAMILIES = ("antmaze", "kitchen")
KITCHEN_ENV = "FrankaKitchen-v1"
KITCHEN_TASKS = ("microwave", "kettle", "bottom burner", "light switch")
"""D4RL's "mixed" Kitchen tasks."""
ANTMAZE_ENV = "AntMaze_Medium_Diverse_GR-v4"
"""The AntMaze environment of D4RL's antmaze-medium-diverse data."""


def import_gymnasium_robotics():
    """`gymnasium` with gymnasium-robotics' environments registered (quietly: its import prints
    a notice about Adroit on stderr)."""
    import gymnasium as gym

    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
        import gymnasium_robotics
    gym.register_envs(gymnasium_robotics)
    return gym


def env_family(env_id: str) -> str:
    """``"antmaze"`` for ``AntMaze_*`` ids, ``"kitchen"`` for ``FrankaKitchen-*`` ids."""
    if env_id.startswith("AntMaze_"):
        return "antmaze"
    if env_id.startswith("FrankaKitchen"):
        return "kitchen"
    raise UsageError(f"unsupported environment {env_id!r}: use an AntMaze_* id (e.g. "
                     f"{ANTMAZE_ENV}) or FrankaKitchen-v1")


def env_kwargs(env_id: str) -> dict[str, Any]:
    """The D4RL construction arguments of an environment id's family."""
    if env_family(env_id) == "antmaze":
        return {"continuing_task": True, "reset_target": False}
    return {"tasks_to_complete": list(KITCHEN_TASKS)}


def make_env(env_id: str, **overrides: Any):
    """``gym.make(env_id)`` with the family's D4RL arguments (``overrides`` replace them)."""
    return _gym_make(env_id, **{**env_kwargs(env_id), **overrides})


def make_env_from_spec(spec):
    """Rebuild an environment from a gymnasium ``EnvSpec`` (e.g. a Minari dataset's)."""
    return _gym_make(spec)


def _gym_make(env, **kwargs: Any):
    """``gym.make`` with gymnasium-robotics registered and Gymnasium's "AntMaze v4 is out of
    date" notice silenced (the D4RL datasets are v4's)."""
    gym = import_gymnasium_robotics()
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*is out of date", category=DeprecationWarning)
        return gym.make(env, **kwargs)


def env_dt(env) -> float | None:
    """Seconds per environment step: the MuJoCo env's ``dt`` (frame skip x timestep), found on
    the unwrapped env or the MuJoCo env it wraps (AntMaze's ``ant_env``, Kitchen's
    ``robot_env``); None when there is none."""
    import gymnasium as gym

    unwrapped = env.unwrapped
    candidates = [unwrapped] + [value for value in vars(unwrapped).values()
                                if isinstance(value, gym.Env)]
    for candidate in candidates:
        dt = getattr(candidate, "dt", None)
        if dt is not None:
            return float(dt)
    return None
