"""`Dataset`: read a mocapkit dataset (a directory with manifest.json) or a single shard file.

Both formats return identical arrays: HDF5 training arrays and the MCAP raw topic hold the same
float32 values bit for bit. Each shard's sha256 is checked against the manifest when the
dataset first opens it (``verify=False``, the CLI's ``--no-verify``, skips the check), so a
corrupted shard is reported as one line naming it, whichever feature is damaged; a shard that
cannot be read at all is reported the same way. A dataset directory that a live process is
still writing is refused (`mocapkit.outputs.check_not_being_written`).
"""

from __future__ import annotations

import contextlib
from pathlib import Path
from typing import Iterable, Iterator, Sequence

import h5py

from mocapkit.clip import Clip, FeatureSpec
from mocapkit.errors import InputError
from mocapkit.fileio import sha256_file
from mocapkit.outputs import check_not_being_written
from mocapkit.shards import hdf5_shard
from mocapkit.shards.manifest import MANIFEST_NAME, ClipEntry, Manifest, ShardEntry
from mocapkit.shards.stats import FeatureStats
from mocapkit.workers import hand_over

verify_shards = True
"""Default of `Dataset`'s ``verify`` (the CLI's ``--no-verify`` clears it for a command;
workers get it from their parent)."""
hand_over(__name__, "verify_shards")


class Dataset:
    """A dataset on disk. ``Dataset.open(path)`` accepts a dataset directory, its
    ``manifest.json``, or one ``.h5`` / ``.mcap`` shard (then a manifest is derived from the
    shard, without statistics)."""

    def __init__(self, root: Path, manifest: Manifest, verify: bool | None = None):
        self.root = Path(root)
        self.manifest = manifest
        self.verify = verify_shards if verify is None else verify
        self._h5_files: dict[str, h5py.File] = {}
        self._verified: set[str] = set()

    # -- opening ------------------------------------------------------------------------------
    @staticmethod
    def open(path: str | Path, verify: bool | None = None) -> "Dataset":
        """``verify``: check each shard's sha256 on first use (default `verify_shards`)."""
        path = Path(path)
        if path.is_dir() or path.name == MANIFEST_NAME:
            root = path if path.is_dir() else path.parent
            check_not_being_written(root)
            manifest_path = root / MANIFEST_NAME
            if not manifest_path.is_file():
                raise InputError(root, f"not a mocapkit dataset (no {MANIFEST_NAME})")
            try:
                return Dataset(root, Manifest.load(manifest_path), verify)
            except (ValueError, KeyError, TypeError) as err:
                raise InputError(manifest_path, f"unreadable manifest: {err}") from None
        if not path.exists():
            raise InputError(path, "no such file or directory")
        if path.suffix == ".h5":
            return Dataset(path.parent, _manifest_of_h5_shard(path))
        if path.suffix == ".mcap":
            return Dataset(path.parent, _manifest_of_mcap_shard(path))
        raise InputError(path, "not a dataset directory, manifest.json, .h5 or .mcap shard")

    # -- metadata -----------------------------------------------------------------------------
    @property
    def kind(self) -> str:
        return self.manifest.kind

    @property
    def features(self) -> list[FeatureSpec]:
        return self.manifest.features

    @property
    def clip_ids(self) -> list[str]:
        return self.manifest.clip_ids

    @property
    def clips(self) -> list[ClipEntry]:
        return self.manifest.clips

    def stats(self, name: str) -> FeatureStats:
        if name not in self.manifest.statistics:
            raise KeyError(f"no statistics for feature {name!r}")
        return self.manifest.statistics[name]

    @property
    def manifest_sha256(self) -> str | None:
        path = self.root / MANIFEST_NAME
        return sha256_file(path) if path.is_file() else None

    def __len__(self) -> int:
        return len(self.manifest.clips)

    # -- arrays -------------------------------------------------------------------------------
    def read_clip(self, clip_id: str, features: Iterable[str] | None = None,
                  format: str | None = None, full_precision: bool = False) -> Clip:
        """One clip's arrays (training dtype; float64 from the dm_control layer with
        ``full_precision`` for motion HDF5). ``format`` picks ``h5`` or ``mcap`` (default: h5
        when present)."""
        entry = self.manifest.clip(clip_id)
        fmt, shard = entry.shard_for(format)
        if shard is None:
            raise InputError(self.root, f"clip {clip_id} has no {fmt} shard")
        names = list(features) if features is not None else [s.name for s in self.features]
        if fmt == "h5":
            h5 = self._h5(shard)
            with self._reading(shard):
                clip = hdf5_shard.read_h5_clip(h5, clip_id, names, full_precision)
        else:
            (clip,) = self._read_mcap(shard, names, [clip_id])
        return _with_metadata(clip, entry)

    def iter_clips(self, features: Iterable[str] | None = None, format: str | None = None,
                   clip_ids: Sequence[str] | None = None,
                   full_precision: bool = False) -> Iterator[Clip]:
        """Clips in manifest order (or ``clip_ids`` order). MCAP shards are read once per shard
        for all the requested clips they hold (a per-clip MCAP read parses the whole index)."""
        names = list(features) if features is not None else None
        wanted = list(clip_ids) if clip_ids is not None else self.clip_ids
        entries = [self.manifest.clip(clip_id) for clip_id in wanted]
        use_mcap = [e.shard_for(format)[0] == "mcap" for e in entries]
        if not any(use_mcap):
            for clip_id in wanted:
                yield self.read_clip(clip_id, names, format, full_precision)
            return
        by_shard: dict[str, list[str]] = {}
        for entry, mcap in zip(entries, use_mcap):
            if mcap:
                by_shard.setdefault(entry.mcap_shard, []).append(entry.id)
        names = names or [s.name for s in self.features]
        pending: dict[str, Clip] = {}
        for entry, mcap in zip(entries, use_mcap):
            if not mcap:
                yield self.read_clip(entry.id, names, format, full_precision)
                continue
            if entry.id not in pending:
                shard = entry.mcap_shard
                for clip in self._read_mcap(shard, names, by_shard.pop(shard)):
                    pending[clip.clip_id] = clip
            yield _with_metadata(pending.pop(entry.id), entry)

    def _h5(self, shard: str) -> h5py.File:
        if shard not in self._h5_files:
            self.check_shard(shard)
            with self._reading(shard):
                self._h5_files[shard] = h5py.File(self.root / shard, "r")
        return self._h5_files[shard]

    def _read_mcap(self, shard: str, features: list[str], clip_ids: list[str]) -> list[Clip]:
        from mocapkit.shards.mcap_shard import read_mcap_shard

        self.check_shard(shard)
        with self._reading(shard):
            return list(read_mcap_shard(self.root / shard, features=features, clip_ids=clip_ids))

    def check_shard(self, shard: str) -> None:
        """The first time a shard is used: its sha256 against the manifest (when verifying)."""
        if not self.verify or shard in self._verified:
            return
        path = self.root / shard
        entry = next((s for s in self.manifest.shards if s.path == shard), None)
        if not path.is_file():
            raise InputError(path, f"shard missing; run `mocapkit validate {self.root}`")
        if entry is not None and sha256_file(path) != entry.sha256:
            raise InputError(path, "sha256 differs from the manifest (corrupted or rewritten); "
                                   f"run `mocapkit validate {self.root}`")
        self._verified.add(shard)

    @contextlib.contextmanager
    def _reading(self, shard: str) -> Iterator[None]:
        """Reading failures of a shard (a damaged file) as one `InputError` naming it."""
        try:
            yield
        except InputError:
            raise
        except Exception as err:  # h5py, mcap and protobuf raise many types on damaged bytes
            raise InputError(self.root / shard, f"unreadable shard ({type(err).__name__}: "
                                                f"{err}); run `mocapkit validate {self.root}`"
                             ) from None

    def close(self) -> None:
        for handle in self._h5_files.values():
            handle.close()
        self._h5_files.clear()

    def __enter__(self) -> "Dataset":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __getstate__(self):  # picklable for DataLoader workers: file handles reopen lazily
        return {"root": self.root, "manifest": self.manifest, "verify": self.verify,
                "verified": set(self._verified)}

    def __setstate__(self, state):
        self.__init__(state["root"], state["manifest"], state.get("verify"))
        self._verified = set(state.get("verified", ()))


def _with_metadata(clip: Clip, entry: ClipEntry) -> Clip:
    """The manifest's provenance, report, licence and citation on a clip read from a shard."""
    clip.source, clip.report = entry.source, entry.report
    clip.license, clip.citation = entry.license, entry.citation
    return clip


def _manifest_of_h5_shard(path: Path) -> Manifest:
    try:
        with h5py.File(path, "r") as h5:
            kind, specs = hdf5_shard.shard_header(h5)
            clips = []
            for clip_id in hdf5_shard.clip_ids(h5):
                group = h5[clip_id]
                clips.append(ClipEntry(id=clip_id, frames=int(group.attrs["num_steps"]),
                                       dt=float(group.attrs["dt"]), h5_shard=path.name))
    except (OSError, ValueError, KeyError) as err:
        raise InputError(path, f"not a readable mocapkit HDF5 shard: {err}") from None
    shard = ShardEntry(path.name, "h5", path.stat().st_size, sha256_file(path),
                       [c.id for c in clips], sum(c.frames for c in clips))
    return Manifest(kind=kind, features=specs, shards=[shard], clips=clips)


def _manifest_of_mcap_shard(path: Path) -> Manifest:
    from mocapkit.shards.mcap_shard import mcap_clip_index, mcap_shard_header

    try:
        kind, specs = mcap_shard_header(path)
        index = mcap_clip_index(path)
    except Exception as err:  # the mcap library raises several exception types
        raise InputError(path, f"not a readable mocapkit MCAP shard: {err}") from None
    clips = [ClipEntry(id=item["id"], frames=int(item["frames"]), dt=float(item["dt"]),
                       mcap_shard=path.name) for item in index]
    shard = ShardEntry(path.name, "mcap", path.stat().st_size, sha256_file(path),
                       [c.id for c in clips], sum(c.frames for c in clips))
    return Manifest(kind=kind, features=specs, shards=[shard], clips=clips)
