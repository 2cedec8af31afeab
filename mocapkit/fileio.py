"""Small file helpers: content hashes, JSON, and atomic file writes (temporary name, then
rename)."""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import re
import secrets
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
    tmp = None
    try:  # created inside the try: an interrupt at any point leaves no temporary file behind
        tmp = create_temporary(path, directory=False)
        yield tmp
        os.replace(tmp, path)
    except BaseException:
        if tmp is not None:
            tmp.unlink(missing_ok=True)
        raise


def temporary_name(path: Path) -> Path:
    """A fresh hidden sibling name ``.<name>.<random>.tmp`` of ``path`` (not created)."""
    return path.with_name(f".{path.name}.{secrets.token_hex(4)}.tmp")


def create_temporary(path: Path, directory: bool, registry: set[Path] | None = None) -> Path:
    """Create a new empty file or folder `temporary_name` beside ``path`` with the permissions a
    plain ``open`` / ``mkdir`` gives under the umask. The name joins ``registry`` (of what to
    clean up at exit) *before* it is created, so that an interrupt at any point can never leave
    an unregistered one behind."""
    while True:
        tmp = temporary_name(path)
        if registry is not None:
            registry.add(tmp)
        try:
            if directory:
                os.mkdir(tmp, 0o777)
            else:
                os.close(os.open(tmp, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o666))
            return tmp
        except FileExistsError:  # another one's: never ours to clean up
            if registry is not None:
                registry.discard(tmp)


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
