"""MCAP shards: clips as raw float32 frames (any kind) plus Foxglove 3D topics (``motion``).

Layout of a shard (profile "", zstd chunks of at most `CHUNK_BYTES` uncompressed)::

    /mocapkit/frames      schema `mocapkit/msg/<Kind>Frame` (ros2msg), encoding cdr: one message
                          per frame; fields ``float32[N] <feature>`` in feature order, so a message
                          is the 4-byte CDR header (little endian) + the frame's float32 values.
    /mocapkit/transforms  ``motion`` only: `foxglove.FrameTransforms` (protobuf), one per frame,
                          31 transforms ``world`` -> tracked body from body_positions /
                          body_quaternions, stamped with the frame's log time.
    /mocapkit/scene       ``motion`` only: one `foxglove.SceneUpdate` per clip at its first frame,
                          an entity per body (frame-locked geometry of the V2020 geoms).
    metadata "mocapkit.dataset"  format, format_version, kind, features (JSON FeatureSpecs),
                          raw_topic, clips, frames, plus the caller's metadata keys.
    metadata "mocapkit.clip"     one per clip: id, frames, dt, start_ns, end_ns (log time of the
                          first and last frame), source_path, source_sha256, license, citation,
                          source and report (JSON).

Log time is clip time: clip k's frame i is at ``start_ns[k] + i * round(dt * 1e9)`` ns, clips back
to back in order with ``gap_s`` between one clip's end (``frames * dt``) and the next one's start
(the first at 0). Every chunk holds one channel, with a message index: per clip, each raw chunk
is followed by the FrameTransforms chunks of the same frames, so reading the raw topic
decompresses only raw data. Message records are assembled in bulk with numpy (`_BulkWriter`);
all other records are serialised by the `mcap` library. Files contain no wall-clock times: the
same input gives the same bytes.
"""

from __future__ import annotations

import contextlib
import json
import re
import struct
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator, Sequence

import numpy as np
import zstandard
from mcap.data_stream import ReadDataStream, RecordBuilder
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.reader import SeekingReader
from mcap.records import (
    Channel,
    Chunk,
    ChunkIndex,
    DataEnd,
    Footer,
    Header,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
    SummaryOffset,
)
from mcap.stream_reader import CRCValidationError, get_chunk_data_stream
from mcap.writer import MCAP0_MAGIC

from mocapkit.clip import Clip, FeatureSpec
from mocapkit.errors import InputError, UsageError
from mocapkit.fileio import atomic_path, canonical_json
from mocapkit.kinematics import v2020
from mocapkit.shards import foxglove
from mocapkit.shards.manifest import KINDS

FORMAT_NAME = "mocapkit-mcap"
FORMAT_VERSION = 1
LIBRARY = f"{FORMAT_NAME}/{FORMAT_VERSION}"
"""Header library string: fixed (no package versions) so the bytes do not depend on them."""
RAW_TOPIC = "/mocapkit/frames"
TRANSFORMS_TOPIC = "/mocapkit/transforms"
SCENE_TOPIC = "/mocapkit/scene"
DATASET_RECORD = "mocapkit.dataset"
CLIP_RECORD = "mocapkit.clip"
WORLD_FRAME = "world"
CHUNK_BYTES = 256 * 1024
"""Upper bound on a chunk's uncompressed size (window reads slow down 5x at 1 MiB)."""

_ZSTD_LEVEL = 1  # on float frames level 1 compresses as well as 3, ~2x faster
_CDR_LE_HEADER = b"\x00\x01\x00\x00"
_MESSAGE_HEADER = np.dtype([("opcode", "u1"), ("length", "<u8"), ("channel", "<u2"),
                            ("sequence", "<u4"), ("log_time", "<u8"), ("publish_time", "<u8")])
"""A message record up to its data (packed, 31 bytes)."""
_MESSAGE_HEADER_BYTES = _MESSAGE_HEADER.itemsize
_RECORD_PREFIX_BYTES = 9  # every record starts with opcode (1) and length (8)
_FIELD_NAME = re.compile(r"^[a-z](?:_?[a-z0-9]+)*$")  # ros2msg field names


def frame_ns(dt: float) -> int:
    """A clip's frame step in integer nanoseconds (log times are multiples of it)."""
    return int(round(float(dt) * 1e9))


# --------------------------------------------------------------------------------------------
# Writing


def write_mcap_shard(path: Path, clips: Sequence[Clip], features: Sequence[FeatureSpec], *,
                     kind: str, metadata: dict[str, str] | None = None,
                     gap_s: float = 1.0) -> None:
    """Write ``clips`` to one MCAP file at ``path`` (atomically: temporary name, then rename).

    Every feature must be float32 with ``extra_frames == 0`` and a ros2msg-valid name; clip
    arrays (any float dtype) are cast to float32, and `read_mcap_shard` returns exactly those
    float32 values. ``kind == "motion"`` also writes the Foxglove topics and needs the
    ``body_positions`` (93) and ``body_quaternions`` (124, wxyz) features.
    """
    features = tuple(features)
    _check_features(features, kind)
    dataset_record = _dataset_record(features, kind, metadata, clips)
    starts = _clip_starts(clips, gap_s)
    raw_schema = "\n".join(f"float32[{spec.size}] {spec.name}" for spec in features) + "\n"
    with atomic_path(path) as tmp, open(tmp, "wb") as stream:
        writer = _BulkWriter(stream)
        channels = {RAW_TOPIC: writer.add_channel(
            RAW_TOPIC, "cdr", writer.add_schema(f"mocapkit/msg/{kind.capitalize()}Frame",
                                                "ros2msg", raw_schema.encode()))}
        if kind == "motion":
            from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms
            from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate

            for topic, message in ((TRANSFORMS_TOPIC, FrameTransforms),
                                   (SCENE_TOPIC, SceneUpdate)):
                channels[topic] = writer.add_channel(topic, "protobuf", writer.add_schema(
                    message.DESCRIPTOR.full_name, "protobuf",
                    foxglove.file_descriptor_set(message)))
        writer.add_metadata(DATASET_RECORD, dataset_record)
        for clip, start in zip(clips, starts):
            writer.add_metadata(CLIP_RECORD, _clip_record(clip, start))
        for clip, start in zip(clips, starts):
            _write_clip(writer, channels, clip, start, features)
        writer.finish()


def _write_clip(writer: "_BulkWriter", channels: dict[str, int], clip: Clip, start_ns: int,
                features: Sequence[FeatureSpec]) -> None:
    """A clip's raw frames and, when ``channels`` has the Foxglove topics, its SceneUpdate and
    FrameTransforms: time blocks of one raw chunk, each followed by the transforms chunks of
    the same frames."""
    num_frames = clip.num_frames
    log_times = start_ns + np.arange(num_frames, dtype=np.int64) * frame_ns(clip.dt)
    values = np.concatenate([_float32_frames(clip, spec) for spec in features], axis=1)
    raw = np.empty((num_frames, len(_CDR_LE_HEADER) + 4 * values.shape[1]), np.uint8)
    raw[:, :len(_CDR_LE_HEADER)] = np.frombuffer(_CDR_LE_HEADER, np.uint8)
    raw[:, len(_CDR_LE_HEADER):] = np.ascontiguousarray(values, dtype="<f4").view(np.uint8)
    raw_messages = _Messages(channels[RAW_TOPIC], log_times, raw.reshape(-1),
                             np.arange(num_frames + 1) * raw.shape[1])
    if TRANSFORMS_TOPIC not in channels:
        writer.add_chunks(raw_messages, 0, num_frames)
        return
    scene = np.frombuffer(foxglove.v2020_scene_update(start_ns), np.uint8)
    writer.add_chunks(_Messages(channels[SCENE_TOPIC], log_times[:1], scene,
                                np.array([0, len(scene)])), 0, 1)
    columns = _column_slices(features)
    positions = values[:, columns["body_positions"]].reshape(num_frames, -1, 3)
    quaternions_wxyz = values[:, columns["body_quaternions"]].reshape(num_frames, -1, 4)
    transforms = _Messages(channels[TRANSFORMS_TOPIC], log_times,
                           *foxglove.encode_frame_transforms(
                               log_times, WORLD_FRAME, v2020.TRACKED_BODY_NAMES,
                               positions.astype(np.float64),
                               quaternions_wxyz[:, :, [1, 2, 3, 0]].astype(np.float64)))
    for begin, end in _chunk_ranges(raw_messages, 0, num_frames):
        writer.add_chunks(raw_messages, begin, end)
        writer.add_chunks(transforms, begin, end)


def _float32_frames(clip: Clip, spec: FeatureSpec) -> np.ndarray:
    """(T, size) float32 of one feature of a clip, checked against its spec."""
    name = spec.name
    if name not in clip.arrays:
        raise ValueError(f"clip {clip.clip_id!r} has no feature {name!r}")
    array = np.asarray(clip.arrays[name])
    if not np.issubdtype(array.dtype, np.floating):
        raise ValueError(f"clip {clip.clip_id!r} feature {name!r} is {array.dtype}, not float")
    if array.shape != (clip.num_frames, *spec.shape):
        raise ValueError(f"clip {clip.clip_id!r} feature {name!r} has shape {array.shape}, "
                         f"expected {(clip.num_frames, *spec.shape)}")
    return array.reshape(clip.num_frames, -1).astype(np.float32, copy=False)


def _check_features(features: Sequence[FeatureSpec], kind: str) -> None:
    if kind not in KINDS:
        raise ValueError(f"kind must be one of {KINDS}, got {kind!r}")
    names = [spec.name for spec in features]
    if not names or len(set(names)) != len(names):
        raise ValueError(f"feature names must be non-empty and unique: {names}")
    for spec in features:
        if spec.dtype != "float32":
            raise ValueError(f"feature {spec.name!r} is {spec.dtype}: the MCAP raw topic holds "
                             "float32 features only")
        if spec.extra_frames:
            raise ValueError(f"feature {spec.name!r} has extra_frames: one message per frame")
        if not _FIELD_NAME.match(spec.name):
            raise ValueError(f"feature name {spec.name!r} is not a ros2msg field name")
    if kind == "motion":
        sizes = {spec.name: spec.size for spec in features}
        if sizes.get("body_positions") != 93 or sizes.get("body_quaternions") != 124:
            raise ValueError("motion shards need body_positions (93) and body_quaternions (124)")


def _clip_starts(clips: Sequence[Clip], gap_s: float) -> list[int]:
    """Log time (ns) of each clip's first frame: back to back, ``gap_s`` apart, from 0."""
    if gap_s < 0:
        raise ValueError(f"gap_s must be >= 0, got {gap_s}")
    ids = [clip.clip_id for clip in clips]
    if len(set(ids)) != len(ids):
        raise ValueError("clip ids must be unique within a shard")
    starts, next_start = [], 0
    for clip in clips:
        if frame_ns(clip.dt) <= 0 or clip.num_frames < 1:
            raise ValueError(f"clip {clip.clip_id!r} needs dt > 0 and at least one frame")
        starts.append(next_start)
        next_start += clip.num_frames * frame_ns(clip.dt) + int(round(gap_s * 1e9))
    return starts


def _dataset_record(features: Sequence[FeatureSpec], kind: str, metadata: dict[str, str] | None,
                    clips: Sequence[Clip]) -> dict[str, str]:
    record = {
        "format": FORMAT_NAME,
        "format_version": str(FORMAT_VERSION),
        "kind": kind,
        "features": canonical_json([spec.to_json() for spec in features]),
        "raw_topic": RAW_TOPIC,
        "clips": str(len(clips)),
        "frames": str(sum(clip.num_frames for clip in clips)),
    }
    for key, value in sorted((metadata or {}).items()):
        if key in record:
            raise ValueError(f"metadata key {key!r} is reserved by the MCAP dataset record")
        if not isinstance(key, str) or not isinstance(value, str):
            raise ValueError(f"metadata must map str to str, got {key!r}: {value!r}")
        record[key] = value
    return record


def _clip_record(clip: Clip, start_ns: int) -> dict[str, str]:
    return {
        "id": clip.clip_id,
        "frames": str(clip.num_frames),
        "dt": repr(float(clip.dt)),
        "start_ns": str(start_ns),
        "end_ns": str(start_ns + (clip.num_frames - 1) * frame_ns(clip.dt)),
        "source_path": str(clip.source.get("path", "")),
        "source_sha256": str(clip.source.get("sha256", "")),
        "license": clip.license,
        "citation": clip.citation,
        "source": canonical_json(clip.source),
        "report": canonical_json(clip.report),
    }


def _column_slices(features: Sequence[FeatureSpec]) -> dict[str, slice]:
    """Each feature's columns in a raw frame (float32 values, feature order)."""
    bounds = np.concatenate([[0], np.cumsum([spec.size for spec in features])]).tolist()
    return {spec.name: slice(bounds[i], bounds[i + 1]) for i, spec in enumerate(features)}


# --------------------------------------------------------------------------------------------
# MCAP records in bulk


@dataclass(frozen=True)
class _Messages:
    """Messages of one channel: message i is ``buffer[offsets[i]:offsets[i + 1]]``, logged (and
    published) at ``log_times[i]`` ns with sequence number i."""

    channel: int
    log_times: np.ndarray  # (n,) int64
    buffer: np.ndarray  # (N,) uint8
    offsets: np.ndarray  # (n + 1,) int64


def _chunk_ranges(messages: _Messages, begin: int, end: int) -> list[tuple[int, int]]:
    """Split messages [begin, end) into near-equal runs whose records fit in `CHUNK_BYTES`."""
    largest = int(np.diff(messages.offsets[begin:end + 1]).max()) + _MESSAGE_HEADER_BYTES
    parts = -(-(end - begin) // max(1, CHUNK_BYTES // largest))
    bounds = [begin + (end - begin) * k // parts for k in range(parts + 1)]
    return list(zip(bounds[:-1], bounds[1:]))


def _message_records(messages: _Messages, begin: int, end: int) -> tuple[np.ndarray, np.ndarray]:
    """Message records [begin, end) back to back: ((bytes,) uint8, (n,) record offsets)."""
    offsets = messages.offsets[begin:end + 1]
    lengths = np.diff(offsets)
    count = end - begin
    record_offsets = offsets[:-1] - offsets[0] + _MESSAGE_HEADER_BYTES * np.arange(count)
    headers = np.empty(count, _MESSAGE_HEADER)
    headers["opcode"] = Opcode.MESSAGE
    headers["length"] = lengths + _MESSAGE_HEADER_BYTES - _RECORD_PREFIX_BYTES
    headers["channel"] = messages.channel
    headers["sequence"] = np.arange(begin, end)
    headers["log_time"] = headers["publish_time"] = messages.log_times[begin:end]
    header_bytes = headers.view(np.uint8).reshape(count, _MESSAGE_HEADER_BYTES)
    records = np.empty(int(offsets[-1] - offsets[0]) + _MESSAGE_HEADER_BYTES * count, np.uint8)
    run_starts = np.flatnonzero(np.diff(lengths, prepend=-1))  # runs of equal-length messages
    for first, last in zip(run_starts, [*run_starts[1:], count]):
        size = _MESSAGE_HEADER_BYTES + int(lengths[first])
        block = records[record_offsets[first]:record_offsets[first] + (last - first) * size]
        block = block.reshape(last - first, size)
        block[:, :_MESSAGE_HEADER_BYTES] = header_bytes[first:last]
        block[:, _MESSAGE_HEADER_BYTES:] = messages.buffer[
            offsets[first]:offsets[last]].reshape(last - first, -1)
    return records, record_offsets


class _BulkWriter:
    """An MCAP writer for messages that arrive in bulk, one channel per chunk.

    The `mcap` library's record classes serialise every record except messages and message
    indexes, which are assembled with numpy a chunk at a time (the library's writer adds one
    message per Python call, ~6 us each). File layout: magic, header, schemas, channels,
    metadata, then each chunk followed by its message index; data end (with the data-section
    CRC); the summary (schemas, channels, statistics, chunk indexes, metadata indexes, summary
    offsets); footer, magic.
    """

    def __init__(self, stream) -> None:
        self.stream = stream
        self.data_crc = 0
        self.schemas: list[Schema] = []
        self.channels: list[Channel] = []
        self.chunk_indexes: list[ChunkIndex] = []
        self.metadata_indexes: list[MetadataIndex] = []
        self.message_counts: dict[int, int] = {}
        self.compressor = zstandard.ZstdCompressor(level=_ZSTD_LEVEL)
        self._write(MCAP0_MAGIC)
        self._write_record(Header(profile="", library=LIBRARY))

    def _write(self, data) -> int:
        offset = self.stream.tell()
        self.stream.write(data)
        self.data_crc = zlib.crc32(data, self.data_crc)
        return offset

    def _write_record(self, record) -> tuple[int, int]:
        builder = RecordBuilder()
        record.write(builder)
        data = builder.end()
        return self._write(data), len(data)

    def add_schema(self, name: str, encoding: str, data: bytes) -> int:
        self.schemas.append(Schema(id=len(self.schemas) + 1, data=data, encoding=encoding,
                                   name=name))
        self._write_record(self.schemas[-1])
        return self.schemas[-1].id

    def add_channel(self, topic: str, message_encoding: str, schema_id: int) -> int:
        self.channels.append(Channel(id=len(self.channels) + 1, topic=topic,
                                     message_encoding=message_encoding, metadata={},
                                     schema_id=schema_id))
        self._write_record(self.channels[-1])
        self.message_counts[self.channels[-1].id] = 0
        return self.channels[-1].id

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        offset, length = self._write_record(Metadata(name=name, metadata=data))
        self.metadata_indexes.append(MetadataIndex(offset=offset, length=length, name=name))

    def add_chunks(self, messages: _Messages, begin: int, end: int) -> None:
        """Messages [begin, end) in as many chunks as `CHUNK_BYTES` needs."""
        for first, last in _chunk_ranges(messages, begin, end):
            records, record_offsets = _message_records(messages, first, last)
            log_times = messages.log_times[first:last]
            times = {"message_start_time": int(log_times.min()),
                     "message_end_time": int(log_times.max())}
            compressed = self.compressor.compress(records)
            chunk_offset, chunk_length = self._write_record(Chunk(
                compression="zstd", data=compressed, uncompressed_crc=zlib.crc32(records),
                uncompressed_size=len(records), **times))
            # A MessageIndex record, built in bulk: (log time, offset) u64 pairs.
            entries = np.stack([log_times, record_offsets], axis=1).astype("<u8").tobytes()
            index_length = _RECORD_PREFIX_BYTES + 2 + 4 + len(entries)
            index_offset = self._write(struct.pack(
                "<BQHI", Opcode.MESSAGE_INDEX, index_length - _RECORD_PREFIX_BYTES,
                messages.channel, len(entries)) + entries)
            self.chunk_indexes.append(ChunkIndex(
                chunk_start_offset=chunk_offset, chunk_length=chunk_length,
                message_index_offsets={messages.channel: index_offset},
                message_index_length=index_length, compression="zstd",
                compressed_size=len(compressed), uncompressed_size=len(records), **times))
            self.message_counts[messages.channel] += last - first

    def finish(self) -> None:
        self._write_record(DataEnd(data_section_crc=self.data_crc))
        statistics = Statistics(
            message_count=sum(self.message_counts.values()), schema_count=len(self.schemas),
            channel_count=len(self.channels), attachment_count=0,
            metadata_count=len(self.metadata_indexes), chunk_count=len(self.chunk_indexes),
            message_start_time=min((c.message_start_time for c in self.chunk_indexes), default=0),
            message_end_time=max((c.message_end_time for c in self.chunk_indexes), default=0),
            channel_message_counts=self.message_counts)
        summary_start = self.stream.tell()
        summary = RecordBuilder()
        group_offsets = []
        for opcode, group in ((Opcode.SCHEMA, self.schemas), (Opcode.CHANNEL, self.channels),
                              (Opcode.STATISTICS, [statistics]),
                              (Opcode.CHUNK_INDEX, self.chunk_indexes),
                              (Opcode.METADATA_INDEX, self.metadata_indexes)):
            if group:
                group_start = summary.count
                for record in group:
                    record.write(summary)
                group_offsets.append(SummaryOffset(
                    group_opcode=opcode, group_start=summary_start + group_start,
                    group_length=summary.count - group_start))
        summary_offset_start = summary_start + summary.count
        for record in group_offsets:
            record.write(summary)
        summary_bytes = summary.end()
        # The footer's CRC covers the summary and the footer up to the CRC field.
        summary_crc = zlib.crc32(struct.pack("<BQQQ", Opcode.FOOTER, 8 + 8 + 4, summary_start,
                                             summary_offset_start), zlib.crc32(summary_bytes))
        footer = RecordBuilder()
        Footer(summary_start=summary_start, summary_offset_start=summary_offset_start,
               summary_crc=summary_crc).write(footer)
        self.stream.write(summary_bytes + footer.end() + MCAP0_MAGIC)


# --------------------------------------------------------------------------------------------
# Reading


def mcap_dataset_info(path: Path) -> dict:
    """The dataset record of a shard: ``kind``, ``features`` (tuple of FeatureSpec), ``frames``,
    ``clips`` (counts), ``metadata`` (the caller's keys given to `write_mcap_shard`)."""
    with _open_shard(path) as shard:
        return shard.info


def mcap_shard_header(path: Path) -> tuple[str, tuple[FeatureSpec, ...]]:
    """A shard's ``(kind, features)``."""
    info = mcap_dataset_info(path)
    return info["kind"], info["features"]


def mcap_clip_index(path: Path) -> list[dict]:
    """Per clip, in file order: ``id``, ``frames``, ``dt`` (s), ``start_ns`` / ``end_ns`` (log
    times of the first / last frame), ``source`` and ``report`` (dicts), ``license``,
    ``citation``."""
    with _open_shard(path) as shard:
        return shard.clips


def read_mcap_shard(path: Path, features: Sequence[str] | None = None,
                    clip_ids: Sequence[str] | None = None) -> list[Clip]:
    """Clips of a shard from its raw topic: float32 arrays (T, *shape) exactly as written.

    Args:
      features: feature names to return (default: all, in file order).
      clip_ids: clips to return, in this order (default: all, in file order).

    Raises:
      InputError: the file is not a readable mocapkit MCAP shard (names the problem).
      UsageError: an unknown feature or clip id was asked for.
    """
    with _open_shard(path) as shard:
        specs = shard.info["features"]
        names = [spec.name for spec in specs] if features is None else list(features)
        unknown = sorted(set(names) - {spec.name for spec in specs})
        if unknown:
            raise UsageError(f"{path}: no feature {', '.join(unknown)}")
        by_id = {clip["id"]: i for i, clip in enumerate(shard.clips)}
        wanted = list(by_id) if clip_ids is None else list(clip_ids)
        missing = [clip_id for clip_id in wanted if clip_id not in by_id]
        if missing or len(set(wanted)) != len(wanted):
            raise UsageError(f"{path}: unknown or repeated clip ids {missing or wanted}")
        frames = shard.read_frames([by_id[clip_id] for clip_id in wanted])
    columns = _column_slices(specs)
    shapes = {spec.name: spec.shape for spec in specs}
    clips = []
    for clip_id in wanted:
        record = shard.clips[by_id[clip_id]]
        values = frames[by_id[clip_id]]
        clips.append(Clip(
            clip_id, record["dt"],
            {name: np.ascontiguousarray(values[:, columns[name]]).reshape(-1, *shapes[name])
             for name in names},
            source=record["source"], report=record["report"], license=record["license"],
            citation=record["citation"]))
    return clips


@contextlib.contextmanager
def _open_shard(path: Path) -> Iterator["_ShardReader"]:
    """An open shard; mcap's and the decoder's errors become `InputError` naming the file."""
    try:
        with open(path, "rb") as stream:
            yield _ShardReader(Path(path), stream)
    except (McapError, CRCValidationError, zstandard.ZstdError, struct.error, OSError) as err:
        raise InputError(path, f"not a readable mocapkit MCAP shard: {err}") from err


class _ShardReader:
    """Summary, dataset and clip records of an open shard, and its raw-frame decoder."""

    def __init__(self, path: Path, stream) -> None:
        self.path, self.stream = path, stream
        self.reader = SeekingReader(stream)
        self.summary = self.reader.get_summary()
        if self.summary is None:
            raise InputError(path, "MCAP file has no summary section (truncated?)")
        records: dict[str, list[dict[str, str]]] = {DATASET_RECORD: [], CLIP_RECORD: []}
        for record in self.reader.iter_metadata():
            records.setdefault(record.name, []).append(record.metadata)
        if len(records[DATASET_RECORD]) != 1:
            raise InputError(path, f"expected one {DATASET_RECORD!r} metadata record")
        dataset = dict(records[DATASET_RECORD][0])
        if dataset.get("format") != FORMAT_NAME or \
                dataset.get("format_version") not in {str(v) for v in range(1, FORMAT_VERSION + 1)}:
            raise InputError(path, f"not a {FORMAT_NAME} v{FORMAT_VERSION} shard")
        try:
            specs = tuple(FeatureSpec.from_json(obj) for obj in json.loads(dataset.pop("features")))
            self.info = {
                "kind": dataset.pop("kind"), "features": specs,
                "clips": int(dataset.pop("clips")), "frames": int(dataset.pop("frames")),
                "metadata": {k: v for k, v in dataset.items() if k not in
                             ("format", "format_version", "raw_topic")},
            }
            self.raw_topic = dataset["raw_topic"]
            self.clips = [_parse_clip_record(path, record) for record in records[CLIP_RECORD]]
        except (KeyError, ValueError, TypeError) as err:
            raise InputError(path, f"bad mocapkit metadata record: {err!r}") from err
        if len(self.clips) != self.info["clips"] or \
                sum(clip["frames"] for clip in self.clips) != self.info["frames"]:
            raise InputError(path, "clip records do not match the dataset record's counts")
        if any(a["end_ns"] >= b["start_ns"] for a, b in zip(self.clips, self.clips[1:])):
            raise InputError(path, "clip records overlap or are out of log-time order")
        self.row_floats = sum(spec.size for spec in specs)

    def read_frames(self, clip_indices: Sequence[int]) -> dict[int, np.ndarray]:
        """(frames, row_floats) float32 raw values of the given clips (indices in file order)."""
        starts = np.array([clip["start_ns"] for clip in self.clips], np.int64)
        steps = np.array([frame_ns(clip["dt"]) for clip in self.clips], np.int64)
        lengths = np.array([clip["frames"] for clip in self.clips], np.int64)
        row_base = np.full(len(self.clips), -1, np.int64)  # first output row; -1 = skipped
        selected = np.asarray(clip_indices, np.int64)
        row_base[selected] = np.concatenate([[0], np.cumsum(lengths[selected])[:-1]]) \
            if len(selected) else []
        total = int(lengths[selected].sum())
        values = np.empty((total, self.row_floats), "<f4")
        value_bytes = values.view(np.uint8)
        filled = np.zeros(total, bool)
        stored = 0

        def store(log_times: np.ndarray, payloads: np.ndarray) -> None:
            """Put frames (log times (n,), raw float32 bytes (n, 4 * row_floats)) in place."""
            nonlocal stored
            clip = np.searchsorted(starts, log_times, side="right") - 1
            known = np.maximum(clip, 0)
            frame, remainder = np.divmod(log_times - starts[known], steps[known])
            bad = (clip < 0) | (remainder != 0) | (frame >= lengths[known])
            if bad.any():
                raise InputError(self.path, f"raw message at log time "
                                 f"{int(log_times[bad][0])} ns is not a frame of any clip")
            keep = row_base[clip] >= 0
            out_rows = row_base[clip[keep]] + frame[keep]
            if filled[out_rows].any():
                raise InputError(self.path, "a frame appears twice on the raw topic")
            value_bytes[out_rows] = payloads[keep]
            filled[out_rows] = True
            stored += len(out_rows)

        spans = np.stack([starts[selected], starts[selected]
                          + (lengths[selected] - 1) * steps[selected]], axis=1)
        self._decode_raw(store, spans)
        if stored != total or not filled.all():
            raise InputError(self.path, f"the raw topic has {stored} of the {total} frames")
        return {int(k): values[row_base[k]:row_base[k] + lengths[k]] for k in selected}

    def _decode_raw(self, store, spans: np.ndarray) -> None:
        """Call ``store(log_times, rows)`` for the raw messages of every chunk that overlaps a
        [first, last] log-time span, via the chunk and message indexes."""
        channel = next((c.id for c in self.summary.channels.values()
                        if c.topic == self.raw_topic), None)
        if channel is None:
            raise InputError(self.path, f"no {self.raw_topic} channel")
        message_bytes = len(_CDR_LE_HEADER) + 4 * self.row_floats
        for chunk_index in self.summary.chunk_indexes:
            if channel not in chunk_index.message_index_offsets:
                if not chunk_index.message_index_offsets:
                    raise InputError(self.path, "chunks have no message indexes "
                                     "(rewrite the file with `mcap recover`)")
                continue
            if not ((spans[:, 0] <= chunk_index.message_end_time)
                    & (spans[:, 1] >= chunk_index.message_start_time)).any():
                continue
            self.stream.seek(chunk_index.message_index_offsets[channel])
            head = self.stream.read(15)  # opcode, record length, channel id, entries length
            if head[0] != Opcode.MESSAGE_INDEX:
                raise InputError(self.path, "bad message index offset")
            entries = np.frombuffer(self.stream.read(struct.unpack_from("<I", head, 11)[0]),
                                    "<u8").reshape(-1, 2)
            self.stream.seek(chunk_index.chunk_start_offset + _RECORD_PREFIX_BYTES)
            data_stream, size = get_chunk_data_stream(Chunk.read(ReadDataStream(self.stream)),
                                                      validate_crc=True)
            chunk = np.frombuffer(data_stream.read(size), np.uint8)
            offsets = entries[:, 1].astype(np.int64)
            record = _MESSAGE_HEADER_BYTES + message_bytes
            if len(offsets) == 0 or offsets.min() < 0 or offsets.max() + record > len(chunk):
                raise InputError(self.path, "message index points outside its chunk")
            # Record: opcode (1), length (8), channel/sequence/times (22), CDR header, floats.
            layout = offsets[:, None] + np.arange(_MESSAGE_HEADER_BYTES + len(_CDR_LE_HEADER))
            heads = chunk[layout]
            lengths = heads[:, 1:9].copy().view("<u8")[:, 0]
            if (heads[:, 0] != Opcode.MESSAGE).any() or \
                    (lengths != record - _RECORD_PREFIX_BYTES).any() or \
                    (heads[:, _MESSAGE_HEADER_BYTES:] != np.frombuffer(_CDR_LE_HEADER, np.uint8)
                     ).any():
                raise InputError(self.path, "raw message is not a little-endian CDR frame "
                                 f"of {self.row_floats} float32")
            payload_start = _MESSAGE_HEADER_BYTES + len(_CDR_LE_HEADER)
            if (np.diff(offsets) == record).all():  # consecutive records: one reshaped view
                payloads = chunk[offsets[0]:offsets[0] + len(offsets) * record].reshape(
                    -1, record)[:, payload_start:]
            else:
                payloads = chunk[offsets[:, None] + np.arange(payload_start, record)]
            store(entries[:, 0].astype(np.int64), payloads)


def _parse_clip_record(path: Path, record: dict[str, str]) -> dict:
    clip = {
        "id": record["id"], "frames": int(record["frames"]), "dt": float(record["dt"]),
        "start_ns": int(record["start_ns"]), "end_ns": int(record["end_ns"]),
        "source": json.loads(record["source"]), "report": json.loads(record["report"]),
        "license": record["license"], "citation": record["citation"],
    }
    if clip["frames"] < 1 or frame_ns(clip["dt"]) <= 0 or \
            clip["end_ns"] != clip["start_ns"] + (clip["frames"] - 1) * frame_ns(clip["dt"]):
        raise InputError(path, f"inconsistent clip record for {clip['id']!r}")
    return clip
