"""MCAP shards: raw float32 frames round trip bit for bit; Foxglove FrameTransforms / SceneUpdate
decode (with foxglove_schemas_protobuf and the mcap library's own reader) to the input poses."""

from __future__ import annotations

import collections
import json

import mujoco
import numpy as np
import pytest
from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.reader import NonSeekingReader, make_reader
from mcap.records import Chunk, MessageIndex
from mcap.stream_reader import StreamReader, breakup_chunk, get_chunk_data_stream

from mocapkit.clip import Clip, FeatureSpec
from mocapkit.errors import InputError, UsageError
from mocapkit.kinematics import v2020
from mocapkit.kinematics.motion_arrays import MOTION_ARRAYS
from mocapkit.shards import foxglove
from mocapkit.shards.mcap_shard import (
    CHUNK_BYTES,
    RAW_TOPIC,
    SCENE_TOPIC,
    TRANSFORMS_TOPIC,
    mcap_clip_index,
    mcap_dataset_info,
    mcap_shard_header,
    read_mcap_shard,
    write_mcap_shard,
)
from mocapkit.sources.synthetic import synthetic_clip

LENGTHS = (37, 420, 1)  # 420 frames span several raw and transform chunks
NAMES = [spec.name for spec in MOTION_ARRAYS]


@pytest.fixture(scope="module")
def clips() -> list[Clip]:
    clips = [synthetic_clip(f"synthetic_{i}", frames, seed=3 + i, dtype="float32",
                            turn_rate=0.2, amplitude=0.5) for i, frames in enumerate(LENGTHS)]
    clips[1].report = {"clipped": {"lfemurrx": 2}, "note": "ok"}
    clips[1].citation = "CMU Graphics Lab Motion Capture Database"
    return clips


@pytest.fixture(scope="module")
def shard(tmp_path_factory, clips):
    path = tmp_path_factory.mktemp("mcap") / "shard.mcap"
    write_mcap_shard(path, clips, MOTION_ARRAYS, kind="motion",
                     metadata={"dataset": "unit-test", "fps": "33.333"})
    return path


def _messages(path, topic):
    with open(path, "rb") as stream:
        return [(channel, message) for _, channel, message in
                make_reader(stream).iter_messages(topics=[topic])]


def test_round_trip_is_bit_identical(shard, clips):
    got = read_mcap_shard(shard)
    assert [clip.clip_id for clip in got] == [clip.clip_id for clip in clips]
    for original, back in zip(clips, got):
        assert back.num_frames == original.num_frames and back.dt == original.dt
        assert list(back.arrays) == NAMES
        for name in NAMES:
            expected, actual = original.arrays[name], back.arrays[name]
            assert actual.dtype == np.float32 and actual.shape == expected.shape
            assert np.array_equal(actual.view(np.uint32), expected.view(np.uint32)), name
        assert (back.source, back.report) == (original.source, original.report)
        assert (back.license, back.citation) == (original.license, original.citation)


def test_float64_arrays_are_stored_as_their_float32_values(tmp_path, clips):
    wide = Clip("wide", 0.03, {name: clips[0].arrays[name].astype(np.float64) + 1e-9
                               for name in NAMES})
    write_mcap_shard(tmp_path / "a.mcap", [wide], MOTION_ARRAYS, kind="motion")
    back = read_mcap_shard(tmp_path / "a.mcap")[0]
    for name in NAMES:
        assert np.array_equal(back.arrays[name], wide.arrays[name].astype(np.float32))


def test_raw_topic_is_cdr_float32_arrays_in_feature_order(shard, clips):
    with open(shard, "rb") as stream:
        summary = make_reader(stream).get_summary()
    (channel,) = [c for c in summary.channels.values() if c.topic == RAW_TOPIC]
    schema = summary.schemas[channel.schema_id]
    assert (channel.message_encoding, schema.encoding) == ("cdr", "ros2msg")
    assert schema.name == "mocapkit/msg/MotionFrame"
    assert schema.data.decode().splitlines() == [
        f"float32[{spec.size}] {spec.name}" for spec in MOTION_ARRAYS]
    messages = [message for _, message in _messages(shard, RAW_TOPIC)]
    assert len(messages) == sum(LENGTHS)
    frames = np.concatenate([np.concatenate([clip.arrays[n].reshape(clip.num_frames, -1)
                                             for n in NAMES], axis=1) for clip in clips])
    for message, frame in zip(messages, frames):
        assert message.data[:4] == b"\x00\x01\x00\x00"  # CDR, little endian
        assert np.array_equal(np.frombuffer(message.data[4:], "<f4"), frame)


def test_frame_transforms_decode_to_the_body_poses(shard, clips):
    messages = _messages(shard, TRANSFORMS_TOPIC)
    assert len(messages) == sum(LENGTHS)  # one FrameTransforms per frame
    channel = messages[0][0]
    with open(shard, "rb") as stream:
        schema = make_reader(stream).get_summary().schemas[channel.schema_id]
    assert (schema.name, schema.encoding, channel.message_encoding) == \
        ("foxglove.FrameTransforms", "protobuf", "protobuf")
    positions = np.concatenate([c.arrays["body_positions"] for c in clips]).reshape(-1, 31, 3)
    quaternions = np.concatenate([c.arrays["body_quaternions"] for c in clips]).reshape(-1, 31, 4)
    for (_, message), position, quaternion in zip(messages, positions, quaternions):
        decoded = FrameTransforms.FromString(message.data)
        assert len(decoded.transforms) == 31
        assert [t.child_frame_id for t in decoded.transforms] == list(v2020.TRACKED_BODY_NAMES)
        assert {t.parent_frame_id for t in decoded.transforms} == {"world"}
        assert {t.timestamp.ToNanoseconds() for t in decoded.transforms} == {message.log_time}
        got = np.array([[t.translation.x, t.translation.y, t.translation.z, t.rotation.w,
                         t.rotation.x, t.rotation.y, t.rotation.z] for t in decoded.transforms])
        assert np.array_equal(got, np.concatenate([position, quaternion], axis=1))


def test_protobuf_schemas_are_self_contained_descriptor_sets(shard):
    """Foxglove builds decoders from the schema bytes alone: do the same in a fresh pool."""
    with open(shard, "rb") as stream:
        schemas = {s.name: s for s in make_reader(stream).get_summary().schemas.values()}
    transforms = _messages(shard, TRANSFORMS_TOPIC)[5][1].data
    for name, payload in (("foxglove.FrameTransforms", transforms),
                          ("foxglove.SceneUpdate", _messages(shard, SCENE_TOPIC)[0][1].data)):
        pool = descriptor_pool.DescriptorPool()
        for file in descriptor_pb2.FileDescriptorSet.FromString(schemas[name].data).file:
            pool.Add(file)
        decoder = message_factory.GetMessageClass(pool.FindMessageTypeByName(name))
        assert decoder.FromString(payload).SerializeToString(deterministic=True) == \
            (FrameTransforms if name.endswith("Transforms") else SceneUpdate).FromString(
                payload).SerializeToString(deterministic=True)


def test_scene_update_draws_each_body_where_mujoco_puts_its_geoms(shard, clips):
    scenes = _messages(shard, SCENE_TOPIC)
    starts = [clip["start_ns"] for clip in mcap_clip_index(shard)]
    assert [message.log_time for _, message in scenes] == starts  # one per clip, at its start
    scene = SceneUpdate.FromString(scenes[1][1].data)
    assert [e.id for e in scene.entities] == list(v2020.TRACKED_BODY_NAMES)
    assert all(e.frame_locked and e.frame_id == e.id for e in scene.entities)
    assert {e.timestamp.ToNanoseconds() for e in scene.entities} == {starts[1]}
    assert all(c.bottom_scale == c.top_scale == 1 for e in scene.entities for c in e.cylinders)

    # Compose a frame's transforms with the primitives' poses; compare with MuJoCo's geoms.
    clip, frame = clips[1], 200
    transforms = FrameTransforms.FromString(_messages(shard, TRANSFORMS_TOPIC)[
        LENGTHS[0] + frame][1].data)
    model, index = v2020.shared_model()
    data = mujoco.MjData(model)
    data.qpos[:] = clip.arrays["qpos"][frame]
    mujoco.mj_kinematics(model, data)
    drawn = []
    for entity, transform in zip(scene.entities, transforms.transforms):
        q = transform.rotation
        body_rotation = np.zeros(9)
        mujoco.mju_quat2Mat(body_rotation, np.array([q.w, q.x, q.y, q.z]))
        body_position = np.array([transform.translation.x, transform.translation.y,
                                  transform.translation.z])
        for primitive in [*entity.cylinders, *entity.spheres]:
            p = primitive.pose.position
            drawn.append(body_position + body_rotation.reshape(3, 3) @ [p.x, p.y, p.z])
    expected = []
    for geom in range(model.ngeom):
        if model.geom_bodyid[geom] == 0:
            continue  # the floor
        expected.append(data.geom_xpos[geom])
        if model.geom_type[geom] == mujoco.mjtGeom.mjGEOM_CAPSULE:
            axis = data.geom_xmat[geom].reshape(3, 3)[:, 2] * model.geom_size[geom, 1]
            expected += [data.geom_xpos[geom] + axis, data.geom_xpos[geom] - axis]
    drawn, expected = np.array(drawn), np.array(expected)
    assert len(drawn) == len(expected) == 125  # 47 walker geoms + 2 end spheres x 39 capsules
    distance = np.linalg.norm(drawn[:, None] - expected[None], axis=2)
    assert distance.min(axis=0).max() < 2e-5 and distance.min(axis=1).max() < 2e-5


def test_metadata_records_give_clip_boundaries_and_provenance(shard, clips):
    index = mcap_clip_index(shard)
    assert [c["id"] for c in index] == [clip.clip_id for clip in clips]
    step, gap = 30_000_000, 1_000_000_000
    start = 0
    for record, clip in zip(index, clips):
        assert (record["frames"], record["dt"]) == (clip.num_frames, 0.03)
        assert record["start_ns"] == start
        assert record["end_ns"] == start + (clip.num_frames - 1) * step
        assert record["source"] == clip.source and record["license"] == "CC0-1.0"
        start += clip.num_frames * step + gap
    per_clip = collections.Counter()
    for _, message in _messages(shard, RAW_TOPIC):
        (owner,) = [c["id"] for c in index if c["start_ns"] <= message.log_time <= c["end_ns"]]
        per_clip[owner] += 1
    assert per_clip == {clip.clip_id: clip.num_frames for clip in clips}

    with open(shard, "rb") as stream:
        records = list(make_reader(stream).iter_metadata())
    assert [r.name for r in records] == ["mocapkit.dataset"] + ["mocapkit.clip"] * len(clips)
    dataset = records[0].metadata
    assert dataset["kind"] == "motion" and dataset["dataset"] == "unit-test"
    assert [(f["name"], f["shape"], f["units"]) for f in json.loads(dataset["features"])] == \
        [(s.name, list(s.shape), s.units) for s in MOTION_ARRAYS]
    assert records[2].metadata["source_path"] == clips[1].source["path"]
    assert json.loads(records[2].metadata["report"]) == clips[1].report
    info = mcap_dataset_info(shard)
    assert mcap_shard_header(shard) == ("motion", MOTION_ARRAYS)
    assert info["features"] == MOTION_ARRAYS and info["frames"] == sum(LENGTHS)
    assert info["metadata"] == {"dataset": "unit-test", "fps": "33.333"}


def test_chunks_are_zstd_bounded_and_crcs_check(shard):
    with open(shard, "rb") as stream:
        reader = make_reader(stream)
        summary = reader.get_summary()
    statistics = summary.statistics
    assert statistics.message_count == 2 * sum(LENGTHS) + len(LENGTHS)
    assert (statistics.message_start_time, statistics.message_end_time) == \
        (0, mcap_clip_index(shard)[-1]["end_ns"])
    assert all(c.compression == "zstd" and c.uncompressed_size <= CHUNK_BYTES
               for c in summary.chunk_indexes)
    assert all(len(c.message_index_offsets) == 1 for c in summary.chunk_indexes)
    with open(shard, "rb") as stream:  # message indexes as the mcap library parses them
        for chunk in summary.chunk_indexes:
            ((channel, offset),) = chunk.message_index_offsets.items()
            stream.seek(offset)
            index = next(StreamReader(stream, skip_magic=True).records)
            assert isinstance(index, MessageIndex) and index.channel_id == channel
            stream.seek(chunk.chunk_start_offset + 9)
            data_stream, size = get_chunk_data_stream(Chunk.read(ReadDataStream(stream)), True)
            data = data_stream.read(size)
            records = breakup_chunk(Chunk(compression="", data=data, message_end_time=0,
                                          message_start_time=0, uncompressed_crc=0,
                                          uncompressed_size=size))
            assert [(m.log_time, m.channel_id) for m in records] == \
                [(t, channel) for t, _ in index.records]
            starts = [o for _, o in index.records] + [size]
            assert [data[o] for o in starts[:-1]] == [Opcode.MESSAGE] * len(records)
            assert [b - a for a, b in zip(starts, starts[1:])] == \
                [9 + 22 + len(m.data) for m in records]
    with open(shard, "rb") as stream:  # validates chunk and data-section CRCs
        assert sum(1 for _ in NonSeekingReader(stream, validate_crcs=True).iter_messages()) == \
            statistics.message_count


def test_same_input_gives_identical_bytes(tmp_path, clips, shard):
    write_mcap_shard(tmp_path / "again.mcap", clips, MOTION_ARRAYS, kind="motion",
                     metadata={"fps": "33.333", "dataset": "unit-test"})
    assert (tmp_path / "again.mcap").read_bytes() == shard.read_bytes()


def test_exception_mid_write_leaves_no_partial_file(tmp_path, clips):
    broken = Clip("broken", 0.03, {n: a for n, a in clips[0].arrays.items() if n != "joints"})
    broken.arrays["joints"] = clips[0].arrays["joints"][:, :10]  # wrong width, found mid-write
    path = tmp_path / "shard.mcap"
    with pytest.raises(ValueError, match="joints"):
        write_mcap_shard(path, [clips[1], broken], MOTION_ARRAYS, kind="motion")
    assert list(tmp_path.iterdir()) == []
    path.write_bytes(b"previous")
    with pytest.raises(ValueError):
        write_mcap_shard(path, [clips[1], broken], MOTION_ARRAYS, kind="motion")
    assert path.read_bytes() == b"previous" and list(tmp_path.iterdir()) == [path]


def test_rejects_what_the_raw_topic_cannot_hold(tmp_path, clips):
    path = tmp_path / "x.mcap"
    doubles = (FeatureSpec("qpos", (63,), "m", "", dtype="float64"),)
    with pytest.raises(ValueError, match="float32"):
        write_mcap_shard(path, clips[:1], doubles, kind="latent")
    with pytest.raises(ValueError, match="ros2msg"):
        write_mcap_shard(path, clips[:1], (FeatureSpec("Bad-Name", (3,), "", ""),),
                         kind="latent")
    with pytest.raises(ValueError, match="body_positions"):
        write_mcap_shard(path, clips[:1], MOTION_ARRAYS[:2], kind="motion")
    ints = Clip("ints", 0.03, {"steps": np.zeros((4, 2), np.int32)})
    with pytest.raises(ValueError, match="not float"):
        write_mcap_shard(path, [ints], (FeatureSpec("steps", (2,), "", ""),), kind="offline")
    assert not path.exists()


def test_reads_a_subset_of_features_and_clips(shard, clips):
    got = read_mcap_shard(shard, features=["body_quaternions", "joints"],
                          clip_ids=[clips[2].clip_id, clips[0].clip_id])
    assert [c.clip_id for c in got] == [clips[2].clip_id, clips[0].clip_id]
    for back, original in zip(got, [clips[2], clips[0]]):
        assert list(back.arrays) == ["body_quaternions", "joints"]
        for name in back.arrays:
            assert np.array_equal(back.arrays[name], original.arrays[name])
    with pytest.raises(UsageError, match="velocity_x"):
        read_mcap_shard(shard, features=["velocity_x"])
    with pytest.raises(UsageError, match="nope"):
        read_mcap_shard(shard, clip_ids=["nope"])


def test_latent_kind_keeps_shapes_and_has_no_foxglove_topics(tmp_path, rng):
    specs = (FeatureSpec("latent", (4, 8), "", "z"), FeatureSpec("mask", (1,), "", ""))
    clips = [Clip(f"c{i}", 0.03 * (i + 1), {"latent": rng.normal(size=(n, 4, 8)),
                                             "mask": rng.normal(size=(n, 1))})
             for i, n in enumerate((5, 300))]
    write_mcap_shard(tmp_path / "z.mcap", clips, specs, kind="latent", gap_s=0.0)
    with open(tmp_path / "z.mcap", "rb") as stream:
        summary = make_reader(stream).get_summary()
    assert [c.topic for c in summary.channels.values()] == [RAW_TOPIC]
    assert mcap_clip_index(tmp_path / "z.mcap")[1]["start_ns"] == 5 * 30_000_000
    for back, original in zip(read_mcap_shard(tmp_path / "z.mcap"), clips):
        assert back.dt == original.dt
        for name in ("latent", "mask"):
            assert back.arrays[name].shape == original.arrays[name].shape
            assert np.array_equal(back.arrays[name], original.arrays[name].astype(np.float32))


def test_damaged_files_raise_input_error_naming_the_file(tmp_path, shard):
    data = bytearray(shard.read_bytes())
    with open(shard, "rb") as stream:
        summary = make_reader(stream).get_summary()
    (raw_channel,) = [c.id for c in summary.channels.values() if c.topic == RAW_TOPIC]
    chunk = [c for c in summary.chunk_indexes if raw_channel in c.message_index_offsets][2]
    data[chunk.chunk_start_offset + chunk.chunk_length // 2] ^= 0xFF
    flipped = tmp_path / "flipped.mcap"
    flipped.write_bytes(bytes(data))
    with pytest.raises(InputError, match="flipped.mcap"):
        read_mcap_shard(flipped)
    truncated = tmp_path / "truncated.mcap"
    truncated.write_bytes(shard.read_bytes()[:-100])
    with pytest.raises(InputError, match="truncated.mcap"):
        mcap_clip_index(truncated)


def test_bulk_frame_transforms_equal_protobuf_built_messages(rng):
    """Timestamps of every varint length (seconds 0 .. 2**33, nanos 0 .. 999999999), zeros and
    negative zeros: the bulk bytes decode to the message built field by field."""
    log_times = np.concatenate([[0, 1, 127, 128, 999_999_999, 10**9, 2**33 * 10**9 + 7],
                                rng.integers(0, 10**13, 50)]).astype(np.int64)
    names = ("a", "child_" * 30, "face")  # a long name needs a 2-byte length prefix
    translations = rng.normal(size=(len(log_times), 3, 3))
    rotations = rng.normal(size=(len(log_times), 3, 4))
    translations[0] = 0.0
    rotations[1] = -0.0
    buffer, offsets = foxglove.encode_frame_transforms(log_times, "world", names, translations,
                                                       rotations)
    assert offsets[-1] == len(buffer)
    for t, log_time in enumerate(log_times):
        built = FrameTransforms()
        for b, name in enumerate(names):
            transform = built.transforms.add(parent_frame_id="world", child_frame_id=name)
            transform.timestamp.FromNanoseconds(int(log_time))
            transform.translation.x, transform.translation.y, transform.translation.z = \
                translations[t, b]
            (transform.rotation.x, transform.rotation.y, transform.rotation.z,
             transform.rotation.w) = rotations[t, b]
        decoded = FrameTransforms.FromString(buffer[offsets[t]:offsets[t + 1]].tobytes())
        assert decoded == built
        assert np.signbit(decoded.transforms[0].rotation.x) == np.signbit(rotations[t, 0, 0])
