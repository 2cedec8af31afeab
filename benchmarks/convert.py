"""Conversion throughput, one run: output frames/s per core, end to end with the full feature set.

- ``amc_frames_per_s``: the real CMU clip 01_01 (``../shared/data/cmu``, else the bundled 10 s
  excerpt) through mocapkit's whole per-clip path — parse ASF/AMC, retarget, resample to 0.03 s,
  place on the ground, MuJoCo features (dm_control's set + qpos/qvel) — in one process.
- ``parse_amc_frames_per_s``: dm_control's `suite.utils.parse_amc.convert` on the same AMC
  (qpos + forward-difference qvel for the suite humanoid only) as the baseline;
  ``amc_ratio`` = ours / baseline (target >= 3).
- ``amass_frames_per_s``: a synthetic 10-minute 120 Hz SMPL+H file through the same path
  (target >= 30,000).
- ``write_frames_per_s``: writing those frames as HDF5 + MCAP shards (not part of the above).

    python benchmarks/convert.py [--repeats 5] [--json]
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

from mocapkit.kinematics.motion_arrays import MOTION_ARRAYS
from mocapkit.pipelines.convert import ConvertConfig, SourceFile, convert_file
from mocapkit.shards.writer import DatasetWriter
from mocapkit.sources.cmu import bundled_clip
from mocapkit.sources.synthetic import smooth_random_motion, write_smplh

from timing import best_time

SHARED_CMU = Path(__file__).resolve().parents[2] / "shared" / "data" / "cmu"


def frames_per_second(run, repeats: int) -> tuple[float, int]:
    """(output frames / fastest wall time, frames) over ``repeats`` calls of ``run``."""
    seconds, frames = best_time(run, repeats)
    return frames / seconds, frames


def cmu_files() -> tuple[Path, Path, str]:
    if (SHARED_CMU / "01_01.amc").is_file():
        return SHARED_CMU / "01_01.amc", SHARED_CMU / "01.asf", "real 01_01 (2,751 frames)"
    amc, asf = bundled_clip()
    return amc, asf, "bundled 01_01 excerpt (1,200 frames)"


def parse_amc_baseline(amc: Path):
    """dm_control's converter needs a plain-text AMC and the suite humanoid's physics."""
    import gzip

    from dm_control.suite import humanoid_CMU
    from dm_control.suite.utils import parse_amc

    physics = humanoid_CMU.Physics.from_xml_string(*humanoid_CMU.get_model_and_assets())
    if amc.suffix == ".gz":
        plain = Path(tempfile.mkdtemp()) / amc.stem
        plain.write_bytes(gzip.decompress(amc.read_bytes()))
        amc = plain
    return lambda: parse_amc.convert(str(amc), physics, 0.03).qpos.shape[1]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--amass-minutes", type=float, default=10.0)
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    args = parser.parse_args()

    amc, asf, label = cmu_files()
    config = ConvertConfig(sources=[], out="", asf=str(asf))
    amc_source = SourceFile(amc, amc.parent, "amc")
    clips = []

    def ours_amc() -> int:
        clips[:] = convert_file(amc_source, config)
        return clips[0].num_frames

    figures: dict[str, float] = {}
    convert_file(amc_source, config)  # warm caches (model compile) outside the timing
    figures["amc_frames_per_s"], amc_frames = frames_per_second(ours_amc, args.repeats)
    figures["parse_amc_frames_per_s"], _ = frames_per_second(parse_amc_baseline(amc), args.repeats)
    figures["amc_ratio"] = figures["amc_frames_per_s"] / figures["parse_amc_frames_per_s"]

    with tempfile.TemporaryDirectory() as tmp:
        source_frames = int(args.amass_minutes * 60 * 120)
        npz = write_smplh(Path(tmp) / "KIT" / "1" / "synthetic_poses.npz",
                          smooth_random_motion(source_frames, seed=0))
        amass_source = SourceFile(npz, Path(tmp), "amass")
        amass_clips = []

        def ours_amass() -> int:
            amass_clips[:] = convert_file(amass_source, config)
            return amass_clips[0].num_frames

        figures["amass_frames_per_s"], amass_frames = frames_per_second(ours_amass, args.repeats)

        def write() -> int:
            with DatasetWriter(Path(tmp) / "out", "motion", MOTION_ARRAYS) as writer:
                for clip in clips + amass_clips:
                    writer.add(clip)
            return sum(c.num_frames for c in clips + amass_clips)

        figures["write_frames_per_s"], _ = frames_per_second(write, 2)

    if args.json:
        print(json.dumps({k: round(v, 3) for k, v in figures.items()}))
        return
    print(f"AMC: {label}, {amc_frames:,} output frames at 0.03 s; AMASS: synthetic "
          f"{args.amass_minutes:g} min SMPL+H at 120 Hz, {amass_frames:,} output frames")
    print(f"{'measurement (output frames/s, 1 process)':46s} {'value':>10s}  target")
    for key, text, target in (
            ("amc_frames_per_s", "mocapkit AMC end to end (features incl.)", ""),
            ("parse_amc_frames_per_s", "dm_control parse_amc.convert (baseline)", ""),
            ("amc_ratio", "ratio", ">= 3"),
            ("amass_frames_per_s", "mocapkit AMASS end to end (features incl.)", ">= 30,000"),
            ("write_frames_per_s", "writing HDF5 + MCAP shards", "")):
        print(f"{text:46s} {figures[key]:10,.2f}  {target}")


if __name__ == "__main__":
    main()
