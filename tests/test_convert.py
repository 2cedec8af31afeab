"""`mocapkit convert` end to end: real CMU excerpt + synthetic AMASS files, real shards."""

from __future__ import annotations

import gzip
import shutil
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from mocapkit.cli.app import app
from mocapkit.shards.dataset import Dataset
from mocapkit.shards.validate import validate
from mocapkit.sources.cmu import bundled_clip
from mocapkit.sources.synthetic import smooth_random_motion, write_smplh

runner = CliRunner()


@pytest.fixture(scope="module")
def sources(tmp_path_factory) -> Path:
    """CMU/01.asf + 01_01.amc (bundled excerpt, first 4 s) and two AMASS-format files."""
    root = tmp_path_factory.mktemp("sources")
    amc, asf = bundled_clip()
    cmu = root / "cmu"
    cmu.mkdir()
    shutil.copyfile(asf, cmu / "01.asf.gz")
    lines = gzip.decompress(amc.read_bytes()).decode().splitlines(keepends=True)
    cut = next(i for i, line in enumerate(lines) if line.strip() == "481")  # 480 frames
    (cmu / "01_01.amc").write_text("".join(lines[:cut]))
    for trial, seed in ((1, 0), (2, 1)):
        write_smplh(root / "amass" / "KIT" / "3" / f"walk_0{trial}_poses.npz",
                    smooth_random_motion(360, seed=seed))
    (root / "amass" / "KIT" / "3" / "shape.npz").write_bytes(b"not motion")  # ignored
    (root / "README.txt").write_text("ignored")
    return root


def convert(*args: str):
    return runner.invoke(app, ["convert", *args], catch_exceptions=False)


def dataset_bytes(root: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(root.iterdir())}


@pytest.fixture(scope="module")
def converted(sources, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("out") / "v2020"
    result = convert(str(sources), "--out", str(out))
    assert result.exit_code == 0, result.output
    return out


def test_converts_cmu_and_amass_with_provenance(converted):
    dataset = Dataset.open(converted)
    assert dataset.clip_ids == ["CMU_001_01", "KIT_3_walk_01", "KIT_3_walk_02"]
    assert dataset.manifest.formats == ["h5", "mcap"]
    cmu = dataset.manifest.clip("CMU_001_01")
    assert cmu.frames == int(479 / 120 / 0.03) + 1 and cmu.dt == 0.03
    assert cmu.source["path"] == "cmu/01_01.amc"  # relative to the SOURCES root
    assert cmu.source["format"] == "cmu_amc" and cmu.source["skeleton"] == "01.asf.gz"
    assert "do not resell" in cmu.license and "mocap.cs.cmu.edu" in cmu.citation
    kit = dataset.manifest.clip("KIT_3_walk_02")
    assert kit.source["path"] == "amass/KIT/3/walk_02_poses.npz"
    assert "non-commercial" in kit.license
    for entry in dataset.clips:  # the retarget report travels with every clip
        assert {"clipped_frames", "max_penetration_cm", "foot_skate_cm_per_s"} <= set(
            entry.report)
    assert "keypoint_error_cm" in kit.report
    clip = dataset.read_clip("CMU_001_01", full_precision=True)
    assert np.isfinite(clip.arrays["body_positions"]).all()
    feet = clip.arrays["body_positions"].reshape(-1, 31, 3)[:, [3, 8], 2]
    assert 0.0 < np.median(feet.min(1)) < 0.12  # foot bodies just above the floor
    assert validate(converted).ok


def test_rerun_reuses_everything_and_equals_a_fresh_run(converted, sources, tmp_path):
    before = dataset_bytes(converted)
    result = convert(str(sources), "--out", str(converted))
    assert result.exit_code == 0
    assert "up to date (reused)" in result.output and "│ 3" in result.output.replace(" 3 ", "│ 3")
    assert dataset_bytes(converted) == before
    fresh = tmp_path / "fresh"
    assert convert(str(sources), "--out", str(fresh)).exit_code == 0
    assert dataset_bytes(fresh) == before


def test_workers_do_not_change_the_bytes(converted, sources, tmp_path):
    parallel = tmp_path / "parallel"
    assert convert(str(sources), "--out", str(parallel), "--workers", "2").exit_code == 0
    assert dataset_bytes(parallel) == dataset_bytes(converted)


def test_changed_source_or_dt_reconverts(converted, sources, tmp_path):
    out = tmp_path / "copy"
    shutil.copytree(converted, out)
    changed = tmp_path / "changed"
    shutil.copytree(sources, changed)
    write_smplh(changed / "amass" / "KIT" / "3" / "walk_01_poses.npz",
                smooth_random_motion(300, seed=7))
    shutil.copytree(converted, tmp_path / "changed_out")
    result = convert(str(changed), "--out", str(tmp_path / "changed_out"))
    assert result.exit_code == 0
    manifest = Dataset.open(tmp_path / "changed_out").manifest
    assert manifest.clip("KIT_3_walk_01").frames == int(299 / 120 / 0.03) + 1
    assert manifest.clip("CMU_001_01").cache_key == Dataset.open(converted).manifest.clip(
        "CMU_001_01").cache_key
    result = convert(str(sources), "--out", str(out), "--dt", "0.06")
    assert result.exit_code == 0
    assert {e.dt for e in Dataset.open(out).clips} == {0.06}


def test_bad_inputs_are_named_and_never_abort_the_others(sources, tmp_path):
    mixed = tmp_path / "mixed"
    shutil.copytree(sources, mixed)
    (mixed / "cmu" / "01_02.amc").write_text(":FULLY-SPECIFIED\n:DEGREES\n1\nroot 1 2\n")
    (mixed / "amass" / "KIT" / "3" / "broken_poses.npz").write_bytes(b"PK\x03\x04 truncated")
    out = tmp_path / "out"
    result = convert(str(mixed), "--out", str(out))
    assert result.exit_code == 1
    assert "01_02.amc" in result.output and "broken_poses.npz" in result.output
    assert Dataset.open(out).clip_ids == ["CMU_001_01", "KIT_3_walk_01", "KIT_3_walk_02"]
    strict = tmp_path / "strict"
    result = convert(str(mixed), "--out", str(strict), "--strict")
    assert result.exit_code == 1 and not strict.exists()
    assert not any(p.name.startswith(".strict") for p in tmp_path.iterdir())


def test_subset_filter_is_not_a_rejection(sources, tmp_path):
    out = tmp_path / "subset"
    result = convert(str(sources), "--out", str(out), "--subset", "cmu_locomotion_small")
    assert result.exit_code == 0, result.output
    assert Dataset.open(out).clip_ids == ["CMU_001_01"]  # the KIT clips are filtered out
    ids = tmp_path / "exclude.txt"
    ids.write_text("# leave one out\nKIT_3_walk_01\n")
    result = convert(str(sources / "amass"), "--out", str(tmp_path / "ex"), "--exclude", str(ids))
    assert result.exit_code == 0
    assert Dataset.open(tmp_path / "ex").clip_ids == ["KIT_3_walk_02"]


def test_filters_see_the_ids_the_clips_get(tmp_path):
    """A file under no AMASS sub-dataset folder is named by its path below SOURCES; the subset
    and --exclude filters must test that id, not the bare file stem."""
    root = tmp_path / "lab"
    for name, seed in (("take1", 0), ("take2", 1)):
        write_smplh(root / "MyLab" / "s1" / f"{name}_poses.npz",
                    smooth_random_motion(60, seed=seed))
    stems, ids = tmp_path / "stems.txt", tmp_path / "ids.txt"
    stems.write_text("take2\n")  # no clip has this id
    ids.write_text("MyLab_s1_take2\n")
    result = convert(str(root), "--out", str(tmp_path / "a"), "--exclude", str(stems))
    assert result.exit_code == 0, result.output
    assert Dataset.open(tmp_path / "a").clip_ids == ["MyLab_s1_take1", "MyLab_s1_take2"]
    result = convert(str(root), "--out", str(tmp_path / "b"), "--exclude", str(ids))
    assert result.exit_code == 0, result.output
    assert Dataset.open(tmp_path / "b").clip_ids == ["MyLab_s1_take1"]


def test_partitions_merge_to_the_whole(converted, sources, tmp_path):
    parts = []
    for k in (1, 2):
        part = tmp_path / f"part{k}"
        assert convert(str(sources), "--out", str(part), "--partition", f"{k}/2").exit_code == 0
        parts.append(part)
    assert set(Dataset.open(parts[0]).clip_ids).isdisjoint(Dataset.open(parts[1]).clip_ids)
    merged = tmp_path / "merged"
    result = runner.invoke(app, ["merge", *map(str, parts), "--out", str(merged)])
    assert result.exit_code == 0, result.output
    whole = Dataset.open(converted).manifest
    got = Dataset.open(merged).manifest
    assert sorted(got.clip_ids) == whole.clip_ids
    np.testing.assert_allclose(got.statistics["joints"].sum, whole.statistics["joints"].sum,
                               rtol=1e-9)
    assert validate(merged).ok


def test_dm_control_h5_source_is_reshard_exact(converted, tmp_path):
    out = tmp_path / "reshard"
    result = convert(str(converted / "shard-00000.h5"), "--out", str(out), "--format", "h5")
    assert result.exit_code == 0, result.output
    original, again = Dataset.open(converted), Dataset.open(out)
    assert again.clip_ids == original.clip_ids
    for clip_id in original.clip_ids:
        a = original.read_clip(clip_id, full_precision=True).arrays
        b = again.read_clip(clip_id, full_precision=True).arrays
        for name in a:
            np.testing.assert_array_equal(a[name], b[name])


@pytest.mark.parametrize("args, message", [
    (["--dt", "0.0333"], "physics step"),
    (["--format", "zip"], "--format"),
    (["--partition", "3/2"], "--partition"),
    (["--subset", "nope"], "unknown subset"),
])
def test_usage_errors_exit_2(sources, tmp_path, args, message):
    result = convert(str(sources), "--out", str(tmp_path / "o"), *args)
    assert result.exit_code == 2 and message in result.output


def test_existing_non_dataset_output_is_a_usage_error(sources, tmp_path):
    (tmp_path / "busy").mkdir()
    (tmp_path / "busy" / "notes.txt").write_text("mine")
    result = convert(str(sources), "--out", str(tmp_path / "busy"))
    assert result.exit_code == 2 and "not a mocapkit dataset" in result.output
    assert (tmp_path / "busy" / "notes.txt").read_text() == "mine"
