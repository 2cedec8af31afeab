"""Worker processes, started and stopped one way.

Every worker is spawned, never forked: a fork copies the parent's threads' locks (the
interrupt watchdog's among them) in whatever state they are in. A spawned process starts from
module defaults, so the command's process-wide settings (`--wait`, `--no-verify`: module
attributes that their modules declare with `hand_over`) go with it explicitly. A worker gets
SIGTERM when its parent dies, however it dies (Linux), and is stopped within a deadline
(`stop`).

Two signal modes (``signals``):
- ``"parent"``: the worker ignores SIGINT (the terminal sends Ctrl-C to the whole process
  group; the parent handles it and stops its workers) and dies on SIGTERM;
- ``"command"``: SIGINT and SIGTERM act as in a command (`interrupts.install`), so that a
  worker running a whole stage unwinds its own outputs and exits 130 / 143.

`Worker` runs one function and sends the exception that ended it back whole (or its message,
where it does not pickle); `pool` is a ``multiprocessing`` pool of ``"parent"`` workers for
map-style work.
"""

from __future__ import annotations

import importlib
import multiprocessing
import multiprocessing.connection
import multiprocessing.pool
import os
import signal
import sys
import time
from collections.abc import Callable, Iterable, Sequence
from typing import Any

from mocapkit.errors import MocapkitError

_HANDED_OVER: list[tuple[str, str]] = []


def hand_over(module: str, attribute: str) -> None:
    """Declare ``module.attribute`` a process-wide setting that workers get from the parent
    (a module calls this for its own settings when it is imported)."""
    if (module, attribute) not in _HANDED_OVER:
        _HANDED_OVER.append((module, attribute))


def settings() -> dict[str, Any]:
    """The current value of every `hand_over` setting, ``"module:attribute" -> value``."""
    return {f"{module}:{attribute}": getattr(sys.modules[module], attribute)
            for module, attribute in _HANDED_OVER}


def apply_settings(values: dict[str, Any]) -> None:
    """Set the `settings` of another process in this one (importing their modules)."""
    for key, value in values.items():
        module, attribute = key.split(":")
        setattr(importlib.import_module(module), attribute, value)


def _prepare(parent_pid: int, values: dict[str, Any], signals: str) -> bool:
    """A worker's start-up; False when the parent has already died."""
    apply_settings(values)
    if signals == "command":
        from mocapkit import interrupts, progress

        interrupts.install()
        progress.bars_allowed = False  # bars from several processes would garble a terminal
    else:
        signal.signal(signal.SIGINT, signal.SIG_IGN)
    if sys.platform.startswith("linux"):
        import ctypes

        pr_set_pdeathsig = 1
        ctypes.CDLL(None, use_errno=True).prctl(pr_set_pdeathsig, signal.SIGTERM)
    return os.getppid() == parent_pid  # else the parent died before that took effect


def _run(target: Callable, args: tuple, parent_pid: int, values: dict[str, Any], signals: str,
         send) -> None:
    if not _prepare(parent_pid, values, signals):
        return
    from mocapkit import interrupts

    try:
        target(*args)
    except interrupts.Interrupted as stop:
        sys.exit(stop.exit_code)
    except BaseException as error:  # sent back whole where it pickles, else as its message
        try:
            send.send(error)
        except Exception:
            send.send(MocapkitError(f"{type(error).__name__}: {error}"))
        sys.exit(1)


class Worker:
    """``target(*args)`` in a spawned process named ``name`` (``target`` and ``args`` must
    pickle; ``target`` lives at a module's top level)."""

    def __init__(self, target: Callable, args: tuple = (), name: str = "worker",
                 signals: str = "parent"):
        if signals not in ("parent", "command"):
            raise ValueError(f"signals must be 'parent' or 'command', not {signals!r}")
        context = multiprocessing.get_context("spawn")
        self._receive, send = context.Pipe(duplex=False)
        self.name = name
        self.process = context.Process(target=_run, name=name, daemon=True,
                                       args=(target, args, os.getpid(), settings(), signals,
                                             send))
        self.process.start()
        send.close()

    @property
    def sentinel(self) -> int:
        return self.process.sentinel

    def is_alive(self) -> bool:
        return self.process.is_alive()

    def error(self) -> BaseException | None:
        """Once the worker has ended: the exception it sent, a `MocapkitError` for a non-zero
        exit without one, or None."""
        try:
            error = self._receive.recv() if self._receive.poll() else None
        except EOFError:  # it sent nothing
            error = None
        except Exception as failure:  # it did not unpickle
            error = MocapkitError(f"{self.name} failed: {failure}")
        if error is None and self.process.exitcode not in (0, None):
            error = MocapkitError(f"{self.name} ended with exit code {self.process.exitcode}")
        return error


def wait_any(workers: Iterable[Worker]) -> None:
    """Block until at least one of ``workers`` has ended."""
    multiprocessing.connection.wait([worker.sentinel for worker in workers])


def stop(processes: Sequence[multiprocessing.process.BaseProcess], grace_s: float,
         terminate_first: bool = True) -> None:
    """End ``processes`` within about ``grace_s`` seconds: SIGTERM at once
    (``terminate_first``; else they are waited for, having been told to stop some other way),
    then SIGKILL for any still running at the deadline."""
    if terminate_first:
        for process in processes:
            process.terminate()
    deadline = time.monotonic() + grace_s
    for process in processes:
        process.join(max(0.0, deadline - time.monotonic()))
        if process.is_alive():
            process.kill()
            process.join()


def pool(workers: int, initializer: Callable | None = None,
         initargs: tuple = ()) -> multiprocessing.pool.Pool:
    """A pool of ``workers`` spawned ``"parent"``-mode processes with this process's
    settings, each then running ``initializer(*initargs)``; ``terminate()`` it on the way
    out."""
    return multiprocessing.get_context("spawn").Pool(
        workers, initializer=_prepare_pool_worker,
        initargs=(os.getpid(), settings(), initializer, initargs))


def _prepare_pool_worker(parent_pid: int, values: dict[str, Any], initializer: Callable | None,
                         initargs: tuple) -> None:
    if not _prepare(parent_pid, values, "parent"):
        os._exit(0)
    if initializer is not None:
        initializer(*initargs)
