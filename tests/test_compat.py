"""Runs and datasets written by earlier mocapkit (tests/data/legacy/, made by make_legacy.py at
commit dba59aa) still load, and compute what that code computed."""

from __future__ import annotations

import dataclasses
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from mocapkit.runs import load_run
from mocapkit.shards.dataset import Dataset
from mocapkit.shards.validate import validate

from conftest import bundled_cmu_source

LEGACY = Path(__file__).parent / "data" / "legacy"


@pytest.fixture(scope="module")
def expected() -> dict[str, np.ndarray]:
    return dict(np.load(LEGACY / "expected.npz"))


@pytest.fixture
def legacy(tmp_path) -> Path:
    """A copy (loading may not write into the repository)."""
    copy = tmp_path / "legacy"
    shutil.copytree(LEGACY, copy)
    return copy


def test_an_old_latent_dataset_opens_and_validates(legacy):
    dataset = Dataset.open(legacy / "latents")
    assert dataset.kind == "latent" and dataset.clip_ids == ["CMU_001_01"]
    clip = dataset.read_clip("CMU_001_01")
    assert clip.arrays["latent"].shape == (40, 4)
    np.testing.assert_array_equal(clip.arrays["latent"], np.tanh(clip.arrays["mean"]))
    assert validate(legacy / "latents").ok


def test_old_vae_and_prior_runs_load_and_compute_the_same(legacy, expected):
    vae = load_run(legacy / "vae").model
    features = torch.from_numpy(expected["vae_features"])
    with torch.no_grad():
        mean, std = vae.encode((features - vae.feature_mean) / vae.feature_std)
    np.testing.assert_allclose(mean.numpy(), expected["vae_mean"], rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(std.numpy(), expected["vae_std"], rtol=1e-6, atol=1e-6)
    prior = load_run(legacy / "prior").model
    latents = torch.from_numpy(expected["prior_latents"])
    with torch.no_grad():
        nll = prior.nll_per_dim(torch.atanh(latents.clamp(-0.99, 0.99)))
    np.testing.assert_allclose(nll.numpy(), expected["prior_nll"], rtol=1e-5, atol=1e-6)


def test_an_old_bc_run_loads_and_acts_the_same(legacy, expected):
    bc = load_run(legacy / "bc").model
    with torch.no_grad():
        mean, _ = bc.encode(torch.from_numpy(expected["bc_future"]))
        action = bc.act(torch.from_numpy(expected["bc_history"]), torch.tanh(mean))
    np.testing.assert_allclose(mean.numpy(), expected["bc_latent_mean"], rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(action.numpy(), expected["bc_action"], rtol=1e-6, atol=1e-6)


def test_an_old_lowlevel_run_loads_and_acts_the_same(legacy, expected):
    policy = load_run(legacy / "lowlevel")
    with torch.no_grad():
        mean = policy.model(torch.from_numpy(expected["lowlevel_vector"])).mean
    np.testing.assert_allclose(mean.numpy(), expected["lowlevel_mean"], rtol=1e-6, atol=1e-6)


def test_an_old_highlevel_run_loads_acts_and_resumes_to_the_same_figures(legacy):
    """tests/data/legacy/highlevel: made by make_legacy_highlevel.py at 1cc52e6, stopped at 40
    of 60 samples."""
    from mocapkit.highlevel.config import HighLevelTrainConfig
    from mocapkit.highlevel.trainer import HighLevelData, fit_highlevel
    from mocapkit.train.run_dir import RunDir
    from mocapkit.train.trainer import train

    expected = dict(np.load(LEGACY / "expected_highlevel.npz"))
    run = load_run(legacy / "highlevel")
    with torch.no_grad():
        latents = run.model.act(torch.as_tensor(expected["stacks"]), deterministic=True)
    np.testing.assert_allclose(latents.numpy(), expected["latents"], atol=1e-6)
    config = RunDir(legacy / "highlevel").read_config(HighLevelTrainConfig)
    config = dataclasses.replace(config, samples=60)
    metrics = train(fit_highlevel, config, HighLevelData(), legacy / "highlevel", resume=True)
    assert metrics["samples"] == 60
    assert metrics["eval_return_mean"] == pytest.approx(float(expected["return_mean_60"]),
                                                        rel=1e-6)


def test_an_old_pipeline_folder_skips_every_finished_stage_wherever_it_lies(tmp_path):
    """tests/data/legacy/pipeline.tar.xz (make_legacy_pipeline.py): a `run humanoid` folder
    through encode, unpacked somewhere else than it was made. Today's code, given the
    folder's own config.json, skips all three stages; a changed setting is still noticed."""
    import json
    import tarfile

    from mocapkit.errors import UsageError
    from mocapkit.pipelines import humanoid

    with tarfile.open(LEGACY / "pipeline.tar.xz") as archive:
        archive.extractall(tmp_path / "moved", filter="data")
    source = bundled_cmu_source(tmp_path / "elsewhere" / "source")
    out = tmp_path / "moved" / "pipeline"
    settings = {**json.loads((out / "config.json").read_text()),
                "sources": [str(source)], "out": str(out)}
    stages = ["convert", "train_vae", "encode"]
    outcomes = humanoid.run(humanoid.HumanoidConfig(**settings), stages, log=lambda _: None)
    assert [o.status for o in outcomes][:3] == ["skipped"] * 3
    assert outcomes[0].outputs == {"data": str(out / "data")}

    changed = {**settings, "vae": {**settings["vae"], "steps": 3}}
    with pytest.raises(UsageError, match=r"\[train_vae\] its settings or inputs changed"):
        humanoid.run(humanoid.HumanoidConfig(**changed), stages, log=lambda _: None)
