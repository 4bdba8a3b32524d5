"""MCAP files the writer makes, read back by the mcap package and by our recovering reader (no bus)."""

import time

import pytest
from mcap.reader import make_reader

from services.recorder import reader
from tests.recorder.synthetic import Rates, Scene
from services.recorder.writer import McapRecorder, RecorderConfig, RecorderError
from shared import schemas as s, topics as t

V = "rov1"


def _samples(n: int, jpeg: bytes) -> list[tuple[str, bytes, bytes | None]]:
    out = []
    for i in range(n):
        stamp = 1_800_000_000_000_000_000 + i * 10_000_000
        out.append((t.TELEMETRY.key(V), s.Telemetry(depth_m=1.0 + i / 100, stamp_ns=stamp, seq=i)
                    .model_dump_json().encode(), None))
        if i % 3 == 0:
            header = s.ImageHeader(width=320, height=240, stamp_ns=stamp, seq=i // 3)
            out.append((t.CAMERA_FORWARD.key(V), jpeg, header.model_dump_json().encode()))
        if i % 7 == 0:
            out.append((t.CMD_PILOT.key(V), b"\xde\xad garbage", None))
    return out


@pytest.fixture(scope="module")
def jpeg() -> bytes:
    return Scene(Rates(width=320, height=240), variants=1).frames[0]


def _record(path, samples, **config):
    rec = McapRecorder(RecorderConfig(path=path, metadata={"vehicle": V, "recording_id": "abc"}, **config))
    rec.start()
    base = time.time_ns()
    for i, sample in enumerate(samples):
        assert rec.add(*sample, received_ns=base + i * 1_000_000)
    return rec.stop()


def test_the_mcap_reader_sees_schemas_channels_and_metadata(tmp_path, jpeg):
    samples = _samples(60, jpeg)
    summary = _record(tmp_path / "a.mcap", samples)
    assert summary["messages"] == len(samples) and summary["raw"] == 9 and not summary["error"]
    with open(tmp_path / "a.mcap", "rb") as handle:
        mcap = make_reader(handle)
        info = mcap.get_summary()
        channels = {c.topic: c for c in info.channels.values()}
        schemas = {sid: sc for sid, sc in info.schemas.items()}
        assert set(channels) == {t.TELEMETRY.key(V), t.CAMERA_FORWARD.key(V), t.CMD_PILOT.key(V) + "/_raw"}
        cam = channels[t.CAMERA_FORWARD.key(V)]
        assert schemas[cam.schema_id].name == "foxglove.CompressedImage"
        assert schemas[cam.schema_id].encoding == "jsonschema" and cam.message_encoding == "json"
        assert schemas[channels[t.TELEMETRY.key(V)].schema_id].name == "trepang.Telemetry"
        assert channels[t.CMD_PILOT.key(V) + "/_raw"].schema_id == 0
        assert info.statistics.message_count == len(samples)
        assert all(chunk.compression == "zstd" for chunk in info.chunk_indexes)
        meta = {m.name: m.metadata for m in mcap.iter_metadata()}
        assert meta["trepang.recording"]["vehicle"] == V and meta["trepang.recording"]["format_version"] == "1"
        in_order = [(c.topic, m.log_time) for _sc, c, m in mcap.iter_messages(log_time_order=True)]
    assert [m[1] for m in in_order] == sorted(m[1] for m in in_order)
    back = [(m.key, *m.wire()) for m in reader.iter_messages([tmp_path / "a.mcap"])]
    assert back == samples


def test_split_by_size_and_duration_gives_complete_parts_that_join_back(tmp_path, jpeg):
    samples = _samples(300, jpeg)
    summary = _record(tmp_path / "big.mcap", samples, max_part_bytes=50_000, chunk_size=16_000)
    files = summary["files"]
    assert len(files) >= 3 and files[0].endswith("big.mcap") and files[1].endswith("big_001.mcap")
    for path in files:
        st = reader.info(path)
        assert st["complete"] and not st["truncated"] and st["messages"] > 0
        assert st["metadata"]["trepang.recording"]["part"] == str(files.index(path))
    # any order on the command line: parts are put back in order
    back = [(m.key, *m.wire()) for m in reader.iter_messages(list(reversed(files)))]
    assert back == samples

    summary = _record(tmp_path / "timed.mcap", samples, max_part_duration_s=0.1)
    assert len(summary["files"]) == 5  # 443 samples 1 ms apart: parts of 100 ms
    assert [(m.key, *m.wire()) for m in reader.iter_messages(summary["files"])] == samples


def test_a_truncated_file_reads_up_to_the_cut(tmp_path, jpeg):
    samples = _samples(200, jpeg)
    _record(tmp_path / "full.mcap", samples, chunk_size=20_000)
    data = (tmp_path / "full.mcap").read_bytes()
    for cut in (len(data) // 3, len(data) // 2 + 17, len(data) - 30):
        path = tmp_path / f"cut{cut}.mcap"
        path.write_bytes(data[:cut])
        state = reader.FileState(path)
        back = [(m.key, *m.wire()) for m in reader.iter_file(path, state)]
        assert state.truncated and not state.complete
        assert 0 < len(back) <= len(samples) and back == samples[:len(back)]
        assert reader.info(path)["truncated"]


def test_unwritable_or_existing_destination_is_a_clear_error(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    rec = McapRecorder(RecorderConfig(path=blocker / "sub" / "a.mcap"))
    with pytest.raises(RecorderError, match="cannot write"):
        rec.start()
    existing = tmp_path / "exists.mcap"
    existing.write_text("keep me")
    with pytest.raises(RecorderError, match="exists already"):
        McapRecorder(RecorderConfig(path=existing)).start()
    assert existing.read_text() == "keep me"


def test_not_an_mcap_file_is_refused_clearly(tmp_path):
    path = tmp_path / "x.mcap"
    path.write_bytes(b"hello world, not mcap")
    with pytest.raises(reader.RecordingReadError, match="not an MCAP file"):
        list(reader.iter_file(path))
    with pytest.raises(reader.RecordingReadError, match="does not exist"):
        list(reader.iter_file(tmp_path / "missing.mcap"))


def test_a_full_queue_counts_instead_of_blocking(tmp_path, jpeg):
    rec = McapRecorder(RecorderConfig(path=tmp_path / "q.mcap", queue_max_bytes=len(jpeg) * 2))
    rec.start()
    header = s.ImageHeader(width=320, height=240).model_dump_json().encode()
    results = [rec.add(t.CAMERA_FORWARD.key(V), jpeg, header) for _ in range(200)]
    summary = rec.stop()
    assert summary["overflow"] == results.count(False) and summary["messages"] == results.count(True)
    assert rec.add(t.CAMERA_FORWARD.key(V), jpeg, header) is False  # stopped


def test_replay_loops_scales_time_and_skips_the_offset(tmp_path, jpeg):
    from services.recorder.replay import ReplayOptions, replay

    samples = _samples(40, jpeg)  # 40 telemetry + images + garbage, 1 ms apart
    rec = McapRecorder(RecorderConfig(path=tmp_path / "r.mcap"))
    rec.start()
    base = time.time_ns()
    for i, sample in enumerate(samples):
        rec.add(*sample, received_ns=base + i * 5_000_000)  # 5 ms apart: span (n-1) * 5 ms
    rec.stop()
    span_s = (len(samples) - 1) * 0.005
    sent: list = []

    def put(key, payload, attachment):
        sent.append((time.perf_counter(), key, payload, attachment))

    stats = replay([tmp_path / "r.mcap"], put, ReplayOptions(loop=True, max_loops=2))
    assert stats.passes == 2 and [x[1:] for x in sent] == samples + samples
    sent.clear()
    stats = replay([tmp_path / "r.mcap"], put, ReplayOptions(speed=2.0, vehicle="other"))
    took = sent[-1][0] - sent[0][0]
    assert abs(took - span_s / 2) < 0.05 and all(x[1].startswith("trepang/other/") for x in sent)
    sent.clear()
    replay([tmp_path / "r.mcap"], put, ReplayOptions(start_s=0.1, topics=("trepang/*/vehicle/*",)))
    # messages from 0.1 s on (index 20 at 5 ms apart), telemetry only
    assert [x[2] for x in sent] == [p for k, p, a in samples[20:] if k.endswith("/vehicle/telemetry")]
    with pytest.raises(ValueError, match="speed"):
        ReplayOptions(speed=0)
