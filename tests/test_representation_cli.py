"""`train vae`, `encode`, `train prior`, `sample` through the real CLI on tiny synthetic data:
run directories and metrics, exact resume, encode determinism and locality, the prior's NLL
figures, sampled datasets, provenance checks, and a 2-process gloo run under torchrun."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from mocapkit.data.latents import latent_provenance
from mocapkit.data.windows import MotionWindows
from mocapkit.kinematics import v2020
from mocapkit.kinematics.motion_arrays import MOTION_ARRAYS
from mocapkit.models.encoding import encoder_receptive_field
from mocapkit.runs import load_run
from mocapkit.shards.dataset import Dataset
from mocapkit.shards.validate import validate
from mocapkit.shards.writer import DatasetWriter
from mocapkit.sources.synthetic import synthetic_clip
from mocapkit.train.run_dir import load_checkpoint
from mocapkit.train.splits import split_frames

from cli_helpers import assert_picture, invoke, one_line, read_log


def tiny_vae(steps: int = 6, seed: int = 0) -> list[str]:
    return ["--steps", str(steps), "--seed", str(seed), "--batch-size", "4", "--window", "16",
            "--channels", "8", "--res-blocks", "1", "--latent-dim", "4", "--log-every", "1",
            "--checkpoint-every", "3", "--warmup-steps", "2", "--device", "cpu"]


TINY_PRIOR = ["--steps", "8", "--batch-size", "4", "--seq-len", "8", "--layers", "1",
              "--d-model", "32", "--components", "2", "--log-every", "4", "--device", "cpu"]


def write_motion(root: Path, clips) -> Path:
    with DatasetWriter(root, "motion", MOTION_ARRAYS) as writer:
        for clip in clips:
            writer.add(clip)
    return root


@pytest.fixture(scope="module")
def work(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("representation")


@pytest.fixture(scope="module")
def data(work) -> Path:
    return write_motion(work / "data", [
        synthetic_clip("SYN_A", 80, seed=1),
        synthetic_clip("SYN_B", 60, seed=2, heading=1.0, turn_rate=0.3),
        synthetic_clip("SYN_C", 40, seed=3, speed=0.5)])


@pytest.fixture(scope="module")
def other_data(work) -> Path:
    return write_motion(work / "other", [synthetic_clip("SYN_A", 80, seed=7)])


@pytest.fixture(scope="module")
def vae_run(work, data) -> Path:
    invoke("train", "vae", "--data", data, "--out", work / "vae", *tiny_vae())
    return work / "vae"


@pytest.fixture(scope="module")
def latents(work, vae_run) -> Path:
    invoke("encode", "--model", vae_run, "--out", work / "latents")  # --data from the run
    return work / "latents"


@pytest.fixture(scope="module")
def prior_run(work, latents) -> Path:
    invoke("train", "prior", "--latents", latents, "--out", work / "prior", *TINY_PRIOR)
    return work / "prior"


# -- train vae ----------------------------------------------------------------------------------
def test_train_vae_writes_config_checkpoints_metrics_and_log(vae_run, data):
    config = json.loads((vae_run / "config.json").read_text())
    assert config["kind"] == "vae" and config["data"] == str(data.resolve())
    assert config["steps"] == 6 and config["model"]["latent_dim"] == 4
    state = load_checkpoint(vae_run / "checkpoints" / "final.pt")
    assert state["provenance"] == {"data_manifest_sha256": Dataset.open(data).manifest_sha256}
    metrics = json.loads((vae_run / "metrics.json").read_text())
    for key in ("train_mpjpe_cm", "val_mpjpe_cm", "val_root_orientation_error_deg",
                "val_joint_angle_error_deg"):
        assert np.isfinite(metrics[key]) and metrics[key] > 0, key
    assert [int(r["step"]) for r in read_log(vae_run)] == list(range(1, 7))
    assert_picture(vae_run / "curves.png")  # train and validation curves against steps
    # the VAE normalizes with the statistics of its training frames only (validation unseen)
    assert config["normalization"] == "train-split"
    dataset = Dataset.open(data)
    split = split_frames([(e.id, e.frames) for e in dataset.clips], config["val_clips"])
    train_rows = np.concatenate([dataset.read_clip(c, ["vae_features"]).arrays["vae_features"][
        a:b] for c, ranges in split.train.items() for a, b in ranges])
    model = load_run(vae_run).model
    np.testing.assert_allclose(model.feature_mean.numpy(), train_rows.mean(0), rtol=1e-5,
                               atol=1e-6)
    np.testing.assert_allclose(model.feature_std.numpy(),
                               np.maximum(train_rows.std(0), 1e-3), rtol=1e-5, atol=1e-6)
    everything, _ = dataset.stats("vae_features").normalization()
    assert not np.allclose(model.feature_mean.numpy(), everything, rtol=1e-4)


def test_existing_out_without_resume_is_exit_2(vae_run, data):
    result = invoke("train", "vae", "--data", data, "--out", vae_run, *tiny_vae(), code=2)
    assert "--resume" in one_line(result)
    assert "--data is required" in one_line(invoke("train", "vae", "--out", vae_run.parent / "x",
                                                   code=2))


def test_resume_alone_reproduces_the_uninterrupted_losses(work, vae_run, data):
    split = work / "vae_split"
    invoke("train", "vae", "--data", data, "--out", split, *tiny_vae(steps=3))
    assert len(read_log(split)) == 3
    invoke("train", "vae", "--resume", split, "--steps", 6)  # config.json gives the rest
    whole, resumed = read_log(vae_run), read_log(split)
    assert [r["step"] for r in resumed] == [r["step"] for r in whole]
    for a, b in zip(whole, resumed):
        assert (a["loss"], a["recon"], a["kl"]) == (b["loss"], b["recon"], b["kl"])
    assert json.loads((split / "metrics.json").read_text())["val_mpjpe_cm"] == json.loads(
        (vae_run / "metrics.json").read_text())["val_mpjpe_cm"]
    result = invoke("train", "vae", "--resume", split, "--lr", "0.1", code=2)
    assert "lr" in one_line(result)


# -- encode -------------------------------------------------------------------------------------
def test_encode_writes_latents_matching_the_source(latents, data, vae_run):
    source, encoded = Dataset.open(data), Dataset.open(latents)
    assert encoded.kind == "latent" and encoded.manifest.formats == ["h5", "mcap"]
    assert [(e.id, e.frames, e.dt) for e in encoded.clips] == [
        (e.id, e.frames, e.dt) for e in source.clips]
    assert [(e.license, e.citation, e.source) for e in encoded.clips] == [
        (e.license, e.citation, e.source) for e in source.clips]
    trained = load_run(vae_run)
    assert encoded.manifest.provenance == {
        "source_dataset": str(data.resolve()),
        "data_manifest_sha256": source.manifest_sha256,
        "encoder_run": str(vae_run.resolve()), "encoder_kind": "vae",
        "encoder_checkpoint_sha256": trained.checkpoint_sha256}
    clip = encoded.read_clip("SYN_B")
    assert clip.arrays["mean"].shape == (60, 4) and (clip.arrays["std"] > 0).all()
    np.testing.assert_allclose(clip.arrays["latent"], np.tanh(clip.arrays["mean"]), atol=1e-6)
    mcap = encoded.read_clip("SYN_B", format="mcap")
    for name in ("mean", "std", "latent"):
        np.testing.assert_array_equal(mcap.arrays[name], clip.arrays[name])
    assert validate(latents).ok


def test_latent_provenance_records_absolute_paths(data, vae_run, monkeypatch):
    monkeypatch.chdir(data.parent)
    record = latent_provenance(Dataset.open(data.name), os.path.relpath(vae_run), "vae", "e" * 64)
    assert record["source_dataset"] == str(data.resolve())
    assert record["encoder_run"] == str(vae_run.resolve())


def test_encode_is_deterministic(work, latents, vae_run, data):
    again = work / "latents_again"
    invoke("encode", "--model", vae_run, "--data", data, "--out", again)
    first, second = Dataset.open(latents).manifest, Dataset.open(again).manifest
    assert [s.sha256 for s in first.shards] == [s.sha256 for s in second.shards]
    for shard in first.shards:
        assert (latents / shard.path).read_bytes() == (again / shard.path).read_bytes()
    invoke("encode", "--model", vae_run, "--out", again, code=2)  # exists


def test_interior_frames_equal_windowed_encoding(latents, vae_run, data):
    vae = load_run(vae_run).model
    reach = encoder_receptive_field(vae.config)
    assert reach == 4  # 1 conv + 1 residual block (2 convs) + 1 conv, kernel 3
    windows = MotionWindows(data, ["vae_features"], window=16, stride=5, pad=False,
                            statistics={"vae_features": (vae.feature_mean.numpy(),
                                                         vae.feature_std.numpy())})
    batch = windows.batch(np.arange(len(windows)))
    with torch.no_grad():
        mean, std = vae.encode(batch["vae_features"], batch["mask"])
    encoded = Dataset.open(latents)
    whole = {clip_id: encoded.read_clip(clip_id).arrays for clip_id in encoded.clip_ids}
    inner = slice(reach, 16 - reach)
    for i, (segment, start) in enumerate(zip(batch["segment"], batch["start"])):
        clip_id = windows.segments[int(segment)].clip_id
        frames = slice(int(start) + reach, int(start) + 16 - reach)
        np.testing.assert_allclose(mean[i, inner].numpy(), whole[clip_id]["mean"][frames],
                                   atol=1e-5)
        np.testing.assert_allclose(std[i, inner].numpy(), whole[clip_id]["std"][frames],
                                   rtol=1e-5)
    # the window edges do differ: the whole clip sees frames the window lacks
    first_clip = windows.segments[int(batch["segment"][1])].clip_id
    start = int(batch["start"][1])
    assert not np.allclose(mean[1, 0].numpy(), whole[first_clip]["mean"][start], atol=1e-5)


def test_encode_refuses_another_dataset_unless_allowed(work, vae_run, other_data):
    result = invoke("encode", "--model", vae_run, "--data", other_data, "--out",
                    work / "latents_other", code=1)
    message = one_line(result)
    assert str(vae_run.resolve()) in message and str(other_data.resolve()) in message
    invoke("encode", "--model", vae_run, "--data", other_data, "--out", work / "latents_other",
           "--allow-other-data")
    assert Dataset.open(work / "latents_other").manifest.provenance["source_dataset"] == str(
        other_data.resolve())


# -- train prior --------------------------------------------------------------------------------
def test_train_prior_reports_nll_and_baselines_with_provenance(prior_run, latents):
    metrics = json.loads((prior_run / "metrics.json").read_text())
    for key in ("val_nll_per_dim", "baseline_standard_normal_nll_per_dim",
                "baseline_fitted_gaussian_nll_per_dim"):
        assert np.isfinite(metrics[key]), key
    assert metrics["val_frames"] > 0
    assert_picture(prior_run / "curves.png")
    config = json.loads((prior_run / "config.json").read_text())
    assert config["latents"] == str(latents.resolve())
    assert config["model"]["latent_dim"] == 4 and config["model"]["num_components"] == 2
    assert config["model"]["entropy_weight"] == 0.2  # the humanoid prior for VAE latents
    encoded = Dataset.open(latents)
    state = load_checkpoint(prior_run / "checkpoints" / "final.pt")
    assert state["provenance"] == {
        "latents_manifest_sha256": encoded.manifest_sha256,
        "encoder_checkpoint_sha256": encoded.manifest.provenance["encoder_checkpoint_sha256"],
        "data_manifest_sha256": encoded.manifest.provenance["data_manifest_sha256"]}


def test_prior_defaults_follow_the_encoder_kind(tmp_path):
    from mocapkit.clip import Clip
    from mocapkit.data.latents import latent_features
    from mocapkit.pipelines.representation import default_prior_config

    with DatasetWriter(tmp_path / "bc_latents", "latent", latent_features(8), formats=("h5",),
                       provenance={"encoder_kind": "bc"}) as writer:
        values = np.zeros((5, 8), np.float32)
        writer.add(Clip("ep0", 1.0, {"mean": values, "std": values + 1, "latent": values}))
    model = default_prior_config(tmp_path / "bc_latents").model
    assert (model.latent_dim, model.num_layers, model.num_components, model.entropy_weight,
            model.d_model) == (8, 2, 4, 0.01, 256)


# -- sample -------------------------------------------------------------------------------------
def test_sample_writes_valid_continuations_with_plausibility(work, prior_run, vae_run, data):
    out = work / "samples"
    result = invoke("sample", "--prior", prior_run, "--from", "SYN_A:40", "--seconds", "0.3",
                    "--count", "2", "--out", out)
    assert "SYN_A_from40" in result.output
    samples = Dataset.open(out)
    assert samples.kind == "motion" and samples.manifest.formats == ["h5", "mcap"]
    assert samples.clip_ids == ["SYN_A_from40_sample00", "SYN_A_from40_sample01"]
    assert all(e.frames == 8 + 10 for e in samples.clips)  # context (seq_len 8) + 0.3 s
    assert validate(out).ok
    real = Dataset.open(data).read_clip("SYN_A", ["qpos"], full_precision=True).arrays["qpos"]
    first = samples.read_clip("SYN_A_from40_sample00", ["qpos"], full_precision=True)
    second = samples.read_clip("SYN_A_from40_sample01", ["qpos"], full_precision=True)
    np.testing.assert_array_equal(first.arrays["qpos"][:8], real[32:40])
    assert not np.allclose(first.arrays["qpos"][8:], second.arrays["qpos"][8:])
    # the root continues from the last context pose: one frame's step, not a jump
    step = np.linalg.norm(first.arrays["qpos"][8, :2] - real[39, :2])
    assert step < 0.2
    report = samples.manifest.clips[0].report
    assert report["context_frames"] == 8 and report["continuation_frames"] == 10
    for key in ("joint_limit_violation_frames", "max_joint_limit_violation_deg",
                "foot_skate_cm_per_s", "ground_offset_cm", "max_penetration_cm"):
        assert np.isfinite(report[key]), key
    assert first.license == Dataset.open(data).manifest.clip("SYN_A").license
    assert samples.manifest.provenance["prior_checkpoint_sha256"] == load_run(
        prior_run).checkpoint_sha256
    settings = samples.manifest.config["sample"]  # --vae / --data from the prior's latents
    assert (settings["vae"], settings["data"]) == (str(vae_run.resolve()), str(data.resolve()))
    for clip_id in samples.clip_ids:  # per sample: its root path beside the real clip's, and
        assert_picture(out / "figures" / f"{clip_id}_paths.png")  # a filmstrip
        assert_picture(out / "figures" / f"{clip_id}_filmstrip.png", min_width=800)


def test_plot_draws_any_motion_clip(data, tmp_path):
    invoke("plot", data, "--out", tmp_path / "first.png")
    assert_picture(tmp_path / "first.png", min_width=800, min_height=500)
    invoke("plot", data, "--clip", "SYN_A", "--out", tmp_path / "a.png")
    assert_picture(tmp_path / "a.png", min_width=800, min_height=500)
    assert "no such clip" in one_line(invoke("plot", data, "--clip", "NOPE", "--out",
                                             tmp_path / "b.png", code=2))


def test_sample_is_reproducible_and_can_omit_the_context(work, prior_run):
    args = ["sample", "--prior", prior_run, "--from", "SYN_B:30", "--seconds", "0.15", "--count",
            "1", "--seed", "3"]
    invoke(*args, "--out", work / "s1")
    invoke(*args, "--out", work / "s2", "--without-context")
    with_context = Dataset.open(work / "s1").read_clip("SYN_B_from30_sample00", ["qpos"])
    without = Dataset.open(work / "s2").read_clip("SYN_B_from30_sample00", ["qpos"])
    assert len(without.arrays["qpos"]) == 5
    np.testing.assert_array_equal(with_context.arrays["qpos"][8:], without.arrays["qpos"])


def test_joint_limit_report_counts_out_of_range_hinges():
    from mocapkit.kinematics.plausibility import joint_limit_report

    _, index = v2020.shared_model()
    qpos = np.tile(v2020.rest_qpos(), (4, 1))
    qpos[:, 7:] = index.joint_range.mean(axis=1)  # (the rest pose is outside a few ranges)
    qpos[1, 7] = index.joint_range[0, 1] + np.radians(5.0)
    qpos[2, 8:10] = index.joint_range[1:3, 0] - np.radians(1.0)
    report = joint_limit_report(qpos, index.joint_range)
    assert report["joint_limit_violation_frames"] == 2
    assert report["joint_limit_violation_values"] == 3
    assert report["max_joint_limit_violation_deg"] == pytest.approx(5.0)


# -- provenance ---------------------------------------------------------------------------------
def test_sample_with_latents_of_another_dataset_is_exit_1(work, prior_run, latents, other_data):
    result = invoke("sample", "--prior", prior_run, "--data", other_data, "--from", "SYN_A:40",
                    "--seconds", "0.1", "--out", work / "bad1", code=1)
    message = one_line(result)
    assert str(latents.resolve()) in message and str(other_data.resolve()) in message
    assert not (work / "bad1").exists()


def test_sample_with_a_prior_of_another_vae_is_exit_1(work, prior_run, data):
    other_vae = work / "vae_other"
    invoke("train", "vae", "--data", data, "--out", other_vae, *tiny_vae(steps=2, seed=1))
    result = invoke("sample", "--prior", prior_run, "--vae", other_vae, "--from", "SYN_A:40",
                    "--seconds", "0.1", "--out", work / "bad2", code=1)
    message = one_line(result)
    assert str(prior_run.resolve()) in message and str(other_vae.resolve()) in message
    assert "encoder checkpoint" in message


def test_bad_context_is_a_usage_error(work, prior_run):
    for context in ("SYN_A", "NOPE:3", "SYN_A:999"):
        invoke("sample", "--prior", prior_run, "--from", context, "--seconds", "0.1",
               "--out", work / "bad3", code=2)


# -- data parallel (~10 s: two fresh processes) ---------------------------------------------------
def test_two_process_gloo_train_vae_under_torchrun(tmp_path, data):
    run = tmp_path / "ddp"
    env = dict(os.environ, OMP_NUM_THREADS="1")
    completed = subprocess.run(
        [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "2",
         "-m", "mocapkit.cli.app", "train", "vae", "--data", str(data), "--out", str(run),
         *tiny_vae()], capture_output=True, text=True, timeout=300, env=env)
    assert completed.returncode == 0, completed.stderr[-3000:]
    rows = read_log(run)
    assert [int(r["step"]) for r in rows] == list(range(1, 7))
    assert float(rows[0]["samples_per_s"]) > 0
    assert load_checkpoint(run / "checkpoints" / "final.pt")["step"] == 6
    metrics = json.loads((run / "metrics.json").read_text())
    assert np.isfinite(metrics["val_mpjpe_cm"])
