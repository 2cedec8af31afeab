"""Evaluation of a high-level policy and what it writes: `evaluate` (the deterministic policy
over fixed-seed episodes), RUN/eval.csv (`EvalLog`) and RUN/curves.png (`write_curves`)."""

from __future__ import annotations

import csv
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch

from mocapkit.fileio import atomic_path
from mocapkit.highlevel.config import HighLevelTrainConfig
from mocapkit.highlevel.integrations import Plain
from mocapkit.highlevel.sac import SACLearner
from mocapkit.highlevel.tasks import ANTMAZE_GOAL as GOAL
from mocapkit.highlevel.tasks import ANTMAZE_XY as XY
from mocapkit.highlevel.tasks import VectorTask
from mocapkit.interrupts import raise_if_pending
from mocapkit.train.curves import Panel, plot_panels

EVAL_CSV = "eval.csv"
CURVES = "curves.png"


def evaluate(config: HighLevelTrainConfig, task: VectorTask, learner: SACLearner,
             integration: Callable[[int], Plain], device: torch.device,
             records: list[dict[str, Any]] | None = None) -> dict[str, float]:
    """``eval_episodes`` episodes with the deterministic policy in the lock-step environments
    of ``task`` (episode i resets with seed i, in waves of ``task.count``; ``integration(E)``
    acts without exploration, a fresh one per wave): ``success_rate``
    (AntMaze: episodes in which ``success`` was ever reported), ``return_mean``, Kitchen
    ``completed_subtasks_mean`` (at the episode's end), ``episodes``, ``length_mean``.
    ``records``, when given, receives one dict per episode (``episode``, ``return``,
    ``steps``, ``success`` / ``completed_subtasks``; AntMaze: ``xy`` (T + 1, 2) the ant's path
    and ``goal`` (2,))."""
    count, episodes = task.count, config.eval_episodes
    returns, lengths, successes, completed = [], [], [], []
    paths: dict[int, list[np.ndarray]] = {}
    generator = torch.Generator(device).manual_seed(0)  # temperature-0 options draw nothing
    for first in range(0, episodes, count):
        wave = np.arange(min(count, episodes - first))
        task.reset(wave, first + wave)
        acting = integration(count)
        active = np.zeros(count, bool)
        active[wave] = True
        total = np.zeros(count)
        steps = np.zeros(count, np.int64)
        success = np.zeros(count, bool)
        if records is not None and task.draws_paths:
            paths = {int(env): [task.stack[env, -1, XY].copy()] for env in wave}  # not a view
        while active.any():
            raise_if_pending()
            stacks = torch.as_tensor(task.stacks(), device=device)

            def propose(envs: np.ndarray, stacks: torch.Tensor = stacks) -> np.ndarray:
                return learner.act(stacks[envs], deterministic=True).cpu().numpy()

            acted = acting.act(propose, 0, np.random.default_rng(0), generator)
            result = task.step(acted.executed, active)
            total += np.where(active, result.reward, 0.0)
            steps += active
            success |= active & result.success
            for env in paths:
                if active[env]:
                    paths[env].append(result.observation[env, XY])
            ended = active & (result.terminated | result.truncated)
            for env in np.flatnonzero(ended):
                returns.append(total[env])
                lengths.append(steps[env])
                successes.append(success[env])
                completed.append(result.completed[env])
                if records is not None:
                    record = {"episode": int(first + env), "return": float(total[env]),
                              "steps": int(steps[env]),
                              **task.episode_record(success[env], result.completed[env],
                                                    int(env))}
                    if task.draws_paths:
                        record.update(xy=np.stack(paths[env]),
                                      goal=result.observation[env, GOAL].copy())
                    records.append(record)
            active &= ~ended
    return {"episodes": float(len(returns)), "return_mean": float(np.mean(returns)),
            "length_mean": float(np.mean(lengths)), **task.episode_figures(successes, completed)}


class EvalLog:
    """RUN/eval.csv: one row per evaluation; a resumed run first drops rows past its
    checkpoint."""

    COLUMNS = ("samples", "updates", "success_rate", "return_mean", "completed_subtasks_mean",
               "score_mean", "episodes", "length_mean")

    def __init__(self, path: Path, resume_samples: int):
        self.path = path
        self.rows: list[dict[str, Any]] = []
        if path.exists():
            with open(path, newline="") as handle:
                self.rows = [r for r in csv.DictReader(handle)
                             if int(float(r["samples"])) <= resume_samples]
        self._rewrite()

    def _rewrite(self) -> None:
        with atomic_path(self.path) as tmp, open(tmp, "w", newline="") as handle:
            writer = csv.DictWriter(handle, self.columns(), extrasaction="ignore")
            writer.writeheader()
            writer.writerows(self.rows)

    def columns(self) -> list[str]:
        present = {key for row in self.rows for key, value in row.items() if value != ""}
        return [c for c in self.COLUMNS if c in present or c in ("samples", "return_mean")]

    def add(self, row: dict[str, Any]) -> None:
        self.rows.append(row)
        self._rewrite()


def write_curves(path: Path, rows: list[dict[str, Any]], title: str) -> None:
    """Evaluation success rate (AntMaze) or completed subtasks (Kitchen) and return against
    samples, as a PNG (`train.curves.plot_panels`)."""
    samples = [float(r["samples"]) for r in rows]
    panels = [Panel(label, label, [("", samples, [float(r[name]) for r in rows], "o-")])
              for name, label in (("success_rate", "success rate"),
                                  ("completed_subtasks_mean", "completed subtasks"),
                              ("score_mean", "task score"),
                                  ("return_mean", "return"))
              if rows and str(rows[0].get(name, "")) != ""]
    plot_panels(panels, path, "samples", title)


# -- the training run ------------------------------------------------------------------------------
