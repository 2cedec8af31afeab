"""HDF5 shards, manifest, statistics, validate, merge, export: real h5py / dm_control / mcap."""

from __future__ import annotations

import json
import os

import h5py
import numpy as np
import pytest

from mocapkit.clip import FeatureSpec
from mocapkit.errors import UsageError
from mocapkit.fileio import sha256_file
from mocapkit.kinematics.motion_arrays import MOTION_ARRAYS
from mocapkit.shards.dataset import Dataset
from mocapkit.shards.rewrite import export_dataset, merge_datasets
from mocapkit.shards.stats import FeatureStats
from mocapkit.shards.validate import validate
from mocapkit.shards.writer import DatasetWriter
from mocapkit.sources.synthetic import synthetic_clip


def write_motion(root, clips, formats=("h5",), shard_bytes=10**9):
    with DatasetWriter(root, "motion", MOTION_ARRAYS, formats=formats,
                       shard_bytes=shard_bytes, config={"test": True}) as writer:
        for clip in clips:
            writer.add(clip, cache_key="k-" + clip.clip_id)
    return Dataset.open(root)


@pytest.fixture(scope="module")
def clips():
    return [synthetic_clip("CMU_001_01", 120, seed=1), synthetic_clip("CMU_002_01", 75, seed=2),
            synthetic_clip("CMU_003_01", 40, seed=3, speed=0.5)]


def test_h5_round_trip_and_manifest(tmp_path, clips):
    dataset = write_motion(tmp_path / "ds", clips, shard_bytes=1)  # one shard per clip
    manifest = dataset.manifest
    assert manifest.clip_ids == [c.clip_id for c in clips]
    assert len(manifest.shards) == 3 and manifest.total_frames == 235
    for shard in manifest.shards:  # sha256s match the files
        assert sha256_file(dataset.root / shard.path) == shard.sha256
        assert (dataset.root / shard.path).stat().st_size == shard.bytes
    for clip in clips:
        stored = dataset.read_clip(clip.clip_id)
        for spec in MOTION_ARRAYS:
            assert stored.arrays[spec.name].dtype == np.float32
            np.testing.assert_array_equal(stored.arrays[spec.name],
                                          clip.arrays[spec.name].astype(np.float32))
        exact = dataset.read_clip(clip.clip_id, full_precision=True)
        for spec in MOTION_ARRAYS:  # the dm_control layer keeps float64 exactly
            expected = clip.arrays[spec.name]
            if spec.name == "vae_features":  # not in dm_control's layout: the stored float32
                expected = expected.astype(np.float32).astype(np.float64)
            np.testing.assert_array_equal(exact.arrays[spec.name], expected)
        entry = manifest.clip(clip.clip_id)
        assert entry.license == "CC0-1.0" and entry.source == clip.source
        assert entry.duration == pytest.approx(clip.num_frames * 0.03)
    raw = json.loads((dataset.root / "manifest.json").read_text())
    assert raw["format_version"] == 1 and raw["kind"] == "motion"
    assert raw["config"] == {"test": True}
    assert [f["name"] for f in raw["features"]] == [s.name for s in MOTION_ARRAYS]


def test_dm_control_reads_shards_and_tracking_task_initialises(tmp_path, clips):
    from dm_control.locomotion.mocap import loader

    from mocapkit.envs.dm_control_tracking import dm_control_tracking_env

    dataset = write_motion(tmp_path / "ds", clips, shard_bytes=1)
    links = str(dataset.root / "dataset.h5")
    os.chdir(tmp_path)  # external links resolve beside dataset.h5, not the working directory
    trajectories = loader.HDF5TrajectoryLoader(links)
    assert list(trajectories.keys()) == [c.clip_id for c in clips]
    trajectory = trajectories.get_trajectory("CMU_002_01")
    assert trajectory.num_steps == 75 and trajectory.dt == pytest.approx(0.03)
    np.testing.assert_allclose(trajectory.as_dict()["walker/joints"],
                               clips[1].arrays["joints"], atol=1e-12)
    env = dm_control_tracking_env(links, [c.clip_id for c in clips], min_steps=1)
    env.reset()  # raises if the initial tracking error exceeds 1e-2
    timestep = env.step(np.zeros(56))
    assert 0.0 < timestep.reward <= 1.0


def test_same_clips_give_identical_bytes(tmp_path, clips):
    first = write_motion(tmp_path / "a", clips)
    second = write_motion(tmp_path / "b", clips)
    for name in ("shard-00000.h5", "dataset.h5", "manifest.json"):
        assert (first.root / name).read_bytes() == (second.root / name).read_bytes()


def test_exception_mid_write_leaves_nothing(tmp_path, clips):
    root = tmp_path / "ds"
    with pytest.raises(RuntimeError):
        with DatasetWriter(root, "motion", MOTION_ARRAYS, formats=("h5",),
                           shard_bytes=1) as writer:
            writer.add(clips[0])  # a full shard is written to the staging area
            raise RuntimeError("boom")
    assert not root.exists()
    assert list(tmp_path.iterdir()) == []  # no staging leftovers either


def test_exception_mid_rewrite_keeps_the_old_dataset(tmp_path, clips):
    root = tmp_path / "ds"
    write_motion(root, clips[:1])
    before = {p.name: p.read_bytes() for p in root.iterdir()}
    with pytest.raises(ValueError, match="missing features"):
        with DatasetWriter(root, "motion", MOTION_ARRAYS, formats=("h5",)) as writer:
            writer.add(clips[1])
            broken = synthetic_clip("CMU_009_09", 10)
            del broken.arrays["qvel"]
            writer.add(broken)
    assert {p.name: p.read_bytes() for p in root.iterdir()} == before


@pytest.mark.parametrize("damage", ["flip", "truncate"])
def test_validate_names_a_damaged_shard(tmp_path, clips, damage):
    dataset = write_motion(tmp_path / "ds", clips, shard_bytes=1)
    assert validate(dataset.root).ok
    victim = dataset.root / "shard-00001.h5"
    data = bytearray(victim.read_bytes())
    if damage == "flip":
        data[len(data) // 2] ^= 0xFF
    else:
        data = data[: len(data) // 2]
    victim.write_bytes(bytes(data))
    report = validate(dataset.root, stop_at_first=True)
    assert not report.ok
    assert "shard-00001.h5" in report.problems[0]
    assert ("corrupted" if damage == "flip" else "truncated") in report.problems[0]


def test_validate_finds_nan_and_bad_shapes(tmp_path, clips):
    dataset = write_motion(tmp_path / "ds", clips[:1])
    shard = dataset.root / "shard-00000.h5"
    with h5py.File(shard, "r+") as h5:
        h5["CMU_001_01/mocapkit/joints"][5, 3] = np.nan
    manifest = json.loads((dataset.root / "manifest.json").read_text())
    manifest["shards"][0]["sha256"] = sha256_file(shard)  # a consistent but bad shard
    manifest["shards"][0]["bytes"] = shard.stat().st_size
    (dataset.root / "manifest.json").write_text(json.dumps(manifest))
    report = validate(dataset.root)
    assert any("joints has NaN/Inf" in p for p in report.problems)


def test_statistics_merge_equals_statistics_of_the_union(rng):
    spec = FeatureSpec("x", (3,), "m", "test", hist_range=(-2.0, 2.0))
    a, b = rng.normal(size=(500, 3)), rng.normal(size=(300, 3)) * 2
    merged = FeatureStats.of(a, spec).merge(FeatureStats.of(b, spec))
    union = FeatureStats.of(np.concatenate([a, b]), spec)
    np.testing.assert_allclose(merged.mean, union.mean, rtol=1e-12)
    np.testing.assert_allclose(merged.std, union.std, rtol=1e-12)
    np.testing.assert_array_equal(merged.hist, union.hist)
    np.testing.assert_array_equal(merged.overflow, union.overflow)
    np.testing.assert_allclose(union.mean, np.concatenate([a, b]).mean(0), rtol=1e-12)
    assert union.hist.sum() + union.underflow.sum() + union.overflow.sum() == 800 * 3
    median = union.quantile(0.5)
    np.testing.assert_allclose(median, np.median(np.concatenate([a, b]), 0), atol=0.07)
    restored = FeatureStats.from_json(json.loads(json.dumps(union.to_json())))
    np.testing.assert_array_equal(restored.hist, union.hist)


def test_merge_combines_without_rereading(tmp_path, clips):
    part1 = write_motion(tmp_path / "p1", clips[:2])
    part2 = write_motion(tmp_path / "p2", clips[2:])
    whole = write_motion(tmp_path / "whole", clips)
    merged = merge_datasets([part1.root, part2.root], tmp_path / "merged")
    assert merged.clip_ids == whole.manifest.clip_ids
    for name, stats in whole.manifest.statistics.items():
        np.testing.assert_array_equal(merged.statistics[name].hist, stats.hist)
        np.testing.assert_allclose(merged.statistics[name].sum, stats.sum, rtol=1e-12)
    assert validate(tmp_path / "merged").ok
    clip = Dataset.open(tmp_path / "merged").read_clip("CMU_003_01")
    np.testing.assert_array_equal(clip.arrays["qpos"], clips[2].arrays["qpos"].astype(np.float32))
    with pytest.raises(Exception, match="also in"):
        merge_datasets([part1.root, part1.root], tmp_path / "dup")


def test_export_round_trip_h5_mcap_h5_is_exact(tmp_path, clips):
    source = write_motion(tmp_path / "h5", clips)
    export_dataset(source.root, "mcap", tmp_path / "mcap")
    export_dataset(tmp_path / "mcap", "h5", tmp_path / "back")
    back = Dataset.open(tmp_path / "back")
    mcap = Dataset.open(tmp_path / "mcap")
    assert back.manifest.formats == ["h5"] and mcap.manifest.formats == ["mcap"]
    for clip in clips:
        original = source.read_clip(clip.clip_id)
        via_mcap = mcap.read_clip(clip.clip_id)
        again = back.read_clip(clip.clip_id)
        for spec in MOTION_ARRAYS:
            np.testing.assert_array_equal(via_mcap.arrays[spec.name], original.arrays[spec.name])
            np.testing.assert_array_equal(again.arrays[spec.name], original.arrays[spec.name])
    assert validate(tmp_path / "back").ok and validate(tmp_path / "mcap").ok
    with pytest.raises(UsageError, match="already exists"):
        export_dataset(source.root, "mcap", tmp_path / "mcap")
