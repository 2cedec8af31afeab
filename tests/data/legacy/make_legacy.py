"""How tests/data/legacy/ was made: runs and datasets written by mocapkit at commit dba59aa
(before the layer and trainer restructuring), with the outputs that code computed
(expected.npz), so that tests can check today's code still loads them and computes the same.

Run from a checkout of that commit (the installed layout: cli/ and pipelines/ reachable as
mocapkit.cli / mocapkit.pipelines) with MINARI_DATASETS_PATH pointing at an empty folder:
    python make_legacy.py OUT
"""

import gzip
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import torch

out = Path(sys.argv[1])
out.mkdir(parents=True)
work = out / "work"
work.mkdir()


def cli(*args):
    subprocess.run([sys.executable, "-m", "mocapkit.cli.app", *map(str, args)], check=True,
                   env={**__import__("os").environ, "OMP_NUM_THREADS": "1"})


from mocapkit.sources.cmu import bundled_clip  # noqa: E402

amc, asf = bundled_clip()
lines = gzip.decompress(amc.read_bytes()).decode().splitlines(keepends=True)
cut = next(i for i, line in enumerate(lines) if line.strip() == "145")  # 144 frames: 1.2 s
(work / "01_01.amc").write_text("".join(lines[:cut]))
(work / "01.asf").write_bytes(gzip.decompress(asf.read_bytes()))
cli("convert", work / "01_01.amc", "--out", out / "motion", "--format", "h5")
cli("train", "vae", "--data", out / "motion", "--out", out / "vae", "--steps", "3",
    "--batch-size", "2", "--window", "16", "--channels", "8", "--res-blocks", "1",
    "--latent-dim", "4", "--warmup-steps", "1", "--device", "cpu")
cli("encode", "--model", out / "vae", "--data", out / "motion", "--out", out / "latents",
    "--format", "h5")
cli("train", "prior", "--latents", out / "latents", "--out", out / "prior", "--steps", "3",
    "--batch-size", "2", "--seq-len", "8", "--layers", "1", "--d-model", "16",
    "--components", "2", "--warmup-steps", "1", "--device", "cpu")
cli("train", "lowlevel", "--data", out / "motion", "--latents", out / "latents", "--out",
    out / "lowlevel", "--steps", "2", "--envs", "2", "--unroll", "4", "--hidden", "8",
    "--layers", "2", "--device", "cpu")
cli("d4rl", "collect", "AntMaze_UMaze-v4", "-n", "2", "-T", "12", "--dataset-id",
    "legacy/antmaze-v0")
cli("d4rl", "import", "legacy/antmaze-v0", "--out", out / "antmaze")

from mocapkit.offline.models import bc_config  # noqa: E402
from mocapkit.offline.training import train_bc  # noqa: E402

train_bc(bc_config("antmaze", steps=3, batch_size=8, device="cpu", val_clips="episode_1",
                   **{"model.hidden": 16, "model.encoder_hidden": 16}), out / "antmaze",
         out / "bc", progress=False)

# what this code computes with them
from mocapkit.rl.policy import load_policy  # noqa: E402
from mocapkit.shards.dataset import Dataset  # noqa: E402
from mocapkit.train.trainers import load_trained  # noqa: E402

generator = torch.Generator().manual_seed(0)
vae = load_trained(out / "vae").model
features = torch.as_tensor(Dataset.open(out / "motion").read_clip("CMU_001_01", [
    "vae_features"]).arrays["vae_features"])[None]
with torch.no_grad():
    vae_mean, vae_std = vae.encode((features - vae.feature_mean) / vae.feature_std)
    prior = load_trained(out / "prior").model
    latents = torch.tanh(torch.randn(2, 9, 4, generator=generator))
    prior_nll = prior.nll_per_dim(torch.atanh(latents.clamp(-0.99, 0.99)))
    bc = load_trained(out / "bc").model
    history = torch.randn(3, 1, 27, generator=generator)
    future = torch.randn(3, 5, 27, generator=generator)
    bc_latent_mean, _ = bc.encode(future)
    bc_action = bc.act(history, torch.tanh(bc_latent_mean))
    policy = load_policy(out / "lowlevel")
    vector = torch.randn(3, policy.layout.size, generator=generator)
    lowlevel_mean = policy.network(vector).mean
np.savez(out / "expected.npz", vae_features=features.numpy(), vae_mean=vae_mean.numpy(),
         vae_std=vae_std.numpy(), prior_latents=latents.numpy(), prior_nll=prior_nll.numpy(),
         bc_history=history.numpy(), bc_future=future.numpy(),
         bc_latent_mean=bc_latent_mean.numpy(), bc_action=bc_action.numpy(),
         lowlevel_vector=vector.numpy(), lowlevel_mean=lowlevel_mean.numpy())
shutil.rmtree(work)
shutil.rmtree(out / "motion")  # (its features are in expected.npz)
shutil.rmtree(out / "antmaze")  # (the latents are the dataset kept)
for run in ("vae", "prior", "lowlevel", "bc"):  # keep what loading needs: final.pt's model
    for extra in ("log.csv", "tensorboard"):
        path = out / run / extra
        shutil.rmtree(path) if path.is_dir() else path.unlink(missing_ok=True)
    checkpoints = out / run / "checkpoints"
    for path in checkpoints.iterdir():
        if path.name != "final.pt":
            path.unlink()
    state = torch.load(checkpoints / "final.pt", weights_only=True)
    for key in ("optimizer", "rng", "rank_states"):  # not read when loading a finished run
        state.pop(key, None)
    torch.save(state, checkpoints / "final.pt")
