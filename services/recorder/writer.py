"""Writing bus samples to MCAP files: queue, writer thread, durability, splitting, errors.

No bus here: :meth:`McapRecorder.add` takes ``(key, payload, attachment)`` bytes
(``service.py`` feeds it from a raw subscription) and never blocks or raises; a
writer thread encodes (:mod:`services.recorder.codec`) and writes.

Durability: the file is an MCAP with zstd-compressed chunks. Every
``flush_interval_s`` (0.5 s by default, the requirement is at least once a
second) the chunk in progress is closed and written and the file object is
flushed to the operating system, so a ``kill -9`` of the recorder loses at most
that interval: the file then has no summary section, but every record up to the
last flush is complete, and :func:`services.recorder.reader.read_messages`
(built on the ``mcap`` package's stream reader) reads it. An ``fsync`` is not
done by default (a killed process does not lose the page cache; a power cut is
another matter: ``fsync=True`` syncs at each flush, at some cost).

Ordering and time: each sample is stamped on arrival (``log_time``, ns since the
epoch) under one lock, forced strictly increasing, and written in that order, so
file order, ``log_time`` order and arrival order are one and the same. The
source stamp (``stamp_ns`` of the message, when it has one) is the MCAP
``publish_time``.

Splitting: a new part starts when the current one is bigger than
``max_part_bytes`` (checked after every message, so a part overshoots by at most
one chunk) or older than ``max_part_duration_s``. Part 0 is the path asked for,
part *i* is ``<stem>_<iii>.mcap``. Every part is a complete MCAP on its own
(schemas, channels, the ``trepang.recording`` metadata with the part index).

Errors: a file that cannot be opened raises :class:`RecorderError` from
:meth:`McapRecorder.start`; a write that fails later (disk full, a file-size
limit, the disk gone) stops the recording cleanly: nothing more is accepted,
the file is closed as it is (readable up to the last good flush), ``error``
says what happened in plain words and ``on_error`` is called once.
"""

from __future__ import annotations

import collections
import errno
import logging
import os
import threading
import time
from dataclasses import dataclass, field
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path
from typing import Any, Callable

from mcap.writer import CompressionType, Writer

from services.recorder import codec

log = logging.getLogger("trepang.recorder.writer")

MiB = 1 << 20
FORMAT_VERSION = "1"
METADATA_NAME = "trepang.recording"


def trepang_version() -> str:
    try:
        return version("trepang")
    except PackageNotFoundError:  # pragma: no cover - running from a bare checkout
        return "0+unknown"


class RecorderError(RuntimeError):
    """A recording that cannot be started or continued; the message says why."""


@dataclass
class RecorderConfig:
    path: Path
    max_part_bytes: int | None = None
    max_part_duration_s: float | None = None
    flush_interval_s: float = 0.5
    chunk_size: int = 4 * MiB
    queue_max_bytes: int = 256 * MiB
    fsync: bool = False
    overwrite: bool = False
    metadata: dict[str, str] = field(default_factory=dict)


@dataclass
class KeyCounts:
    messages: int = 0
    raw: int = 0
    bytes: int = 0
    first_ns: int = 0
    last_ns: int = 0
    raw_reason: str = ""


def part_path(path: Path, index: int) -> Path:
    path = Path(path)
    if index == 0:
        return path
    return path.with_name(f"{path.stem}_{index:03d}{path.suffix or '.mcap'}")


def describe_os_error(exc: OSError, path: Path) -> str:
    name = errno.errorcode.get(exc.errno or 0, "")
    hint = ""
    if exc.errno == errno.ENOSPC:
        hint = ": the disk is full"
    elif exc.errno == errno.EFBIG:
        hint = ": the file-size limit is reached (ulimit -f) or the filesystem's maximum file size"
    elif exc.errno in (errno.EACCES, errno.EPERM, errno.EROFS):
        hint = ": no permission to write there (or a read-only filesystem)"
    elif exc.errno in (errno.ENOENT, errno.ENOTDIR):
        hint = ": the directory does not exist"
    elif exc.errno == errno.EEXIST:
        hint = ": the file exists already; choose another name or delete it"
    return f"cannot write {path}{hint} ({exc.strerror or exc}{', ' + name if name else ''})"


class _Part:
    """One MCAP file of a recording."""

    def __init__(self, path: Path, index: int, config: RecorderConfig, first_ns: int) -> None:
        self.path, self.index, self.config, self.first_ns = path, index, config, first_ns
        path.parent.mkdir(parents=True, exist_ok=True)
        self.file = open(path, "wb" if config.overwrite else "xb")
        self.writer = Writer(self.file, chunk_size=config.chunk_size, compression=CompressionType.ZSTD)
        self.writer.start(profile="", library=f"trepang-recorder/{trepang_version()}")
        self.writer.add_metadata(METADATA_NAME, {**config.metadata, "part": str(index),
                                                  "format_version": FORMAT_VERSION})
        self.schemas: dict[tuple[str, bytes], int] = {}
        self.channels: dict[str, int] = {}
        self.sequence: dict[int, int] = collections.defaultdict(int)
        self.messages = 0
        self.flush()

    def channel_id(self, spec: codec.ChannelSpec) -> int:
        cid = self.channels.get(spec.topic)
        if cid is not None:
            return cid
        schema_id = 0
        if spec.schema_name:
            skey = (spec.schema_name, spec.schema_data)
            schema_id = self.schemas.get(skey, 0)
            if not schema_id:
                schema_id = self.schemas[skey] = self.writer.register_schema(
                    spec.schema_name, spec.schema_encoding, spec.schema_data)
        cid = self.channels[spec.topic] = self.writer.register_channel(
            spec.topic, spec.message_encoding, schema_id, spec.metadata())
        return cid

    def write(self, encoded: codec.Encoded, log_time: int) -> None:
        cid = self.channel_id(encoded.spec)
        seq = self.sequence[cid]
        self.sequence[cid] = (seq + 1) & 0xFFFFFFFF
        self.writer.add_message(cid, log_time, encoded.data, encoded.publish_time_ns or log_time, seq)
        self.messages += 1

    def size(self) -> int:
        return self.file.tell()

    def flush(self) -> None:
        self.writer.flush()
        if self.config.fsync:
            os.fsync(self.file.fileno())

    def finish(self) -> None:
        self.writer.finish()
        self.file.flush()
        if self.config.fsync:
            os.fsync(self.file.fileno())
        self.file.close()

    def abandon(self) -> None:
        """Close after a write error without writing anything more."""
        try:
            self.file.close()
        except OSError:
            pass


class McapRecorder:
    """One recording: ``start()``, ``add()`` from any thread, ``stop()``."""

    def __init__(self, config: RecorderConfig, on_error: Callable[[str], None] | None = None,
                 on_raw: Callable[[str, str], None] | None = None) -> None:
        self.config = config
        self.on_error = on_error
        self.on_raw = on_raw
        self._cond = threading.Condition()
        self._items: collections.deque = collections.deque()
        self._queued_bytes = 0
        self._accepting = False
        self._stopping = False
        self._last_log_time = 0
        self._thread: threading.Thread | None = None
        self._part: _Part | None = None
        self._rotate = False
        self.files: list[Path] = []
        self.closed_bytes = 0
        self.messages = 0
        self.raw = 0
        self.overflow = 0
        self.error = ""
        self.started_ns = 0
        self.stopped_ns = 0
        self.keys: dict[str, KeyCounts] = {}
        self._stats_lock = threading.Lock()

    # ------------------------------------------------------------------ control
    def start(self) -> None:
        self.started_ns = time.time_ns()
        try:
            self._part = self._open_part(0, self.started_ns)
        except OSError as exc:
            self.error = describe_os_error(exc, self.config.path)
            raise RecorderError(self.error) from exc
        with self._cond:
            self._accepting = True
        self._thread = threading.Thread(target=self._run, name="mcap-writer", daemon=True)
        self._thread.start()

    def _open_part(self, index: int, first_ns: int) -> _Part:
        path = part_path(self.config.path, index)
        part = _Part(path, index, self.config, first_ns)
        self.files.append(path)
        return part

    def stop(self, timeout_s: float = 10.0) -> dict[str, Any]:
        """Write what is queued, finish the file (summary, footer) and return the summary."""
        with self._cond:
            self._accepting = False
            self._stopping = True
            self._cond.notify()
        if self._thread is not None:
            self._thread.join(timeout_s)
        if not self.stopped_ns:
            self.stopped_ns = time.time_ns()
        return self.status()

    @property
    def active(self) -> bool:
        return self._accepting

    # ------------------------------------------------------------------ input
    def add(self, key: str, payload: bytes, attachment: bytes | None = None, received_ns: int | None = None) -> bool:
        """Queue one sample; False if it was not taken (stopped, or the queue is full)."""
        size = len(payload) + (len(attachment) if attachment is not None else 0)
        with self._cond:
            if not self._accepting:
                return False
            if self._queued_bytes + size > self.config.queue_max_bytes:
                self.overflow += 1
                return False
            stamp = received_ns or time.time_ns()
            if stamp <= self._last_log_time:
                stamp = self._last_log_time + 1
            self._last_log_time = stamp
            self._items.append((key, payload, attachment, stamp))
            self._queued_bytes += size
            self._cond.notify()
        return True

    # ------------------------------------------------------------------ the writer thread
    def _run(self) -> None:
        interval = self.config.flush_interval_s
        next_flush = time.monotonic() + interval
        while True:
            with self._cond:
                while not self._items and not self._stopping:
                    remaining = next_flush - time.monotonic()
                    if remaining <= 0:
                        break
                    self._cond.wait(remaining)
                batch, self._items = self._items, collections.deque()
                self._queued_bytes = 0
                stopping = self._stopping
            try:
                for key, payload, attachment, log_time in batch:
                    self._write(key, payload, attachment, log_time)
                if time.monotonic() >= next_flush:
                    assert self._part is not None
                    self._part.flush()
                    next_flush = time.monotonic() + interval
                if stopping:
                    assert self._part is not None
                    self._part.finish()
                    self.closed_bytes += self._part.path.stat().st_size
                    self._part = None
                    self.stopped_ns = time.time_ns()
                    return
            except OSError as exc:
                self._fail(exc)
                return
            except Exception as exc:  # a bug must stop the recording visibly, not silently
                log.exception("recorder writer failed")
                self._fail(exc)
                return

    def _write(self, key: str, payload: bytes, attachment: bytes | None, log_time: int) -> None:
        part = self._part
        assert part is not None
        cfg = self.config
        if part.messages and (self._rotate or (cfg.max_part_duration_s is not None
                                               and log_time - part.first_ns >= cfg.max_part_duration_s * 1e9)):
            part.finish()
            self.closed_bytes += part.path.stat().st_size
            part = self._part = self._open_part(part.index + 1, log_time)
            self._rotate = False
        encoded = codec.encode_sample(key, payload, attachment)
        part.write(encoded, log_time)
        with self._stats_lock:
            counts = self.keys.get(key)
            if counts is None:
                counts = self.keys[key] = KeyCounts(first_ns=log_time)
            counts.messages += 1
            counts.bytes += len(payload) + (len(attachment) if attachment is not None else 0)
            counts.last_ns = log_time
            self.messages += 1
            if encoded.spec.kind == codec.KIND_RAW:
                counts.raw += 1
                self.raw += 1
                if not counts.raw_reason:
                    counts.raw_reason = encoded.reason
        if encoded.spec.kind == codec.KIND_RAW and self.on_raw is not None:
            self.on_raw(key, encoded.reason)
        if cfg.max_part_bytes is not None and part.size() >= cfg.max_part_bytes:
            self._rotate = True

    def _fail(self, exc: Exception) -> None:
        path = self._part.path if self._part is not None else self.config.path
        if isinstance(exc, OSError):
            self.error = "recording stopped: " + describe_os_error(exc, path)
        else:
            self.error = f"recording stopped: {type(exc).__name__}: {exc}"
        with self._cond:
            self._accepting = False
            self._items.clear()
            self._queued_bytes = 0
        if self._part is not None:
            try:
                self.closed_bytes += self._part.path.stat().st_size
            except OSError:
                pass
            self._part.abandon()
            self._part = None
        self.stopped_ns = time.time_ns()
        if self.on_error is not None:
            try:
                self.on_error(self.error)
            except Exception:
                log.exception("on_error callback raised")

    # ------------------------------------------------------------------ status
    def bytes_written(self) -> int:
        part = self._part
        current = 0
        if part is not None:
            try:
                current = part.size()
            except (OSError, ValueError):
                current = 0
        return self.closed_bytes + current

    def status(self) -> dict[str, Any]:
        with self._stats_lock:
            keys = {k: {"messages": c.messages, "raw": c.raw, "bytes": c.bytes, "raw_reason": c.raw_reason}
                    for k, c in self.keys.items()}
            messages, raw = self.messages, self.raw
        end = self.stopped_ns or time.time_ns()
        return {
            "active": self.active,
            "path": str(self.files[-1]) if self.files else str(self.config.path),
            "files": [str(p) for p in self.files],
            "messages": messages,
            "raw": raw,
            "overflow": self.overflow,
            "bytes_written": self.bytes_written(),
            "duration_s": round((end - self.started_ns) / 1e9, 3) if self.started_ns else 0.0,
            "error": self.error,
            "keys": keys,
        }
