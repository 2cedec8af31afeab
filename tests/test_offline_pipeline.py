"""Offline phase 2 through the real CLI: `train bc`, `encode`, `train prior` on offline latents,
`d4rl eval` in the real environments, and `mocapkit run antmaze`. Data: tiny random-policy
datasets collected with the real gymnasium-robotics envs into real Minari datasets."""

from __future__ import annotations

import csv
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from mocapkit import provenance
from mocapkit.data.latents import check_encodes
from mocapkit.models.prior import LatentPrior, PriorConfig
from mocapkit.offline.models import OfflineBC, bc_config
from mocapkit.offline.rollout import PriorLatents
from mocapkit.offline.steps import OfflineSteps
from mocapkit.pipelines.offline import train_bc_stage as train_bc
from mocapkit.runs import load_run
from mocapkit.shards.dataset import Dataset
from mocapkit.train.run_dir import load_checkpoint

from cli_helpers import assert_picture, invoke, one_line, read_log
from conftest import collect_and_import

ANTMAZE = "AntMaze_Medium_Diverse_GR-v4"
KITCHEN = "FrankaKitchen-v1"


@pytest.fixture(scope="module")
def work(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("offline-pipeline")


@pytest.fixture(scope="module")
def antmaze(minari_root, work) -> Path:
    """3 random-policy AntMaze episodes of 30 steps, collected and imported."""
    return collect_and_import(ANTMAZE, "pipe/antmaze-random-v0", work / "antmaze", episodes=3,
                              max_steps=30, seed=7)


@pytest.fixture(scope="module")
def kitchen(minari_root, work) -> Path:
    """2 random-policy Kitchen episodes of 12 steps, collected and imported."""
    return collect_and_import(KITCHEN, "pipe/kitchen-random-v0", work / "kitchen", episodes=2,
                              max_steps=12, seed=2)


@pytest.fixture(scope="module")
def bc_run(antmaze, work) -> Path:
    """`train bc` on the AntMaze data through the CLI (60 steps, lr 1e-3)."""
    run = work / "bc"
    invoke("train", "bc", "--data", antmaze, "--out", run, "--steps", 60, "--batch-size", 32,
           "--lr", 1e-3, "--log-every", 10, "--device", "cpu")
    return run


@pytest.fixture(scope="module")
def latents(bc_run, antmaze, work) -> Path:
    out = work / "latents"
    invoke("encode", "--model", bc_run, "--data", antmaze, "--out", out)
    return out


@pytest.fixture(scope="module")
def prior_run(latents, work) -> Path:
    run = work / "prior"
    invoke("train", "prior", "--latents", latents, "--out", run, "--steps", 4, "--batch-size",
           4, "--device", "cpu")
    return run


# -- train bc ---------------------------------------------------------------------------------
def test_train_bc_writes_the_run_and_beats_zeros_on_training_data(bc_run, antmaze):
    config = json.loads((bc_run / "config.json").read_text())
    assert config["kind"] == "bc" and config["env"] == "antmaze"  # from the dataset
    assert config["data"] == str(antmaze.resolve())
    assert (config["model"]["observation_dim"], config["model"]["action_dim"],
            config["model"]["latent_dim"]) == (27, 8, 8)
    assert (bc_run / "checkpoints" / "final.pt").is_file()
    metrics = json.loads((bc_run / "metrics.json").read_text())
    assert metrics["steps"] == 60 and (metrics["train_steps"], metrics["val_steps"]) == (81, 9)
    assert metrics["train_action_error"] < 0.8 * metrics["train_action_error_zero"], metrics
    # predicting zeros on the validation steps (each episode's last 3): the mean action norm
    dataset = Dataset.open(antmaze)
    actions = np.concatenate([dataset.read_clip(c, ["actions"]).arrays["actions"][27:]
                              for c in dataset.clip_ids])
    assert metrics["val_action_error_zero"] == pytest.approx(
        float(np.linalg.norm(actions, axis=1).mean()), rel=1e-5)
    assert metrics["val_action_error"] > 0
    rows = read_log(bc_run)
    assert [int(r["step"]) for r in rows] == list(range(10, 61, 10))
    assert rows[-1]["val_action_error"] and rows[-1]["val_action_error_zero"]
    assert float(rows[-1]["loss"]) < float(rows[0]["loss"])
    assert_picture(bc_run / "curves.png")
    trained = load_run(bc_run)
    assert isinstance(trained.model, OfflineBC) and not trained.model.training
    assert trained.provenance[provenance.DATA_MANIFEST] == dataset.manifest_sha256


def test_train_bc_resume_reproduces_an_uninterrupted_run(antmaze, tmp_path):
    config = bc_config("antmaze", steps=12, batch_size=16, checkpoint_every=6, log_every=2,
                       device="cpu")
    whole = tmp_path / "whole"
    train_bc(config, antmaze, whole)
    killed = tmp_path / "killed"  # the same run killed after its step-6 checkpoint
    shutil.copytree(whole, killed)
    (killed / "checkpoints" / "final.pt").unlink()
    (killed / "metrics.json").unlink()
    with open(killed / "log.csv", "a") as handle:  # a row written after the checkpoint
        handle.write("8,0.0003,1,1,99,99,99,99\n")
    assert [p.name for p in (killed / "checkpoints").iterdir()] == ["step_00000006.pt"]
    invoke("train", "bc", "--resume", killed)  # settings and data from RUN/config.json
    expected = load_checkpoint(whole / "checkpoints" / "final.pt")["model"]
    resumed = load_checkpoint(killed / "checkpoints" / "final.pt")["model"]
    for name, tensor in expected.items():
        torch.testing.assert_close(resumed[name], tensor, rtol=0, atol=0, msg=name)
    columns = ("step", "loss", "bc", "kl", "action_error")
    assert [[r[c] for c in columns] for r in read_log(killed)] == \
        [[r[c] for c in columns] for r in read_log(whole)]
    metrics = json.loads((killed / "metrics.json").read_text())
    assert metrics["val_action_error"] == json.loads(
        (whole / "metrics.json").read_text())["val_action_error"]
    invoke("train", "bc", "--data", antmaze, "--out", whole, code=2)  # exists: not resumed
    kitchen_run = invoke("train", "bc", "--resume", killed, "--env", "kitchen", code=2)
    assert "is a antmaze run" in one_line(kitchen_run)


# -- encode -----------------------------------------------------------------------------------
def test_encode_shapes_values_and_provenance(latents, bc_run, antmaze):
    encoded, source = Dataset.open(latents), Dataset.open(antmaze)
    assert encoded.kind == "latent" and encoded.clip_ids == source.clip_ids
    assert [e.frames for e in encoded.clips] == [e.frames for e in source.clips] == [30] * 3
    assert encoded.manifest.formats == ["h5", "mcap"]
    trained = load_run(bc_run)
    record = encoded.manifest.provenance
    assert record["encoder_kind"] == "bc"
    assert record[provenance.ENCODER_CHECKPOINT] == trained.checkpoint_sha256
    check_encodes(encoded, source)
    steps = OfflineSteps(source, history=1, future=5)
    for index, clip_id in enumerate(source.clip_ids):
        clip = encoded.read_clip(clip_id)
        assert clip.arrays["mean"].shape == (30, 8) and clip.arrays["std"].dtype == np.float32
        with torch.no_grad():  # the encoder over the next 5 observations, eval mode
            mean, std = trained.model.encode(*steps.episode_futures(index))
        np.testing.assert_array_equal(clip.arrays["mean"], mean.numpy())
        np.testing.assert_array_equal(clip.arrays["std"], std.numpy())
        np.testing.assert_array_equal(clip.arrays["latent"], torch.tanh(mean).numpy())
        assert np.abs(clip.arrays["latent"]).max() < 1


def test_encode_is_deterministic_and_kitchen_latents_are_10d(latents, bc_run, antmaze, kitchen,
                                                            tmp_path):
    invoke("encode", "--model", bc_run, "--data", antmaze, "--out", tmp_path / "again")
    for shard in ("shard-00000.h5", "shard-00000.mcap"):
        assert (tmp_path / "again" / shard).read_bytes() == (latents / shard).read_bytes()
    run = tmp_path / "kitchen-bc"
    invoke("train", "bc", "--data", kitchen, "--out", run, "--steps", 2, "--batch-size", 8,
           "--device", "cpu")
    assert json.loads((run / "config.json").read_text())["model"]["history"] == 4
    invoke("encode", "--model", run, "--data", kitchen, "--out", tmp_path / "kitchen-latents",
           "--format", "h5")
    encoded = Dataset.open(tmp_path / "kitchen-latents")
    assert [e.frames for e in encoded.clips] == [12, 12]
    assert encoded.manifest.feature("latent").shape == (10,)
    wrong = invoke("encode", "--model", run, "--data", antmaze, "--out", tmp_path / "x", code=1)
    assert "takes (59,)" in one_line(wrong)


@pytest.mark.skipif(torch.cuda.is_available(), reason="needs a machine without CUDA")
def test_encode_honours_device_for_a_bc_run(bc_run, antmaze, tmp_path):
    result = invoke("encode", "--model", bc_run, "--data", antmaze, "--out", tmp_path / "x",
                    "--device", "cuda", code=2)
    assert "no CUDA device" in one_line(result)
    assert not (tmp_path / "x").exists()


# -- train prior ------------------------------------------------------------------------------
def test_train_prior_on_offline_latents_uses_the_offline_prior(prior_run, latents, bc_run):
    model = json.loads((prior_run / "config.json").read_text())["model"]
    assert (model["latent_dim"], model["num_layers"], model["d_model"], model["num_components"],
            model["entropy_weight"], model["seq_len"]) == (8, 2, 256, 4, 0.01, 64)
    prior = load_run(prior_run)
    assert prior.provenance[provenance.ENCODER_CHECKPOINT] == \
        load_run(bc_run).checkpoint_sha256
    assert "val_nll_per_dim" in json.loads((prior_run / "metrics.json").read_text())


# -- d4rl eval --------------------------------------------------------------------------------
def test_d4rl_eval_rolls_out_both_latent_sources_in_antmaze(bc_run, prior_run):
    result = invoke("d4rl", "eval", "--policy", bc_run, "--prior", prior_run, "--episodes", 2,
                    "--max-steps", 15, "--seed", 3)
    assert "reenactment" in result.output and "prior" in result.output
    report = json.loads((bc_run / "eval.json").read_text())
    assert report["env_id"] == ANTMAZE and report["episodes"] == 2
    assert set(report["sources"]) == {"reenactment", "prior"}
    for source in report["sources"].values():
        assert source["episodes"] == 2 and 0.0 <= source["success_rate"] <= 1.0
        assert "completed_subtasks_mean" not in source
        assert [e["steps"] for e in source["per_episode"]] == [15, 15]
        assert [e["seed"] for e in source["per_episode"]] == [3, 4]
        assert source["return_mean"] == np.mean([e["return"] for e in source["per_episode"]])
    invoke("d4rl", "eval", "--policy", bc_run, "--prior", prior_run, "--episodes", 2,
           "--max-steps", 15, "--seed", 3)
    assert json.loads((bc_run / "eval.json").read_text())["sources"] == report["sources"]


def test_reenactment_starts_where_the_demonstration_started(antmaze):
    """The AntMaze re-enactment puts the ant in the dataset episode's stored state with its
    goal: replaying that episode's actions from there reproduces its observations."""
    from mocapkit.offline.envs import make_env
    from mocapkit.offline.evaluate import env_spec_of
    from mocapkit.offline.rollout import AntMazeStarts

    dataset = Dataset.open(antmaze)
    steps = OfflineSteps(dataset, history=1, future=5)
    starts = AntMazeStarts(steps, clips=[1])
    env_id, kwargs = env_spec_of(dataset)
    env = make_env(env_id, **kwargs)
    try:
        env.reset(seed=123)  # somewhere else, toward another goal
        observation = starts(env, 0)
        episode = dataset.read_clip(dataset.clip_ids[1])
        np.testing.assert_allclose(observation["observation"], episode.arrays["observation"][0],
                                   atol=1e-12)
        np.testing.assert_allclose(observation["desired_goal"],
                                   episode.arrays["desired_goal"][0], atol=1e-12)
        for t in range(10):
            observation, *_ = env.step(episode.arrays["actions"][t])
            np.testing.assert_allclose(observation["observation"],
                                       episode.arrays["observation"][t + 1], atol=1e-8)
    finally:
        env.close()


def test_d4rl_eval_in_the_real_kitchen(kitchen, tmp_path, monkeypatch):
    run = tmp_path / "bc"
    invoke("train", "bc", "--data", kitchen, "--out", run, "--steps", 2, "--batch-size", 8,
           "--device", "cpu")
    monkeypatch.chdir(tmp_path)
    invoke("d4rl", "eval", "--policy", "bc", "--episodes", 1, "-T", 6)  # a relative RUN
    report = json.loads((run / "eval.json").read_text())
    source = report["sources"]["replayed_latents"]  # Kitchen data records no states
    assert report["policy_run"] == str(run.resolve()) and report["prior_run"] is None
    assert report["env_id"] == KITCHEN and set(report["sources"]) == {"replayed_latents"}
    assert source["completed_subtasks_mean"] == 0.0 and "success_rate" not in source
    assert source["per_episode"][0]["steps"] == 6


def test_collect_with_a_trained_policy_and_its_prior(bc_run, prior_run, minari_root):
    import minari

    invoke("d4rl", "collect", ANTMAZE, "--episodes", 2, "--max-steps", 15, "--dataset-id",
           "test/antmaze-bc-v0", "--policy", bc_run, "--prior", prior_run, "--seed", 3)
    invoke("d4rl", "collect", ANTMAZE, "--episodes", 2, "--max-steps", 15, "--dataset-id",
           "test/antmaze-bc-again-v0", "--policy", bc_run, "--prior", prior_run, "--seed", 3)
    first = list(minari.load_dataset("test/antmaze-bc-v0").iterate_episodes())
    again = list(minari.load_dataset("test/antmaze-bc-again-v0").iterate_episodes())
    assert [len(e.actions) for e in first] == [15, 15]
    for a, b in zip(first, again):  # a seed gives the same data
        np.testing.assert_array_equal(a.actions, b.actions)
    assert np.abs(first[0].actions).max() <= 1.0 and first[0].actions.std() > 0
    invoke("d4rl", "collect", ANTMAZE, "--episodes", 1, "--max-steps", 5, "--dataset-id",
           "test/antmaze-bad-v0", "--prior", prior_run, code=2)  # --prior needs --policy RUN


def test_a_prior_of_another_encoder_is_a_clear_error(bc_run, prior_run, antmaze, tmp_path):
    other = tmp_path / "other-bc"
    invoke("train", "bc", "--data", antmaze, "--out", other, "--steps", 2, "--seed", 1,
           "--device", "cpu")
    result = invoke("d4rl", "eval", "--policy", other, "--prior", prior_run, "--episodes", 1,
                    code=1)
    message = one_line(result)
    assert "different encoder checkpoint" in message and str(prior_run) in message
    assert not (other / "eval.json").exists()
    swapped = invoke("d4rl", "eval", "--policy", bc_run, "--prior", other, "--episodes", 1, code=2)
    assert "is a bc run; expected a train prior run" in one_line(swapped)


def test_prior_latents_sample_over_the_latent_history():
    torch.manual_seed(0)
    prior = LatentPrior(PriorConfig(latent_dim=3, d_model=16, num_layers=1, num_components=2,
                                    seq_len=4)).eval()
    first = [np.array([0.1, -0.2, 0.3], np.float32), np.array([0.5, 0.5, -0.5], np.float32)]

    def episode(latents, index, steps=7):
        return np.stack([latents(index, t, None) for t in range(steps)])

    latents = PriorLatents(prior, first, seed=5)
    zs = episode(latents, 1)
    np.testing.assert_array_equal(zs[0], first[1])
    assert (np.abs(zs) < 1).all() and len({tuple(z) for z in zs}) == 7
    np.testing.assert_array_equal(episode(PriorLatents(prior, first, seed=5), 1), zs)
    assert not np.array_equal(episode(PriorLatents(prior, first, seed=6), 1), zs)
    # step t continues the latents handed out so far (the last seq_len = 4 of them)
    generator = torch.Generator().manual_seed(5 + 1)
    context = torch.from_numpy(zs[None, :6])
    expected = zs[:1]
    for t in range(1, 7):
        nxt = prior.generate(context[:, max(0, t - 4):t], 1, 1.0, generator)
        expected = np.concatenate([expected, nxt[0].numpy()])
    np.testing.assert_allclose(zs, expected, rtol=0, atol=0)
    with pytest.raises(ValueError, match="in order"):
        latents(1, 3, None)


# -- mocapkit run antmaze ---------------------------------------------------------------------
def test_run_antmaze_end_to_end_and_rerun_skips_finished_stages(minari_root, antmaze, tmp_path):
    out = tmp_path / "pipe"
    args = ["run", "antmaze", "pipe/antmaze-random-v0", "--out", out,
            "--bc-steps", 20, "--bc-batch-size", 16, "--prior-steps", 3, "--device", "cpu"]
    first = one_line(invoke(*args))
    for stage in ("import", "train_bc", "encode", "train_prior"):
        assert f"[{stage}] running" in first
    imported, source = Dataset.open(out / "data"), Dataset.open(antmaze)
    assert imported.manifest.config["content_sha256"] == source.manifest.config["content_sha256"]
    encoded = Dataset.open(out / "latents")
    check_encodes(encoded, imported)
    prior = load_run(out / "prior")
    assert prior.model.config.num_components == 4
    assert prior.provenance[provenance.ENCODER_CHECKPOINT] == \
        load_run(out / "bc").checkpoint_sha256
    state = json.loads((out / "pipeline.json").read_text())["stages"]
    assert set(state) == {"import", "train_bc", "encode", "train_prior"}

    again = one_line(invoke(*args))
    assert again.count("up to date, skipped") == 4 and "running" not in again

    # more BC steps: the latents and the prior made from the old BC exist, so the run stops
    # (issue 23: nothing finished is replaced unasked); with --force they are moved aside,
    # train_bc continues its run (the first 20 steps' log rows are kept), and everything
    # downstream of the new checkpoint runs again
    log_before = read_log(out / "bc")
    stopped = one_line(invoke(*args[:5], "--bc-steps", 30, *args[7:], code=2))
    assert "[train_bc] its settings or inputs changed" in stopped and "--force" in stopped
    more = one_line(invoke(*args[:5], "--bc-steps", 30, *args[7:], "--force"))
    assert (out / "latents.replaced-1").is_dir() and (out / "prior.replaced-1").is_dir()
    assert "[import] up to date" in more and "[train_bc] running" in more
    assert "[encode] running" in more and "[train_prior] running" in more
    log_after = read_log(out / "bc")
    assert log_after[:len(log_before)] == log_before and log_after[-1]["step"] == "30"
    assert json.loads((out / "bc" / "metrics.json").read_text())["steps"] == 30
    only = one_line(invoke(*args[:5], "--bc-steps", 30, *args[7:], "--stages", "encode"))
    assert "[encode] up to date" in only and "train_bc" not in only
    bad = invoke(*args, "--stages", "train_vae", code=2)
    assert "unknown stage" in one_line(bad)
    # the Minari copy deleted after the import: what was imported still stands
    folder = minari_root / "pipe" / "antmaze-random-v0"
    folder.rename(tmp_path / "moved")
    try:
        gone = one_line(invoke(*args[:5], "--bc-steps", 30, *args[7:]))
        assert gone.count("up to date, skipped") == 4
    finally:
        (tmp_path / "moved").rename(folder)


# -- the opt-in train_highlevel stage (issue 17) --------------------------------------------------
HIGHLEVEL_STAGE = ("--highlevel-samples", 40, "--seeds", "0,1", "--integrations", "none,options",
                   "--highlevel-eval-every", 20, "--highlevel-eval-episodes", 2)


@pytest.mark.slow
def test_run_antmaze_train_highlevel_stage_compares_integrations_and_resumes(
        minari_root, antmaze, tmp_path):
    from test_reliability import paused, start, wait_for

    pretrain = ["pipe/antmaze-random-v0", "--bc-steps", 10, "--bc-batch-size", 16,
                "--prior-steps", 2, "--device", "cpu"]
    whole = tmp_path / "whole"  # its runs trained 2 at once; "killed" below trains them serially
    first = one_line(invoke("run", "antmaze", *pretrain, "--out", whole, *HIGHLEVEL_STAGE,
                            "--stages", "import,train_bc,encode,train_prior,train_highlevel",
                            "--highlevel-workers", 2))
    assert "[train_highlevel] running" in first and "compare.png" in first
    names = ["none-seed0", "none-seed1", "options-seed0", "options-seed1"]
    assert sorted(p.name for p in (whole / "highlevel").iterdir()) == names
    for name in names:
        run = whole / "highlevel" / name
        config = json.loads((run / "config.json").read_text())
        integration, seed = name.split("-seed")
        assert (config["integration"], config["seed"], config["preset"], config["samples"],
                config["task"]) == (integration, int(seed), "cpu", 40, "antmaze-medium")
        assert config["prior"] == (None if integration == "none" else
                                   str((whole / "prior").resolve()))
        with open(run / "eval.csv", newline="") as handle:
            assert [r["samples"] for r in csv.DictReader(handle)] == ["20", "40"]
    assert_picture(whole / "compare.png")
    table = first[first.index("integration seeds samples"):]
    assert "none 0,1 40" in table and "options 0,1 40" in table
    state = json.loads((whole / "pipeline.json").read_text())["stages"]
    assert set(state["train_highlevel"]["outputs"]) == {"compare", *names}
    # the default stays the four pretraining stages; a re-run of all five skips them all
    default = one_line(invoke("run", "antmaze", *pretrain, "--out", whole, *HIGHLEVEL_STAGE))
    assert default.count("up to date, skipped") == 4 and "train_highlevel" not in default
    again = one_line(invoke("run", "antmaze", *pretrain, "--out", whole, *HIGHLEVEL_STAGE,
                            "--stages", "train_highlevel"))
    assert "[train_highlevel] up to date, skipped" in again

    # killed after the first run's first checkpoint, the stage continues that run exactly (and
    # one run after another gives what 2 processes gave)
    killed = tmp_path / "killed"
    invoke("run", "antmaze", *pretrain, "--out", killed)
    env, marker = paused(tmp_path, "highlevel-checkpointed")
    process = start("run", "antmaze", *pretrain, "--out", killed, *HIGHLEVEL_STAGE, "--stages",
                    "train_highlevel", env=env)
    wait_for(lambda: marker.exists() or process.poll() is not None, what="a checkpoint")
    process.kill()
    assert process.wait() != 0, process.stderr.read()
    resumed = one_line(invoke("run", "antmaze", *pretrain, "--out", killed, *HIGHLEVEL_STAGE,
                              "--stages", "train_highlevel"))
    assert "none-seed0: continuing" in resumed and "options-seed1: training" in resumed, resumed
    for name in names:
        assert (killed / "highlevel" / name / "eval.csv").read_text() == \
            (whole / "highlevel" / name / "eval.csv").read_text(), name
    assert "unknown" in one_line(invoke("run", "antmaze", *pretrain, "--out", killed,
                                        "--integrations", "none,bogus", code=2))
    assert "integers" in one_line(invoke("run", "antmaze", *pretrain, "--out", killed,
                                         "--seeds", "0,x", code=2))


@pytest.mark.slow
def test_run_kitchen_train_highlevel_stage(minari_root, kitchen, tmp_path):
    out = tmp_path / "kitchen"
    result = one_line(invoke("run", "kitchen", "pipe/kitchen-random-v0", "--out", out,
                             "--bc-steps", 4, "--bc-batch-size", 8, "--prior-steps", 2,
                             "--device", "cpu", "--stages",
                             "import,train_bc,encode,train_prior,train_highlevel",
                             "--highlevel-samples", 20, "--integrations", "regularize",
                             "--highlevel-eval-episodes", 1))
    run = out / "highlevel" / "regularize-seed0"
    config = json.loads((run / "config.json").read_text())
    assert (config["task"], config["integration"], config["context"], config["delta"]) == \
        ("kitchen", "regularize", 4, 0.01)
    with open(run / "eval.csv", newline="") as handle:
        rows = list(csv.DictReader(handle))
    assert [r["samples"] for r in rows] == [str(2 * k) for k in range(1, 11)]
    assert rows[-1]["completed_subtasks_mean"] == "0.0"
    assert "regularize 0 20" in result
    assert_picture(out / "compare.png")
