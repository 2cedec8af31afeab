"""Shared CLI plumbing: exit codes, turning library errors into one-line messages, progress
bars and ``--stages`` lists."""

from __future__ import annotations

import contextlib
import functools
import inspect
import signal
import traceback
from typing import Callable, Iterator, TypeVar

import typer
from rich.console import Console
from rich.markup import escape

from mocapkit.errors import MocapkitError, UsageError
from mocapkit.interrupts import Interrupted, pending

EXIT_OK = 0
EXIT_REJECTED = 1  # the work ran, but some inputs were rejected or a check failed
EXIT_USAGE = 2  # bad flags, existing output, ...

console = Console()
err_console = Console(stderr=True)


def _no_type_for_flags() -> None:
    """Typer's rich help shows ``<bool>`` after every on/off flag, which takes no value: show no
    type for flags (the one change mocapkit makes to typer's rendering)."""
    from typer.core import TyperOption

    shown = TyperOption.display_type_rich
    if getattr(shown, "mocapkit", False):
        return

    def display_type_rich(self, ctx):
        return None if self.is_flag else shown(self, ctx)

    display_type_rich.mocapkit = True
    TyperOption.display_type_rich = display_type_rich


_no_type_for_flags()
debug = False
"""Whether the running command was given ``--debug`` (set by `command`)."""

F = TypeVar("F", bound=Callable)


def fail(message: str, code: int) -> "typer.Exit":
    """Print ``error: message`` on stderr (one line) and return the Exit to raise."""
    err_console.print(f"[bold red]error:[/] {escape(message)}", highlight=False, soft_wrap=True)
    return typer.Exit(code)


def _extra_option(name: str, flag: str, help: str) -> inspect.Parameter:
    return inspect.Parameter(name, inspect.Parameter.KEYWORD_ONLY, annotation=bool,
                             default=typer.Option(False, flag, help=help))


_DEBUG = _extra_option("debug_flag", "--debug", "Show the full traceback of an unexpected error.")
_WAIT = _extra_option("wait", "--wait", "If another process is writing the same output, wait "
                      "for it to finish instead of failing.")
_NO_VERIFY = _extra_option("no_verify", "--no-verify", "Skip the sha256 check of each shard "
                           "against its manifest when it is first opened.")


def command(*, writes: bool = False, reads: bool = False) -> Callable[[F], F]:
    """Decorator for every command: adds ``--debug`` (and ``--wait`` to commands that write,
    ``--no-verify`` to commands that read datasets) and turns errors into one line and an exit
    code: `UsageError` 2 (an output another process writes included), other `MocapkitError` 1,
    Ctrl-C / SIGTERM 130 / 143, anything else 1 as "an internal error (a bug)" with the
    traceback under ``--debug``."""

    def decorate(func: F) -> F:
        @functools.wraps(func)
        def wrapper(*args, debug_flag: bool = False, wait: bool = False,
                    no_verify: bool = False, **kwargs):
            global debug
            from mocapkit import outputs
            from mocapkit.shards import dataset

            saved = outputs.wait_for_locks, dataset.verify_shards, debug
            outputs.wait_for_locks, dataset.verify_shards, debug = wait, not no_verify, debug_flag
            try:
                result = func(*args, **kwargs)
                if pending() is not None:  # the work finished, but the user asked it to stop
                    raise Interrupted(pending())  # (unless it came as the output went in place)
                return result
            except (typer.Exit, typer.Abort, typer.TyperException):
                if pending() is not None:
                    raise _interrupted(128 + pending()) from None
                raise
            except KeyboardInterrupt as err:
                raise _interrupted(err.exit_code if isinstance(err, Interrupted) else 130
                                   ) from None
            except Exception as err:
                if pending() is not None:  # a library wrapped our Interrupted (mujoco does)
                    raise _interrupted(128 + pending()) from None
                if isinstance(err, UsageError):
                    raise fail(str(err), EXIT_USAGE) from None
                if isinstance(err, MocapkitError):
                    raise fail(str(err), EXIT_REJECTED) from None
                if debug_flag:
                    err_console.print(traceback.format_exc(), highlight=False, markup=False)
                raise fail(bug_message(err), EXIT_REJECTED) from None
            finally:
                outputs.wait_for_locks, dataset.verify_shards, debug = saved

        extra = [_DEBUG] + ([_WAIT] if writes else []) + ([_NO_VERIFY] if reads else [])
        signature = inspect.signature(func, eval_str=True)
        wrapper.__signature__ = signature.replace(
            parameters=[*signature.parameters.values(), *extra])
        wrapper.__annotations__ = {**func.__annotations__,
                                   **{p.name: "bool" for p in extra}}
        return wrapper  # type: ignore[return-value]

    return decorate


def _interrupted(code: int) -> typer.Exit:
    err_console.print(f"interrupted ({signal.Signals(code - 128).name}); outputs left as they "
                      "were", highlight=False)
    return typer.Exit(code)


def bug_message(err: BaseException) -> str:
    """The one line for an unexpected exception."""
    return (f"internal error (a bug in mocapkit; please report it): {type(err).__name__}: "
            f"{err} (rerun with --debug for the traceback)")


@contextlib.contextmanager
def progress_bar(label: str, unit: str = "items") -> Iterator[Callable[[int, int], None]]:
    """A `mocapkit.progress.Progress` (a bar on a terminal, a line every 30 s elsewhere);
    yields the ``progress(done, total)`` callback the library functions take."""
    from mocapkit.progress import Progress

    progress = Progress(label, unit=unit)
    try:
        yield lambda done, total: progress.update(done, total)
    finally:
        progress.close()


def parse_stages(stages: str | None) -> list[str] | None:
    """``--stages "a, b"`` -> ``["a", "b"]``; None (all stages) when not given."""
    return [name.strip() for name in stages.split(",") if name.strip()] if stages else None
