"""How many torch threads a command uses: the thread rule.

OpenMP threads spin while they wait for each other. Alone on a machine that is the fastest
setting, but beside another busy process a 2-thread torch job crawls (one of its threads is
descheduled and the other spins; `benchmarks/under_load.py` measures it), while 1 thread keeps
its speed. So, unless ``--threads N`` (or ``MOCAPKIT_THREADS``) fixes the count:

* small work (single samples, small batches: acting, BC and SAC updates) uses 1 thread, where
  more threads do not pay for their synchronisation;
* large work (VAE and prior batches, whole-clip encoding) starts with as many threads as there
  are idle CPUs in the process's affinity mask (at least 1, at most torch's default), measured
  over a fraction of a second when training starts;
* a `ThreadGovernor` in the training loop re-measures every few seconds and drops to 1 thread
  as soon as other processes keep a CPU busy (it never goes back up within a run).

The count chosen is recorded (config.json's ``threads_chosen``, log.csv's ``threads`` column).
Thread counts can change the last bits of some reductions (the prior's attention), so runs are
bit-identical for the same count: fix it with ``--threads`` when that matters.

The OpenMP wait policy must be set before torch is imported, which the CLI entry point and
tests/conftest.py do (`configure_openmp`).
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass

THREADS_ENV = "MOCAPKIT_THREADS"
SAMPLE_SECONDS = 0.3
"""How long `busy_other_cpus` watches the CPUs."""
BUSY_THRESHOLD = 0.5
"""CPUs kept busy by other processes (CPU-seconds per second) above which work gets 1 thread."""
CHECK_EVERY_SECONDS = 5.0


def configure_openmp() -> None:
    """Call before torch is imported. Leaves OpenMP's default wait policy (spinning: fastest
    alone; `ThreadGovernor` handles contention) unless the user set one, and makes idle
    OpenMP threads stop spinning sooner than libgomp's default (GOMP_SPINCOUNT 300,000), which
    bounds the cost of the seconds before the governor reacts."""
    if "OMP_WAIT_POLICY" not in os.environ:
        os.environ.setdefault("GOMP_SPINCOUNT", "30000")


def _cpu_times(cpus: set[int]) -> float | None:
    """Busy seconds of ``cpus`` since boot (/proc/stat: user, nice, system, irq, softirq,
    steal), None where /proc/stat is unreadable."""
    try:
        lines = open("/proc/stat").read().splitlines()
    except OSError:
        return None
    ticks = os.sysconf("SC_CLK_TCK")
    busy = 0
    for line in lines:
        fields = line.split()
        if not fields[0].startswith("cpu") or fields[0] == "cpu":
            continue
        if int(fields[0][3:]) in cpus:
            user, nice, system, _, _, irq, softirq, steal = (int(v) for v in fields[1:9])
            busy += user + nice + system + irq + softirq + steal
    return busy / ticks


def available_cpus() -> set[int]:
    """The CPUs this process may run on."""
    try:
        return set(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return set(range(os.cpu_count() or 1))


class LoadMeter:
    """CPU-seconds per second that *other* processes used on this process's CPUs since the
    previous `measure` (total busy time minus this process's own CPU time)."""

    def __init__(self) -> None:
        self.cpus = available_cpus()
        self._last = self._snapshot()

    def _snapshot(self) -> tuple[float, float | None, float]:
        return time.monotonic(), _cpu_times(self.cpus), time.process_time()

    def measure(self) -> float | None:
        now, busy, own = self._snapshot()
        then, busy_before, own_before = self._last
        self._last = (now, busy, own)
        if busy is None or busy_before is None or now - then <= 0:
            return None
        return max(0.0, (busy - busy_before) - (own - own_before)) / (now - then)


def busy_other_cpus(seconds: float = SAMPLE_SECONDS) -> float | None:
    """Other processes' CPU use over ``seconds`` (CPUs kept busy; None where unknown)."""
    meter = LoadMeter()
    time.sleep(seconds)
    return meter.measure()


@dataclass(frozen=True)
class ThreadChoice:
    threads: int
    reason: str


def choose_threads(requested: int = 0, large_work: bool = True) -> ThreadChoice:
    """The thread rule (module docstring): ``requested`` > 0 (``--threads``), else
    ``$MOCAPKIT_THREADS``, else 1 for small work, else the idle CPUs."""
    import torch

    if requested > 0:
        return ThreadChoice(requested, "--threads")
    if os.environ.get(THREADS_ENV, "").isdigit() and int(os.environ[THREADS_ENV]) > 0:
        return ThreadChoice(int(os.environ[THREADS_ENV]), THREADS_ENV)
    if not large_work:
        return ThreadChoice(1, "small work")
    cpus = len(available_cpus())
    busy = busy_other_cpus()
    if busy is None:
        return ThreadChoice(min(cpus, torch.get_num_threads()), "CPU load unknown")
    idle = int(cpus - busy + 0.5)
    threads = max(1, min(idle, cpus, _default_threads()))
    return ThreadChoice(threads, f"{busy:.1f} of {cpus} CPUs busy with other work")


def _default_threads() -> int:
    import torch

    return max(1, torch.get_num_threads())


def apply(choice: ThreadChoice) -> None:
    import torch

    torch.set_num_threads(choice.threads)


class ThreadGovernor:
    """Drops torch to 1 thread when other processes keep a CPU busy (checked every
    `CHECK_EVERY_SECONDS`); `tick` is called once per training step and is cheap otherwise."""

    def __init__(self, choice: ThreadChoice):
        self.threads = choice.threads
        self.fixed = choice.reason in ("--threads", THREADS_ENV) or choice.threads == 1
        self._meter = None if self.fixed else LoadMeter()
        self._next = time.monotonic() + CHECK_EVERY_SECONDS

    def tick(self) -> int:
        """The current thread count (after a check, when one is due)."""
        if self.fixed or time.monotonic() < self._next:
            return self.threads
        self._next = time.monotonic() + CHECK_EVERY_SECONDS
        busy = self._meter.measure()
        if busy is not None and busy > BUSY_THRESHOLD:
            import torch

            self.threads = 1
            self.fixed = True
            torch.set_num_threads(1)
        return self.threads
