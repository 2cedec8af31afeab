"""What `train vae --preset cpu` adds to the paper's VAE training: the FK terms on every k-th
frame, the annealed auxiliary terms (feature MSE, integrated heading), the cosine learning-rate
schedule, the windowed heading metric, the presets; and a slow test that it learns."""

from __future__ import annotations

import dataclasses
import gzip
import json
import math

import numpy as np
import pytest
import torch
from test_vae import DT, smooth_clip
from typer.testing import CliRunner

from mocapkit.cli.app import app
from mocapkit.errors import UsageError
from mocapkit.kinematics.vae_features import FEATURE_SLICES, feature_statistics, vae_features
from mocapkit.models.vae import (
    MotionVAE,
    VAEConfig,
    annealed_weight,
    reconstruction_metrics,
    select_frames,
    windowed_root_orientation_error_deg,
)
from mocapkit.shards.dataset import Dataset
from mocapkit.train.config import (
    VAE_PRESETS,
    TrainConfig,
    VAETrainConfig,
    config_from_dict,
    config_to_dict,
    vae_preset,
)
from mocapkit.train.loop import learning_rate

YAW_RATE = FEATURE_SLICES["yaw_rate"].start


@pytest.fixture(scope="module")
def clips() -> tuple[torch.Tensor, np.ndarray, np.ndarray]:
    """(2, 64, 66) float32 normalized features of two smooth clips and their statistics."""
    raw = np.stack([vae_features(smooth_clip(64, seed=s), DT) for s in (0, 1)])
    mean, std = feature_statistics(raw.reshape(-1, raw.shape[-1]))
    return torch.as_tensor((raw - mean) / std, dtype=torch.float32), mean, std


def make_vae(clips, **config) -> MotionVAE:
    _, mean, std = clips
    torch.manual_seed(0)
    return MotionVAE(VAEConfig(channels=16, num_res_blocks=1, **config), torch.as_tensor(mean),
                     torch.as_tensor(std))


def forward(vae: MotionVAE, features: torch.Tensor) -> dict[str, torch.Tensor]:
    torch.manual_seed(1)
    return vae(features)


# -- schedules ----------------------------------------------------------------------------------
def test_annealed_weight_decays_linearly_to_zero():
    assert [annealed_weight(2.0, 100, s) for s in (0, 25, 50, 100, 150)] == [2.0, 1.5, 1.0, 0, 0]
    assert annealed_weight(0.3, 0, 10_000) == 0.3  # 0 steps: constant


def test_cosine_learning_rate_after_warm_up():
    config = TrainConfig(steps=1001, lr=1e-3, warmup_steps=100, lr_schedule="cosine",
                         lr_final_fraction=0.1)
    assert learning_rate(config, 0) == pytest.approx(1e-5)  # warm-up: lr / 100
    assert learning_rate(config, 49) == pytest.approx(5e-4)
    assert learning_rate(config, 100) == pytest.approx(1e-3)  # the cosine's top
    midpoint = 100 + (1000 - 100) // 2
    assert learning_rate(config, midpoint) == pytest.approx(1e-3 * (0.1 + 0.9 * 0.5))
    assert learning_rate(config, 1000) == pytest.approx(1e-4)  # the last step: the final lr
    quarter = 100 + (1000 - 100) // 4
    assert learning_rate(config, quarter) == pytest.approx(
        1e-3 * (0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi / 4))))
    constant = dataclasses.replace(config, lr_schedule="constant")
    assert learning_rate(constant, 100) == learning_rate(constant, 1000) == 1e-3


def test_schedule_settings_validate_themselves():
    with pytest.raises(UsageError, match="lr_schedule"):
        TrainConfig(lr_schedule="linear")
    with pytest.raises(UsageError, match="lr_final_fraction"):
        TrainConfig(lr_final_fraction=1.5)
    with pytest.raises(UsageError, match="loss_frame_stride"):
        VAEConfig(loss_frame_stride=0)
    with pytest.raises(UsageError, match="feature_loss_weight"):
        VAEConfig(feature_loss_weight=-1.0)


# -- loss terms ---------------------------------------------------------------------------------
def test_loss_frames_are_every_kth_frame_from_a_phase_per_window(clips):
    vae = make_vae(clips, loss_frame_stride=4)
    torch.manual_seed(0)
    frames = vae.loss_frames(8, 64)
    assert frames.shape == (8, 16)
    assert (frames.diff(dim=1) == 4).all()
    assert ((frames[:, 0] >= 0) & (frames[:, 0] < 4)).all() and frames.max() <= 63
    assert len(set(frames[:, 0].tolist())) > 1  # phases differ between windows
    assert make_vae(clips).loss_frames(8, 64) is None  # stride 1: every frame


def test_strided_terms_are_the_papers_terms_on_those_frames_and_average_to_them(clips):
    """Each phase's terms equal the full-frame terms at its frames; the mean over the 4 phases
    is the paper's per-frame mean (what the random phase estimates without bias)."""
    features = clips[0]
    vae = make_vae(clips, loss_frame_stride=4)
    out = forward(vae, features)
    full_reference, full_pose = vae.loss_poses(features, out["reconstruction"], None, None)
    full = vae.loss_terms(features, None, out, full_reference, full_pose, None)
    per_frame = vae.reconstruction_terms(full_reference, full_pose)
    by_phase = []
    for phase in range(4):
        frames = (phase + 4 * torch.arange(16)).expand(2, 16)
        reference, pose = vae.loss_poses(features, out["reconstruction"], None, frames)
        terms = vae.loss_terms(features, None, out, reference, pose, frames)
        torch.testing.assert_close(terms["recon"], select_frames(per_frame["recon"],
                                                                 frames).mean())
        by_phase.append(terms)
    for name in ("recon", "d_jpos", "d_jrot", "r_root", "r_app", "r_bq"):
        torch.testing.assert_close(torch.stack([t[name] for t in by_phase]).mean(), full[name])
    torch.testing.assert_close(by_phase[0]["kl"], full["kl"])  # KL: every frame, always


def test_feature_term_is_the_normalized_mse_with_its_annealed_weight(clips):
    features = clips[0]
    vae = make_vae(clips, feature_loss_weight=2.0, feature_loss_steps=100)
    out = forward(vae, features)
    reference, pose = vae.loss_poses(features, out["reconstruction"], None, None)
    expected_mse = ((out["reconstruction"] - features) ** 2).mean()
    for step, weight in ((0, 2.0), (75, 0.5), (100, 0.0), (500, 0.0)):
        vae.set_training_step(step)
        terms = vae.loss_terms(features, None, out, reference, pose, None)
        torch.testing.assert_close(terms["feature_mse"], expected_mse)
        paper = terms["recon"] + 0.2 * terms["kl"]
        torch.testing.assert_close(terms["loss"], paper + weight * expected_mse)


def test_heading_term_integrates_the_yaw_rate_error(clips):
    """A reconstruction whose yaw rate is off by a constant 0.5 rad/s has a heading error of
    0.5 * dt * t rad at frame t of the window (t = 0: both start at yaw 0)."""
    features = clips[0]
    vae = make_vae(clips, heading_loss_weight=0.5)
    off = features.clone()
    off[..., YAW_RATE] += 0.5 / vae.feature_std[YAW_RATE]
    error = vae.heading_error(features, off)
    expected = 0.5 * DT * torch.arange(64, dtype=torch.float32).expand(2, 64)
    torch.testing.assert_close(error, expected, atol=1e-5, rtol=1e-5)
    mask = torch.ones(2, 64, dtype=torch.bool)
    mask[1, 32:] = False  # padded frames add no more error (and are left out of means)
    torch.testing.assert_close(vae.heading_error(features, off, mask)[1, 32:],
                               torch.full((32,), 0.5 * DT * 32), atol=1e-5, rtol=1e-5)
    out = dict(forward(vae, features), reconstruction=off)
    reference, pose = vae.loss_poses(features, off, None, None)
    terms = vae.loss_terms(features, None, out, reference, pose, None)
    torch.testing.assert_close(terms["heading_error"], expected.mean())
    torch.testing.assert_close(terms["loss"], terms["recon"] + 0.2 * terms["kl"]
                               + 0.5 * expected.mean())


def test_joint_offsets_shift_each_windows_hinges_by_one_draw(clips):
    """Only the 56 hinge features move, by one offset per window and hinge (the same at every
    frame), drawn with the configured std; eval mode and std 0 leave windows as they are."""
    features = clips[0].repeat(200, 1, 1)  # 400 windows of 64 frames
    joints = FEATURE_SLICES["joints"]
    vae = make_vae(clips, joint_offset_std=0.5)
    torch.manual_seed(3)
    shifted = vae.augment(features)
    offset = shifted - features
    rest = torch.ones(features.shape[-1], dtype=torch.bool)
    rest[joints] = False
    assert (offset[..., rest] == 0).all()
    torch.testing.assert_close(offset[..., joints], offset[:, :1, joints].expand(-1, 64, -1))
    per_window = offset[:, 0, joints]
    assert per_window.std().item() == pytest.approx(0.5, rel=0.05)
    assert per_window.mean().abs().item() < 0.02
    assert per_window[0].ne(per_window[1]).all()  # a fresh draw per window
    assert vae.eval().augment(features) is features
    assert make_vae(clips).augment(features) is features


def test_the_loop_tells_the_model_its_step(clips, tmp_path):
    """Over a short run the annealed weight reaches 0: the final loss is the paper's."""
    from mocapkit.train.distributed import DistContext
    from mocapkit.train.loop import train_loop
    from mocapkit.train.run_dir import RunDir

    vae = make_vae(clips, feature_loss_weight=1.0, feature_loss_steps=4)
    seen = []
    original = vae.set_training_step
    vae.set_training_step = lambda step: (seen.append(step), original(step))
    batch = {"vae_features": clips[0]}
    config = TrainConfig(steps=6, batch_size=2, device="cpu", warmup_steps=0, log_every=1)
    train_loop(vae, lambda start, stop: iter([batch] * (stop - start)), config,
               RunDir(tmp_path / "run"), DistContext())
    assert seen == list(range(6))
    assert vae.loss_weights()["feature_mse"] == 0.0


# -- the windowed heading metric -----------------------------------------------------------------
def test_windowed_root_orientation_error_on_a_hand_made_rotation():
    """Reference: a clip turning at 1 rad/s; reconstruction: the same with the yaw rate 0.1 rad/s
    too high (tilt and everything else equal), so at frame t the whole-clip error is 0.1 dt t
    and the windowed error 0.1 dt (t mod 256), in radians (at most 103 degrees: no wrap)."""
    frames = 600
    reference = torch.as_tensor(vae_features(smooth_clip(frames, seed=2), DT))
    reference[:, YAW_RATE] = 1.0
    turned = reference.clone()
    turned[:, YAW_RATE] += 0.1
    t = torch.arange(frames, dtype=torch.float64)
    windowed = windowed_root_orientation_error_deg(reference, turned, DT)
    np.testing.assert_allclose(windowed.numpy(), np.rad2deg(0.1 * DT * (t % 256)).numpy(),
                               atol=1e-6)
    whole = windowed_root_orientation_error_deg(reference, turned, DT, window=frames)
    np.testing.assert_allclose(whole.numpy(), np.rad2deg(0.1 * DT * t).numpy(), atol=1e-6)
    assert windowed.mean() < 0.5 * whole.mean()


def test_reconstruction_metrics_report_both_heading_figures(clips):
    features, _, _ = clips
    vae = make_vae(clips)
    clip = torch.cat((features[0], features[1]))  # 128 frames
    whole = reconstruction_metrics(vae, [clip])
    windowed = reconstruction_metrics(vae, [clip], heading_window=32)
    assert windowed["window_root_orientation_error_deg"] > 0
    # one window as long as the clip is the whole-clip figure
    assert whole["window_root_orientation_error_deg"] == pytest.approx(
        reconstruction_metrics(vae, [clip], heading_window=128)[
            "window_root_orientation_error_deg"])
    assert whole["window_root_orientation_error_deg"] == pytest.approx(
        whole["root_orientation_error_deg"], rel=1e-4)


# -- presets ------------------------------------------------------------------------------------
def test_presets_paper_is_the_default_and_cpu_records_itself():
    assert vae_preset("paper") == VAETrainConfig()
    cpu = vae_preset("cpu")
    assert cpu.preset == "cpu" and cpu.model.loss_frame_stride > 1
    assert cpu.lr_schedule == "cosine" and cpu.model.feature_loss_weight > 0
    # the auxiliary term is gone well before the end: the final objective is the paper's
    assert 0 < cpu.model.feature_loss_steps < cpu.steps
    assert 0 < cpu.model.heading_loss_steps <= cpu.steps and cpu.model.joint_offset_std > 0
    assert vae_preset("cpu", steps=7, **{"model.kl_weight": 0.1}).steps == 7
    with pytest.raises(UsageError, match="--preset"):
        vae_preset("gpu")
    for name, settings in VAE_PRESETS.items():
        data = config_to_dict(vae_preset(name))
        assert data["preset"] == name
        assert config_from_dict(data, VAETrainConfig) == vae_preset(name)


def test_a_run_without_the_new_settings_loads_as_the_paper_preset():
    data = config_to_dict(VAETrainConfig())
    for key in ("preset", "lr_schedule", "lr_final_fraction"):
        del data[key]
    for key in ("loss_frame_stride", "feature_loss_weight", "feature_loss_steps",
                "heading_loss_weight", "heading_loss_steps", "joint_offset_std"):
        del data["model"][key]
    assert config_from_dict(data, VAETrainConfig) == VAETrainConfig()


def test_cli_preset_flags_override_and_resume_keeps_it(tmp_path):
    from mocapkit.kinematics.motion_arrays import MOTION_ARRAYS
    from mocapkit.shards.writer import DatasetWriter
    from mocapkit.sources.synthetic import synthetic_clip

    data = tmp_path / "data"
    with DatasetWriter(data, "motion", MOTION_ARRAYS, formats=("h5",)) as writer:
        writer.add(synthetic_clip("SYN_0", 40, seed=0))
    run = tmp_path / "run"
    runner = CliRunner()
    result = runner.invoke(app, ["train", "vae", "--data", str(data), "--out", str(run),
                                 "--preset", "cpu", "--steps", "2", "--window", "16",
                                 "--batch-size", "2", "--channels", "8", "--res-blocks", "1",
                                 "--device", "cpu"])
    assert result.exit_code == 0, result.output
    config = json.loads((run / "config.json").read_text())
    cpu = vae_preset("cpu")
    assert config["preset"] == "cpu" and config["steps"] == 2 and config["window"] == 16
    assert config["lr"] == cpu.lr and config["lr_schedule"] == "cosine"
    assert config["model"]["loss_frame_stride"] == cpu.model.loss_frame_stride
    metrics = json.loads((run / "metrics.json").read_text())
    assert "val_window_root_orientation_error_deg" in metrics
    result = runner.invoke(app, ["train", "vae", "--resume", str(run), "--preset", "paper"])
    assert result.exit_code == 2 and "--preset" in result.output


# -- it learns ----------------------------------------------------------------------------------
@pytest.mark.slow
def test_cpu_preset_fits_two_bundled_excerpts(tmp_path):
    """`train vae --preset cpu` on two excerpts of the bundled CMU clip (frames 0-159 and
    170-329 at 0.03 s, 5 s each): within 400 steps of 16 windows of 64 frames the train MPJPE
    (whole excerpts, root frame) falls below 6 cm (an untrained VAE: ~30 cm)."""
    from mocapkit.kinematics.motion_arrays import MOTION_ARRAYS
    from mocapkit.shards.writer import DatasetWriter
    from mocapkit.sources.cmu import bundled_clip

    amc, asf = bundled_clip()
    (tmp_path / "01_01.amc").write_bytes(gzip.decompress(amc.read_bytes()))
    (tmp_path / "01.asf").write_bytes(gzip.decompress(asf.read_bytes()))
    runner = CliRunner()
    result = runner.invoke(app, ["convert", str(tmp_path / "01_01.amc"), "--out",
                                 str(tmp_path / "cmu"), "--format", "h5"])
    assert result.exit_code == 0, result.output
    excerpts = tmp_path / "excerpts"
    with DatasetWriter(excerpts, "motion", MOTION_ARRAYS, formats=("h5",)) as writer:
        clip = next(Dataset.open(tmp_path / "cmu").iter_clips(full_precision=True))
        for start in (0, 170):
            writer.add(dataclasses.replace(
                clip, clip_id=f"{clip.clip_id}_{start:04d}",
                arrays={k: v[start:start + 160] for k, v in clip.arrays.items()}))
    run = tmp_path / "vae"
    result = runner.invoke(app, [
        "train", "vae", "--data", str(excerpts), "--out", str(run), "--preset", "cpu",
        "--steps", "400", "--batch-size", "16", "--window", "64", "--feature-loss-steps", "200",
        "--val-clips", "CMU_001_01_0170:130-160", "--device", "cpu", "--threads", "1"])
    assert result.exit_code == 0, result.output
    metrics = json.loads((run / "metrics.json").read_text())
    assert metrics["train_mpjpe_cm"] < 6.0, metrics
