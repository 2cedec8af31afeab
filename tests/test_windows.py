"""MotionWindows: anchors, pad masks, splits, normalization, order, streaming, DataLoader."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from mocapkit.data.windows import MotionWindows, Segment
from mocapkit.kinematics.motion_arrays import MOTION_ARRAYS
from mocapkit.shards.writer import DatasetWriter
from mocapkit.sources.synthetic import synthetic_clip

LENGTHS = {"CMU_001_01": 50, "CMU_002_01": 23, "CMU_003_01": 10}


@pytest.fixture(scope="module")
def dataset_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("windows") / "ds"
    with DatasetWriter(root, "motion", MOTION_ARRAYS, formats=("h5",), shard_bytes=1) as w:
        for i, (clip_id, frames) in enumerate(LENGTHS.items()):
            w.add(synthetic_clip(clip_id, frames, seed=i))
    return root


def test_anchor_index_with_and_without_padding(dataset_root):
    full = MotionWindows(dataset_root, ["joints"], window=16, stride=4, pad=False)
    # only windows entirely inside a clip: starts 0..34 step 4 (9) and 0..7 (2); 10 frames: none
    assert len(full) == 9 + 2
    padded = MotionWindows(dataset_root, ["joints"], window=16, stride=4, pad=True)
    assert len(padded) == len(range(0, 50, 4)) + len(range(0, 23, 4)) + len(range(0, 10, 4))
    assert full.batch(np.arange(len(full)))["mask"].all()


def test_pad_mask_and_values_at_clip_end(dataset_root):
    windows = MotionWindows(dataset_root, ["joints"], window=16, stride=1, pad=True,
                            normalize=False)
    clip = windows.dataset.read_clip("CMU_003_01", ["joints"])
    index = int(np.flatnonzero((windows.anchors[:, 0] == 2) & (windows.anchors[:, 1] == 4))[0])
    item = windows[index]
    assert item["mask"].tolist() == [True] * 6 + [False] * 10
    np.testing.assert_array_equal(item["joints"][:6].numpy(), clip.arrays["joints"][4:10])
    np.testing.assert_array_equal(item["joints"][6:].numpy(),
                                  np.repeat(clip.arrays["joints"][9:10], 10, 0))  # edge padding


def test_segments_split_one_clip(dataset_root):
    train = MotionWindows(dataset_root, ["qpos"], window=8, stride=1, pad=False,
                          segments=[Segment("CMU_001_01", 0, 40)])
    val = MotionWindows(dataset_root, ["qpos"], window=8, stride=1, pad=False,
                        segments=[Segment("CMU_001_01", 40, 50)])
    assert len(train) == 33 and len(val) == 3
    assert train.anchors[:, 1].max() + 8 <= 40 and val.anchors[:, 1].min() == 40
    with pytest.raises(ValueError, match="outside"):
        MotionWindows(dataset_root, ["qpos"], window=8, segments=[Segment("CMU_001_01", 0, 51)])


def test_normalization_uses_manifest_statistics(dataset_root):
    windows = MotionWindows(dataset_root, ["joints"], window=10, stride=10, pad=False)
    raw = MotionWindows(dataset_root, ["joints"], window=10, stride=10, pad=False,
                        normalize=False)
    stats = windows.dataset.stats("joints")
    batch, raw_batch = windows.batch(np.arange(len(windows))), raw.batch(np.arange(len(raw)))
    expected = (raw_batch["joints"].numpy() - stats.mean) / np.maximum(stats.std, 1e-6)
    np.testing.assert_allclose(batch["joints"].numpy(), expected, rtol=1e-4, atol=1e-4)


def test_order_depends_only_on_seed_epoch_rank_world(dataset_root):
    windows = MotionWindows(dataset_root, ["joints"], window=4, stride=1, pad=False)
    again = MotionWindows(dataset_root, ["joints"], window=4, stride=1, pad=False)
    np.testing.assert_array_equal(windows.order(3, epoch=2), again.order(3, epoch=2))
    assert not np.array_equal(windows.order(3, epoch=2), windows.order(3, epoch=3))
    ranks = [windows.order(3, epoch=0, rank=r, world_size=3) for r in range(3)]
    assert len({len(r) for r in ranks}) == 1
    assert set(np.concatenate(ranks)) == set(range(len(windows)))


def test_streaming_mode_returns_the_same_batches(dataset_root):
    in_ram = MotionWindows(dataset_root, ["qpos", "joints"], window=12, stride=3)
    streaming = MotionWindows(dataset_root, ["qpos", "joints"], window=12, stride=3,
                              in_memory=False)
    order = streaming.order(0)
    shards = streaming._shard_of_segment[streaming.anchors[order, 0]]
    assert (shards[1:] != shards[:-1]).sum() == len(LENGTHS) - 1  # one block per shard
    for start in range(0, len(order), 7):
        indices = order[start:start + 7]
        a, b = in_ram.batch(indices), streaming.batch(indices)
        for key in a:
            assert torch.equal(a[key], b[key]), key


def test_dataloader_workers(dataset_root):
    windows = MotionWindows(dataset_root, ["joints"], window=8, stride=2)
    sampler = torch.utils.data.BatchSampler(windows.order(1).tolist(), batch_size=5,
                                            drop_last=False)
    expected = windows.batch(windows.order(1))["joints"]
    batched = torch.utils.data.DataLoader(windows, batch_sampler=sampler,
                                          collate_fn=lambda batch: batch, num_workers=2)
    assert torch.equal(torch.cat([batch["joints"] for batch in batched]), expected)
    unbatched = torch.utils.data.DataLoader(windows, sampler=sampler, batch_size=None,
                                            num_workers=2)
    assert torch.equal(torch.cat([batch["joints"] for batch in unbatched]), expected)
