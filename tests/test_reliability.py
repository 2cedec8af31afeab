"""Reliability with real processes and real signals: one writer per output, nothing leaked or
lost after kill -9, Ctrl-C / SIGTERM within 2 s, one-line errors instead of tracebacks."""

from __future__ import annotations

import gzip
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import pytest

from mocapkit import outputs
from mocapkit.shards.dataset import Dataset
from mocapkit.shards.validate import validate
from mocapkit.sources.cmu import bundled_clip

from cli_helpers import invoke, one_line

TRAIN_VAE_SMALL = ("--steps", "100000", "--batch-size", "2", "--window", "16", "--channels",
                   "8", "--res-blocks", "1", "--latent-dim", "4", "--warmup-steps", "1",
                   "--log-every", "1", "--device", "cpu")


def start(*args, env: dict | None = None, cwd: Path | None = None) -> subprocess.Popen:
    """``mocapkit ARGS`` as a real process (stdout and stderr piped)."""
    full_env = {**os.environ, "PYTHONUNBUFFERED": "1", **(env or {})}
    return subprocess.Popen([sys.executable, "-m", "mocapkit.cli.app", *map(str, args)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=full_env, cwd=cwd)


def run(*args, env: dict | None = None, cwd: Path | None = None, timeout: float = 300
        ) -> subprocess.CompletedProcess:
    process = start(*args, env=env, cwd=cwd)
    out, err = process.communicate(timeout=timeout)
    return subprocess.CompletedProcess(process.args, process.returncode, out, err)


def wait_for(condition, timeout: float = 120.0, what: str = "condition") -> None:
    deadline = time.monotonic() + timeout
    while not condition():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.02)


def paused(tmp_path: Path, point: str) -> tuple[dict, Path]:
    """The environment that makes a process pause at ``point`` and the file it then writes."""
    marker = tmp_path / f"paused-{point}-{time.monotonic_ns()}"
    return {"MOCAPKIT_TEST_PAUSE": point, "MOCAPKIT_TEST_PAUSE_FILE": str(marker)}, marker


def leftovers(out: Path) -> list[str]:
    return sorted(p.name for p in out.parent.iterdir()
                  if p.name.startswith(f".{out.name}.") and not p.name.endswith(".lock"))


@pytest.fixture(scope="module")
def amc_folder(tmp_path_factory) -> Path:
    """01.asf and four trials (the bundled 10 s excerpt under four names)."""
    folder = tmp_path_factory.mktemp("cmu")
    amc, asf = bundled_clip()
    (folder / "01.asf").write_bytes(gzip.decompress(asf.read_bytes()))
    text = gzip.decompress(amc.read_bytes())
    for trial in range(1, 5):
        (folder / f"01_0{trial}.amc").write_bytes(text)
    return folder


@pytest.fixture(scope="module")
def dataset(amc_folder, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("data") / "v2020"
    invoke("convert", amc_folder / "01_01.amc", amc_folder / "01_02.amc", "--out", out)
    return out


# -- one writer per output ------------------------------------------------------------------------
def test_a_second_writer_exits_2_and_wait_queues_behind_the_first(amc_folder, tmp_path):
    out = tmp_path / "out"
    env, marker = paused(tmp_path, "locked")
    first = start("convert", amc_folder / "01_01.amc", "--out", out, env=env)
    try:
        wait_for(marker.exists, what="the first writer to hold the lock")
        tick = time.monotonic()
        second = run("convert", amc_folder / "01_02.amc", "--out", out)
        assert time.monotonic() - tick < 20  # at once (interpreter start-up included)
        assert second.returncode == 2, second.stderr
        message = " ".join(second.stderr.split())
        assert f"{out} is being written by {first.pid} on {socket.gethostname()} since" in message
        queued = start("convert", amc_folder / "01_02.amc", "--out", out, "--wait")
        time.sleep(3)
        assert queued.poll() is None  # still queued behind the first
    finally:
        first.kill()
        first.wait()
    out_text, err_text = queued.communicate(timeout=300)
    assert queued.returncode == 0, err_text
    assert "waiting" in err_text and "taking over the lock" in err_text  # the owner died
    assert Dataset.open(out).clip_ids == ["CMU_001_02"]  # the queued run's output, whole


def test_a_dead_writers_lock_is_taken_over_with_a_notice(amc_folder, tmp_path):
    out = tmp_path / "out"
    env, marker = paused(tmp_path, "locked")
    first = start("convert", amc_folder / "01_01.amc", "--out", out, env=env)
    wait_for(marker.exists, what="the lock")
    first.kill()
    first.wait()
    assert outputs.lock_path(out).exists()  # left behind by kill -9
    again = run("convert", amc_folder / "01_01.amc", "--out", out)
    assert again.returncode == 0, again.stderr
    assert f"taking over the lock of {out} from {first.pid}" in " ".join(again.stderr.split())
    assert not outputs.lock_path(out).exists()


def test_an_input_being_written_is_refused(dataset, amc_folder, tmp_path):
    data = tmp_path / "data"
    shutil.copytree(dataset, data)
    env, marker = paused(tmp_path, "locked")
    writer = start("convert", amc_folder / "01_01.amc", "--out", data, env=env)
    try:
        wait_for(marker.exists, what="the lock")
        result = run("train", "vae", "--data", data, "--out", tmp_path / "run", *TRAIN_VAE_SMALL)
        assert result.returncode == 2
        assert f"{data} is being written by {writer.pid}" in " ".join(result.stderr.split())
    finally:
        writer.kill()
        writer.wait()


def test_only_rank_0_takes_the_lock(tmp_path, monkeypatch):
    monkeypatch.setenv("RANK", "1")
    with outputs.output_lock(tmp_path / "out"):
        assert not outputs.lock_path(tmp_path / "out").exists()
    monkeypatch.setenv("RANK", "0")
    with outputs.output_lock(tmp_path / "out"):
        assert outputs.lock_path(tmp_path / "out").exists()
        with outputs.output_lock(tmp_path / "out"):  # re-entrant in one process
            pass
        assert outputs.lock_path(tmp_path / "out").exists()
    assert not outputs.lock_path(tmp_path / "out").exists()


# -- nothing leaked, nothing lost ------------------------------------------------------------------
def test_staging_of_a_killed_convert_is_removed_by_the_next_run(amc_folder, tmp_path):
    out = tmp_path / "out"
    env, marker = paused(tmp_path, "shard-written")
    killed = start("convert", amc_folder, "--out", out, "--shard-mb", "1", env=env)
    wait_for(marker.exists, what="a shard to be written")
    killed.kill()
    killed.wait()
    assert leftovers(out) and not out.exists()  # a staging folder with an owner file
    staging = out.parent / leftovers(out)[0]
    assert str(killed.pid) in (staging / outputs.OWNER_FILE).read_text()
    again = run("convert", amc_folder, "--out", out)
    assert again.returncode == 0, again.stderr
    assert "removed 1 leftover(s) of an interrupted run" in " ".join(again.stderr.split())
    assert leftovers(out) == []
    assert validate(out).ok


def test_a_kill_between_the_renames_never_loses_the_old_output(dataset, amc_folder, tmp_path):
    out = tmp_path / "out"
    shutil.copytree(dataset, out)
    old_manifest = (out / "manifest.json").read_bytes()
    env, marker = paused(tmp_path, "between-renames")
    killed = start("convert", amc_folder, "--out", out, env=env)  # four clips replace two
    wait_for(marker.exists, timeout=300, what="the old output to be renamed aside")
    killed.kill()
    killed.wait()
    assert not out.exists() and any(".old-" in name for name in leftovers(out))
    # the next run holding the lock restores the old output before anything else
    failed = run("convert", amc_folder, tmp_path / "missing.amc", "--out", out, "--strict")
    assert failed.returncode == 1
    assert "restored" in failed.stderr
    assert (out / "manifest.json").read_bytes() == old_manifest
    assert validate(out).ok and leftovers(out) == []


# -- Ctrl-C and SIGTERM ---------------------------------------------------------------------------
def interrupt(process: subprocess.Popen, signum: int) -> tuple[float, str]:
    """Send ``signum``; (seconds until the process exited, its stderr)."""
    tick = time.monotonic()
    process.send_signal(signum)
    _, err = process.communicate(timeout=30)
    return time.monotonic() - tick, err


@pytest.mark.slow
def test_convert_stops_within_2_s_at_any_point_of_its_writing(amc_folder, tmp_path):
    out = tmp_path / "out"
    timed = run("convert", amc_folder, "--out", tmp_path / "timing")
    assert timed.returncode == 0
    # the writing phase: from the staging folder's creation to the dataset in place
    probe = start("convert", amc_folder, "--out", tmp_path / "probe")
    wait_for(lambda: leftovers(tmp_path / "probe"), what="staging")
    began = time.monotonic()
    wait_for(lambda: (tmp_path / "probe" / "manifest.json").exists(), what="the dataset")
    writing = time.monotonic() - began
    probe.wait()
    for k in range(10):
        signum = (signal.SIGINT, signal.SIGTERM)[k % 2]
        process = start("convert", amc_folder, "--out", out)
        wait_for(lambda: leftovers(out) or process.poll() is not None, what="staging")
        time.sleep(writing * k / 10)
        if process.poll() is not None:  # finished before the signal: a complete dataset
            assert process.returncode == 0
            shutil.rmtree(out)
            continue
        seconds, err = interrupt(process, signum)
        assert seconds < 2.0, (k, seconds, err)
        if process.returncode == 0:  # the signal came after the swap: complete
            assert validate(out).ok
            shutil.rmtree(out)
            continue
        assert process.returncode == 128 + signum, (k, process.returncode, err)
        assert "Exception ignored" not in err
        assert not out.exists() and leftovers(out) == [], (k, leftovers(out))
    again = run("convert", amc_folder, "--out", out)
    assert again.returncode == 0 and validate(out).ok


@pytest.mark.parametrize("point", ["step", "checkpoint"])
def test_train_vae_stops_within_2_s_and_resumes(dataset, tmp_path, point):
    run_dir = tmp_path / "run"
    env, marker = paused(tmp_path, "checkpoint")
    args = ("train", "vae", "--data", dataset, "--out", run_dir, *TRAIN_VAE_SMALL,
            "--checkpoint-every", "5")
    process = start(*args, env=env if point == "checkpoint" else {})
    if point == "checkpoint":
        wait_for(marker.exists, what="a checkpoint being written")
    else:
        wait_for(lambda: (run_dir / "log.csv").exists()
                 and len((run_dir / "log.csv").read_text().splitlines()) > 3, what="steps")
    seconds, err = interrupt(process, signal.SIGINT)
    assert seconds < 2.0 and process.returncode == 130, err
    assert not list(run_dir.rglob(".*.tmp"))  # no half-written checkpoint
    resumed = run("train", "vae", "--resume", run_dir, "--steps", "12")
    assert resumed.returncode == 0, resumed.stderr
    assert (run_dir / "checkpoints" / "final.pt").is_file()


def test_d4rl_collect_and_export_stop_within_2_s(dataset, tmp_path):
    env = {"MINARI_DATASETS_PATH": str(tmp_path / "minari")}
    process = start("d4rl", "collect", "AntMaze_UMaze-v4", "--episodes", "1000", "-T", "1000",
                    "--dataset-id", "test/interrupted-v0", env=env)
    time.sleep(8)  # well into the episodes
    seconds, err = interrupt(process, signal.SIGTERM)
    assert seconds < 2.0 and process.returncode == 143, err
    assert not (tmp_path / "minari" / "test" / "interrupted-v0").exists()
    done = run("d4rl", "collect", "AntMaze_UMaze-v4", "--episodes", "2", "-T", "20",
               "--dataset-id", "test/interrupted-v0", env=env)
    assert done.returncode == 0, done.stderr

    out = tmp_path / "exported"
    env, marker = paused(tmp_path, "shard-written")
    process = start("export", dataset, "--format", "mcap", "--out", out, env=env)
    wait_for(marker.exists, what="export writing")
    seconds, err = interrupt(process, signal.SIGINT)
    assert seconds < 2.0 and process.returncode == 130, err
    assert not out.exists() and leftovers(out) == []
    assert run("export", dataset, "--format", "mcap", "--out", out).returncode == 0


# -- errors instead of tracebacks -----------------------------------------------------------------
def corrupt(path: Path, offset_fraction: float = 0.5) -> None:
    data = bytearray(path.read_bytes())
    data[int(len(data) * offset_fraction)] ^= 0xFF
    path.write_bytes(bytes(data))


def test_a_corrupted_shard_is_one_line_naming_it(dataset, amc_folder, tmp_path):
    data = tmp_path / "data"
    shutil.copytree(dataset, data)
    corrupt(data / "shard-00000.h5")
    for args in (("train", "vae", "--data", data, "--out", tmp_path / "run", *TRAIN_VAE_SMALL),
                 ("export", data, "--format", "mcap", "--out", tmp_path / "x"),
                 ("convert", amc_folder / "01_01.amc", amc_folder / "01_03.amc", "--out", data)):
        result = invoke(*args, code=1)
        text = one_line(result)
        assert f"{data / 'shard-00000.h5'}: sha256 differs from the manifest" in text, text
        assert f"mocapkit validate {data}" in text
        assert "Traceback" not in result.output


def test_an_unread_feature_is_caught_by_the_hash_and_no_verify_skips_it(dataset, tmp_path):
    data = tmp_path / "data"
    shutil.copytree(dataset, data)
    with h5py.File(data / "shard-00000.h5", "r+") as h5:  # a feature training never reads
        h5["CMU_001_01/walkers/walker_0/center_of_mass"][0, 0] += 1.0
    invoke("train", "vae", "--data", data, "--out", tmp_path / "a", "--steps", "2",
           *TRAIN_VAE_SMALL[2:], code=1)
    invoke("train", "vae", "--data", data, "--out", tmp_path / "b", "--steps", "2",
           *TRAIN_VAE_SMALL[2:], "--no-verify")


def test_unreadable_shard_without_verification_is_one_line(dataset, tmp_path):
    data = tmp_path / "data"
    shutil.copytree(dataset, data)
    (data / "shard-00000.h5").write_bytes(b"garbage" * 100)
    result = invoke("export", data, "--format", "mcap", "--out", tmp_path / "x", "--no-verify",
                    code=1)
    assert "unreadable shard" in one_line(result) and "mocapkit validate" in one_line(result)


def test_bad_dataset_id_is_a_usage_error(tmp_path, monkeypatch):
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path))
    result = invoke("d4rl", "collect", "AntMaze_UMaze-v4", "--episodes", "1", "-T", "5",
                    "--dataset-id", "badid", code=2)
    assert "namespace/name-vN" in one_line(result)


def test_nothing_converted_writes_no_dataset(tmp_path):
    bad = tmp_path / "bad.amc"
    bad.write_text("not an amc file\n")
    (tmp_path / "bad.asf").write_text("garbage")
    result = invoke("convert", bad, "--out", tmp_path / "out", code=1)
    assert "no clip converted: no dataset written" in one_line(result)
    assert not (tmp_path / "out").exists()


def test_validate_fails_an_empty_dataset_and_trainers_name_it(dataset, tmp_path):
    from mocapkit.shards.writer import DatasetWriter

    source = Dataset.open(dataset)
    empty = tmp_path / "empty"
    DatasetWriter(empty, "motion", source.features).close()
    assert "holds no clips" in validate(empty).problems[0]
    result = invoke("train", "vae", "--data", empty, "--out", tmp_path / "run", code=1)
    assert f"{empty}: the dataset holds no clips" in one_line(result)


def test_a_missing_or_garbage_asf_is_named(amc_folder, tmp_path):
    result = invoke("convert", amc_folder / "01_01.amc", "--asf", tmp_path / "typo.asf",
                    "--out", tmp_path / "a", code=1)
    assert f"{tmp_path / 'typo.asf'}: skeleton (--asf) not found" in one_line(result)
    garbage = tmp_path / "garbage.asf"
    garbage.write_text(":version 1.10\n:name x\n")
    result = invoke("convert", amc_folder / "01_01.amc", "--asf", garbage, "--out",
                    tmp_path / "b", code=1)
    assert f"{garbage}: no :bonedata bones" in one_line(result)


@pytest.mark.parametrize("damage", ["deleted", "truncated", "extra link", "dangling link"])
def test_validate_checks_dataset_h5(dataset, tmp_path, damage):
    data = tmp_path / "data"
    shutil.copytree(dataset, data)
    links = data / "dataset.h5"
    if damage == "deleted":
        links.unlink()
    elif damage == "truncated":
        links.write_bytes(links.read_bytes()[:100])
    elif damage == "extra link":
        with h5py.File(links, "r+") as h5:
            h5["CMU_999_99"] = h5py.ExternalLink("shard-00000.h5", "/CMU_001_01")
    else:
        with h5py.File(links, "r+") as h5:
            del h5["CMU_001_02"]
            h5["CMU_001_02"] = h5py.ExternalLink("shard-00000.h5", "/NOT_THERE")
    report = validate(data)
    assert not report.ok and "dataset.h5" in report.problems[0], report.problems


def test_a_bug_is_reported_as_a_bug_and_debug_shows_the_traceback(amc_folder, tmp_path,
                                                                monkeypatch):
    import mocapkit.pipelines.convert as convert_stage

    def broken(source, config):
        raise TypeError("an internal mistake")

    monkeypatch.setattr(convert_stage, "convert_file", broken)
    result = invoke("convert", amc_folder / "01_01.amc", "--out", tmp_path / "a", code=1)
    text = one_line(result)
    assert "internal error (a bug in mocapkit" in text and "TypeError: an internal mistake" in text
    assert "Traceback" not in result.output
    result = invoke("convert", amc_folder / "01_01.amc", "--out", tmp_path / "b", "--debug",
                    code=1)
    assert "Traceback" in result.output and "in broken" in result.output


def test_manifest_bytes_do_not_depend_on_how_paths_are_typed(amc_folder, tmp_path):
    absolute = run("convert", amc_folder / "01_01.amc", "--out", tmp_path / "a")
    relative = run("convert", "01_01.amc", "--out", tmp_path / "b", cwd=amc_folder)
    assert absolute.returncode == 0 and relative.returncode == 0, relative.stderr
    assert (tmp_path / "a" / "manifest.json").read_bytes() == \
        (tmp_path / "b" / "manifest.json").read_bytes()


# -- under load ----------------------------------------------------------------------------------
def test_progress_lines_when_not_on_a_terminal(dataset, tmp_path):
    result = run("train", "vae", "--data", dataset, "--out", tmp_path / "run",
                 *TRAIN_VAE_SMALL[2:], "--steps", "60", env={"MOCAPKIT_PROGRESS_EVERY": "0.2"})
    assert result.returncode == 0, result.stderr
    lines = [line for line in result.stderr.splitlines() if line.startswith("train: ")]
    assert len(lines) >= 2, result.stderr
    assert "/60 steps" in lines[0] and "steps/s" in lines[0] and "loss" in lines[0]


def test_the_thread_rule(monkeypatch):
    from mocapkit import threads

    monkeypatch.delenv(threads.THREADS_ENV, raising=False)
    assert threads.choose_threads(3).threads == 3
    assert threads.choose_threads(0, large_work=False).threads == 1
    monkeypatch.setenv(threads.THREADS_ENV, "2")
    assert threads.choose_threads(0).reason == threads.THREADS_ENV
    monkeypatch.delenv(threads.THREADS_ENV)
    burner = subprocess.Popen([sys.executable, "-c", "while True: pass"])
    try:
        time.sleep(0.5)
        busy = threads.busy_other_cpus(0.5)
        assert busy is not None and busy > threads.BUSY_THRESHOLD
        if len(threads.available_cpus()) <= 2:
            assert threads.choose_threads(0).threads == 1
        monkeypatch.setattr(threads, "CHECK_EVERY_SECONDS", 0.3)
        governor = threads.ThreadGovernor(threads.ThreadChoice(2, "auto"))
        time.sleep(0.5)
        assert governor.tick() == 1
    finally:
        burner.kill()
        burner.wait()
    assert np.isfinite(threads.busy_other_cpus(0.1) or 0.0)


def test_atomic_files_and_staging_folders_get_the_umask_permissions(tmp_path):
    """mkstemp / mkdtemp make 0600 / 0700 entries: a colleague on a shared machine could not
    read a run's config.json or curves.png."""
    from mocapkit.fileio import atomic_path
    from mocapkit.outputs import discard_staging, make_staging_dir

    saved = os.umask(0o022)
    try:
        with atomic_path(tmp_path / "config.json") as tmp:
            tmp.write_text("{}")
        staging = make_staging_dir(tmp_path / "out")
        assert (staging.stat().st_mode & 0o777) == 0o755
        discard_staging(staging)
    finally:
        os.umask(saved)
    assert ((tmp_path / "config.json").stat().st_mode & 0o777) == 0o644
