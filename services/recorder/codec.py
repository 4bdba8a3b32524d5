"""The reversible mapping between a bus sample and an MCAP message.

A bus sample is ``(key, payload, attachment)``: the bytes exactly as Zenoh
carried them. The recorder must write them so that Foxglove and any MCAP reader
understand them *and* so that replay puts the very same bytes back on the
wire. Each MCAP channel is one key expression and has one *kind*
(``trepang.kind`` in the channel metadata, beside ``trepang.key``, the exact
key):

``json``
    A registered JSON topic whose payload validates against its pydantic model
    and that carries no attachment. MCAP data = the payload bytes unchanged;
    message encoding ``json``; schema = the model's JSON Schema
    (``jsonschema``, named ``trepang.<Model>``).
``log``
    The per-service log topics. The wire JSON of :class:`~shared.schemas.LogRecord`
    already holds every field of ``foxglove.Log`` (plus the bus envelope, which
    Foxglove's schema allows), so data = the payload unchanged, schema
    ``foxglove.Log``.
``image``
    A camera topic: JPEG/PNG payload + :class:`~shared.schemas.ImageHeader`
    JSON attachment. Data = a ``foxglove.CompressedImage`` JSON object
    (``timestamp``, ``frame_id``, ``format``, ``data`` = base64 of the payload, as
    Foxglove's JSON encoding of bytes requires) plus ``trepang_header``: the
    attachment text verbatim. Replay decodes the base64 (exact) and encodes the
    header text as UTF-8 (exact, because only valid UTF-8 headers take this path).
``json_schemaless``
    A key no topic in :mod:`shared.topics` names (a stream added since) whose
    payload is a JSON object and that carries no attachment: data = payload,
    ``json`` without a schema (schema id 0, as MCAP allows).
``raw``
    Everything else: garbage bytes, a message that fails its model, an image
    without a valid header, an attachment where none belongs. **Recorded, not
    skipped**: a recording is for debugging too, and replay must reproduce the
    bad message that broke something. Such samples go to a sibling channel
    ``<key>/_raw`` (so the key's ``json`` channel stays valid for every tool),
    message encoding ``trepang.raw``, no schema, data framed as
    ``u8 has_attachment | u32le attachment_length | attachment | payload``.
    They are counted per key (``raw`` in the recorder status).
"""

from __future__ import annotations

import base64
import json
import struct
from dataclasses import dataclass, field

from pydantic import BaseModel, ValidationError

from services.recorder import foxglove
from shared import topics as t
from shared.schemas import ImageHeader, json_schema

KIND_JSON = "json"
KIND_LOG = "log"
KIND_IMAGE = "image"
KIND_SCHEMALESS = "json_schemaless"
KIND_RAW = "raw"
KINDS = (KIND_JSON, KIND_LOG, KIND_IMAGE, KIND_SCHEMALESS, KIND_RAW)

RAW_SUFFIX = "/_raw"
RAW_ENCODING = "trepang.raw"
_RAW_HEAD = struct.Struct("<BI")

_JPEG_MAGIC = b"\xff\xd8"
_PNG_MAGIC = b"\x89PNG"


@dataclass(frozen=True)
class ChannelSpec:
    """What an MCAP channel (and its schema) must be for one key and kind."""

    key: str
    kind: str
    topic: str                       # MCAP channel topic
    message_encoding: str
    schema_name: str = ""            # "" = no schema (schema id 0)
    schema_encoding: str = ""
    schema_data: bytes = b""

    def metadata(self) -> dict[str, str]:
        return {"trepang.key": self.key, "trepang.kind": self.kind}


@dataclass
class Encoded:
    spec: ChannelSpec
    data: bytes
    publish_time_ns: int | None = None   # the source stamp when the sample has one
    reason: str = ""                      # why it went raw
    extra: dict = field(default_factory=dict)


_SCHEMA_CACHE: dict[type, bytes] = {}


def _model_schema(model: type[BaseModel]) -> bytes:
    data = _SCHEMA_CACHE.get(model)
    if data is None:
        data = _SCHEMA_CACHE[model] = json_schema(model).encode()
    return data


def channel_spec(key: str, kind: str, model: type[BaseModel] | None = None) -> ChannelSpec:
    if kind == KIND_JSON:
        assert model is not None
        return ChannelSpec(key, kind, key, "json", f"trepang.{model.__name__}", "jsonschema", _model_schema(model))
    if kind == KIND_LOG:
        return ChannelSpec(key, kind, key, "json", foxglove.LOG, "jsonschema", foxglove.schema_text(foxglove.LOG_SCHEMA))
    if kind == KIND_IMAGE:
        return ChannelSpec(key, kind, key, "json", foxglove.COMPRESSED_IMAGE, "jsonschema",
                           foxglove.schema_text(foxglove.COMPRESSED_IMAGE_SCHEMA))
    if kind == KIND_SCHEMALESS:
        return ChannelSpec(key, kind, key, "json")
    if kind == KIND_RAW:
        return ChannelSpec(key, kind, key + RAW_SUFFIX, RAW_ENCODING)
    raise ValueError(f"unknown channel kind {kind!r}")


def frame_raw(payload: bytes, attachment: bytes | None) -> bytes:
    att = attachment or b""
    return _RAW_HEAD.pack(1 if attachment is not None else 0, len(att)) + att + payload


def unframe_raw(data: bytes) -> tuple[bytes, bytes | None]:
    if len(data) < _RAW_HEAD.size:
        raise ValueError(f"raw record of {len(data)} bytes is shorter than its {_RAW_HEAD.size}-byte head")
    has_att, length = _RAW_HEAD.unpack_from(data)
    start = _RAW_HEAD.size
    if start + length > len(data):
        raise ValueError(f"raw record claims a {length}-byte attachment but holds {len(data) - start} bytes")
    attachment = data[start:start + length] if has_att else None
    return data[start + length:], attachment


def _raw(key: str, payload: bytes, attachment: bytes | None, reason: str) -> Encoded:
    return Encoded(channel_spec(key, KIND_RAW), frame_raw(payload, attachment), None, reason)


def _reason(exc: Exception) -> str:
    if isinstance(exc, ValidationError):
        errors = exc.errors()
        first = errors[0] if errors else {}
        loc = ".".join(str(p) for p in first.get("loc", ())) or "<root>"
        return f"{exc.title}: {loc}: {first.get('msg', '')}"
    return f"{type(exc).__name__}: {exc}"[:300]


def encode_sample(key: str, payload: bytes, attachment: bytes | None) -> Encoded:
    """Classify one bus sample and build its MCAP message data (see the module doc)."""
    topic = t.topic_for_key(key)
    if topic is not None and topic.kind == "image":
        if attachment is None:
            return _raw(key, payload, attachment, "image without its header attachment")
        try:
            header_text = attachment.decode("utf-8")
            header = ImageHeader.model_validate_json(attachment)
        except (UnicodeDecodeError, ValidationError, ValueError) as exc:
            return _raw(key, payload, attachment, f"bad image header: {_reason(exc)}")
        magic = _JPEG_MAGIC if header.encoding == "jpeg" else _PNG_MAGIC
        if not payload.startswith(magic):
            return _raw(key, payload, attachment, f"payload is not {header.encoding} (bad magic bytes)")
        stamp = header.stamp_ns
        message = {
            "timestamp": {"sec": stamp // 1_000_000_000, "nsec": stamp % 1_000_000_000},
            "frame_id": header.frame_id,
            "format": header.encoding,
            "data": base64.b64encode(payload).decode("ascii"),
            "trepang_header": header_text,
        }
        return Encoded(channel_spec(key, KIND_IMAGE), json.dumps(message, separators=(",", ":")).encode(),
                       stamp or None, extra={"header": header})
    if attachment is not None:
        return _raw(key, payload, attachment, "attachment on a topic that carries none")
    if topic is not None and topic.kind == "json":
        try:
            msg = topic.model.model_validate_json(payload)
        except (ValidationError, ValueError, UnicodeDecodeError) as exc:
            return _raw(key, payload, attachment, _reason(exc))
        kind = KIND_LOG if topic is t.LOG else KIND_JSON
        stamp = getattr(msg, "stamp_ns", 0) or None
        return Encoded(channel_spec(key, kind, topic.model), payload, stamp, extra={"message": msg})
    if topic is None:
        try:
            value = json.loads(payload)
        except (ValueError, UnicodeDecodeError) as exc:
            return _raw(key, payload, attachment, f"not JSON: {_reason(exc)}")
        if not isinstance(value, dict):
            return _raw(key, payload, attachment, "JSON but not an object")
        stamp = value.get("stamp_ns")
        return Encoded(channel_spec(key, KIND_SCHEMALESS), payload,
                       stamp if isinstance(stamp, int) and stamp > 0 else None)
    return _raw(key, payload, attachment, f"{topic.kind} topic seen as a publication")


def decode_message(kind: str, data: bytes) -> tuple[bytes, bytes | None]:
    """The exact ``(payload, attachment)`` that was on the wire, from an MCAP message."""
    if kind in (KIND_JSON, KIND_LOG, KIND_SCHEMALESS):
        return data, None
    if kind == KIND_IMAGE:
        message = json.loads(data)
        return base64.b64decode(message["data"], validate=True), message["trepang_header"].encode("utf-8")
    if kind == KIND_RAW:
        return unframe_raw(data)
    raise ValueError(f"unknown channel kind {kind!r}")


def decode_image(data: bytes) -> tuple[ImageHeader, bytes]:
    """(header, encoded image bytes) of an ``image`` channel's message."""
    payload, attachment = decode_message(KIND_IMAGE, data)
    assert attachment is not None
    return ImageHeader.model_validate_json(attachment), payload
