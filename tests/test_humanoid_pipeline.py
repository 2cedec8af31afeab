"""`mocapkit run humanoid` / `quickstart`: the stages chained, resumable, on the bundled clip."""

from __future__ import annotations

import json

import pytest
from typer.testing import CliRunner

from mocapkit.cli.app import app
from mocapkit.errors import UsageError
from mocapkit.pipelines import humanoid
from mocapkit.shards.dataset import Dataset

from cli_helpers import assert_picture
from conftest import bundled_cmu_source

runner = CliRunner()
TINY = {"vae": {"steps": 4, "batch_size": 4, "window": 32, "checkpoint_every": 2,
                "model.channels": 16, "val_clips": "CMU_001_01:267-334"},
        "prior": {"steps": 3, "batch_size": 4, "checkpoint_every": 3, "model.seq_len": 16,
                  "model.d_model": 32, "model.num_layers": 1, "val_clips": "CMU_001_01:267-334"},
        "lowlevel": {"steps": 2, "batch_size": 4, "hidden": 32, "layers": 2, "eval_envs": 2,
                     "vmpo.unroll": 8},
        "sample_seconds": 0.6, "sample_count": 2}


@pytest.fixture
def source(tmp_path):
    return bundled_cmu_source(tmp_path / "source")


def test_pipeline_runs_every_stage_then_skips_them(source, tmp_path):
    out = tmp_path / "run"
    config = humanoid.HumanoidConfig(sources=[str(source)], out=str(out), device="cpu", **TINY)
    stages = ["convert", "train_vae", "encode", "train_prior", "sample"]
    outcomes = humanoid.run(config, stages, log=lambda line: None)
    assert [o.status for o in outcomes][:5] == ["ran"] * 5
    assert Dataset.open(out / "data").clip_ids == ["CMU_001_01"]
    assert Dataset.open(out / "latents").manifest.provenance["encoder_kind"] == "vae"
    vae_metrics = json.loads((out / "vae" / "metrics.json").read_text())
    assert {"train_mpjpe_cm", "val_mpjpe_cm"} <= set(vae_metrics)
    assert "val_nll_per_dim" in json.loads((out / "prior" / "metrics.json").read_text())
    samples = Dataset.open(out / "samples")
    assert len(samples.clip_ids) == 2 and samples.kind == "motion"
    assert json.loads((out / "config.json").read_text())["vae"]["steps"] == 4

    again = humanoid.run(config, stages, log=lambda line: None)
    assert [o.status for o in again][:5] == ["skipped"] * 5

    longer = humanoid.HumanoidConfig(sources=[str(source)], out=str(out), device="cpu",
                                     **{**TINY, "vae": {**TINY["vae"], "steps": 6}})
    # more VAE steps: the latents, prior and samples made from the old VAE exist, so the run
    # stops (issue 23: nothing finished is replaced unasked); --force moves them aside
    with pytest.raises(UsageError, match=r"\[train_vae\] its settings or inputs changed"):
        humanoid.run(longer, stages, log=lambda line: None)
    third = {o.name: o.status for o in humanoid.run(longer, stages, log=lambda line: None,
                                                     force=True)}
    assert third == {"convert": "skipped", "train_vae": "ran", "encode": "ran",
                     "train_prior": "ran", "sample": "ran", "train_lowlevel": "not selected"}
    rows = (out / "vae" / "log.csv").read_text().splitlines()
    assert rows[-1].startswith("6,")  # the VAE continued from step 4, not from scratch
    for old in ("vae.replaced-1", "latents.replaced-1", "prior.replaced-1"):
        assert (out / old).is_dir(), old  # the old outputs kept aside

    lowlevel = humanoid.run(longer, ["train_lowlevel"], log=lambda line: None)
    assert lowlevel[-1].status == "ran"
    metrics = json.loads((out / "lowlevel" / "metrics.json").read_text())
    assert {"eval_reward_per_step", "zero_action_reward_per_step"} <= set(metrics)


def test_unknown_stage_is_a_usage_error(source, tmp_path):
    result = runner.invoke(app, ["run", "humanoid", str(source), "--out",
                                 str(tmp_path / "o"), "--stages", "convert,dance"])
    assert result.exit_code == 2 and "dance" in result.output



@pytest.mark.parametrize("occupant", ["file", "foreign directory"])
def test_quickstart_refuses_an_out_it_did_not_write(tmp_path, occupant):
    out = tmp_path / "qs"
    if occupant == "file":
        out.write_text("not mine")
    else:
        out.mkdir()
        (out / "notes.txt").write_text("not mine")
    result = runner.invoke(app, ["quickstart", "--out", str(out)])
    assert result.exit_code == 2
    assert "is not a quickstart directory" in result.output
    assert not (tmp_path / "qs" / "source").exists()


@pytest.mark.slow
def test_quickstart_end_to_end(tmp_path):
    result = runner.invoke(app, ["quickstart", "--out", str(tmp_path / "qs"), "--device", "cpu"])
    assert result.exit_code == 0, result.output
    for name in ("data", "vae", "latents", "prior", "samples"):
        assert name in result.output and (tmp_path / "qs" / name).is_dir()
    metrics = json.loads((tmp_path / "qs" / "vae" / "metrics.json").read_text())
    assert metrics["train_mpjpe_cm"] < 5.0
    text = " ".join(result.output.split())
    pictures = [tmp_path / "qs" / "vae" / "curves.png", tmp_path / "qs" / "prior" / "curves.png",
                *sorted((tmp_path / "qs" / "samples" / "figures").glob("*.png"))]
    assert len(pictures) == 2 + 3 * 2  # 3 samples: paths and filmstrip each
    for picture in pictures:
        assert str(picture) in text  # the quickstart prints where its pictures are
        assert_picture(picture)
    for step in ("view the motion in Foxglove", "/mocapkit/transforms", "mocapkit convert",
                 "what the numbers mean", "validation MPJPE", "shipped controller"):
        assert step in text, step
