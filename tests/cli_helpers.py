"""Helpers for tests that drive the real CLI (typer's CliRunner) and read run directories."""

from __future__ import annotations

import csv
from pathlib import Path

from typer.testing import CliRunner

from mocapkit.cli.app import app

runner = CliRunner()


def invoke(*args, code: int = 0):
    """Run ``mocapkit ARGS...`` in-process and assert its exit code."""
    result = runner.invoke(app, [str(a) for a in args])
    assert result.exit_code == code, result.output + repr(result.exception)
    return result


def one_line(result) -> str:
    """The command's output with all whitespace runs collapsed (rich wraps long lines)."""
    return " ".join(result.output.split())


def read_log(run: Path) -> list[dict[str, str]]:
    """Rows of ``RUN/log.csv``."""
    with open(Path(run) / "log.csv", newline="") as handle:
        return list(csv.DictReader(handle))


def assert_picture(path: Path, min_width: int = 300, min_height: int = 200) -> None:
    """``path`` is a PNG of at least that many pixels whose content is not blank (many distinct
    colours, not one flat colour)."""
    import numpy as np
    from matplotlib import image

    path = Path(path)
    assert path.is_file() and path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", path
    pixels = image.imread(path)
    height, width = pixels.shape[:2]
    assert width >= min_width and height >= min_height, (path, pixels.shape)
    flat = pixels[..., :3].reshape(-1, 3)
    assert flat.std(axis=0).max() > 0.05, f"{path} is blank"
    assert len(np.unique((flat * 255).astype(np.uint8), axis=0)) > 10, f"{path} is blank"
