"""Writing and reading the MCAP files of the recorder, with the `mcap` package.

Writing: chunked, zstd-compressed. The writer only writes whole records to its stream (a chunk, its
message indexes, a metadata record), and the stream hands every write to the operating system at once, so
a recorder that is killed leaves every completed chunk on disk. A chunk is closed when it reaches
``chunk_size`` bytes or when it has been open ``chunk_interval_s`` seconds, whichever comes first, which
bounds what a kill can lose in bytes and in time. A channel is registered the first time its topic is seen,
and a topic cannot change type. ``finish()`` writes the summary and footer and is safe to call twice.

Reading: one sequential pass that tolerates a file cut short (a killed recorder): it yields the messages of
every complete chunk and then says where and why it stopped, and whether the file was finished (footer and
closing magic present).
"""

from __future__ import annotations

import os
import struct
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import BinaryIO

import zstandard
from mcap.exceptions import McapError
from mcap.records import Channel, Chunk, Footer, Header, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import LIBRARY_IDENTIFIER, CompressionType, Writer

MAGIC = b"\x89MCAP0\r\n"
DEFAULT_CHUNK_SIZE = 1024 * 1024
DEFAULT_CHUNK_INTERVAL_S = 1.0
_READ_ERRORS = (McapError, EOFError, ValueError, struct.error, zstandard.ZstdError)
"""What the mcap reader raises on a file cut short or damaged (CRC mismatches are ValueErrors)."""


@dataclass(frozen=True)
class SchemaSpec:
    """An MCAP schema: its name (e.g. foxglove.RawImage), encoding (e.g. jsonschema) and data."""

    name: str
    encoding: str
    data: bytes


class _OsFlushedFile:
    """A binary file whose every write is handed to the operating system at once; counts its writes."""

    def __init__(self, path: Path) -> None:
        self._file: BinaryIO = open(path, "wb")  # noqa: SIM115 - closed by close()
        self.writes = 0
        self.size = 0

    def write(self, data: bytes) -> int:
        written = self._file.write(data)
        self._file.flush()
        self.writes += 1
        self.size += written
        return written

    def tell(self) -> int:
        return self.size

    def flush(self) -> None:
        self._file.flush()

    def close(self) -> None:
        if not self._file.closed:
            self._file.flush()
            os.fsync(self._file.fileno())
            self._file.close()


class McapFileWriter:
    """One MCAP file being written: channels by topic, messages, metadata; ``finish()`` closes it."""

    def __init__(
        self,
        path: Path,
        *,
        library: str,
        profile: str = "",
        chunk_size: int = DEFAULT_CHUNK_SIZE,
        chunk_interval_s: float = DEFAULT_CHUNK_INTERVAL_S,
    ) -> None:
        if chunk_size < 1024:
            raise ValueError(f"chunk_size={chunk_size!r} is out of range: >= 1024 bytes is allowed")
        if not chunk_interval_s > 0:
            raise ValueError(f"chunk_interval_s={chunk_interval_s!r} is out of range: > 0 is allowed")
        self.path = Path(path)
        self._stream = _OsFlushedFile(self.path)
        self._writer = Writer(self._stream, chunk_size=chunk_size, compression=CompressionType.ZSTD)
        self._writer.start(profile=profile, library=f"{library}; {LIBRARY_IDENTIFIER}")
        self._schemas: dict[SchemaSpec, int] = {}
        self._channels: dict[str, tuple[int, str, str]] = {}
        self._interval_s = chunk_interval_s
        self._chunk_opened = time.monotonic()
        self._writes_seen = self._stream.writes
        self._pending = 0
        self.counts: dict[str, int] = {}
        """Messages written per topic."""
        self.finished = False

    def channel(
        self, topic: str, schema: SchemaSpec | None, message_encoding: str, metadata: dict[str, str] | None = None
    ) -> int:
        """The channel id of ``topic``, registered on first use; ValueError if the topic changes type."""
        known = self._channels.get(topic)
        schema_name = schema.name if schema else ""
        if known is not None:
            channel_id, known_schema, known_encoding = known
            if (known_schema, known_encoding) != (schema_name, message_encoding):
                raise ValueError(
                    f"topic {topic!r} is {known_schema or 'schemaless'}/{known_encoding}, "
                    f"not {schema_name or 'schemaless'}/{message_encoding}"
                )
            return channel_id
        schema_id = 0
        if schema is not None:
            schema_id = self._schemas.get(schema) or self._writer.register_schema(
                schema.name, schema.encoding, schema.data
            )
            self._schemas[schema] = schema_id
        channel_id = self._writer.register_channel(topic, message_encoding, schema_id, metadata or {})
        self._channels[topic] = (channel_id, schema_name, message_encoding)
        self.counts[topic] = 0
        return channel_id

    def write(
        self, topic: str, log_time_ns: int, data: bytes, *, sequence: int = 0, publish_time_ns: int | None = None
    ) -> None:
        """Add a message to a registered topic; times in nanoseconds since the epoch."""
        channel_id = self._channels[topic][0]
        self._writer.add_message(
            channel_id,
            log_time_ns,
            data,
            log_time_ns if publish_time_ns is None else publish_time_ns,
            # MCAP sequence numbers are 32-bit; a longer-running sender wraps around.
            sequence=sequence & 0xFFFFFFFF,
        )
        self.counts[topic] += 1
        self._pending += 1
        self.tick()

    def metadata(self, name: str, values: dict[str, str]) -> None:
        """A metadata record (written to disk at once, outside the chunks)."""
        self._writer.add_metadata(name, {str(k): str(v) for k, v in values.items()})

    def tick(self) -> None:
        """Close the open chunk if it has been open ``chunk_interval_s``; call it when idle, too."""
        if self._stream.writes != self._writes_seen:
            # The writer closed a chunk on its own (size reached): the interval starts again.
            self._writes_seen = self._stream.writes
            self._chunk_opened = time.monotonic()
            self._pending = 0
        if self._pending and time.monotonic() - self._chunk_opened >= self._interval_s:
            self._writer.flush()
            self._writes_seen = self._stream.writes
            self._chunk_opened = time.monotonic()
            self._pending = 0

    @property
    def bytes_written(self) -> int:
        return self._stream.size

    def finish(self) -> None:
        """Write the last chunk, the summary and the footer, and close the file; a second call does nothing."""
        if self.finished:
            return
        self.finished = True
        try:
            self._writer.finish()
        finally:
            self._stream.close()


# --- reading -------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class RecordedMessage:
    topic: str
    schema_name: str
    message_encoding: str
    log_time_ns: int
    publish_time_ns: int
    sequence: int
    data: bytes


@dataclass
class ReadStatus:
    """How a pass over a file ended."""

    finished: bool = False
    """The footer and the closing magic were read: the writer finished the file."""
    stopped_at: int | None = None
    """Byte offset where reading stopped early, if it did."""
    reason: str = ""
    """Why reading stopped early (a cut-short or damaged record)."""


@dataclass
class McapHeader:
    profile: str
    library: str
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    """Metadata records before the first chunk, by name."""


def _open(path: Path) -> BinaryIO:
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such file")
    if not path.is_file():
        raise ValueError(f"{path} is not a file")
    stream = open(path, "rb")  # noqa: SIM115 - the caller closes it
    if stream.read(len(MAGIC)) != MAGIC:
        stream.close()
        raise ValueError(f"{path} is not an MCAP file (it does not start with the MCAP magic bytes)")
    stream.seek(0)
    return stream


def read_header(path: Path) -> McapHeader:
    """The header and the metadata written before the first chunk; ValueError if it is not an MCAP file."""
    status = ReadStatus()
    with _open(path) as stream:
        records = _records(stream, status, emit_chunks=True)
        header = next(records, None)
        if not isinstance(header, Header):
            raise ValueError(f"{path} is not a readable MCAP file: {status.reason or 'it has no header record'}")
        found = McapHeader(profile=header.profile, library=header.library)
        for record in records:
            if isinstance(record, Chunk):
                break
            if isinstance(record, Metadata):
                found.metadata[record.name] = dict(record.metadata)
    return found


def read_metadata(path: Path, status: ReadStatus | None = None) -> dict[str, dict[str, str]]:
    """Every metadata record by name (a later one replaces an earlier one), without opening the chunks."""
    found: dict[str, dict[str, str]] = {}
    with _open(path) as stream:
        for record in _records(stream, status or ReadStatus(), emit_chunks=True):
            if isinstance(record, Metadata):
                found[record.name] = dict(record.metadata)
    return found


def read_messages(path: Path, status: ReadStatus) -> Iterator[RecordedMessage | tuple[str, dict[str, str]]]:
    """Messages in file order, and ``(name, values)`` for each metadata record where it lies in the file.

    Stops quietly at a record that is cut short or damaged; ``status`` then says where and why, and
    otherwise that the file was finished.
    """
    with _open(path) as stream:
        schemas: dict[int, str] = {}
        channels: dict[int, tuple[str, str, str]] = {}
        for record in _records(stream, status, emit_chunks=False):
            if isinstance(record, Schema):
                schemas[record.id] = record.name
            elif isinstance(record, Channel):
                channels[record.id] = (record.topic, schemas.get(record.schema_id, ""), record.message_encoding)
            elif isinstance(record, Message) and record.channel_id in channels:
                topic, schema_name, encoding = channels[record.channel_id]
                yield RecordedMessage(
                    topic, schema_name, encoding, record.log_time, record.publish_time, record.sequence, record.data
                )
            elif isinstance(record, Metadata):
                yield record.name, dict(record.metadata)


def _records(stream: BinaryIO, status: ReadStatus, *, emit_chunks: bool) -> Iterator:
    records = StreamReader(stream, emit_chunks=emit_chunks, validate_crcs=True).records
    while True:
        offset = stream.tell()
        try:
            record = next(records)
        except StopIteration:
            return
        except _READ_ERRORS as exc:
            status.stopped_at = offset
            status.reason = f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__
            return
        if isinstance(record, Footer):
            # The reader checks the closing magic before it ends; a missing one raises above.
            try:
                next(records)
            except StopIteration:
                status.finished = True
            except _READ_ERRORS as exc:
                status.stopped_at = stream.tell()
                status.reason = f"no closing magic after the footer: {exc}"
            return
        yield record
