"""One writer per output, and outputs that are never half-written nor lost.

Every command that writes takes `output_lock(OUT)` first: a lock file ``.<name>.lock`` beside
OUT, held with ``flock`` (the kernel drops it when the process dies, however it dies) and
naming its owner: host, PID and start time. A second writer exits
with "OUT is being written by PID on HOST since TIME" (`OutputLocked`, exit 2) or, with
``wait``, queues. A lock left by a process that is gone is taken over with a one-line notice.
Under torchrun only rank 0 locks. `check_not_being_written(PATH)` refuses an input that a live
writer holds.

Directory outputs are built in a hidden staging folder ``.<name>.<random>.tmp`` beside OUT
(`make_staging_dir`), which carries an owner file, and swapped in by `install_staged_dir`:
the old OUT is first renamed aside to ``.<name>.old-<pid>``, the staging folder renamed to OUT,
and only then the old one deleted. `recover_output` (run by `output_lock` once it holds the
lock) repairs whatever a kill at any point left: a missing OUT with a set-aside old one is
restored, every other leftover of OUT (staging folders, set-aside folders, temporary files) is
deleted, each with one line on stderr. So after the next run OUT is the old or the new output,
never nothing and never a mix.
"""

from __future__ import annotations

import contextlib
import datetime as _datetime
import errno
import fcntl
import functools
import inspect
import json
import os
import shutil
import socket
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Callable, Iterator, TypeVar

from mocapkit.errors import UsageError
from mocapkit.fileio import create_temporary
from mocapkit.interrupts import add_exit_hook, finishing
from mocapkit.workers import hand_over

F = TypeVar("F", bound=Callable)

OWNER_FILE = ".mocapkit-owner.json"
"""Owner of a staging or set-aside folder (removed before a staging folder becomes OUT)."""
WAIT_POLL_SECONDS = 0.2

wait_for_locks = False
"""Default of `output_lock`'s ``wait`` (the CLI's ``--wait`` sets it for the process; workers
get it from their parent)."""
hand_over(__name__, "wait_for_locks")


class OutputLocked(UsageError):
    """An output (or an input) is being written by another live process (exit code 2)."""


def notice(message: str) -> None:
    """One line on stderr (what recovery and lock take-overs report)."""
    print(message, file=sys.stderr, flush=True)


# -- who writes ---------------------------------------------------------------------------------
@dataclass(frozen=True)
class Owner:
    """The process writing an output."""

    host: str
    pid: int
    started: str  # ISO 8601 UTC, seconds

    @staticmethod
    def current() -> "Owner":
        now = _datetime.datetime.now(_datetime.timezone.utc).replace(microsecond=0)
        return Owner(socket.gethostname(), os.getpid(), now.isoformat().replace("+00:00", "Z"))

    def describe(self) -> str:
        return f"{self.pid} on {self.host} since {self.started}"

    def to_json(self) -> str:
        return json.dumps(asdict(self), sort_keys=True) + "\n"

    @staticmethod
    def parse(text: str) -> "Owner | None":
        try:
            data = json.loads(text)
            return Owner(str(data["host"]), int(data["pid"]), str(data["started"]))
        except (ValueError, KeyError, TypeError):
            return None


def _read_owner(path: Path) -> Owner | None:
    try:
        return Owner.parse(path.read_text())
    except OSError:
        return None


# -- what this process holds (released at exit, also on a forced exit) --------------------------
_held_locks: dict[Path, tuple[int, int]] = {}  # resolved output -> (fd, depth)
_staging: set[Path] = set()


def cleanup_for_exit() -> None:
    """Delete this process's staging folders and release its locks: what a forced exit (after
    a swallowed interrupt) does instead of unwinding."""
    for staging in list(_staging):
        shutil.rmtree(staging, ignore_errors=True)
    _staging.clear()
    for output, (fd, _) in list(_held_locks.items()):
        with contextlib.suppress(OSError):
            lock_path(output).unlink()
        with contextlib.suppress(OSError):
            os.close(fd)
    _held_locks.clear()


def _forget_in_child() -> None:
    """After fork: a child neither holds its parent's locks nor owns its staging folders."""
    for fd, _ in _held_locks.values():
        with contextlib.suppress(OSError):
            os.close(fd)
    _held_locks.clear()
    _staging.clear()


os.register_at_fork(after_in_child=_forget_in_child)
add_exit_hook(cleanup_for_exit)  # a staging folder a signal left registered never survives


# -- the lock -----------------------------------------------------------------------------------
def lock_path(output: str | Path) -> Path:
    """``.<name>.lock`` beside ``output``."""
    output = Path(output)
    return output.parent / f".{output.name}.lock"


def _is_rank_zero() -> bool:
    return int(os.environ.get("RANK", "0")) == 0


@contextlib.contextmanager
def output_lock(output: str | Path, wait: bool | None = None) -> Iterator[Path]:
    """Hold the lock of ``output`` for the block (re-entrant within a process), then run
    `recover_output`. ``wait`` (default `wait_for_locks`): queue behind a live writer instead of
    raising `OutputLocked`. Yields the lock file's path; a no-op on torchrun ranks other than
    0."""
    output = Path(output).absolute()
    key = Path(os.path.realpath(output))
    if not _is_rank_zero():
        yield lock_path(output)
        return
    if key in _held_locks:
        fd, depth = _held_locks[key]
        _held_locks[key] = (fd, depth + 1)
        try:
            yield lock_path(output)
        finally:
            if key in _held_locks:  # (the outermost holder may have released it already)
                fd, depth = _held_locks[key]
                _held_locks[key] = (fd, depth - 1)
        return
    fd = _acquire(output, wait_for_locks if wait is None else wait)
    _held_locks[key] = (fd, 1)
    try:
        recover_output(output)
        pause_for_tests("locked")
        yield lock_path(output)
    finally:
        _held_locks.pop(key, None)
        with contextlib.suppress(OSError):
            if os.fstat(fd).st_ino == lock_path(output).stat().st_ino:
                lock_path(output).unlink()
        os.close(fd)


def _acquire(output: Path, wait: bool) -> int:
    """Open and flock ``output``'s lock file (retrying when the file was replaced meanwhile),
    write this process as its owner and return the descriptor."""
    path = lock_path(output)
    path.parent.mkdir(parents=True, exist_ok=True)
    told_waiting = False
    while True:
        fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as err:
            os.close(fd)
            if err.errno not in (errno.EAGAIN, errno.EACCES):
                raise
            owner = _read_owner(path)
            who = owner.describe() if owner else "another process"
            if not wait:
                raise OutputLocked(f"{output} is being written by {who} (pass --wait to queue "
                                   "behind it)") from None
            if not told_waiting:
                notice(f"waiting: {output} is being written by {who}")
                told_waiting = True
            time.sleep(WAIT_POLL_SECONDS)
            continue
        try:
            same_file = os.fstat(fd).st_ino == path.stat().st_ino
        except FileNotFoundError:
            same_file = False
        if not same_file:  # the holder removed the file as we took it: take the new one
            os.close(fd)
            continue
        previous = Owner.parse(os.pread(fd, 4096, 0).decode(errors="replace"))
        if previous is not None:
            notice(f"taking over the lock of {output} from {previous.describe()}, which is "
                   "gone")
        data = Owner.current().to_json().encode()
        os.ftruncate(fd, 0)
        os.pwrite(fd, data, 0)
        return fd


def writes(argument: str) -> Callable[[F], F]:
    """Decorator: the function holds `output_lock` on its output while it runs; ``argument``
    names the parameter holding the output path, or an attribute of one (``"config.out"``)."""
    name, _, attribute = argument.partition(".")

    def decorate(func: F) -> F:
        signature = inspect.signature(func)

        @functools.wraps(func)
        def wrapper(*args, **kwargs):
            bound = signature.bind(*args, **kwargs)
            bound.apply_defaults()
            output = bound.arguments[name]
            if attribute:
                output = getattr(output, attribute)
            with output_lock(output):
                return func(*args, **kwargs)
        return wrapper  # type: ignore[return-value]
    return decorate


def held_by_this_process(path: str | Path) -> bool:
    return Path(os.path.realpath(Path(path).absolute())) in _held_locks


def check_not_being_written(path: str | Path) -> None:
    """`OutputLocked` when a live process other than this one holds ``path``'s lock (an input
    still being written: a run still training, a dataset still being converted)."""
    path = Path(path).absolute()
    lock = lock_path(path)
    if held_by_this_process(path) or not lock.exists():
        return
    try:
        fd = os.open(lock, os.O_RDONLY | os.O_CLOEXEC)
    except FileNotFoundError:
        return
    try:
        fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
    except OSError as err:
        if err.errno not in (errno.EAGAIN, errno.EACCES):
            raise
        owner = _read_owner(lock)
        raise OutputLocked(f"{path} is being written by "
                           f"{owner.describe() if owner else 'another process'}; wait until "
                           "it finishes") from None
    finally:
        os.close(fd)


# -- staging, replacing, recovering -------------------------------------------------------------
def _write_owner(folder: Path) -> None:
    (folder / OWNER_FILE).write_text(Owner.current().to_json())


def make_staging_dir(output: str | Path) -> Path:
    """A hidden sibling folder ``.<name>.<random>.tmp`` of ``output`` to build it in, with the
    permissions a plain ``mkdir`` gives and an owner file; deleted by `cleanup_for_exit`."""
    output = Path(output)
    output.parent.mkdir(parents=True, exist_ok=True)
    staging = create_temporary(output, directory=True, registry=_staging)  # registered first
    _write_owner(staging)
    return staging


def discard_staging(staging: Path) -> None:
    """Delete a staging folder (after a failure)."""
    shutil.rmtree(staging, ignore_errors=True)
    _staging.discard(staging)


def pause_for_tests(point: str) -> None:
    """Tests kill a process at a chosen point: with MOCAPKIT_TEST_PAUSE=point, write the file
    MOCAPKIT_TEST_PAUSE_FILE and sleep until killed."""
    if os.environ.get("MOCAPKIT_TEST_PAUSE") == point:
        Path(os.environ["MOCAPKIT_TEST_PAUSE_FILE"]).write_text(str(os.getpid()))
        time.sleep(3600)


def install_staged_dir(staging: Path, output: str | Path) -> None:
    """Move a complete staging folder to ``output``: the old output is renamed aside first
    (``.<name>.old-<pid>``, with an owner file), deleted only once the new one is in place."""
    output = Path(output)
    # an interrupt that was swallowed must not let a replacement through (finishing raises);
    # one that comes while the output goes in place is too late to stop it: it completes
    with finishing():
        (staging / OWNER_FILE).unlink(missing_ok=True)
        old = None
        if output.exists() or output.is_symlink():
            old = output.with_name(f".{output.name}.old-{os.getpid()}")
            if old.exists():
                shutil.rmtree(old)
            os.replace(output, old)
            pause_for_tests("between-renames")
            if old.is_dir():
                _write_owner(old)
        os.replace(staging, output)
        _staging.discard(staging)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True) if old.is_dir() else old.unlink()


def leftovers(output: str | Path) -> tuple[list[Path], list[Path]]:
    """(set-aside old outputs ``.<name>.old-*``, other leftovers ``.<name>.*.tmp``) beside
    ``output``."""
    output = Path(output)
    if not output.parent.is_dir():
        return [], []
    set_aside = sorted(output.parent.glob(f".{output.name}.old-*"))
    temporary = sorted(output.parent.glob(f".{output.name}.*.tmp"))
    return set_aside, temporary


def recover_output(output: str | Path, report: Callable[[str], None] = notice) -> None:
    """Repair what an interrupted writer of ``output`` left (call holding its lock): restore a
    set-aside old output when ``output`` is missing, delete the other leftovers beside it and
    the temporary files (``.*.tmp``) inside it; one line each on ``report``."""
    output = Path(output)
    set_aside, temporary = leftovers(output)
    if set_aside and not output.exists():
        newest = max(set_aside, key=lambda p: p.stat().st_mtime)
        os.replace(newest, output)
        if output.is_dir():
            (output / OWNER_FILE).unlink(missing_ok=True)
        set_aside.remove(newest)
        report(f"restored {output} from an interrupted replacement ({newest.name})")
    stale = [p for p in set_aside + temporary if p not in _staging]
    if output.is_dir():
        stale += [p for p in output.rglob(".*.tmp") if not _inside_live_output(p, output)]
    if stale:
        size = sum(_size(p) for p in stale)
        for path in stale:
            shutil.rmtree(path, ignore_errors=True) if path.is_dir() else path.unlink(
                missing_ok=True)
        report(f"removed {len(stale)} leftover(s) of an interrupted run of {output} "
               f"({size / 1e6:.1f} MB)")


def _inside_live_output(path: Path, root: Path) -> bool:
    """Whether a folder between ``root`` and ``path`` (or ``path`` itself) is an output that
    another live process holds (its leftovers are its own business)."""
    for folder in [path, *path.parents]:
        if folder == root:
            return False
        for output in (folder, _output_of_leftover(folder)):
            try:
                if output is not None:
                    check_not_being_written(output)
            except OutputLocked:
                return True
    return False


def _output_of_leftover(path: Path) -> Path | None:
    """The output a staging (``.<name>.<random>.tmp``) or set-aside (``.<name>.old-<pid>``)
    path belongs to, None for other paths."""
    name = path.name
    if not name.startswith("."):
        return None
    if ".old-" in name:
        return path.with_name(name[1:].rsplit(".old-", 1)[0])
    if name.endswith(".tmp") and name.count(".") >= 3:
        return path.with_name(name[1:-4].rsplit(".", 1)[0])
    return None


def _size(path: Path) -> int:
    if path.is_dir():
        return sum(p.stat().st_size for p in path.rglob("*") if p.is_file())
    return path.stat().st_size if path.exists() else 0
