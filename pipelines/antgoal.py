"""`train antgoal` as a stage: its settings in environment samples turned into whole PPO
iterations of loop steps (`antgoal_config`), the exact command recorded with the run
(`command_line`), and the training itself (`train_antgoal_stage`)."""

from __future__ import annotations

import shlex
from pathlib import Path
from typing import Any

from mocapkit.rl.antgoal import AntGoalData, AntGoalTrainConfig, train_antgoal
from mocapkit.runs import load_run
from mocapkit.train.config import replace_config
from mocapkit.train.distributed import DistContext
from mocapkit.train.run_dir import RunDir

DEFAULT_SAMPLES = 30_000_000
DEFAULT_EVAL_EVERY = 1_000_000  # environment samples
DEFAULT_CHECKPOINT_EVERY = 250_000  # environment samples


def antgoal_config(run: str | Path, resumed: bool, *, samples: int | None = None,
                   eval_every: int | None = None, checkpoint_every: int | None = None,
                   ppo: dict[str, Any] | None = None, task: dict[str, Any] | None = None,
                   init_from: str | Path | None = None, **settings: Any) -> AntGoalTrainConfig:
    """The config of a `train antgoal` run: a new run's defaults or a resumed run's own
    settings, then the ones given (None: keep). ``samples``, ``eval_every`` and
    ``checkpoint_every`` are environment samples, turned into loop steps of whole PPO
    iterations (``samples`` rounded up, the others to the nearest)."""
    base = RunDir(run).read_config(AntGoalTrainConfig) if resumed else AntGoalTrainConfig()
    ppo_config = replace_config(base.ppo, **(ppo or {}))
    per = ppo_config.steps_per_iteration
    per_iteration = (settings.get("batch_size") or base.batch_size) * ppo_config.unroll

    def whole(value: int | None, default: int) -> int | None:
        value = value if value is not None else (None if resumed else default)
        return None if value is None else max(1, round(value / per_iteration)) * per

    total = samples if samples is not None else (None if resumed else DEFAULT_SAMPLES)
    return replace_config(
        base, ppo=ppo_config, task=replace_config(base.task, **(task or {})),
        steps=None if total is None else -(-int(total) // per_iteration) * per,
        eval_every=whole(eval_every, DEFAULT_EVAL_EVERY),
        checkpoint_every=whole(checkpoint_every, DEFAULT_CHECKPOINT_EVERY),
        log_every=None if resumed else 5 * per,
        init_from=str(Path(init_from).resolve()) if init_from is not None else None,
        **settings)


def command_line(given: dict[str, Any]) -> str:
    """``mocapkit train antgoal`` with the flags given (flag -> value; None: not given)."""
    return shlex.join(["mocapkit", "train", "antgoal"] + [
        str(part) for flag, value in given.items() if value is not None
        for part in (flag, f"{value:g}" if isinstance(value, float) else value)])


def train_antgoal_stage(config: AntGoalTrainConfig, run: str | Path, resume: bool,
                        command: str, ctx: DistContext | None = None) -> dict[str, Any]:
    """Train (or continue) the run ``run``; a warm-started run's provenance names its start
    (also when it is resumed). Returns the metrics."""
    start = (load_run(config.init_from, expect="antgoal", flag="--init-from ")
             if config.init_from else None)
    return train_antgoal(config, run, resume=resume,
                         data=AntGoalData(init_from=start, command=command), ctx=ctx)
