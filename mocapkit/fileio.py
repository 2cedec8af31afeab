"""Small file helpers: content hashes, JSON, and atomic file writes (temporary name, then
rename)."""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import re
import tempfile
from pathlib import Path
from typing import Any, Iterator

_HASH_BLOCK = 1 << 20


def sha256_file(path: str | Path) -> str:
    """Hex sha256 of a file's bytes."""
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(_HASH_BLOCK), b""):
            digest.update(block)
    return digest.hexdigest()


def sha256_bytes(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def sha256_json(obj: Any) -> str:
    """Hash of a JSON-serialisable object in canonical form (sorted keys, no spaces)."""
    return sha256_bytes(canonical_json(obj).encode())


def canonical_json(obj: Any) -> str:
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), default=_json_default)


def _json_default(obj: Any) -> Any:
    import numpy as np

    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"not JSON serialisable: {type(obj).__name__}")


@contextlib.contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """Yield a temporary sibling file name ``.<name>.<random>.tmp``; rename it onto ``path``
    only if the block succeeds (on an exception it is removed), so a reader never sees a
    half-written file. Directories: `mocapkit.outputs.make_staging_dir`."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp_name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    tmp = Path(tmp_name)
    plain_permissions(tmp)  # mkstemp's are 0600: others on a shared machine could not read
    try:
        yield tmp
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def plain_permissions(path: Path) -> None:
    """Give ``path`` the permissions a plain ``open`` / ``mkdir`` gives under the umask."""
    umask = os.umask(0)
    os.umask(umask)
    path.chmod((0o777 if path.is_dir() else 0o666) & ~umask)


_NUMBER_LIST = re.compile(r"\[\s+((?:-?[0-9.eE+-]+|null|true|false)(?:,\s+(?:-?[0-9.eE+-]+|null|"
                          r"true|false))*)\s+\]")


def dumps_readable(obj: Any, indent: int = 1) -> str:
    """Indented JSON (sorted keys) with lists of numbers kept on one line each."""
    text = json.dumps(obj, indent=indent, sort_keys=True, default=_json_default)
    return _NUMBER_LIST.sub(lambda m: "[" + " ".join(m.group(1).split()) + "]", text)


def write_json_atomic(path: str | Path, obj: Any, indent: int | None = 2) -> None:
    """Write ``obj`` as JSON (sorted keys, number lists on one line, trailing newline) via a
    temporary file and rename."""
    text = (dumps_readable(obj, indent) if indent else
            json.dumps(obj, sort_keys=True, default=_json_default)) + "\n"
    with atomic_path(path) as tmp:
        tmp.write_text(text)


def is_occupied(path: str | Path) -> bool:
    """Whether ``path`` is a file or a non-empty directory: an output not to write over."""
    path = Path(path)
    return path.exists() and (not path.is_dir() or any(path.iterdir()))


def read_json(path: str | Path) -> Any:
    return json.loads(Path(path).read_text())
