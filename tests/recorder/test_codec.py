"""The reversible sample <-> MCAP mapping, without a bus."""

import base64
import json

import cv2
import numpy as np
import pytest

from services.recorder import codec, foxglove, keyexpr
from shared import schemas as s, topics as t
from shared.jpeg import encode_jpeg

KEY_CAM = t.CAMERA_FORWARD.key("rov1")
KEY_PILOT = t.CMD_PILOT.key("rov1")


def _jpeg() -> bytes:
    img = np.zeros((48, 64, 3), np.uint8)
    cv2.circle(img, (30, 20), 10, (0, 200, 255), -1)
    return encode_jpeg(img)


def test_json_message_is_stored_verbatim_with_its_model_schema():
    payload = s.Command(surge=0.25, yaw=-1.0, stamp_ns=123, seq=7).model_dump_json().encode()
    enc = codec.encode_sample(KEY_PILOT, payload, None)
    assert enc.spec.kind == codec.KIND_JSON
    assert enc.data == payload
    assert enc.spec.message_encoding == "json" and enc.spec.schema_encoding == "jsonschema"
    assert enc.spec.schema_name == "trepang.Command"
    assert json.loads(enc.spec.schema_data)["title"] == "Command"
    assert enc.publish_time_ns == 123
    assert codec.decode_message(enc.spec.kind, enc.data) == (payload, None)


def test_image_becomes_foxglove_compressed_image_and_comes_back_byte_exact():
    jpeg = _jpeg()
    header = s.ImageHeader(width=64, height=48, stamp_ns=1_700_000_000_123_456_789, seq=3, frame_id="cam_fwd",
                           camera="forward")
    attachment = header.model_dump_json().encode()
    enc = codec.encode_sample(KEY_CAM, jpeg, attachment)
    assert enc.spec.kind == codec.KIND_IMAGE
    assert enc.spec.schema_name == "foxglove.CompressedImage"
    message = json.loads(enc.data)
    assert message["format"] == "jpeg" and message["frame_id"] == "cam_fwd"
    assert message["timestamp"] == {"sec": 1_700_000_000, "nsec": 123_456_789}
    assert base64.b64decode(message["data"]) == jpeg
    # every field Foxglove's schema defines is present with its type
    schema = json.loads(enc.spec.schema_data)
    assert set(schema["properties"]) <= set(message)
    assert codec.decode_message(codec.KIND_IMAGE, enc.data) == (jpeg, attachment)


def test_log_records_use_foxglove_log_and_stay_verbatim():
    rec = s.LogRecord(timestamp={"sec": 5, "nsec": 6}, level=s.LogLevel.WARNING, message="pump stalled",
                      name="trepang.gateway", file="x.py", line=3, stamp_ns=5_000_000_006)
    payload = rec.model_dump_json().encode()
    enc = codec.encode_sample("trepang/rov1/log/vehicle_gateway", payload, None)
    assert enc.spec.kind == codec.KIND_LOG and enc.spec.schema_name == "foxglove.Log"
    assert enc.data == payload
    fields = json.loads(payload)
    assert fields["level"] == 3 and fields["timestamp"] == {"sec": 5, "nsec": 6}
    assert set(json.loads(enc.spec.schema_data)["properties"]) <= set(fields)


def test_foxglove_schema_names_are_exact():
    assert foxglove.COMPRESSED_IMAGE == "foxglove.CompressedImage"
    assert foxglove.LOG == "foxglove.Log"
    assert json.loads(foxglove.schema_text(foxglove.COMPRESSED_IMAGE_SCHEMA))["title"] == "foxglove.CompressedImage"
    assert json.loads(foxglove.schema_text(foxglove.LOG_SCHEMA))["title"] == "foxglove.Log"


@pytest.mark.parametrize("key,payload,attachment,why", [
    (KEY_PILOT, b"\x00\xffnot json", None, "Invalid JSON"),
    (KEY_PILOT, b'{"surge": 7.0}', None, "surge"),                       # out of range
    (KEY_PILOT, b'{"surge": NaN}', None, ""),                            # NaN never validates
    (KEY_PILOT, s.Command().model_dump_json().encode(), b"extra", "attachment"),
    (KEY_CAM, _jpeg(), None, "without its header"),
    (KEY_CAM, _jpeg(), b"\xff\xfe garbage header", "bad image header"),
    (KEY_CAM, b"not a jpeg", s.ImageHeader(width=1, height=1).model_dump_json().encode(), "magic"),
    ("trepang/rov1/newarea/stream", b"\x01\x02", None, "not JSON"),
    ("trepang/rov1/newarea/stream", b"[1, 2]", None, "not an object"),
])
def test_garbage_is_kept_raw_on_a_sibling_channel_byte_exact(key, payload, attachment, why):
    enc = codec.encode_sample(key, payload, attachment)
    assert enc.spec.kind == codec.KIND_RAW
    assert enc.spec.topic == key + "/_raw" and enc.spec.metadata()["trepang.key"] == key
    assert enc.spec.message_encoding == "trepang.raw" and enc.spec.schema_name == ""
    assert why in enc.reason
    assert codec.decode_message(codec.KIND_RAW, enc.data) == (payload, attachment)


def test_unknown_topic_with_json_is_schemaless_json():
    payload = b'{"stamp_ns": 42, "value": 1}'
    enc = codec.encode_sample("trepang/rov1/newarea/stream", payload, None)
    assert enc.spec.kind == codec.KIND_SCHEMALESS and enc.spec.schema_name == "" and enc.data == payload
    assert enc.publish_time_ns == 42


def test_raw_framing_rejects_truncated_records():
    data = codec.frame_raw(b"payload", b"attach")
    assert codec.unframe_raw(data) == (b"payload", b"attach")
    assert codec.unframe_raw(codec.frame_raw(b"", None)) == (b"", None)
    assert codec.unframe_raw(codec.frame_raw(b"x", b"")) == (b"x", b"")
    with pytest.raises(ValueError, match="attachment"):
        codec.unframe_raw(data[:8])
    with pytest.raises(ValueError, match="shorter"):
        codec.unframe_raw(b"\x01")


def test_key_expression_filters():
    assert keyexpr.full_pattern("camera/**", "rov1") == "trepang/rov1/camera/**"
    assert keyexpr.full_pattern("trepang/*/gaze/sample", "rov1") == "trepang/*/gaze/sample"
    assert keyexpr.matches("trepang/rov1/camera/**", KEY_CAM)
    assert keyexpr.matches("trepang/*/camera/*", KEY_CAM)
    assert keyexpr.matches("trepang/rov1/**", "trepang/rov1/log/a/b")
    assert keyexpr.matches("trepang/rov1/camera/**", "trepang/rov1/camera")  # ** matches zero chunks
    assert not keyexpr.matches("trepang/rov1/camera/*", "trepang/rov1/camera/forward/x")
    assert not keyexpr.matches("trepang/rov2/**", KEY_CAM)
    assert keyexpr.with_vehicle(KEY_CAM, "sim9") == "trepang/sim9/camera/forward"
    with pytest.raises(ValueError):
        keyexpr.full_pattern("bad pattern", "rov1")
