"""Shared trainer infrastructure: configs, splits, sampling, run directories and checkpoints,
exact resume, provenance, and 2-process data-parallel training with gloo."""

from __future__ import annotations

import csv
import dataclasses
import json
import os
import re
import typing

import numpy as np
import pytest
import torch
import torch.multiprocessing as mp
from torch import nn

from mocapkit import provenance
from mocapkit.errors import ProvenanceError, UsageError
from mocapkit.models.prior import PriorConfig
from mocapkit.models.vae import VAEConfig
from mocapkit.offline.models import BCTrainConfig
from mocapkit.rl.vmpo import VMPOConfig
from mocapkit.train.config import (
    PriorTrainConfig,
    TrainConfig,
    VAETrainConfig,
    config_from_dict,
    config_to_dict,
    replace_config,
)
from mocapkit.train.distributed import (
    DistContext,
    resolve_device,
    setup_distributed,
    teardown_distributed,
)
from mocapkit.train.loop import learning_rate, train_loop
from mocapkit.train.run_dir import RunDir, load_checkpoint
from mocapkit.train.sampling import (
    StepBatchSampler,
    batch_indices,
    callable_batches,
    dataset_batches,
    ordered_batch_indices,
    step_seed,
)
from mocapkit.train.splits import parse_val_clips, split_frames
from mocapkit.train.trainer import prepare_run, train
from mocapkit.train.trainers import PriorData, VAEData, fit_prior, fit_vae, load_vae

from conftest import free_port


# -- configs ------------------------------------------------------------------------------------
def test_paper_defaults():
    vae = VAETrainConfig()
    assert (vae.window, vae.batch_size, vae.lr, vae.warmup_steps, vae.steps) == (
        256, 128, 3e-4, 100, 100_000)
    assert (vae.model.channels, vae.model.latent_dim, vae.model.num_res_blocks,
            vae.model.kernel_size, vae.model.kl_weight) == (64, 32, 4, 3, 0.2)
    prior = PriorTrainConfig()
    assert (prior.model.seq_len, prior.batch_size, prior.lr, prior.steps) == (64, 32, 3e-4, 10**6)


def test_config_round_trip_and_errors():
    config = replace_config(VAETrainConfig(), steps=7, lr=None, **{"model.latent_dim": 8})
    assert config.steps == 7 and config.lr == 3e-4 and config.model.latent_dim == 8
    data = json.loads(json.dumps(config_to_dict(config)))
    assert data["kind"] == "vae"
    assert config_from_dict(data, VAETrainConfig) == config
    with pytest.raises(UsageError, match="unknown settings"):
        config_from_dict({**data, "bogus": 1}, VAETrainConfig)
    with pytest.raises(UsageError, match="a vae run, not a prior run"):
        config_from_dict(data, PriorTrainConfig)
    old = {**data, "torch_threads": 1}  # a setting renamed since: old config.json files load
    del old["threads"]
    assert config_from_dict(old, VAETrainConfig).threads == 1
    with pytest.raises(UsageError, match="no setting"):
        replace_config(config, nonsense=3)


def test_learning_rate_warmup():
    config = TrainConfig(lr=1e-3, warmup_steps=100)
    assert learning_rate(config, 0) == pytest.approx(1e-5)
    assert learning_rate(config, 49) == pytest.approx(5e-4)
    assert learning_rate(config, 99) == learning_rate(config, 5000) == 1e-3


def test_device_resolution():
    assert resolve_device("cpu") == torch.device("cpu")
    assert resolve_device("auto").type == ("cuda" if torch.cuda.is_available() else "cpu")
    with pytest.raises(UsageError):
        resolve_device("tpu")
    if not torch.cuda.is_available():
        with pytest.raises(UsageError, match="no CUDA"):
            resolve_device("cuda")


# -- splits ---------------------------------------------------------------------------------------
def test_parse_val_clips():
    assert parse_val_clips("CMU_001_01:100-250, CMU_002_03") == [
        ("CMU_001_01", 100, 250), ("CMU_002_03", None, None)]
    for bad in ("A:5-3", "A:x-3", "A,,B", "A:1-"):
        with pytest.raises(UsageError):
            parse_val_clips(bad)


def test_split_by_spec_partitions_frames():
    clips = [("A", 100), ("B", 50)]
    split = split_frames(clips, "A:20-40,A:30-60,B")
    assert split.val == {"A": [(20, 60)], "B": [(0, 50)]}
    assert split.train == {"A": [(0, 20), (60, 100)]}
    assert split.num_frames("train") + split.num_frames("val") == 150
    with pytest.raises(UsageError, match="no clip"):
        split_frames(clips, "C")
    with pytest.raises(UsageError, match="has 50 frames"):
        split_frames(clips, "B:10-51")
    with pytest.raises(UsageError, match="no frames to train"):
        split_frames(clips, "A,B")


def test_default_split_few_clips_takes_clip_ends():
    split = split_frames([("A", 100), ("B", 31), ("C", 1)])
    assert split.val == {"A": [(90, 100)], "B": [(27, 31)]}
    assert split.train == {"A": [(0, 90)], "B": [(0, 27)], "C": [(0, 1)]}


def test_default_split_many_clips_is_by_clip_and_order_independent():
    clips = [(f"clip_{i:02d}", 100 + 10 * i) for i in range(20)]
    split = split_frames(clips)
    assert split_frames(clips[::-1]).val == split.val
    assert all(ranges == [(0, dict(clips)[c])] for c, ranges in split.val.items())
    total = sum(n for _, n in clips)
    assert 0.1 * total <= split.num_frames("val") < 0.1 * total + 300
    assert not set(split.val) & set(split.train)


# -- sampling ----------------------------------------------------------------------------------
def test_batch_indices_cover_epochs_and_split_ranks():
    n, batch = 10, 3
    stream = np.concatenate([batch_indices(n, batch, s, seed=5) for s in range(10)])
    for epoch in range(3):
        assert sorted(stream[epoch * n:(epoch + 1) * n]) == list(range(n))
    # two ranks with batch b see exactly what one rank with batch 2b sees
    for step in range(6):
        both = np.concatenate([batch_indices(n, batch, step, 5, rank, 2) for rank in (0, 1)])
        np.testing.assert_array_equal(both, batch_indices(n, 2 * batch, step, 5))
    assert not np.array_equal(batch_indices(n, batch, 0, 5), batch_indices(n, batch, 0, 6))
    assert step_seed(0, 1, 0) != step_seed(0, 1, 1) != step_seed(0, 2, 0)


def test_datasets_with_their_own_order_are_sampled_in_it():
    def order(seed, epoch, rank, world_size):  # e.g. MotionWindows.order: shards kept together
        return (np.arange(10)[::-1] + 100 * epoch + seed)[rank::world_size]

    batches = list(StepBatchSampler(10, 3, 0, rank=1, world_size=2, start_step=0, stop_step=4,
                                    order=order))
    assert batches == [[8, 6, 4], [2, 0, 108], [106, 104, 102], [100, 208, 206]]
    np.testing.assert_array_equal(ordered_batch_indices(order, 3, 2, 0, 1, 2), batches[2])

    class Ordered(torch.utils.data.Dataset):
        def __len__(self):
            return 10

        def __getitem__(self, i):
            return torch.tensor(i)

        def order(self, seed, epoch, rank=0, world_size=1):
            return np.roll(np.arange(10), epoch + 1)[rank::world_size]

    first = next(dataset_batches(Ordered(), 4, seed=0)(0, 1))
    assert first.tolist() == [9, 0, 1, 2]


# -- run directories, checkpoints, resume ---------------------------------------------------
class RandomWindows(torch.utils.data.Dataset):
    """Random normalized VAE windows; can fail on a chosen item to simulate a crash."""

    def __init__(self, count=12, window=16, seed=0, fail_at=None):
        g = torch.Generator().manual_seed(seed)
        self.features = torch.randn(count, window, 66, generator=g) * 0.3
        self.mask = torch.ones(count, window, dtype=torch.bool)
        self.mask[0, 10:] = False
        self.fetched, self.fail_at = 0, fail_at

    def __len__(self):
        return len(self.features)

    def __getitem__(self, i):
        self.fetched += 1
        if self.fail_at is not None and self.fetched > self.fail_at:
            raise KeyboardInterrupt("simulated crash")
        return {"vae_features": self.features[i], "mask": self.mask[i]}


def small_vae_config(**overrides) -> VAETrainConfig:
    base = VAETrainConfig(steps=6, batch_size=2, window=16, checkpoint_every=3, log_every=1,
                          warmup_steps=2, device="cpu",
                          model=VAEConfig(channels=8, num_res_blocks=1))
    return replace_config(base, **overrides)


def read_log(run) -> list[dict[str, str]]:
    with open(run / "log.csv", newline="") as handle:
        return list(csv.DictReader(handle))


def vae_stats():
    return torch.zeros(66), torch.ones(66)


def test_train_vae_writes_the_run_directory(tmp_path):
    mean, std = vae_stats()
    data = RandomWindows()
    metrics = train(fit_vae, small_vae_config(), VAEData(
        data, mean, std, train_clips=[data.features[1]], val_clips=[data.features[2]],
        provenance={"data_manifest_sha256": "ab" * 32}), tmp_path / "run")
    run = RunDir(tmp_path / "run")
    # the resolved config, with what the thread rule chose (MOCAPKIT_THREADS=1 under the tests)
    assert run.read_config(VAETrainConfig) == dataclasses.replace(small_vae_config(),
                                                                  threads_chosen=1)
    assert {"train_mpjpe_cm", "val_mpjpe_cm", "val_root_orientation_error_deg",
            "val_joint_angle_error_deg"} <= set(metrics)
    assert json.loads(run.metrics_path.read_text()) == pytest.approx(metrics)
    state = load_checkpoint(run.final_checkpoint)  # weights_only=True
    assert state["step"] == 6 and state["config"]["kind"] == "vae"
    assert state["provenance"] == {"data_manifest_sha256": "ab" * 32}
    assert set(state["rng"]) >= {"python", "numpy", "torch"}
    assert [p.name for p in run.step_checkpoints()] == ["step_00000003.pt"]
    rows = read_log(tmp_path / "run")
    assert [int(r["step"]) for r in rows] == list(range(1, 7))
    assert {"loss", "recon", "kl", "lr", "samples_per_s", "val_mpjpe_cm"} <= set(rows[0])
    trained = load_vae(tmp_path / "run")
    assert not trained.model.training and trained.provenance == state["provenance"]
    torch.testing.assert_close(trained.model.state_dict(), state["model"])


def test_existing_run_without_resume_is_a_usage_error(tmp_path):
    (tmp_path / "run").mkdir()
    (tmp_path / "run" / "notes.txt").write_text("x")
    run = RunDir(tmp_path / "run")
    with pytest.raises(UsageError, match="--resume"):
        run.check_new_or_resumable(small_vae_config(), resume=False)
    with pytest.raises(UsageError, match="no config.json"):
        run.check_new_or_resumable(small_vae_config(), resume=True)
    run.write_config(small_vae_config())
    run.check_new_or_resumable(small_vae_config(steps=50), resume=True)  # may extend
    with pytest.raises(UsageError, match="lr"):
        run.check_new_or_resumable(small_vae_config(lr=1e-2), resume=True)


def test_resume_reproduces_an_uninterrupted_run_exactly(tmp_path):
    mean, std = vae_stats()
    config = small_vae_config()
    train(fit_vae, config, VAEData(RandomWindows(), mean, std), tmp_path / "whole")
    # crash while fetching the batch of step 5: steps 1-4 done, checkpoint at 3
    with pytest.raises(KeyboardInterrupt):
        train(fit_vae, config, VAEData(RandomWindows(fail_at=8), mean, std), tmp_path / "split")
    assert len(read_log(tmp_path / "split")) == 4
    train(fit_vae, config, VAEData(RandomWindows(), mean, std), tmp_path / "split", resume=True)
    whole, split = read_log(tmp_path / "whole"), read_log(tmp_path / "split")
    assert [r["step"] for r in split] == [r["step"] for r in whole]
    for a, b in zip(whole, split):
        assert (a["loss"], a["recon"], a["kl"]) == (b["loss"], b["recon"], b["kl"])
    a = load_checkpoint(tmp_path / "whole" / "checkpoints" / "final.pt")
    b = load_checkpoint(tmp_path / "split" / "checkpoints" / "final.pt")
    for name in a["model"]:
        assert torch.equal(a["model"][name], b["model"][name]), name


def test_an_extended_run_stopped_early_resumes_from_its_newest_checkpoint(tmp_path):
    """A finished run (final.pt at step 6) extended to 12 and stopped after the step-9
    checkpoint resumes at step 9, not at the old final.pt, and ends like an unbroken run."""
    mean, std = vae_stats()
    train(fit_vae, small_vae_config(steps=12), VAEData(RandomWindows(), mean, std),
          tmp_path / "whole")
    run = tmp_path / "parts"
    train(fit_vae, small_vae_config(), VAEData(RandomWindows(), mean, std), run)
    with pytest.raises(KeyboardInterrupt):  # steps 7-10 run, the batch of step 11 fails
        train(fit_vae, small_vae_config(steps=12),
              VAEData(RandomWindows(fail_at=2 * 4), mean, std), run, resume=True)
    assert load_checkpoint(run / "checkpoints" / "final.pt")["step"] == 6  # the old end
    assert RunDir(run).latest_checkpoint().name == "step_00000009.pt"
    train(fit_vae, small_vae_config(steps=12), VAEData(RandomWindows(), mean, std), run,
          resume=True)
    assert [int(r["step"]) for r in read_log(run)] == list(range(1, 13))
    a = load_checkpoint(tmp_path / "whole" / "checkpoints" / "final.pt")
    b = load_checkpoint(run / "checkpoints" / "final.pt")
    assert b["step"] == 12
    for name in a["model"]:
        assert torch.equal(a["model"][name], b["model"][name]), name


def test_resume_checks_provenance(tmp_path):
    mean, std = vae_stats()
    config = small_vae_config(steps=2)
    train(fit_vae, config, VAEData(RandomWindows(), mean, std,
                                   provenance={"data_manifest_sha256": "1" * 64}), tmp_path / "run")
    with pytest.raises(ProvenanceError, match="data manifest"):
        train(fit_vae, small_vae_config(steps=4), VAEData(
            RandomWindows(), mean, std, provenance={"data_manifest_sha256": "2" * 64}),
            tmp_path / "run", resume=True)


def test_provenance_record_and_check(tmp_path):
    manifest = tmp_path / "manifest.json"
    manifest.write_text("{}")
    recorded = provenance.record(data_manifest=manifest, encoder_checkpoint_sha256="e" * 64)
    assert set(recorded) == {"data_manifest_sha256", "encoder_checkpoint_sha256"}
    provenance.check(recorded, {"data_manifest_sha256": recorded["data_manifest_sha256"]},
                     "latents L", "dataset D")
    with pytest.raises(ProvenanceError, match="latents L .*encoder checkpoint.*dataset D"):
        provenance.check(recorded, {"encoder_checkpoint_sha256": "f" * 64}, "latents L",
                         "dataset D")


def test_train_prior_reports_nll_and_baselines_on_held_out_windows(tmp_path):
    """Trained on the first 160 frames of four sines, validated on frames 160-239, which it
    never saw: the prior predicts the continuation better than a fitted Gaussian, and that
    better than a standard normal."""
    t = torch.arange(240) * 0.1
    means = torch.stack([torch.sin(t * (i + 1) * 0.3) for i in range(4)], 1)

    class Windows(torch.utils.data.Dataset):
        def __init__(self, first: int, last: int, stride: int = 1):
            self.starts = list(range(first, last - 9 + 1, stride))

        def __len__(self):
            return len(self.starts)

        def __getitem__(self, i):
            start = self.starts[i]
            return {"mean": means[start:start + 9], "std": torch.full((9, 4), 0.05),
                    "mask": torch.ones(9, dtype=torch.bool)}

    config = PriorTrainConfig(steps=150, batch_size=8, log_every=50, device="cpu",
                              model=PriorConfig(latent_dim=4, d_model=32, num_layers=1,
                                                num_components=2, seq_len=8))
    held_out = Windows(160, 240, stride=8)
    metrics = train(fit_prior, config, PriorData(Windows(0, 160), means[:160], held_out),
                    tmp_path / "prior")
    assert metrics["val_frames"] == len(held_out) * 8 == 72
    assert metrics["val_nll_per_dim"] < metrics["baseline_fitted_gaussian_nll_per_dim"]
    assert metrics["baseline_fitted_gaussian_nll_per_dim"] < metrics[
        "baseline_standard_normal_nll_per_dim"]


# -- data parallel -----------------------------------------------------------------------------
class ToyRegression(nn.Module):
    def __init__(self):
        super().__init__()
        self.linear = nn.Linear(4, 1)

    def loss(self, batch):
        error = self.linear(batch["x"])[:, 0] - batch["y"]
        return {"loss": error.square().mean()}


class ToyData(torch.utils.data.Dataset):
    def __init__(self):
        g = torch.Generator().manual_seed(0)
        self.x = torch.randn(40, 4, generator=g)
        self.y = self.x @ torch.tensor([1.0, -2.0, 0.5, 3.0]) + 0.1 * torch.randn(40, generator=g)

    def __len__(self):
        return 40

    def __getitem__(self, i):
        return {"x": self.x[i], "y": self.y[i]}


def _train_toy(ctx: DistContext, out, batch_size: int) -> nn.Module:
    config = TrainConfig(steps=8, batch_size=batch_size, lr=0.05, warmup_steps=0, log_every=4,
                         checkpoint_every=4, device="cpu")
    run = RunDir(out)
    prepare_run(run, config, resume=False, ctx=ctx)
    torch.manual_seed(ctx.rank + 1)  # different inits per rank: DDP must broadcast rank 0's
    model = ToyRegression()
    if ctx.rank == 0:
        torch.manual_seed(123)
        model = ToyRegression()
    batches = dataset_batches(ToyData(), batch_size, config.seed, ctx.rank, ctx.world_size)
    train_loop(model, batches, config, run, ctx)
    return model


def test_train_loop_takes_a_batch_sampling_callable(tmp_path):
    """Trainers without a dataset (e.g. an RL learner) pass sample(step) -> batch."""
    data = ToyData()
    config = TrainConfig(steps=6, batch_size=5, lr=0.05, warmup_steps=0, log_every=3,
                         device="cpu")
    run = RunDir(tmp_path / "run")
    prepare_run(run, config, resume=False, ctx=DistContext())
    seen = []

    def sample(step):
        seen.append(step)
        rows = torch.arange(5) + 5 * step
        return {"x": data.x[rows], "y": data.y[rows]}

    torch.manual_seed(0)
    result = train_loop(ToyRegression(), callable_batches(sample), config, run, DistContext())
    assert seen == list(range(6)) and result.step == 6
    assert [int(r["step"]) for r in read_log(tmp_path / "run")] == [3, 6]


def _ddp_worker(rank: int, world_size: int, port: int, out: str, result_dir: str) -> None:
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), RANK=str(rank),
                      WORLD_SIZE=str(world_size), LOCAL_RANK=str(rank))
    torch.set_num_threads(1)
    ctx = setup_distributed("cpu")
    model = _train_toy(ctx, out, batch_size=4)
    torch.save(model.state_dict(), os.path.join(result_dir, f"rank{rank}.pt"))
    teardown_distributed()  # mp.spawn stops the other rank if this one raised


def test_two_process_gloo_run_synchronises_gradients(tmp_path):
    results = tmp_path / "results"
    results.mkdir()
    mp.spawn(_ddp_worker, args=(2, free_port(), str(tmp_path / "ddp"), str(results)), nprocs=2,
             join=True)
    rank0 = torch.load(results / "rank0.pt", weights_only=True)
    rank1 = torch.load(results / "rank1.pt", weights_only=True)
    for name in rank0:
        assert torch.equal(rank0[name], rank1[name]), name
    # = one process with the global batch (the ranks' mean gradient is the batch gradient)
    single = _train_toy(DistContext(), tmp_path / "single", batch_size=8).state_dict()
    for name in rank0:
        torch.testing.assert_close(rank0[name], single[name], atol=1e-5, rtol=1e-5)
    state = load_checkpoint(tmp_path / "ddp" / "checkpoints" / "final.pt")
    assert state["step"] == 8
    assert len(read_log(tmp_path / "ddp")) == 2


@pytest.mark.parametrize("build, message", [
    (lambda: VAETrainConfig(steps=0), "VAETrainConfig.steps = 0: must be >= 1"),
    (lambda: VAETrainConfig(device="gpu"), "VAETrainConfig.device = 'gpu': must be one of"),
    (lambda: replace_config(VAETrainConfig(), **{"model.kernel_size": 4}),
     "VAEConfig.kernel_size = 4: must be an odd number >= 1"),
    (lambda: PriorConfig(d_model=10, num_heads=3), "d_model = 10: must be a multiple"),
    (lambda: PriorTrainConfig(lr=float("nan")), "PriorTrainConfig.lr = nan: must be > 0.0"),
    (lambda: VMPOConfig(gamma=1.5),
     "VMPOConfig.gamma = 1.5: must be in (0.0, 1.0]"),
    (lambda: BCTrainConfig(env="hopper"),
     "BCTrainConfig.env = 'hopper': must be one of 'antmaze', 'kitchen'"),
])
def test_configs_validate_themselves(build, message):
    with pytest.raises(UsageError, match=re.escape(message)):
        build()


def test_a_bad_setting_is_a_usage_error_before_any_work(tmp_path):
    from cli_helpers import invoke, one_line

    result = invoke("train", "vae", "--data", tmp_path / "missing", "--out", tmp_path / "run",
                    "--device", "gpu", code=2)
    assert "VAETrainConfig.device = 'gpu'" in one_line(result)
    assert not (tmp_path / "run").exists()


# -- upgrades never destroy finished work (issue 23) ---------------------------------------------
def test_a_setting_added_at_its_default_changes_no_key_and_an_old_run_resumes(tmp_path):
    from mocapkit.fileio import read_json, write_json_atomic
    from mocapkit.rl.lowlevel import LowLevelTrainConfig
    from mocapkit.train.config import key_dict

    @dataclasses.dataclass
    class Before:
        steps: int = 10
        lr: float = 1e-3
        kind: typing.ClassVar[str] = "toy"

    @dataclasses.dataclass
    class After(Before):
        schedule: str = "constant"  # added later, at the behaviour runs had before
        ADDED_DEFAULTS: typing.ClassVar[dict] = {"schedule": "constant"}

    assert key_dict(After()) == key_dict(Before()) == {"steps": 10, "lr": 1e-3, "kind": "toy"}
    assert key_dict(After(schedule="cosine"))["schedule"] == "cosine"  # a real change counts
    # an old low-level run (config.json without today's settings) resumes
    run = RunDir(tmp_path / "old")
    config = LowLevelTrainConfig(steps=4, batch_size=2, hidden=8, layers=1, latent_dim=3)
    run.write_config(config)
    stored = read_json(run.config_path)
    for name in LowLevelTrainConfig.ADDED_DEFAULTS:
        del stored[name]
    write_json_atomic(run.config_path, stored)
    run.check_new_or_resumable(run.read_config(LowLevelTrainConfig), resume=True)
    with pytest.raises(UsageError, match="different settings \\['bc_lead'\\]"):
        run.check_new_or_resumable(dataclasses.replace(config, bc_lead=3), resume=True)


def test_a_changed_stage_with_dependants_stops_and_force_moves_them_aside(tmp_path):
    from mocapkit.pipelines.runner import Stage, run_stages

    settings = {"a": 1}

    def make(name):
        def run():
            path = tmp_path / name
            path.mkdir(exist_ok=True)
            (path / "made_with").write_text(str(settings["a"]))
            return {"out": str(path)}
        return run

    stages = [Stage("first", lambda: dict(settings), make("first")),
              Stage("second", lambda: {"first": (tmp_path / "first" / "made_with").read_text()},
                    make("second"))]
    assert [o.status for o in run_stages(tmp_path, stages, log=lambda _: None)] == ["ran", "ran"]
    assert [o.status for o in run_stages(tmp_path, stages, log=lambda _: None)] == [
        "skipped", "skipped"]
    settings["a"] = 2
    with pytest.raises(UsageError, match=r"\[first\] its settings or inputs changed.*second.*"
                                         r"--force"):
        run_stages(tmp_path, stages, log=lambda _: None)
    assert (tmp_path / "second" / "made_with").read_text() == "1"  # nothing touched
    outcomes = run_stages(tmp_path, stages, log=lambda _: None, force=True)
    assert [o.status for o in outcomes] == ["ran", "ran"]
    assert (tmp_path / "first.replaced-1" / "made_with").read_text() == "1"  # a copy
    assert (tmp_path / "second.replaced-1" / "made_with").read_text() == "1"  # moved
    assert (tmp_path / "second" / "made_with").read_text() == "2"


def test_a_moved_pipeline_folder_and_an_old_key_form_still_skip(tmp_path):
    """pipeline.json records outputs relative to its folder, so a moved folder skips; a
    version-1 file (outputs as given) is upgraded; a record made under an earlier key form
    counts as unchanged and is rewritten under today's key."""
    from mocapkit.fileio import read_json, sha256_json, write_json_atomic
    from mocapkit.pipelines.runner import STATE_NAME, Stage, run_stages

    def stages(out, key: dict, earlier=()) -> list[Stage]:
        def run():
            (out / "made").mkdir(exist_ok=True)
            return {"made": str(out / "made")}
        return [Stage("make", lambda: key, run, earlier_keys=lambda: earlier)]

    here = tmp_path / "here"
    assert run_stages(here, stages(here, {"a": 1}), log=lambda _: None)[0].status == "ran"
    assert read_json(here / STATE_NAME)["stages"]["make"]["outputs"] == {"made": "made"}
    there = tmp_path / "there"
    here.rename(there)
    outcome = run_stages(there, stages(there, {"a": 1}), log=lambda _: None)[0]
    assert outcome.status == "skipped" and outcome.outputs == {"made": str(there / "made")}

    # a version-1 file, its output recorded as given, keyed by an earlier form
    write_json_atomic(there / STATE_NAME, {"stages": {"make": {
        "key": sha256_json({"a": 1, "where": str(there)}),
        "outputs": {"made": str(there / "made")}}}})
    assert run_stages(there, stages(there, {"a": 1}), log=lambda _: None)[0].status == "ran"
    write_json_atomic(there / STATE_NAME, {"stages": {"make": {
        "key": sha256_json({"a": 1, "where": str(there)}),
        "outputs": {"made": str(there / "made")}}}})
    (there / "made" / "kept").write_text("")
    outcome = run_stages(there, stages(there, {"a": 1}, [{"a": 1, "where": str(there)}]),
                         log=lambda _: None)[0]
    assert outcome.status == "skipped" and (there / "made" / "kept").exists()
    state = read_json(there / STATE_NAME)
    assert state["version"] == 2 and state["stages"]["make"] == {
        "key": sha256_json({"a": 1}), "outputs": {"made": "made"}}
