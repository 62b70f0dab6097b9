"""Writing and reading the MCAP files of the recorder, with the `mcap` package's records and reader.

Writing: chunked, zstd-compressed (level ``DEFAULT_COMPRESSION_LEVEL``, each chunk's zstd frame with its checksum).
The writer builds its chunks itself, since the package's writer spends more time per message than the recorder
does. It only writes whole records to its stream (a chunk with its message indexes, a metadata record), and the
stream hands every write to the operating system at once, so a recorder that is killed leaves every completed
chunk on disk. A chunk is closed once it holds ``chunk_size`` bytes or has been open ``chunk_interval_s``
seconds, whichever comes first, which bounds what a kill can lose in bytes and in time: before the next message of
another log time, or at the next ``tick``, so that the messages of one time are never split between two chunks.
A channel is registered the first time its topic is seen, and a topic cannot change type. ``finish()`` writes the
summary and footer and is safe to call twice.

Reading: one sequential pass that tolerates a file cut short (a killed recorder): it yields the messages of
every complete chunk and then says where and why it stopped, and whether the file was finished (footer and
closing magic present).
"""

from __future__ import annotations

import os
import struct
import time
import zlib
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import BinaryIO

import zstandard
from mcap.data_stream import RecordBuilder
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.records import (
    Channel,
    Chunk,
    ChunkIndex,
    DataEnd,
    Footer,
    Header,
    McapRecord,
    Message,
    MessageIndex,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
    SummaryOffset,
)
from mcap.stream_reader import StreamReader
from mcap.writer import LIBRARY_IDENTIFIER

MAGIC = b"\x89MCAP0\r\n"
DEFAULT_CHUNK_SIZE = 1024 * 1024
DEFAULT_CHUNK_INTERVAL_S = 1.0
DEFAULT_COMPRESSION_LEVEL = 1
"""zstd level of the chunks: on camera frames level 1 is faster than the library's default (3) and compresses
about as well (see docs/performance.md)."""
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
        self._file: BinaryIO = open(path, "wb", buffering=0)  # noqa: SIM115 - closed by close()
        self.writes = 0
        self.size = 0

    def write(self, data: bytes | bytearray | memoryview) -> int:
        view = memoryview(data)
        while view:  # an unbuffered file may take part of a large write
            view = view[self._file.write(view) :]
        self.writes += 1
        self.size += len(data)
        return len(data)

    def close(self) -> None:
        if not self._file.closed:
            os.fsync(self._file.fileno())
            self._file.close()


_MESSAGE = struct.Struct("<BQHIQQ")
"""A Message record's opcode, length and fixed fields: channel id, sequence, log time, publish time."""
_MESSAGE_FIXED = _MESSAGE.size - 9
"""Bytes of a Message record's fields before its data."""


class McapFileWriter:
    """One MCAP file being written: channels by topic, messages, metadata; ``finish()`` closes it.

    The open chunk is a bytearray of records, each message appended as one packed header and its data, with its
    (log time, offset) in the chunk's message index: the per-message work is a few appends. Closing a chunk
    compresses it (zstd at ``compression_level``, one compressor kept for the whole file, each frame with its
    checksum in place of the chunk's CRC-32) and writes the chunk and its message indexes in one write. Every other
    record (header, metadata, summary, footer) is built by the ``mcap`` package's record classes.
    """

    def __init__(
        self,
        path: Path,
        *,
        library: str,
        profile: str = "",
        chunk_size: int = DEFAULT_CHUNK_SIZE,
        chunk_interval_s: float = DEFAULT_CHUNK_INTERVAL_S,
        compression_level: int = DEFAULT_COMPRESSION_LEVEL,
    ) -> None:
        if chunk_size < 1024:
            raise ValueError(f"chunk_size={chunk_size!r} is out of range: >= 1024 bytes is allowed")
        if not chunk_interval_s > 0:
            raise ValueError(f"chunk_interval_s={chunk_interval_s!r} is out of range: > 0 is allowed")
        if isinstance(compression_level, bool) or not -7 <= compression_level <= 22:
            raise ValueError(f"compression_level={compression_level!r} is out of range: -7 to 22 is allowed")
        self.path = Path(path)
        self._stream = _OsFlushedFile(self.path)
        # The zstd frame's own checksum (xxHash64, checked by every zstd decoder) stands for the chunk's CRC-32,
        # which costs as much as compressing the chunk: a damaged chunk still fails to read.
        self._compressor = zstandard.ZstdCompressor(level=compression_level, write_checksum=True)
        self._chunk_size = chunk_size
        self._schemas: dict[SchemaSpec, Schema] = {}
        self._channels: dict[str, tuple[int, str, str]] = {}
        self._channel_records: dict[int, Channel] = {}
        self._chunk = bytearray()
        self._chunk_index: dict[int, list[tuple[int, int]]] = {}
        self._chunk_start_ns = self._chunk_end_ns = 0
        self._last_ns: int | None = None
        self._chunk_messages = 0
        self._chunk_indexes: list[ChunkIndex] = []
        self._metadata_indexes: list[MetadataIndex] = []
        self._message_counts: dict[int, int] = {}
        self._start_ns = self._end_ns = 0
        self._messages = 0
        self._interval_s = chunk_interval_s
        self._chunk_opened = time.monotonic()
        self.counts: dict[str, int] = {}
        """Messages written per topic."""
        self.finished = False
        self._write_records(Header(profile=profile, library=f"{library}; {LIBRARY_IDENTIFIER}"), prefix=MAGIC)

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
            record = self._schemas.get(schema)
            if record is None:
                record = Schema(id=len(self._schemas) + 1, name=schema.name, encoding=schema.encoding, data=schema.data)
                self._schemas[schema] = record
                self._chunk += _record_bytes(record)
            schema_id = record.id
        channel_id = len(self._channels) + 1
        channel = Channel(
            id=channel_id, topic=topic, message_encoding=message_encoding, schema_id=schema_id, metadata=metadata or {}
        )
        # Schemas and channels go into the open chunk, before the first message that uses them, and into the summary.
        self._chunk += _record_bytes(channel)
        self._channel_records[channel_id] = channel
        self._channels[topic] = (channel_id, schema_name, message_encoding)
        self._message_counts[channel_id] = 0
        self.counts[topic] = 0
        return channel_id

    def write(
        self, topic: str, log_time_ns: int, data: bytes, *, sequence: int = 0, publish_time_ns: int | None = None
    ) -> None:
        """Add a message to a registered topic; times in nanoseconds since the epoch."""
        channel_id = self._channels[topic][0]
        if self._chunk_messages and log_time_ns != self._last_ns and self._full():
            # Closed before a message of another time, so that the messages of one time (a sample and what the
            # recorder derives from it) are never split between two chunks.
            self._close_chunk()
        self._last_ns = log_time_ns
        chunk = self._chunk
        if self._chunk_messages:
            if log_time_ns < self._chunk_start_ns:
                self._chunk_start_ns = log_time_ns
            if log_time_ns > self._chunk_end_ns:
                self._chunk_end_ns = log_time_ns
        else:
            self._chunk_start_ns = self._chunk_end_ns = log_time_ns
            self._chunk_opened = time.monotonic()
        self._chunk_messages += 1
        index = self._chunk_index.get(channel_id)
        if index is None:
            index = self._chunk_index[channel_id] = []
        index.append((log_time_ns, len(chunk)))
        chunk += _MESSAGE.pack(
            0x05,
            _MESSAGE_FIXED + len(data),
            channel_id,
            # MCAP sequence numbers are 32-bit; a longer-running sender wraps around.
            sequence & 0xFFFFFFFF,
            log_time_ns,
            log_time_ns if publish_time_ns is None else publish_time_ns,
        )
        chunk += data
        self._message_counts[channel_id] += 1
        self.counts[topic] += 1

    def _full(self) -> bool:
        return len(self._chunk) >= self._chunk_size or time.monotonic() - self._chunk_opened >= self._interval_s

    def metadata(self, name: str, values: dict[str, str]) -> None:
        """A metadata record (written to disk at once, outside the chunks)."""
        record = Metadata(name=name, metadata={str(k): str(v) for k, v in values.items()})
        offset = self._stream.size
        data = _record_bytes(record)
        self._stream.write(data)
        self._metadata_indexes.append(MetadataIndex(offset=offset, length=len(data), name=name))

    def tick(self) -> None:
        """Close the open chunk if it has reached ``chunk_size`` or been open ``chunk_interval_s``; call it between
        samples and when idle."""
        if self._chunk_messages and self._full():
            self._close_chunk()

    @property
    def bytes_written(self) -> int:
        return self._stream.size

    def _close_chunk(self) -> None:
        """Compress the open chunk and write it with its message indexes; a chunk without messages is kept open."""
        if not self._chunk_messages:
            return
        records = self._chunk
        compressed = self._compressor.compress(records)
        chunk = Chunk(
            compression="zstd",
            data=compressed,
            message_start_time=self._chunk_start_ns,
            message_end_time=self._chunk_end_ns,
            uncompressed_crc=0,  # 0: none (MCAP); the zstd frame carries a checksum
            uncompressed_size=len(records),
        )
        chunk_bytes = _record_bytes(chunk)
        start = self._stream.size
        offsets: dict[int, int] = {}
        indexes = []
        at = start + len(chunk_bytes)
        for channel_id, entries in self._chunk_index.items():
            offsets[channel_id] = at
            index = _record_bytes(MessageIndex(channel_id=channel_id, records=entries))
            indexes.append(index)
            at += len(index)
        self._stream.write(b"".join((chunk_bytes, *indexes)))
        self._chunk_indexes.append(
            ChunkIndex(
                message_start_time=self._chunk_start_ns,
                message_end_time=self._chunk_end_ns,
                chunk_start_offset=start,
                chunk_length=len(chunk_bytes),
                message_index_offsets=offsets,
                message_index_length=at - start - len(chunk_bytes),
                compression="zstd",
                compressed_size=len(compressed),
                uncompressed_size=len(records),
            )
        )
        if self._messages:
            self._start_ns = min(self._start_ns, self._chunk_start_ns)
            self._end_ns = max(self._end_ns, self._chunk_end_ns)
        else:
            self._start_ns, self._end_ns = self._chunk_start_ns, self._chunk_end_ns
        self._messages += self._chunk_messages
        self._chunk = bytearray()
        self._chunk_index = {}
        self._chunk_messages = 0

    def _write_records(self, *records: McapRecord, prefix: bytes = b"") -> None:
        self._stream.write(b"".join((prefix, *(_record_bytes(record) for record in records))))

    def finish(self) -> None:
        """Write the last chunk, the summary and the footer, and close the file; a second call does nothing."""
        if self.finished:
            return
        self.finished = True
        try:
            self._close_chunk()
            self._write_records(DataEnd(data_section_crc=0))
            self._stream.write(self._summary())
        finally:
            self._stream.close()

    def _summary(self) -> bytes:
        """The summary section (schemas, channels, statistics, chunk and metadata indexes, their offsets), the
        footer and the closing magic."""
        summary_start = self._stream.size
        groups = [
            (Opcode.SCHEMA, list(self._schemas.values())),
            (Opcode.CHANNEL, list(self._channel_records.values())),
            (
                Opcode.STATISTICS,
                [
                    Statistics(
                        message_count=self._messages,
                        schema_count=len(self._schemas),
                        channel_count=len(self._channel_records),
                        attachment_count=0,
                        metadata_count=len(self._metadata_indexes),
                        chunk_count=len(self._chunk_indexes),
                        message_start_time=self._start_ns,
                        message_end_time=self._end_ns,
                        channel_message_counts=dict(self._message_counts),
                    )
                ],
            ),
            (Opcode.CHUNK_INDEX, self._chunk_indexes),
            (Opcode.ATTACHMENT_INDEX, []),
            (Opcode.METADATA_INDEX, self._metadata_indexes),
        ]
        parts: list[bytes] = []
        offsets = []
        at = summary_start
        for opcode, records in groups:
            group = b"".join(_record_bytes(record) for record in records)
            offsets.append(SummaryOffset(group_opcode=opcode, group_start=at, group_length=len(group)))
            parts.append(group)
            at += len(group)
        summary_offset_start = at
        parts += [_record_bytes(offset) for offset in offsets]
        summary = b"".join(parts)
        footer_head = struct.pack("<BQQQ", Opcode.FOOTER, 20, summary_start, summary_offset_start)
        summary_crc = zlib.crc32(footer_head, zlib.crc32(summary))
        footer = _record_bytes(
            Footer(summary_start=summary_start, summary_offset_start=summary_offset_start, summary_crc=summary_crc)
        )
        return b"".join((summary, footer, MAGIC))


def _record_bytes(record: McapRecord) -> bytes:
    builder = RecordBuilder()
    record.write(builder)
    return builder.end()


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
