"""The one way worker processes start and stop (`mocapkit.workers`): settings handed over,
errors sent back whole, signals, parent death and deadlines (issue 24)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from mocapkit import workers
from mocapkit.errors import UsageError

REPO = Path(__file__).resolve().parents[1]


def _report_settings(path: str) -> None:
    from mocapkit import outputs
    from mocapkit.shards import dataset

    Path(path).write_text(json.dumps([outputs.wait_for_locks, dataset.verify_shards]))


def _fail(message: str) -> None:
    raise UsageError(message)


class _Unpicklable(Exception):
    def __reduce__(self):
        raise TypeError("no pickling")


def _fail_unpicklable() -> None:
    raise _Unpicklable("a lambda-carrying error")


def _sleep(seconds: float) -> None:
    time.sleep(seconds)


def _ready_then_sleep(path: str, seconds: float) -> None:
    """Mark ``path`` once the worker runs its target (its set-up done), then sleep."""
    Path(path).write_text("ready")
    time.sleep(seconds)


def _wait_until_ready(path: Path, timeout_s: float = 60.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not path.exists():
        assert time.monotonic() < deadline, "the worker never started its target"
        time.sleep(0.05)


def test_workers_get_the_commands_wait_and_no_verify(tmp_path, monkeypatch):
    """`--wait` and `--no-verify` are module settings the CLI sets; a spawned process starts
    from their defaults, so `Worker` and `pool` hand them over."""
    import multiprocessing

    from mocapkit import outputs
    from mocapkit.shards import dataset

    monkeypatch.setattr(outputs, "wait_for_locks", True)
    monkeypatch.setattr(dataset, "verify_shards", False)
    plain = multiprocessing.get_context("spawn").Process(
        target=_report_settings, args=(str(tmp_path / "plain.json"),))
    plain.start()
    plain.join(60)
    worker = workers.Worker(_report_settings, (str(tmp_path / "worker.json"),))
    worker.process.join(60)
    assert worker.error() is None
    processes = workers.pool(1)
    try:
        processes.apply(_report_settings, (str(tmp_path / "pool.json"),))
    finally:
        processes.terminate()
        processes.join()
    seen = {name: json.loads((tmp_path / f"{name}.json").read_text())
            for name in ("plain", "worker", "pool")}
    assert seen == {"plain": [False, True], "worker": [True, False], "pool": [True, False]}


def test_a_workers_error_comes_back_whole_or_as_its_message():
    failing = workers.Worker(_fail, ("clips.h5: not a dataset",), name="the failing worker")
    failing.process.join(60)
    error = failing.error()
    assert isinstance(error, UsageError) and str(error) == "clips.h5: not a dataset"
    odd = workers.Worker(_fail_unpicklable, name="the odd worker")
    odd.process.join(60)
    assert "_Unpicklable: a lambda-carrying error" in str(odd.error())
    fine = workers.Worker(_sleep, (0.0,))
    fine.process.join(60)
    assert fine.error() is None and fine.process.exitcode == 0


def test_parent_workers_ignore_ctrl_c_and_stop_within_the_deadline(tmp_path):
    ready = tmp_path / "ready"
    worker = workers.Worker(_ready_then_sleep, (str(ready), 60.0), signals="parent")
    _wait_until_ready(ready)
    os.kill(worker.process.pid, signal.SIGINT)
    time.sleep(0.5)
    assert worker.is_alive()  # the parent handles Ctrl-C
    started = time.monotonic()
    workers.stop([worker.process], grace_s=1.0)
    assert not worker.is_alive() and time.monotonic() - started < 2.0
    assert worker.process.exitcode == -signal.SIGTERM


def test_command_workers_unwind_on_ctrl_c(tmp_path):
    ready = tmp_path / "ready"
    worker = workers.Worker(_ready_then_sleep, (str(ready), 60.0), signals="command")
    _wait_until_ready(ready)
    os.kill(worker.process.pid, signal.SIGINT)
    worker.process.join(10)
    assert worker.process.exitcode == 130  # as an interrupted command exits
    assert "exit code 130" in str(worker.error())


PARENT = """
import sys, time
sys.path.insert(0, {tests!r})
from mocapkit import workers
from test_workers import _ready_then_sleep
if __name__ == "__main__":  # a spawned child imports this file too
    worker = workers.Worker(_ready_then_sleep, ({ready!r}, 120.0))
    print(worker.process.pid, flush=True)
    time.sleep(120)
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="PR_SET_PDEATHSIG is Linux's")
def test_a_worker_dies_with_its_parent(tmp_path):
    """However the parent dies (here SIGKILL, which it cannot handle), its workers follow."""
    script = tmp_path / "parent.py"
    ready = tmp_path / "ready"
    script.write_text(textwrap.dedent(PARENT.format(tests=str(REPO / "tests"),
                                                    ready=str(ready))))
    parent = subprocess.Popen([sys.executable, str(script)], stdout=subprocess.PIPE, text=True)
    try:
        child = int(parent.stdout.readline())
        _wait_until_ready(ready)  # past the worker's set-up
        os.kill(child, 0)  # alive
        parent.kill()
        parent.wait(10)
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline:
            try:
                os.kill(child, 0)
            except ProcessLookupError:
                break
            time.sleep(0.1)
        else:
            os.kill(child, signal.SIGKILL)
            pytest.fail("the worker outlived its parent by 10 s")
    finally:
        parent.kill()
