"""How tests/data/legacy/pipeline.tar.xz was made: a `mocapkit run humanoid` folder written by
mocapkit at commit b059fcf plus its change to the pipeline records (2026-12-24, #24: outputs
relative to the folder, the convert stage keyed without the sources' location), on the bundled
CMU clip with tiny models, through the stages convert, train_vae and encode. The archive keeps
only what the stages' keys and the skip check read (pipeline.json, config.json, the two
manifests, the VAE's config and final checkpoint: about 90 KB instead of 2.5 MB), so that tests
can check today's code skips every stage of it wherever it lies.

    python tests/data/legacy/make_legacy_pipeline.py
"""

import os
import tarfile
import tempfile
from pathlib import Path

from mocapkit.pipelines import humanoid
from mocapkit.sources.cmu import bundled_clip

ARCHIVE = Path(__file__).resolve().parent / "pipeline.tar.xz"
STAGES = ["convert", "train_vae", "encode"]
KEPT = ["pipeline.json", "config.json", "data/manifest.json", "vae/config.json",
        "vae/checkpoints/final.pt", "latents/manifest.json"]

with tempfile.TemporaryDirectory() as folder:
    os.chdir(folder)
    source = Path("source")
    source.mkdir()
    amc, asf = bundled_clip()
    (source / "01_01.amc.gz").write_bytes(amc.read_bytes())
    (source / "01.asf.gz").write_bytes(asf.read_bytes())
    config = humanoid.HumanoidConfig(
        sources=[str(source)], out="pipeline", device="cpu",
        vae={"steps": 2, "batch_size": 4, "window": 32, "checkpoint_every": 2,
             "model.channels": 4, "val_clips": "CMU_001_01:267-334"})
    humanoid.run(config, STAGES)
    with tarfile.open(ARCHIVE, "w:xz") as archive:
        for name in KEPT:
            archive.add(Path("pipeline") / name)
