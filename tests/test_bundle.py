"""The humanoid bundle (`mocapkit.bundle`) and ``shipped`` in every command that takes it:
slim float16 runs that load and act like the originals, with their provenance relinked."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from mocapkit import provenance
from mocapkit.bundle import write_bundle
from mocapkit.cli.app import app
from mocapkit.errors import ProvenanceError, UsageError
from mocapkit.fileio import sha256_file
from mocapkit.runs import SHIPPED_ROOT_VARIABLE, load_run, locate_run

runner = CliRunner()


def test_shipped_names_one_humanoid_kind_and_says_when_none_ships(tmp_path, monkeypatch):
    monkeypatch.setenv(SHIPPED_ROOT_VARIABLE, str(tmp_path / "nothing"))
    with pytest.raises(UsageError, match="no humanoid lowlevel ships"):
        locate_run("shipped", "lowlevel", "--lowlevel ")
    with pytest.raises(UsageError, match="ships a humanoid lowlevel, vae, prior only"):
        locate_run("shipped", "bc", "--lowlevel ")
    assert locate_run(tmp_path, "lowlevel") == tmp_path  # anything else is a path


@pytest.fixture(scope="module")
def bundle(humanoid_models, tmp_path_factory):
    out = tmp_path_factory.mktemp("bundle") / "humanoid"
    sizes = write_bundle(humanoid_models / "lowlevel", humanoid_models / "vae",
                         humanoid_models / "prior", out, "mocapkit run humanoid ...\n")
    return out, sizes


@pytest.mark.slow
def test_the_bundle_is_slim_and_relinked(bundle, humanoid_models):
    out, sizes = bundle
    assert {"command.txt", "vae/data.json", "lowlevel/checkpoints/final.pt",
            "prior/config.json", "vae/metrics.json"} <= set(sizes)
    state = torch.load(out / "lowlevel" / "checkpoints" / "final.pt", weights_only=True)
    assert set(state) == {"model", "step", "config", "provenance"}  # no optimiser state
    matrices = [v for v in state["model"].values() if v.ndim >= 2]
    assert matrices and all(v.dtype == torch.float16 for v in matrices)
    assert all(v.dtype != torch.float16 for v in state["model"].values() if v.ndim < 2)
    original = humanoid_models / "lowlevel" / "checkpoints" / "final.pt"
    assert sizes["lowlevel/checkpoints/final.pt"] < 0.6 * original.stat().st_size
    vae_sha = sha256_file(out / "vae" / "checkpoints" / "final.pt")
    for kind in ("lowlevel", "prior"):
        recorded = torch.load(out / kind / "checkpoints" / "final.pt", weights_only=True)
        assert recorded["provenance"][provenance.ENCODER_CHECKPOINT] == vae_sha
    assert json.loads((out / "lowlevel" / "config.json").read_text())["latents"] is None
    summary = json.loads((out / "vae" / "data.json").read_text())
    assert summary["clip_ids"] and 0.0 < summary["max_root_speed"] < 5.0


@pytest.mark.slow
def test_a_bundle_of_runs_that_do_not_belong_together_is_refused(humanoid_models, tmp_path):
    with pytest.raises(UsageError, match="a lowlevel run, not a prior run"):
        write_bundle(humanoid_models / "lowlevel", humanoid_models / "vae",
                     humanoid_models / "lowlevel", tmp_path / "b", "")
    other = tmp_path / "other-prior"  # a prior whose latents came from another VAE
    shutil.copytree(humanoid_models / "prior", other)
    final = other / "checkpoints" / "final.pt"
    state = torch.load(final, weights_only=True)
    state["provenance"][provenance.ENCODER_CHECKPOINT] = "0" * 64
    torch.save(state, final)
    with pytest.raises(ProvenanceError, match="not trained on the latents"):
        write_bundle(humanoid_models / "lowlevel", humanoid_models / "vae", other,
                     tmp_path / "b", "")
    assert not (tmp_path / "b").exists()


@pytest.mark.slow
def test_shipped_loads_and_acts_like_the_original(bundle, humanoid_models, monkeypatch):
    monkeypatch.setenv(SHIPPED_ROOT_VARIABLE, str(bundle[0]))
    shipped, original = load_run("shipped", expect="lowlevel"), load_run(
        humanoid_models / "lowlevel", expect="lowlevel")
    observations = torch.randn(5, original.layout.size)
    with torch.no_grad():
        np.testing.assert_allclose(shipped.model(observations).mean,
                                   original.model(observations).mean, atol=2e-2)
    assert load_run("shipped", expect="prior").config.latents is None


@pytest.mark.slow
def test_every_humanoid_command_takes_shipped(bundle, humanoid_models, tmp_path, monkeypatch):
    monkeypatch.setenv(SHIPPED_ROOT_VARIABLE, str(bundle[0]))
    data = str(humanoid_models / "data")
    report = runner.invoke(app, ["lowlevel-report", "shipped", "--data", data, "--out",
                                 str(tmp_path / "report"), "--episodes", "1", "--prior",
                                 "shipped"])
    assert report.exit_code == 0, report.output
    figures = json.loads((tmp_path / "report" / "report.json").read_text())
    assert figures["per_clip"]
    decoded = figures["decoded_references"]  # the shipped VAE and prior made references
    assert set(decoded) == {"vae_decoded", "prior_sampled"}
    for kind in decoded.values():
        assert kind["episodes"] >= 1 and 0.0 < kind["reward_per_step"] <= 1.45
    plan = runner.invoke(app, ["plan", "--task", "gotosphere", "--prior", "shipped",
                               "--lowlevel", "shipped", "--out", str(tmp_path / "plan"),
                               "--episodes", "1", "--episode-steps", "8", "--candidates", "4",
                               "--horizon", "16"])
    assert plan.exit_code == 0, plan.output
    metrics = json.loads((tmp_path / "plan" / "metrics.json").read_text())
    assert metrics["max_root_speed"] == pytest.approx(
        json.loads((bundle[0] / "vae" / "data.json").read_text())["max_root_speed"])
    clip = json.loads((humanoid_models / "data" / "manifest.json").read_text())["clips"][0]
    sample = runner.invoke(app, ["sample", "--prior", "shipped", "--data", data, "--out",
                                 str(tmp_path / "samples"), "--seconds", "0.3", "--from",
                                 f"{clip['id']}:40", "--count", "1"])
    assert sample.exit_code == 0, sample.output
    high = runner.invoke(app, ["train", "highlevel", "--task", "gototargets", "--lowlevel",
                               "shipped", "--prior", "shipped", "--integration", "options",
                               "--samples", "10", "--eval-every", "10", "--eval-episodes", "1",
                               "--max-steps", "5", "--out", str(tmp_path / "high")])
    assert high.exit_code == 0, high.output
    saved = json.loads((tmp_path / "high" / "config.json").read_text())
    assert (saved["lowlevel"], saved["prior"]) == ("shipped", "shipped")  # portable
    no_data = runner.invoke(app, ["sample", "--prior", "shipped", "--out",
                                  str(tmp_path / "samples2"), "--seconds", "0.3", "--from",
                                  f"{clip['id']}:40"])
    assert no_data.exit_code == 2 and "--data is required" in no_data.output


@pytest.mark.slow
def test_the_quickstart_ends_with_the_shipped_controller_on_the_walk(bundle, tmp_path,
                                                                      monkeypatch, capsys):
    from mocapkit.cli.humanoid import _show_shipped_controller

    monkeypatch.setenv(SHIPPED_ROOT_VARIABLE, str(bundle[0]))
    _show_shipped_controller(tmp_path)
    text = capsys.readouterr().out
    assert "shipped controller on DM_humanoid3d_walk" in " ".join(text.split())
    assert str(tmp_path / "shipped-report" / "tracking.png") in "".join(text.split())
    assert (tmp_path / "shipped-report" / "tracking.png").stat().st_size > 0
    monkeypatch.setenv(SHIPPED_ROOT_VARIABLE, str(tmp_path / "none"))
    _show_shipped_controller(tmp_path / "other")
    assert "none ships yet" in capsys.readouterr().out


@pytest.mark.slow
def test_decoded_references_start_at_the_clip_and_are_tracking_references(humanoid_models):
    from mocapkit.envs.references import REFERENCE_ARRAYS
    from mocapkit.models.vae import VAE_FEATURES_KEY
    from mocapkit.pipelines.lowlevel_report import decoded_references
    from mocapkit.shards.dataset import Dataset

    dataset = Dataset.open(humanoid_models / "data")
    clip = next(dataset.iter_clips([*REFERENCE_ARRAYS, VAE_FEATURES_KEY], full_precision=True))
    vae, prior = (load_run(humanoid_models / kind) for kind in ("vae", "prior"))
    latent = Dataset.open(humanoid_models / "latents").read_clip(
        clip.clip_id, ["latent"]).arrays["latent"]
    made = decoded_references(vae, [clip], [latent], [clip.arrays[VAE_FEATURES_KEY]], prior,
                              seconds=1.0)
    (decoded,), (decoded_latents,) = made["vae_decoded"]
    assert decoded.num_frames == clip.num_frames == len(decoded_latents)
    np.testing.assert_allclose(decoded.arrays["position"][0, :2], clip.arrays["position"][0, :2])
    assert set(REFERENCE_ARRAYS) <= set(decoded.arrays)
    (sampled,), (sampled_latents,) = made["prior_sampled"]
    assert sampled.num_frames == len(sampled_latents) == 32 + round(1.0 / clip.dt)
    assert np.abs(sampled_latents).max() <= 1.0
