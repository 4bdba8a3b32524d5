"""Reading recordings back: messages, wire bytes, metadata and a summary, even from a killed recorder.

A recording written by :mod:`services.recorder.writer` is in arrival order, so a
linear pass over the file (the ``mcap`` package's :class:`~mcap.stream_reader.StreamReader`)
yields messages in ``log_time`` order without the summary section. That is also
the recovery: a file whose recorder was killed ends without a summary and maybe
inside a record; the pass stops at the first incomplete record and reports the
file as ``truncated`` with everything before it intact (at most the last
flush interval is lost).

Channels written by another tool (no ``trepang.key`` metadata) are listed by
:func:`info` but skipped by :func:`iter_messages`: their bytes cannot be put
back on the wire with certainty.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Iterator

from mcap.records import Channel, Footer, Message, Metadata, Schema
from mcap.stream_reader import StreamReader

from services.recorder import codec, keyexpr
from services.recorder.writer import METADATA_NAME


@dataclass
class RecordedMessage:
    key: str
    kind: str
    topic: str
    log_time: int
    publish_time: int
    sequence: int
    data: bytes
    schema_name: str

    def wire(self) -> tuple[bytes, bytes | None]:
        """The exact (payload, attachment) that was on the bus."""
        return codec.decode_message(self.kind, self.data)


@dataclass
class FileState:
    """What a pass over one file found besides the messages."""

    path: Path
    truncated: bool = False
    truncated_reason: str = ""
    complete: bool = False          # footer reached: the recorder closed it properly
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    channels: dict[int, Channel] = field(default_factory=dict)
    schemas: dict[int, Schema] = field(default_factory=dict)
    foreign_channels: set[int] = field(default_factory=set)
    bad_messages: int = 0


class RecordingReadError(RuntimeError):
    pass


def _scan(path: Path, state: FileState) -> Iterator[RecordedMessage]:
    try:
        handle = open(path, "rb")
    except OSError as exc:
        raise RecordingReadError(f"cannot open {path}: {exc.strerror or exc}") from exc
    with handle:
        records = StreamReader(handle, record_size_limit=1 << 31).records
        while True:
            try:
                record = next(records)
            except StopIteration:
                return
            except Exception as exc:
                # The end of a file whose writer was killed: an incomplete record.
                if isinstance(exc, (ValueError,)) and "magic" in str(exc).lower() and handle.tell() <= 8:
                    raise RecordingReadError(f"{path} is not an MCAP file ({exc})") from exc
                state.truncated = True
                state.truncated_reason = f"{type(exc).__name__}: {exc}"[:200] or type(exc).__name__
                return
            if isinstance(record, Schema):
                state.schemas[record.id] = record
            elif isinstance(record, Channel):
                state.channels[record.id] = record
                if "trepang.key" not in record.metadata or record.metadata.get("trepang.kind") not in codec.KINDS:
                    state.foreign_channels.add(record.id)
            elif isinstance(record, Metadata):
                state.metadata[record.name] = dict(record.metadata)
            elif isinstance(record, Footer):
                state.complete = True
            elif isinstance(record, Message):
                channel = state.channels.get(record.channel_id)
                if channel is None:
                    state.bad_messages += 1
                    continue
                schema = state.schemas.get(channel.schema_id)
                yield RecordedMessage(
                    key=channel.metadata.get("trepang.key", channel.topic),
                    kind=channel.metadata.get("trepang.kind", ""),
                    topic=channel.topic, log_time=record.log_time, publish_time=record.publish_time,
                    sequence=record.sequence, data=record.data,
                    schema_name=schema.name if schema is not None else "")


def _check_file(path: Path) -> None:
    with open(path, "rb") as handle:
        magic = handle.read(8)
    if magic != b"\x89MCAP0\r\n":
        raise RecordingReadError(f"{path} is not an MCAP file (it does not start with the MCAP magic bytes)")


def iter_file(path: Path | str, state: FileState | None = None, topics: Iterable[str] = (),
              include_foreign: bool = False) -> Iterator[RecordedMessage]:
    """Messages of one file in file (= arrival) order; ``topics`` are key-expression filters."""
    path = Path(path)
    if not path.exists():
        raise RecordingReadError(f"{path} does not exist")
    _check_file(path)
    state = state if state is not None else FileState(path)
    patterns = tuple(topics)
    for message in _scan(path, state):
        if not message.kind and not include_foreign:
            continue
        if patterns and not keyexpr.matches_any(patterns, message.key):
            continue
        yield message


def order_parts(paths: Iterable[Path | str]) -> list[Path]:
    """Files in recording order: parts of one recording by part index, otherwise as given."""
    found = []
    for position, p in enumerate(paths):
        path = Path(p)
        if not path.exists():
            raise RecordingReadError(f"{path} does not exist")
        meta = recording_metadata(path)
        found.append((meta.get("recording_id", f"~{position}"), int(meta.get("part", 0) or 0), position, path))
    first_seen: dict[str, int] = {}
    for rec_id, _part, position, _path in found:
        first_seen.setdefault(rec_id, position)
    found.sort(key=lambda row: (first_seen[row[0]], row[1], row[2]))
    return [row[3] for row in found]


def recording_metadata(path: Path | str) -> dict[str, str]:
    """The ``trepang.recording`` metadata record of a file (written before the first chunk)."""
    path = Path(path)
    _check_file(path)
    with open(path, "rb") as handle:
        try:
            for record in StreamReader(handle, record_size_limit=1 << 31).records:
                if isinstance(record, Metadata) and record.name == METADATA_NAME:
                    return dict(record.metadata)
                if isinstance(record, Message):
                    break
        except Exception:
            pass
    return {}


def iter_messages(paths: Iterable[Path | str], topics: Iterable[str] = (),
                  states: list[FileState] | None = None) -> Iterator[RecordedMessage]:
    """Messages of several files (parts) in recording order."""
    for path in order_parts(paths):
        state = FileState(path)
        if states is not None:
            states.append(state)
        yield from iter_file(path, state, topics)


def info(path: Path | str) -> dict[str, Any]:
    """Topics, counts, rates, duration and metadata of one file (``trepang record info``)."""
    path = Path(path)
    state = FileState(path)
    per_channel: dict[int, dict[str, Any]] = {}
    first = last = None
    total = 0
    channel_of_topic: dict[str, int] = {}
    for message in iter_file(path, state, include_foreign=True):
        total += 1
        first = message.log_time if first is None else first
        last = message.log_time
        cid = channel_of_topic.get(message.topic)
        if cid is None:
            cid = next(i for i, c in state.channels.items() if c.topic == message.topic)
            channel_of_topic[message.topic] = cid
        row = per_channel.setdefault(cid, {"count": 0, "first_ns": message.log_time, "last_ns": message.log_time,
                                           "bytes": 0})
        row["count"] += 1
        row["last_ns"] = message.log_time
        row["bytes"] += len(message.data)
    duration = (last - first) / 1e9 if first is not None and last is not None else 0.0
    topics = []
    for cid, channel in sorted(state.channels.items(), key=lambda kv: kv[1].topic):
        row = per_channel.get(cid, {"count": 0, "first_ns": 0, "last_ns": 0, "bytes": 0})
        span = (row["last_ns"] - row["first_ns"]) / 1e9
        schema = state.schemas.get(channel.schema_id)
        topics.append({
            "topic": channel.topic,
            "key": channel.metadata.get("trepang.key", channel.topic),
            "kind": channel.metadata.get("trepang.kind", "foreign"),
            "schema": schema.name if schema is not None else "",
            "message_encoding": channel.message_encoding,
            "count": row["count"],
            "rate_hz": round((row["count"] - 1) / span, 2) if row["count"] > 1 and span > 0 else 0.0,
            "bytes": row["bytes"],
        })
    return {
        "path": str(path),
        "size_bytes": path.stat().st_size,
        "complete": state.complete,
        "truncated": state.truncated,
        "truncated_reason": state.truncated_reason,
        "messages": total,
        "start_ns": first or 0,
        "end_ns": last or 0,
        "duration_s": round(duration, 3),
        "metadata": state.metadata,
        "topics": topics,
    }


def format_info(summary: dict[str, Any]) -> str:
    lines = [f"file:      {summary['path']} ({summary['size_bytes'] / 1e6:.2f} MB)",
             f"state:     {'complete' if summary['complete'] else 'not closed (recovered)'}"
             + (f"; truncated at the end: {summary['truncated_reason']}" if summary["truncated"] else ""),
             f"messages:  {summary['messages']}",
             f"duration:  {summary['duration_s']:.3f} s"]
    meta = summary["metadata"].get(METADATA_NAME)
    if meta:
        lines.append(f"recorded:  vehicle {meta.get('vehicle', '?')}, trepang {meta.get('trepang_version', '?')}, "
                     f"started {meta.get('started_at', '?')}, part {meta.get('part', '0')}")
    width = max([len(t["topic"]) for t in summary["topics"]] + [5])
    lines.append("")
    lines.append(f"{'topic':<{width}}  {'count':>7}  {'rate Hz':>8}  {'MB':>7}  schema")
    for row in summary["topics"]:
        lines.append(f"{row['topic']:<{width}}  {row['count']:>7}  {row['rate_hz']:>8.2f}  "
                     f"{row['bytes'] / 1e6:>7.2f}  {row['schema'] or '(' + row['message_encoding'] + ')'}")
    return "\n".join(lines)


def dumps_info(summary: dict[str, Any]) -> str:
    return json.dumps(summary, indent=2, sort_keys=True)


def repair(path: Path | str, out: Path | str) -> dict[str, Any]:
    """Rewrite a recording that was not closed (recorder killed, disk full) as a complete,
    indexed MCAP: the same metadata, schemas, channels and messages (bytes and times
    unchanged) up to the last complete record, with a summary and footer."""
    from mcap.writer import CompressionType, Writer

    from services.recorder.writer import trepang_version

    path, out = Path(path), Path(out)
    if out.exists():
        raise RecordingReadError(f"{out} exists already; choose another name or delete it")
    state = FileState(path)
    count = 0
    with open(out, "xb") as handle:
        writer = Writer(handle, compression=CompressionType.ZSTD)
        writer.start(profile="", library=f"trepang-recorder/{trepang_version()} (repaired)")
        schema_ids: dict[int, int] = {}
        channel_ids: dict[int, int] = {}
        written_meta: set[str] = set()
        for message in iter_file(path, state, include_foreign=True):
            for name, data in state.metadata.items():
                if name not in written_meta:
                    writer.add_metadata(name, data)
                    written_meta.add(name)
            cid = next(i for i, c in state.channels.items() if c.topic == message.topic)
            if cid not in channel_ids:
                channel = state.channels[cid]
                sid = 0
                if channel.schema_id:
                    if channel.schema_id not in schema_ids:
                        schema = state.schemas[channel.schema_id]
                        schema_ids[channel.schema_id] = writer.register_schema(schema.name, schema.encoding,
                                                                               schema.data)
                    sid = schema_ids[channel.schema_id]
                channel_ids[cid] = writer.register_channel(channel.topic, channel.message_encoding, sid,
                                                           dict(channel.metadata))
            writer.add_message(channel_ids[cid], message.log_time, message.data, message.publish_time,
                               message.sequence)
            count += 1
        for name, data in state.metadata.items():
            if name not in written_meta:
                writer.add_metadata(name, data)
        writer.finish()
    return {"path": str(out), "messages": count, "source_truncated": state.truncated,
            "source_complete": state.complete}
