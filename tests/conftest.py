"""Shared fixtures. Real data lives in ../shared/data (read-only); tests using it skip without
it, and fail instead under CI=true (CI has it)."""

from __future__ import annotations

import json
import os
import sys
import warnings
from importlib import metadata
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def _prefer_the_installed_package() -> None:
    """``python -m pytest`` puts the repository first on sys.path, where the source folder
    mocapkit/ (without cli/ and pipelines/, which only an installed package holds as
    mocapkit.cli / mocapkit.pipelines) would shadow a non-editable install (``pip install .``):
    then test the installed package."""
    try:
        direct_url = metadata.distribution("mocapkit").read_text("direct_url.json")
    except metadata.PackageNotFoundError:
        return
    if direct_url and json.loads(direct_url).get("dir_info", {}).get("editable"):
        return  # an editable install maps mocapkit.cli / .pipelines onto the repository
    sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != REPO]


_prefer_the_installed_package()

import numpy as np  # noqa: E402
import pytest  # noqa: E402

warnings.filterwarnings("ignore", message=".*DISPLAY environment variable.*")
os.environ.setdefault("MUJOCO_GL", "disable")
# One torch thread for every trainer (the thread rule's override): CI machines have 2 cores, and
# a second thread slows down many times over when another process (a DDP peer, a DataLoader
# worker, a subprocess under test) competes for them. OpenMP is configured before torch loads.
os.environ.setdefault("MOCAPKIT_THREADS", "1")
from mocapkit.threads import configure_openmp  # noqa: E402

configure_openmp()

SHARED_DATA = Path(os.environ.get("MOCAPKIT_SHARED_DATA", REPO.parent / "shared" / "data"))


def free_port() -> int:
    """A free TCP port on localhost (for a torch.distributed rendezvous)."""
    import socket

    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def shared_file(*parts: str) -> Path:
    """Path under ../shared/data; when it is absent the test skips, or fails under CI=true (CI
    has the data: a missing file there is a broken set-up, not a reason to test less)."""
    path = SHARED_DATA.joinpath(*parts)
    if not path.exists():
        if os.environ.get("CI", "").lower() == "true":
            pytest.fail(f"CI=true but the real data is missing: {path}")
        pytest.skip(f"real data not available: {path}")
    return path


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(0)


@pytest.fixture(scope="session")
def v2020_model():
    from mocapkit.kinematics import v2020

    return v2020.shared_model()


def bundled_cmu_source(folder: Path) -> Path:
    """``folder`` (made) holding the bundled CMU clip as a `convert` source: 01_01.amc.gz and
    01.asf.gz."""
    from mocapkit.sources.cmu import bundled_clip

    amc, asf = bundled_clip()
    folder.mkdir(parents=True)
    (folder / "01_01.amc.gz").write_bytes(amc.read_bytes())
    (folder / "01.asf.gz").write_bytes(asf.read_bytes())
    return folder


@pytest.fixture(scope="session")
def humanoid_models(tmp_path_factory) -> Path:
    """Quickstart-size VAE, prior and low level on the bundled CMU clip (``RUN/vae``,
    ``RUN/prior``, ``RUN/lowlevel``; `mocapkit.pipelines.humanoid`), built once per session."""
    from mocapkit.pipelines import humanoid

    root = tmp_path_factory.mktemp("humanoid_models")
    source = bundled_cmu_source(root / "source")
    tiny = {"vae": {"steps": 4, "batch_size": 4, "window": 32, "model.channels": 16},
            "prior": {"steps": 3, "batch_size": 4, "model.seq_len": 64, "model.d_model": 32,
                      "model.num_layers": 1},
            "lowlevel": {"steps": 2, "batch_size": 4, "hidden": 32, "layers": 2,
                         "eval_envs": 2, "vmpo.unroll": 8}}
    config = humanoid.HumanoidConfig(sources=[str(source)], out=str(root / "run"),
                                     device="cpu", **tiny)
    humanoid.run(config, ["convert", "train_vae", "encode", "train_prior", "train_lowlevel"],
                 log=lambda line: None)
    return root / "run"


@pytest.fixture(scope="module")
def minari_root(tmp_path_factory):
    """A fresh, empty ``$MINARI_DATASETS_PATH`` for the module's tests (offline data)."""
    root = tmp_path_factory.mktemp("minari")
    with pytest.MonkeyPatch.context() as patch:
        patch.setenv("MINARI_DATASETS_PATH", str(root))
        yield root


def collect_and_import(env_id: str, dataset_id: str, out: Path, *, episodes: int,
                       max_steps: int, seed: int) -> Path:
    """A random-policy Minari dataset collected in the real ``env_id`` (under the
    ``minari_root`` fixture's ``$MINARI_DATASETS_PATH``), imported as an offline dataset at
    ``out``; returns ``out``."""
    from mocapkit.offline.minari_io import collect, import_minari

    collect(env_id, episodes=episodes, max_steps=max_steps, dataset_id=dataset_id, seed=seed)
    import_minari(dataset_id, out)
    return out


@pytest.fixture(scope="session", autouse=True)
def one_torch_thread():
    """One intra-op thread for code outside the trainers too (see MOCAPKIT_THREADS above)."""
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)
