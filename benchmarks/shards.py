"""Shard and window throughput, one run, synthetic V2020 motion with real MuJoCo features.

Measures write and read frames/s of HDF5 and MCAP datasets (all topics; reads return the
training arrays), random 256-frame windows/s in batches of 128 from `MotionWindows` in RAM mode
(the dataset decoded into memory once) and in streaming mode (windows read from the HDF5 shards
per batch, for datasets larger than memory), and the same gather from an in-memory numpy array
(the ceiling of RAM mode). Targets (issue 4): MotionWindows >= 50 %
of the numpy ceiling; MCAP write with all topics >= 20k frames/s; MCAP raw read >= 50k frames/s.

    python benchmarks/shards.py [--frames 20000] [--repeats 3] [--json]
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

import numpy as np

from mocapkit.data.windows import MotionWindows
from mocapkit.kinematics.motion_arrays import MOTION_ARRAYS
from mocapkit.shards.dataset import Dataset
from mocapkit.shards.writer import DatasetWriter
from mocapkit.sources.synthetic import synthetic_clip

from timing import best_rate

WINDOW, BATCH = 256, 128
WINDOW_FEATURES = ["qpos", "body_positions"]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--frames", type=int, default=20_000)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--batches", type=int, default=20)
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    args = parser.parse_args()

    clip_frames = 2_000
    clips = [synthetic_clip(f"SYN_{i:03d}", clip_frames, seed=i)
             for i in range(max(1, args.frames // clip_frames))]
    frames = sum(c.num_frames for c in clips)
    figures: dict[str, float] = {"frames": frames}
    with tempfile.TemporaryDirectory() as tmp:
        roots = {fmt: Path(tmp) / fmt for fmt in ("h5", "mcap")}

        def write(fmt: str) -> None:
            with DatasetWriter(roots[fmt], "motion", MOTION_ARRAYS, formats=(fmt,)) as writer:
                for clip in clips:
                    writer.add(clip)

        def read(fmt: str) -> None:
            with Dataset.open(roots[fmt]) as dataset:
                list(dataset.iter_clips(format=fmt))

        for fmt in ("h5", "mcap"):
            figures[f"{fmt}_write_frames_per_s"] = best_rate(frames, lambda fmt=fmt: write(fmt),
                                                             args.repeats)
            figures[f"{fmt}_read_frames_per_s"] = best_rate(frames, lambda fmt=fmt: read(fmt),
                                                            args.repeats)
            figures[f"{fmt}_bytes_per_frame"] = sum(
                p.stat().st_size for p in roots[fmt].iterdir()) / frames

        windows = MotionWindows(roots["h5"], WINDOW_FEATURES, window=WINDOW, stride=1, pad=False,
                                in_memory=True)
        streamed = MotionWindows(roots["h5"], WINDOW_FEATURES, window=WINDOW, stride=1,
                                 pad=False, in_memory=False)
        order = windows.order(seed=0)
        stream_order = streamed.order(seed=0)
        windows.batch(order[:BATCH])  # decode into RAM once, outside the timing
        count = args.batches * BATCH

        def motion_windows() -> None:
            for b in range(args.batches):
                windows.batch(order[b * BATCH:(b + 1) * BATCH])

        def streamed_windows() -> None:
            for b in range(args.batches):
                streamed.batch(stream_order[b * BATCH:(b + 1) * BATCH])

        array = np.concatenate([windows._arrays[name] for name in WINDOW_FEATURES], 1)
        rng = np.random.default_rng(0)

        def numpy_windows() -> None:
            for _ in range(args.batches):
                starts = rng.integers(0, len(array) - WINDOW, BATCH)
                np.ascontiguousarray(array[starts[:, None] + np.arange(WINDOW)])

        figures["windows_per_s"] = best_rate(count, motion_windows, args.repeats)
        figures["streamed_windows_per_s"] = best_rate(count, streamed_windows, args.repeats)
        figures["numpy_windows_per_s"] = best_rate(count, numpy_windows, args.repeats)
    figures["windows_ratio"] = figures["windows_per_s"] / figures["numpy_windows_per_s"]
    figures["streamed_ratio"] = figures["streamed_windows_per_s"] / figures["windows_per_s"]

    if args.json:
        print(json.dumps({k: round(v, 3) for k, v in figures.items()}))
        return
    print(f"{frames:,} frames of synthetic motion, {len(clips)} clips, "
          f"{len(MOTION_ARRAYS)} features; windows {WINDOW} x batch {BATCH} of "
          f"{'+'.join(WINDOW_FEATURES)}")
    print(f"{'measurement':38s} {'value':>12s}  target")
    rows = [("h5 write frames/s", "h5_write_frames_per_s", ""),
            ("h5 read frames/s", "h5_read_frames_per_s", ""),
            ("mcap write frames/s (all topics)", "mcap_write_frames_per_s", ">= 20,000"),
            ("mcap read frames/s (raw topic)", "mcap_read_frames_per_s", ">= 50,000"),
            ("h5 bytes/frame", "h5_bytes_per_frame", ""),
            ("mcap bytes/frame", "mcap_bytes_per_frame", ""),
            ("MotionWindows windows/s, RAM mode", "windows_per_s", ""),
            ("MotionWindows windows/s, streaming", "streamed_windows_per_s", ""),
            ("numpy ceiling windows/s", "numpy_windows_per_s", ""),
            ("MotionWindows RAM / numpy", "windows_ratio", ">= 0.5"),
            ("MotionWindows streaming / RAM", "streamed_ratio", "")]
    for label, key, target in rows:
        print(f"{label:38s} {figures[key]:12,.2f}  {target}")


if __name__ == "__main__":
    main()
