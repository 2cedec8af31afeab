"""Ctrl-C and SIGTERM that stop a command within 2 s, whatever it is doing.

`install()` (the CLI entry point calls it) turns SIGINT and SIGTERM into `Interrupted`, raised
in the main thread at the next bytecode; context managers unwind (staging folders deleted, locks
released) and the CLI exits 130 / 143. An exception raised where Python can only report it (a
``__del__`` or weakref callback: "Exception ignored in ...", which `install` silences for
`Interrupted`) or that a library wraps in its own exception (mujoco) would be lost, so the
signal is also remembered: long loops and the last step before an output is swapped in call
`raise_if_pending`, the CLI checks `pending` when a command ends, and a watchdog thread, woken
by the signal through a wakeup fd even while the main thread runs C code, ends the process after
`GRACE_SECONDS`. Both ways out (that forced exit and `exit_process`) run the exit hooks first
(`add_exit_hook`: `outputs` deletes this process's staging folders and releases its locks).
`exit_process` keeps late signals from killing the process in the interpreter's teardown.
A forked child leaves signals to its parent (mocapkit's own workers are spawned, not forked:
`mocapkit.workers`).
"""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import sys
import threading
import time
from typing import Callable, Iterator

GRACE_SECONDS = 1.5
"""Seconds between a signal and a forced exit when the command has not stopped by itself."""
SIGNALS = (signal.SIGINT, signal.SIGTERM)


class Interrupted(KeyboardInterrupt):
    """The command was interrupted by ``signum``; the process exits with 128 + signum."""

    def __init__(self, signum: int):
        super().__init__(signal.Signals(signum).name)
        self.signum = signum

    @property
    def exit_code(self) -> int:
        return 128 + self.signum


_pending: int | None = None
_pending_at: float | None = None  # time.monotonic() of the first signal
_final_at: float | None = None  # when the command's last output started going in place
_deferring = False
_wakeup: socket.socket | None = None


def _handler(signum: int, frame) -> None:
    global _pending, _pending_at
    if _pending_at is None:
        _pending_at = time.monotonic()
    _pending = signum
    if not _deferring:
        raise Interrupted(signum)


def raise_if_pending() -> None:
    """Raise `Interrupted` again if a signal arrived (its first raise may have been lost);
    otherwise work goes on, and a signal interrupts it at once again (after `finishing`)."""
    global _deferring
    if _pending is not None:
        raise Interrupted(_pending)
    _deferring = False


def pending() -> int | None:
    """The signal received, if any, unless it came too late to stop anything (`finishing`)."""
    if _pending is None or _final_at is None or _pending_at is None:
        return _pending
    return None if _pending_at >= _final_at else _pending


@contextlib.contextmanager
def finishing() -> Iterator[None]:
    """Put an output in place: raise if a signal is pending, else run the block to its end
    and count every signal from its start as too late to stop the command, which ends with
    its own exit code: the output is complete. From the block on a signal is only recorded,
    until work goes on (the next `raise_if_pending`, which every loop calls, raises it; the
    watchdog still ends a command that does not stop). `outputs.install_staged_dir` renames a
    finished output into place inside it."""
    global _deferring, _final_at
    raise_if_pending()
    _deferring = True
    _final_at = time.monotonic()
    try:
        yield
    except BaseException:
        _deferring = False
        raise


def _watchdog(reader: socket.socket) -> None:
    while True:  # the C-level handler writes the number of every signal Python handles
        data = reader.recv(1)
        if not data:
            return
        signum = data[0]
        if signum in SIGNALS:
            break
    threading.Event().wait(GRACE_SECONDS)
    run_exit_hooks()
    print(f"interrupted ({signal.Signals(signum).name})", file=sys.stderr, flush=True)
    os._exit(128 + signum)


_exit_hooks: list[Callable[[], None]] = []


def add_exit_hook(hook: Callable[[], None]) -> None:
    """Call ``hook`` when the process ends through `exit_process` or the watchdog's forced
    exit (`outputs` registers its cleanup: staging folders a signal left behind, however early
    it came, are deleted)."""
    if hook not in _exit_hooks:
        _exit_hooks.append(hook)


def run_exit_hooks() -> None:
    for hook in _exit_hooks:
        hook()


def install() -> None:
    """Handle SIGINT and SIGTERM as described in the module docstring (main thread only;
    idempotent)."""
    global _wakeup
    if _wakeup is not None or threading.current_thread() is not threading.main_thread():
        return
    reader, writer = socket.socketpair()
    writer.setblocking(False)
    signal.set_wakeup_fd(writer.fileno(), warn_on_full_buffer=False)
    _wakeup = writer
    threading.Thread(target=_watchdog, args=(reader,), name="mocapkit-interrupt-watchdog",
                     daemon=True).start()
    for signum in SIGNALS:
        signal.signal(signum, _handler)
    default_hook = sys.unraisablehook

    def unraisable(report) -> None:
        if not isinstance(report.exc_value, Interrupted):  # remembered in `_pending` anyway
            default_hook(report)

    sys.unraisablehook = unraisable


def exit_process(code: int) -> None:
    """End the process with ``code``, or 128 + signum if a signal arrived: signals are only
    recorded from here on, exit handlers run, then the interpreter's teardown is skipped (it
    restores the default handlers, under which a late signal would kill the process)."""
    import atexit

    def record(signum: int, frame) -> None:
        global _pending, _pending_at
        if _pending_at is None:
            _pending_at = time.monotonic()
        _pending = signum

    for signum in SIGNALS:
        signal.signal(signum, record)
    atexit._run_exitfuncs()
    run_exit_hooks()
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):
            pass
    signum = pending()
    os._exit(128 + signum if signum is not None else code)


def _reset_in_child() -> None:
    """After fork: the parent handles signals and ends its workers (SIGINT ignored, SIGTERM
    default, no wakeup fd)."""
    global _wakeup, _pending, _pending_at, _final_at, _deferring
    if _wakeup is None:
        return
    signal.set_wakeup_fd(-1)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    _wakeup, _pending, _pending_at, _final_at, _deferring = None, None, None, None, False


os.register_at_fork(after_in_child=_reset_in_child)
