"""The run's append-only log: MCAP (read by Foxglove and ROS 2 tools) with one JSON channel per topic.

Crash safety: messages go into compressed chunks that are closed and written to disk on every
`flush()` (the runner flushes each control cycle or at a fixed wall-clock interval, and fsyncs
at a slower rate). A process killed with SIGKILL therefore leaves a file whose every flushed chunk
reads back; `read_run_log` reads such a truncated file up to its last complete record.

The log writes through `RunLog.storage` (a `LogStorage`, the file as the MCAP writer sees it), so
that a storage which refuses writes can be simulated without reaching into the writer:
`storage.fail_with(errno.ENOSPC)` makes the disk full from then on.
"""
from __future__ import annotations

import dataclasses
import enum
import json
import os
import struct
import threading
import time
from pathlib import Path
from typing import Any, Iterator, NamedTuple

import numpy as np
from mcap.exceptions import McapError
import zstandard
from mcap.reader import StreamReader
from mcap.records import Channel, Chunk, Message
from mcap.stream_reader import CRCValidationError, breakup_chunk
from mcap.writer import CompressionType, Writer

from needle.errors import DataError, UserError

PROFILE = "needle-run"
LOG_NAME = "log.mcap"


class LogStorageError(UserError):
    """The log cannot be written (disk full, read-only, removed): the run must stop safely."""


class LogStorage:
    """The run log's open file, as the MCAP writer and the log use it (write, flush, tell, fileno,
    close). Once `fail_with` is called, every write and flush raises as the OS does when the disk
    is full or read-only; what was written before stays in the file, and closing still closes it."""

    def __init__(self, file):
        self._file = file
        self._refusal: tuple[int, str] | None = None

    def fail_with(self, code: int, message: str | None = None) -> None:
        """From now on refuse writes and flushes with OSError(`code`, `message`) (default: the OS's text)."""
        self._refusal = (code, message if message is not None else os.strerror(code))

    def _refuse(self) -> None:
        if self._refusal is not None:
            raise OSError(*self._refusal)

    def write(self, data) -> int:
        self._refuse()
        return self._file.write(data)

    def flush(self) -> None:
        self._refuse()
        self._file.flush()

    def tell(self) -> int:
        return self._file.tell()

    def fileno(self) -> int:
        return self._file.fileno()

    def close(self) -> None:
        self._file.close()


class LogRecord(NamedTuple):
    topic: str
    t: float
    payload: dict


def to_plain(value: Any) -> Any:
    """Dataclasses, enums, numpy values -> JSON-ready Python values (NaN/inf -> None)."""
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: to_plain(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, enum.Enum):
        return value.value if not isinstance(value, enum.Flag) or value.name is None else value.name
    if isinstance(value, dict):
        return {str(k): to_plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [to_plain(v) for v in value]
    if isinstance(value, np.ndarray):
        return to_plain(value.tolist())
    if isinstance(value, (np.floating, float)):
        value = float(value)
        return value if np.isfinite(value) else None
    if isinstance(value, np.integer):
        return int(value)
    if isinstance(value, np.bool_):
        return bool(value)
    return value


class RunLog:
    """Append-only writer. `write(topic, t, payload)` then `flush()` at the cadence of the caller."""

    def __init__(self, path: str | Path, metadata: dict | None = None, fsync_interval_s: float = 1.0):
        self.path = Path(path)
        if self.path.exists():
            raise UserError(f"{self.path}: a log already exists there (runs never overwrite each other)")
        try:
            self.storage = LogStorage(open(self.path, "xb"))
        except OSError as exc:
            raise LogStorageError(f"{self.path}: cannot create the run log ({exc.strerror})") from None
        self._writer = Writer(self.storage, compression=CompressionType.ZSTD, chunk_size=256 * 1024)
        self._channels: dict[str, int] = {}
        self._schema_id = 0
        self._sequence = 0
        self._fsync_interval = fsync_interval_s
        self._last_fsync = time.monotonic()
        self._syncing = threading.Event()
        self._sync_thread: threading.Thread | None = None
        self._closed = False
        self._guard(lambda: self._start(metadata or {}))

    def _start(self, metadata: dict) -> None:
        self._writer.start(profile=PROFILE, library="needle")
        self._schema_id = self._writer.register_schema(
            name="needle.Record", encoding="jsonschema",
            data=json.dumps({"type": "object"}).encode())
        if metadata:
            self._writer.add_metadata("run", {k: json.dumps(to_plain(v)) for k, v in metadata.items()})
        self.flush()

    def _guard(self, action):
        try:
            return action()
        except OSError as exc:
            raise LogStorageError(f"{self.path}: writing the run log failed ({exc.strerror or exc})") from None

    def _channel(self, topic: str) -> int:
        channel = self._channels.get(topic)
        if channel is None:
            channel = self._writer.register_channel(topic=topic, message_encoding="json", schema_id=self._schema_id)
            self._channels[topic] = channel
        return channel

    def write(self, topic: str, t: float, payload: Any) -> None:
        if self._closed:
            raise LogStorageError(f"{self.path}: log already closed")
        data = json.dumps(to_plain(payload), allow_nan=False, separators=(",", ":")).encode()
        stamp = max(0, int(round(t * 1e9)))
        self._sequence += 1
        self._guard(lambda: self._writer.add_message(self._channel(topic), log_time=stamp, data=data,
                                                     publish_time=stamp, sequence=self._sequence))

    def flush(self) -> None:
        """Close the current chunk and push it to the OS; fsync at most every `fsync_interval_s`."""
        def act():
            self._writer.flush()
            now = time.monotonic()
            if now - self._last_fsync >= self._fsync_interval and not self._syncing.is_set():
                # fsync can block for a long while: it runs beside the control loop, one at a time (a killed
                # process loses nothing the OS already has; fsync only guards against power loss)
                self._last_fsync = now
                self._syncing.set()
                self._sync_thread = threading.Thread(target=self._fsync, name="runlog-fsync", daemon=True)
                self._sync_thread.start()
        self._guard(act)

    def _fsync(self) -> None:
        try:
            os.fsync(self.storage.fileno())
        except (OSError, ValueError):   # closed meanwhile, or the disk failed: the next write reports it
            pass
        finally:
            self._syncing.clear()

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        if self._sync_thread is not None:
            self._sync_thread.join()
        try:
            try:
                self._writer.finish()
                self.storage.flush()
                os.fsync(self.storage.fileno())
            finally:
                self.storage.close()    # flushes what is buffered: on a full disk this raises too
        except OSError as exc:
            raise LogStorageError(f"{self.path}: finishing the run log failed ({exc.strerror or exc})") from None

    def __enter__(self) -> "RunLog":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


MAX_CHUNK_BYTES = 32 * 2**20   # decompressed size of one chunk; the writer closes chunks at 256 KiB


class LogDamagedError(DataError):
    """The log is damaged before its end (a checksum or a record does not hold): what follows the
    damage cannot be trusted, so the log is not read past it."""


def read_run_log(path: str | Path) -> Iterator[LogRecord]:
    """Every readable message, in file order. A file cut short by a crash ends at its last complete
    record (what was flushed is kept); a file that is not MCAP at all is a DataError, and one damaged
    before its end (a chunk whose checksum fails, a record that does not parse while more bytes
    follow, a chunk larger than MAX_CHUNK_BYTES once decompressed) is a LogDamagedError naming the
    byte offset and how many messages were read before it."""
    path = Path(path)
    if not path.exists():
        raise DataError(f"{path}: no run log there")
    if not path.is_file():
        raise DataError(f"{path}: the run log is not a regular file")
    size = path.stat().st_size
    topics: dict[int, str] = {}
    messages = 0
    with open(path, "rb") as handle:
        try:
            reader = StreamReader(handle, skip_magic=False, emit_chunks=True, validate_crcs=True,
                                  record_size_limit=size)
            for top in reader.records:
                for record in _chunk_records(top) if isinstance(top, Chunk) else (top,):
                    if isinstance(record, Channel):
                        topics[record.id] = record.topic
                    elif isinstance(record, Message):
                        payload = json.loads(record.data)
                        messages += 1
                        yield LogRecord(topics.get(record.channel_id, "?"), record.log_time * 1e-9, payload)
        except (McapError, EOFError, ValueError, struct.error, UnicodeDecodeError, zstandard.ZstdError,
                MemoryError, OverflowError) as exc:
            at = handle.tell()
            if not topics:
                raise DataError(f"{path}: not a readable MCAP run log ({exc})") from None
            if at >= size and not isinstance(exc, (CRCValidationError, _ChunkTooLarge)):
                return  # truncated tail (crash before the last flush): the rest is intact
            raise LogDamagedError(f"{path}: damaged near byte {at} of {size} ({exc}); {messages} messages "
                                  "read before it") from None


class _ChunkTooLarge(McapError):
    pass


def _chunk_records(chunk: Chunk) -> list:
    """The records of one chunk, decompressed with a bound (a zstd frame may claim any size: a few
    kilobytes can expand to gigabytes) and checked against the chunk's CRC."""
    if chunk.uncompressed_size > MAX_CHUNK_BYTES:
        raise _ChunkTooLarge(f"a chunk claims {chunk.uncompressed_size} bytes decompressed, above the "
                             f"{MAX_CHUNK_BYTES}-byte limit")
    if chunk.compression == "zstd":
        stream = zstandard.ZstdDecompressor().stream_reader(chunk.data)
        parts, total = [], 0
        while total <= chunk.uncompressed_size:
            part = stream.read(chunk.uncompressed_size + 1 - total)
            if not part:
                break
            parts.append(part)
            total += len(part)
        data = b"".join(parts)
        if len(data) != chunk.uncompressed_size:
            raise _ChunkTooLarge(f"a chunk decompresses to {'more' if len(data) > chunk.uncompressed_size else 'fewer'}"
                                 f" bytes than the {chunk.uncompressed_size} it declares")
    elif chunk.compression == "":
        data = chunk.data
    else:
        raise McapError(f"chunk compression {chunk.compression!r}: this log writer only writes zstd")
    return breakup_chunk(dataclasses.replace(chunk, compression="", data=data), validate_crc=True)
