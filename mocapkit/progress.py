"""Progress of long work: a live bar on a terminal, a line every 30 s elsewhere.

When stderr is not a terminal (piped, CI, nohup) a rich bar prints nothing until the end, so
`Progress` prints one line per period instead: ``label: 1,200/5,000 steps (24 %), 5.1 steps/s,
ETA 0:12:25, loss 0.1234``. ``MOCAPKIT_PROGRESS_EVERY=SECONDS`` sets the period.
"""

from __future__ import annotations

import datetime
import os
import sys
import time

PERIOD_ENV = "MOCAPKIT_PROGRESS_EVERY"
DEFAULT_PERIOD_S = 30.0
BAR_REFRESH_S = 0.5
bars_allowed = True
"""False in worker processes that share a terminal: they print lines instead of bars."""


def line_period() -> float:
    """Seconds between progress lines off a terminal (`PERIOD_ENV`, default 30)."""
    try:
        return max(0.0, float(os.environ.get(PERIOD_ENV, DEFAULT_PERIOD_S)))
    except ValueError:
        return DEFAULT_PERIOD_S


class Progress:
    """``update(done, total, **figures)`` as work advances, `close` at the end. ``figures``
    (e.g. ``loss=0.12``; tensors are converted only when shown, so no device sync per step) are
    shown beside the rate; ``start`` is where a resumed job began."""

    def __init__(self, label: str, total: int | None = None, start: int = 0,
                 unit: str = "steps", enabled: bool = True, terminal: bool | None = None):
        self.label, self.total, self.unit = label, total, unit
        self.enabled = enabled
        self.terminal = (bars_allowed and sys.stderr.isatty()) if terminal is None else terminal
        self.start_done = self.done = start
        self.started = self.last_shown = time.perf_counter()
        self.figures: dict[str, object] = {}
        self._bar = None
        if enabled and self.terminal:
            from rich.console import Console
            from rich.progress import (
                BarColumn,
                MofNCompleteColumn,
                TextColumn,
                TimeElapsedColumn,
                TimeRemainingColumn,
            )
            from rich.progress import Progress as RichProgress

            self._bar = RichProgress(
                TextColumn(f"[bold]{label}"), BarColumn(), MofNCompleteColumn(),
                TextColumn("{task.fields[figures]}"), TimeElapsedColumn(), TimeRemainingColumn(),
                console=Console(stderr=True), transient=False)
            self._task = self._bar.add_task(label, total=total, completed=start, figures="")
            self._bar.start()

    def rate(self) -> float:
        """Units per second since the start."""
        return (self.done - self.start_done) / max(time.perf_counter() - self.started, 1e-9)

    def update(self, done: int, total: int | None = None, **figures: object) -> None:
        if not self.enabled:
            return
        self.done = done
        if total is not None:
            self.total = total
        self.figures.update(figures)
        now = time.perf_counter()
        if self._bar is not None:
            if now - self.last_shown >= BAR_REFRESH_S:
                self._bar.update(self._task, completed=done, total=self.total,
                                 figures=self._figures_text())
                self.last_shown = now
        elif now - self.last_shown >= line_period():
            print(self.line(), file=sys.stderr, flush=True)
            self.last_shown = now

    def line(self) -> str:
        """``label: done/total unit (pct), rate, ETA, figures``."""
        rate = self.rate()
        parts = [f"{self.label}: {self.done:,}" + (f"/{self.total:,}" if self.total else "")
                 + f" {self.unit}"]
        if self.total:
            parts[0] += f" ({100.0 * self.done / self.total:.0f} %)"
        parts.append(f"{rate:.3g} {self.unit}/s")
        if self.total and rate > 0:
            eta = datetime.timedelta(seconds=round((self.total - self.done) / rate))
            parts.append(f"ETA {eta}")
        text = self._figures_text()
        return ", ".join(parts + ([text] if text else []))

    def _figures_text(self) -> str:
        return ", ".join(f"{name} {float(value):.4g}" for name, value in self.figures.items())

    def close(self) -> None:
        """Show the final figures (the whole-run rate)."""
        if not self.enabled:
            return
        if self._bar is not None:
            self._bar.update(self._task, completed=self.done, total=self.total,
                             figures=f"{self.rate():.3g} {self.unit}/s " + self._figures_text())
            self._bar.stop()
            self._bar = None
        elif self.done > self.start_done and time.perf_counter() - self.started >= line_period():
            print(self.line(), file=sys.stderr, flush=True)
