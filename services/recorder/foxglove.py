"""Foxglove's well-known schemas the recorder writes, as JSON Schema text.

Foxglove recognises a channel by its schema *name* (``foxglove.CompressedImage``,
``foxglove.Log``) and decodes ``json`` messages against these fields. The
schemas below have the fields, types and bounds of Foxglove's published JSON
Schemas (``@foxglove/schemas``, ``jsonschema/CompressedImage.json`` and
``Log.json``); like those, they do not forbid additional properties, which is
what lets the recorder keep the extra field it needs for byte-exact replay
(``trepang_header`` in images, the bus envelope in logs) in the same message.
"""

from __future__ import annotations

import json
from typing import Any

COMPRESSED_IMAGE = "foxglove.CompressedImage"
LOG = "foxglove.Log"


def _time(description: str) -> dict[str, Any]:
    return {
        "type": "object",
        "title": "time",
        "properties": {
            "sec": {"type": "integer", "minimum": 0},
            "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999},
        },
        "description": description,
    }


COMPRESSED_IMAGE_SCHEMA: dict[str, Any] = {
    "title": COMPRESSED_IMAGE,
    "description": "A compressed image",
    "type": "object",
    "properties": {
        "timestamp": _time("Timestamp of image"),
        "frame_id": {
            "type": "string",
            "description": "Frame of reference for the image. The origin of the frame is the optical center of "
                           "the camera. +x points to the right in the image, +y points down, and +z points into "
                           "the plane of the image.",
        },
        "data": {"type": "string", "contentEncoding": "base64", "description": "Compressed image data"},
        "format": {"type": "string", "description": "Image format (jpeg, png, webp)"},
    },
}

LOG_SCHEMA: dict[str, Any] = {
    "title": LOG,
    "description": "A log message",
    "type": "object",
    "properties": {
        "timestamp": _time("Timestamp of log message"),
        "level": {
            "title": "foxglove.LogLevel",
            "description": "Log level",
            "oneOf": [{"title": name, "const": value} for value, name in
                      enumerate(("UNKNOWN", "DEBUG", "INFO", "WARNING", "ERROR", "FATAL"))],
        },
        "message": {"type": "string", "description": "Log message"},
        "name": {"type": "string", "description": "Process or node name"},
        "file": {"type": "string", "description": "Filename"},
        "line": {"type": "integer", "minimum": 0, "description": "Line number in the file"},
    },
}


def schema_text(schema: dict[str, Any]) -> bytes:
    return json.dumps(schema, separators=(",", ":")).encode()
