"""Shared fixtures. Real data lives in ../shared/data (read-only); tests using it skip
without it."""

from __future__ import annotations

import os
import warnings
from pathlib import Path

import numpy as np
import pytest

warnings.filterwarnings("ignore", message=".*DISPLAY environment variable.*")
os.environ.setdefault("MUJOCO_GL", "disable")
# One torch thread for every trainer (the thread rule's override): CI machines have 2 cores, and
# a second thread slows down many times over when another process (a DDP peer, a DataLoader
# worker, a subprocess under test) competes for them. OpenMP is configured before torch loads.
os.environ.setdefault("MOCAPKIT_THREADS", "1")
from mocapkit.threads import configure_openmp  # noqa: E402

configure_openmp()

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = Path(os.environ.get("MOCAPKIT_SHARED_DATA", REPO.parent / "shared" / "data"))


def free_port() -> int:
    """A free TCP port on localhost (for a torch.distributed rendezvous)."""
    import socket

    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def shared_file(*parts: str) -> Path:
    """Path under ../shared/data, or skip the test when it is absent."""
    path = SHARED_DATA.joinpath(*parts)
    if not path.exists():
        pytest.skip(f"real data not available: {path}")
    return path


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(0)


@pytest.fixture(scope="session")
def v2020_model():
    from mocapkit.kinematics import v2020

    return v2020.shared_model()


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
