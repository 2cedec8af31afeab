"""CUDA smoke tests: one VAE step, one V-MPO update and one BC step through the real trainers on
``cuda``, their losses finite and their checkpoints loading back on the CPU. Skipped without a
CUDA device (CI has none)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from mocapkit.models.vae import VAEConfig
from mocapkit.offline.models import bc_config
from mocapkit.pipelines.offline import train_bc_stage
from mocapkit.rl.lowlevel import LowLevelData, LowLevelTrainConfig, fit_lowlevel
from mocapkit.rl.vmpo import VMPOConfig
from mocapkit.runs import load_run
from mocapkit.sources.synthetic import synthetic_clip
from mocapkit.train.config import VAETrainConfig
from mocapkit.train.trainer import train
from mocapkit.train.trainers import VAEData, fit_vae

from conftest import collect_and_import

pytestmark = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")


def _assert_trained_on_cuda(run) -> None:
    trained = load_run(run, "cpu")  # a CUDA checkpoint loads on the CPU
    assert all(p.device.type == "cpu" for p in trained.model.parameters())
    assert trained.config.device == "cuda"


def test_one_vae_step_on_cuda(tmp_path):
    windows = [{"vae_features": torch.randn(16, 66), "mask": torch.ones(16, dtype=torch.bool)}
               for _ in range(4)]
    config = VAETrainConfig(steps=1, batch_size=2, window=16, warmup_steps=0, device="cuda",
                            model=VAEConfig(channels=8, num_res_blocks=1))
    metrics = train(fit_vae, config, VAEData(windows, torch.zeros(66), torch.ones(66)),
                    tmp_path / "vae")
    assert np.isfinite(metrics["final_train_loss"])
    _assert_trained_on_cuda(tmp_path / "vae")


def test_one_vmpo_update_on_cuda(tmp_path):
    clips = [synthetic_clip("CLIP_A", 40, seed=1)]
    latents = [np.zeros((40, 4), np.float32)]
    config = LowLevelTrainConfig(steps=1, batch_size=2, hidden=16, layers=2, latent_dim=4,
                                 device="cuda", eval_envs=1, vmpo=VMPOConfig(unroll=4))
    metrics = train(fit_lowlevel, config, LowLevelData(clips, latents), tmp_path / "lowlevel")
    assert np.isfinite(metrics["final_train_loss"])
    _assert_trained_on_cuda(tmp_path / "lowlevel")


def test_one_bc_step_on_cuda(minari_root, tmp_path):
    data = collect_and_import("AntMaze_UMaze-v4", "cuda/antmaze-v0", tmp_path / "data",
                              episodes=2, max_steps=12, seed=0)
    config = bc_config("antmaze", steps=1, batch_size=8, device="cuda")
    metrics = train_bc_stage(config, data, tmp_path / "bc")
    assert np.isfinite(metrics["final_train_loss"])
    _assert_trained_on_cuda(tmp_path / "bc")
