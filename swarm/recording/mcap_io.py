"""Writing and reading the MCAP files of the recorder, with the `mcap` package's records and reader.

Writing: chunked, zstd-compressed (level ``DEFAULT_COMPRESSION_LEVEL``), with the CRCs of the MCAP specification:
each chunk's, the data section's and the summary's. The writer builds its chunks itself, since the package's
writer spends more time per message than the recorder does. It only writes whole records to its stream (a chunk
with its message indexes, a metadata record), and the stream hands every write to the operating system at once,
so a recorder that is killed leaves every completed chunk on disk. A chunk is closed once it holds ``chunk_size``
bytes or has been open ``chunk_interval_s`` seconds, whichever comes first, which bounds what a kill can lose in
bytes and in time: before the next message of another log time, or at the next ``tick``, so that the messages of
one time are never split between two chunks.
A channel is registered the first time its topic is seen, and a topic cannot change type. ``finish()`` writes the
summary and footer and is safe to call twice.

Reading: one sequential pass that tolerates a file cut short (a killed recorder, a copy that stopped): it yields
the messages of every complete chunk and then says where and why it stopped, and whether the file was finished
(footer and closing magic present). It checks the CRCs as it goes (each chunk's, the data section's, then the
summary's) and stops at the first chunk that does not match its CRC; for a file cut short it says which record
the file ends inside, at which byte (``ReadStatus.integrity``).
"""

from __future__ import annotations

import io
import os
import struct
import time
import zlib
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, BinaryIO

import zstandard
from mcap.data_stream import ReadDataStream, RecordBuilder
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
    """A binary file whose every write is handed to the operating system at once; counts its writes and keeps the
    CRC-32 of every byte written so far (from the leading magic on: the data section's CRC when the data end
    record is written)."""

    def __init__(self, path: Path, *, crc: bool = True) -> None:
        self._file: BinaryIO = open(path, "wb", buffering=0)  # noqa: SIM115 - closed by close()
        self.writes = 0
        self.size = 0
        self.crc = 0
        self._keep_crc = crc

    def write(self, data: bytes | bytearray | memoryview) -> int:
        view = memoryview(data)
        while view:  # an unbuffered file may take part of a large write
            view = view[self._file.write(view) :]
        self.writes += 1
        self.size += len(data)
        if self._keep_crc:
            self.crc = zlib.crc32(data, self.crc)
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
    takes the CRC-32 of its records, compresses them (zstd at ``compression_level``, one compressor kept for the
    whole file) and writes the chunk and its message indexes in one write. Every other record (header, metadata,
    summary, footer) is built by the ``mcap`` package's record classes. The CRCs are those of the MCAP
    specification: each chunk's (of its uncompressed records), the data section's (in the data end record: every
    byte from the leading magic to the data end record) and the summary's (in the footer: from the start of the
    summary through the footer's summary offset field), so that a reader that checks them finds any damage.
    ``crcs=False`` writes 0 (none) for the chunks' and the data section's, to measure what they cost.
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
        crcs: bool = True,
    ) -> None:
        if chunk_size < 1024:
            raise ValueError(f"chunk_size={chunk_size!r} is out of range: >= 1024 bytes is allowed")
        if not chunk_interval_s > 0:
            raise ValueError(f"chunk_interval_s={chunk_interval_s!r} is out of range: > 0 is allowed")
        if isinstance(compression_level, bool) or not -7 <= compression_level <= 22:
            raise ValueError(f"compression_level={compression_level!r} is out of range: -7 to 22 is allowed")
        self.path = Path(path)
        self._stream = _OsFlushedFile(self.path, crc=crcs)
        self._crcs = crcs
        # The chunk's CRC-32 covers its records; the zstd frame's own checksum would check the same bytes again.
        self._compressor = zstandard.ZstdCompressor(level=compression_level, write_checksum=False)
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
            uncompressed_crc=zlib.crc32(records) if self._crcs else 0,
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
            # The CRC of every byte written so far: the magic, the header and every record of the data section.
            self._write_records(DataEnd(data_section_crc=self._stream.crc if self._crcs else 0))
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


OK = "ok"
"""A CRC that matches what the reader computes."""
NO_CRC = "no CRC"
"""A CRC field of 0: the writer did not compute it (MCAP), nothing to check."""
MISMATCH = "mismatch"
"""A CRC that does not match the bytes: they were damaged after the writer wrote them."""
ABSENT = "absent"
"""Not in the file: cut short before it, or reading stopped before it."""
NOT_CHECKED = "not checked"
"""Present, but the pass did not read what it covers (a pass that does not open the chunks)."""
NO_SUMMARY = "no summary"
"""A footer that says the file has no summary section."""
INCONSISTENT = "inconsistent"
"""A summary whose CRC matches but whose chunk indexes do not point at the file's chunks."""


@dataclass(frozen=True)
class Fault:
    """A record whose bytes cannot be trusted: a chunk that does not decompress, or whose CRC does not match."""

    offset: int
    """Byte offset of the record."""
    record: str
    """What the record is: 'chunk 3' (the file's third chunk), 'a metadata record', ..."""
    problem: str
    chunk: int | None = None
    """The chunk's number in the file (1 for the first), for a chunk."""

    def text(self) -> str:
        return f"{self.record} at byte {self.offset}: {self.problem}"


@dataclass(frozen=True)
class Cut:
    """Where a file cut short ends."""

    size: int
    """The file's length: the byte where it ends."""
    inside: str
    """The record it ends inside ('chunk 5', 'the message indexes of chunk 4', 'the summary', ...), or '' where it
    ends between two records."""
    after: str = ""
    """The last whole record before the end ('chunk 4', 'the message indexes of chunk 4', 'the header', ...)."""
    record_start: int | None = None
    """Byte offset of the record it ends inside."""
    record_length: int | None = None
    """Bytes of that record, its opcode and length included, as its length field says."""
    chunks: int = 0
    """Whole chunks before the end."""

    def text(self) -> str:
        if not self.inside:
            return (
                f"the file ends at byte {self.size}, after {self.after or 'the magic'}, where the next record would "
                "start (no data end, summary or footer)"
            )
        if self.record_start is None or self.record_length is None:
            return f"the file ends at byte {self.size}, inside {self.inside}"
        return (
            f"the file ends at byte {self.size}, inside {self.inside} (from byte {self.record_start}, "
            f"{self.record_length} bytes long; {self.size - self.record_start} of them are in the file)"
        )

    def to_dict(self) -> dict[str, Any]:
        return {
            "at": self.size,
            "inside": self.inside,
            "after": self.after,
            "record_start": self.record_start,
            "record_length": self.record_length,
            "whole_chunks": self.chunks,
        }


@dataclass
class Integrity:
    """What a pass over a file found of its CRCs and its end (see ``read_messages``)."""

    opened: bool = False
    """The pass opened the chunks, so that their CRCs and the data section's were computed."""
    chunks: int = 0
    """Chunk records in the file, whole ones (a cut-short last chunk is not counted)."""
    chunks_ok: int = 0
    """Chunks whose CRC matches their records."""
    chunks_without_crc: int = 0
    """Chunks that decompress but have no CRC (0), as the writer of this software wrote them before it had CRCs."""
    faults: list[Fault] = field(default_factory=list)
    data_section: str = ABSENT
    """OK, NO_CRC, MISMATCH, NOT_CHECKED or ABSENT (no data end record was read)."""
    data_section_detail: str = ""
    summary: str = ABSENT
    """OK, NO_CRC, MISMATCH, INCONSISTENT, NO_SUMMARY or ABSENT (no footer was read)."""
    summary_detail: str = ""
    cut: Cut | None = None
    """Where the file ends, for a file cut short."""
    messages: int = 0
    """Messages read before the first fault or the cut: what the pass yielded."""

    @property
    def damaged(self) -> bool:
        """Bytes that do not match their CRC, or that do not read where the file says they are."""
        return bool(self.faults) or MISMATCH in (self.data_section, self.summary) or self.summary == INCONSISTENT

    @property
    def intact(self) -> bool:
        """Finished and undamaged."""
        return not self.damaged and self.cut is None and self.summary != ABSENT

    def text(self) -> str:
        """One line: 'crc: 42 chunks ok, data section ok, summary ok', or what failed."""
        if not self.opened:
            return "crc: not checked (the chunks were not opened)"
        parts = []
        bad = sum(1 for fault in self.faults if fault.chunk is not None)
        if not self.chunks:
            parts.append("no chunks")
        if self.chunks_ok:
            total = "" if self.chunks_ok == self.chunks else f" of {self.chunks}"
            parts.append(f"{self.chunks_ok}{total} chunks ok")
        if self.chunks_without_crc:
            parts.append(f"{self.chunks_without_crc} chunks without a CRC (they decompress)")
        if bad:
            parts.append(f"{bad} chunk{'s' if bad > 1 else ''} damaged")
        if self.cut is not None and self.data_section == ABSENT and not self.data_section_detail:
            return "crc: " + ", ".join(parts) + "; no data end or summary to check (the file is cut short before them)"
        parts.append(f"data section {_state_text(self.data_section, self.data_section_detail)}")
        if self.cut is not None and self.summary == ABSENT:
            parts.append("summary not in the file (cut short)")
        else:
            parts.append(f"summary {_state_text(self.summary, self.summary_detail)}")
        return "crc: " + ", ".join(parts)

    def to_dict(self) -> dict[str, Any]:
        return {
            "opened": self.opened,
            "chunks": self.chunks,
            "chunks_ok": self.chunks_ok,
            "chunks_without_crc": self.chunks_without_crc,
            "faults": [
                {"offset": f.offset, "record": f.record, "chunk": f.chunk, "problem": f.problem} for f in self.faults
            ],
            "data_section": self.data_section,
            "data_section_detail": self.data_section_detail,
            "summary": self.summary,
            "summary_detail": self.summary_detail,
            "cut": None if self.cut is None else self.cut.to_dict(),
            "damaged": self.damaged,
            "intact": self.intact,
        }


def _state_text(state: str, detail: str) -> str:
    if state == ABSENT and not detail:
        return "absent (not reached)"
    return f"{state} ({detail})" if detail else state


@dataclass
class ReadStatus:
    """How a pass over a file ended."""

    finished: bool = False
    """The footer and the closing magic were read: the writer finished the file."""
    stopped_at: int | None = None
    """Byte offset where reading stopped early, if it did: the damaged record, or the one the file ends inside."""
    reason: str = ""
    """Why reading stopped early (a cut-short or damaged record)."""
    integrity: Integrity = field(default_factory=Integrity)
    """The CRCs checked and where the file ends."""


@dataclass
class McapHeader:
    profile: str
    library: str
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    """Metadata records before the first chunk, by name."""


@dataclass(frozen=True)
class ChunkAt:
    """A chunk that a pass without ``open_chunks`` went past."""

    number: int
    offset: int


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
        records = _records(stream, status, open_chunks=False)
        header = next(records, None)
        if not isinstance(header, Header):
            raise ValueError(f"{path} is not a readable MCAP file: {status.reason or 'it has no header record'}")
        found = McapHeader(profile=header.profile, library=header.library)
        for record in records:
            if isinstance(record, ChunkAt):
                break
            if isinstance(record, Metadata):
                found.metadata[record.name] = dict(record.metadata)
    return found


def read_metadata(path: Path, status: ReadStatus | None = None) -> dict[str, dict[str, str]]:
    """Every metadata record by name (a later one replaces an earlier one), without opening the chunks."""
    found: dict[str, dict[str, str]] = {}
    with _open(path) as stream:
        for record in _records(stream, status or ReadStatus(), open_chunks=False):
            if isinstance(record, Metadata):
                found[record.name] = dict(record.metadata)
    return found


def read_messages(
    path: Path, status: ReadStatus, *, check_all: bool = False
) -> Iterator[RecordedMessage | tuple[str, dict[str, str]]]:
    """Messages in file order, and ``(name, values)`` for each metadata record where it lies in the file.

    Stops quietly at a record that is cut short or damaged (a chunk that does not decompress or whose CRC does not
    match); ``status`` then says where and why, and otherwise that the file was finished. ``status.integrity``
    says what the CRCs were found to be and, for a file cut short, where it ends. With ``check_all`` the pass goes
    on past a damaged chunk to check the CRCs of the rest of the file (yielding nothing more).
    """
    with _open(path) as stream:
        schemas: dict[int, str] = {}
        channels: dict[int, tuple[str, str, str]] = {}
        for record in _records(stream, status, open_chunks=True, check_all=check_all):
            if isinstance(record, Message):
                known = channels.get(record.channel_id)
                if known is not None:
                    topic, schema_name, encoding = known
                    yield RecordedMessage(
                        topic, schema_name, encoding, record.log_time, record.publish_time, record.sequence,
                        record.data,
                    )
            elif isinstance(record, Schema):
                schemas[record.id] = record.name
            elif isinstance(record, Channel):
                channels[record.id] = (record.topic, schemas.get(record.schema_id, ""), record.message_encoding)
            elif isinstance(record, Metadata):
                yield record.name, dict(record.metadata)


def check_file(path: Path) -> ReadStatus:
    """One pass over the whole file that checks every CRC (each chunk's, the data section's, the summary's) and
    finds where a file cut short ends; its ``integrity`` says what it found."""
    status = ReadStatus()
    for _ in read_messages(path, status, check_all=True):
        pass
    return status


def scan_file(path: Path) -> ReadStatus:
    """A pass that opens no chunk (it goes past them by their lengths): whether the file is finished, where a file
    cut short ends, and the summary's CRC; quick on any file, but it checks neither the chunks nor the data
    section."""
    status = ReadStatus()
    with _open(path) as stream:
        for _ in _records(stream, status, open_chunks=False):
            pass
    return status


_HEAD = struct.Struct("<BQ")
"""A record's opcode and length."""
_CHUNK_FIXED = struct.Struct("<QQQI")
"""A chunk's message start and end times, uncompressed size and CRC."""
_MESSAGE_FIELDS = struct.Struct("<HIQQ")
"""A message's channel id, sequence, log time and publish time."""
_FOOTER = struct.Struct("<QQI")
_FOOTER_SIZE = _HEAD.size + _FOOTER.size
_FOOTER_CRC_END = _HEAD.size + 16
"""Bytes of a footer record up to its summary CRC field: the summary's CRC runs through them."""
_PARSED = {
    Opcode.HEADER: Header,
    Opcode.SCHEMA: Schema,
    Opcode.CHANNEL: Channel,
    Opcode.METADATA: Metadata,
    Opcode.CHUNK_INDEX: ChunkIndex,
    Opcode.STATISTICS: Statistics,
}
"""Records read from their bytes by the ``mcap`` package's classes; messages and chunks are read here."""
_NAMES = {
    Opcode.HEADER: "the header",
    Opcode.METADATA: "a metadata record",
    Opcode.SCHEMA: "a schema record",
    Opcode.CHANNEL: "a channel record",
    Opcode.MESSAGE: "a message record",
    Opcode.ATTACHMENT: "an attachment",
    Opcode.DATA_END: "the data end record",
}


def _parse(opcode: int, body: bytes | memoryview) -> McapRecord | None:
    if opcode == Opcode.MESSAGE:
        if len(body) < _MESSAGE_FIELDS.size:
            raise ValueError(f"a message record of {len(body)} bytes")
        channel_id, sequence, log_time, publish_time = _MESSAGE_FIELDS.unpack_from(body)
        return Message(
            channel_id=channel_id,
            sequence=sequence,
            log_time=log_time,
            publish_time=publish_time,
            data=bytes(body[_MESSAGE_FIELDS.size :]),
        )
    kind = _PARSED.get(opcode)
    if kind is None:
        return None
    return kind.read(ReadDataStream(io.BytesIO(body)))


def _chunk_records(data: bytes) -> list[McapRecord]:
    """The schemas, channels and messages in a chunk's uncompressed records; ValueError if they do not frame."""
    out: list[McapRecord] = []
    view = memoryview(data)
    at, end = 0, len(data)
    while at < end:
        if at + _HEAD.size > end:
            raise ValueError(f"a record's opcode and length cut short at byte {at} of the records")
        opcode, length = _HEAD.unpack_from(data, at)
        start = at + _HEAD.size
        at = start + length
        if at > end:
            raise ValueError(f"a record at byte {start - _HEAD.size} of the records runs past their end")
        if opcode in (Opcode.MESSAGE, Opcode.SCHEMA, Opcode.CHANNEL):
            out.append(_parse(opcode, view[start:at]))
    return out


def _open_chunk(body: bytes, *, parse: bool) -> tuple[list[McapRecord], int, str]:
    """A chunk's records (if ``parse``), its CRC field and a problem ('' if none)."""
    try:
        _, _, size, crc = _CHUNK_FIXED.unpack_from(body)
        at = _CHUNK_FIXED.size
        (name_length,) = struct.unpack_from("<I", body, at)
        compression = bytes(body[at + 4 : at + 4 + name_length]).decode()
        at += 4 + name_length
        (records_length,) = struct.unpack_from("<Q", body, at)
        at += 8
        if at + records_length > len(body):
            return [], 0, "its records run past the chunk record's end"
        compressed = memoryview(body)[at : at + records_length]
    except (struct.error, UnicodeDecodeError):
        return [], 0, "its fields do not read"
    try:
        if compression == "zstd":
            data = zstandard.ZstdDecompressor().decompress(compressed, max_output_size=size)
        elif compression == "":
            data = bytes(compressed)
        elif compression == "lz4":
            import lz4.frame  # an optional dependency of the mcap package

            data = lz4.frame.decompress(compressed)
        else:
            return [], crc, f"unknown compression {compression!r}"
    except ImportError:
        return [], crc, f"{compression} is not installed to decompress it"
    except (zstandard.ZstdError, RuntimeError, ValueError) as exc:
        return [], crc, f"its {compression} data does not decompress ({exc})"
    if len(data) != size:
        return [], crc, f"it decompresses to {len(data)} bytes, not the {size} it says"
    if crc:
        computed = zlib.crc32(data)
        if computed != crc:
            return [], crc, f"CRC mismatch (recorded 0x{crc:08x}, computed 0x{computed:08x})"
    if not parse:
        return [], crc, ""
    try:
        return _chunk_records(data), crc, ""
    except (ValueError, struct.error, UnicodeDecodeError, EOFError, McapError) as exc:
        return [], crc, f"its records do not read ({exc})"


def _records(stream: BinaryIO, status: ReadStatus, *, open_chunks: bool, check_all: bool = False) -> Iterator:
    """The records of the data section in file order (the records inside each chunk with ``open_chunks``, else a
    ``ChunkAt`` per chunk), stopping at the first damaged or cut-short record (with ``check_all``: yielding nothing
    after it but checking on); then the summary and the footer are checked. ``status`` says how it ended."""
    found = status.integrity
    found.opened = open_chunks
    size = os.fstat(stream.fileno()).st_size
    stream.seek(0)
    crc = zlib.crc32(stream.read(len(MAGIC)))  # _open checked it
    offset = len(MAGIC)
    chunk_offsets: list[int] = []
    last = "the magic"
    yielding = True

    def damage(fault: Fault) -> bool:
        """Note a damaged record; False where the pass goes no further."""
        nonlocal yielding
        found.faults.append(fault)
        if yielding:
            yielding = False
            status.stopped_at, status.reason = fault.offset, fault.text()
        return check_all

    while True:
        head = stream.read(_HEAD.size)
        if len(head) < _HEAD.size:
            # With its opcode there, the record it ends in has a name.
            inside = f"{_name(head[0], len(chunk_offsets))} (its opcode and length)" if head else ""
            _cut(stream, status, Cut(offset + len(head), inside, last, offset if head else None, None,
                                     len(chunk_offsets)), yielding)
            return
        opcode, length = _HEAD.unpack(head)
        end = offset + _HEAD.size + length
        if end > size:
            size = os.fstat(stream.fileno()).st_size  # a file being written may have grown since
        if end > size:
            footer_at = _tail_footer(stream, size)
            if footer_at is not None and offset < footer_at:
                # The file has its footer: this is not where it was cut, but a length that is not what was written.
                damage(Fault(offset, _name(opcode, len(chunk_offsets)),
                             f"its length ({length} bytes) runs past the footer at byte {footer_at}"))
                found.data_section_detail = f"not reached: the records stop reading at byte {offset}"
                _finish(stream, status, footer_at, None, "", chunk_offsets)
                return
            _cut(stream, status, Cut(size, _name(opcode, len(chunk_offsets)), last, offset, _HEAD.size + length,
                                     len(chunk_offsets)), yielding)
            return
        if opcode == Opcode.DATA_END:
            recorded = struct.unpack_from("<I", stream.read(length).ljust(4, b"\0"))[0]
            if not open_chunks:
                found.data_section = NOT_CHECKED
            elif recorded == 0:
                found.data_section = NO_CRC
            elif recorded == crc:
                found.data_section = OK
            else:
                found.data_section = MISMATCH
                found.data_section_detail = f"recorded 0x{recorded:08x}, computed 0x{crc:08x}"
            _summary(stream, status, end, chunk_offsets, size)
            return
        if opcode == Opcode.FOOTER:
            # A footer without a data end record before it (the data end record is optional to readers).
            found.data_section_detail = "no data end record before the footer"
            stream.seek(end)
            if stream.read(len(MAGIC)) == MAGIC:
                _finish(stream, status, offset, None, "", chunk_offsets)
            else:
                _cut_in_summary(stream, status, offset, size, chunk_offsets, "a record")
            return
        skip = not open_chunks and opcode in (Opcode.CHUNK, Opcode.MESSAGE_INDEX)
        if skip:
            stream.seek(length, io.SEEK_CUR)
            body = b""
        else:
            body = stream.read(length)
            if open_chunks:
                crc = zlib.crc32(body, zlib.crc32(head, crc))
        if opcode == Opcode.CHUNK:
            chunk_offsets.append(offset)
            number = len(chunk_offsets)
            found.chunks += 1
            last = f"chunk {number}"
            if not open_chunks:
                if yielding:
                    yield ChunkAt(number, offset)
            else:
                records, recorded, problem = _open_chunk(body, parse=yielding)
                if problem:
                    if not damage(Fault(offset, f"chunk {number}", problem, number)):
                        return
                else:
                    if recorded:
                        found.chunks_ok += 1
                    else:
                        found.chunks_without_crc += 1
                    if yielding:
                        for record in records:
                            if isinstance(record, Message):
                                found.messages += 1
                            yield record
        elif opcode == Opcode.MESSAGE_INDEX:
            last = f"the message indexes of chunk {len(chunk_offsets)}" if chunk_offsets else "a message index"
        elif not skip:
            last = _name(opcode, len(chunk_offsets))
            try:
                record = _parse(opcode, body)
            except (ValueError, struct.error, UnicodeDecodeError, EOFError, McapError) as exc:
                if not damage(Fault(offset, last, f"it does not read ({type(exc).__name__})")):
                    return
                record = None
            if record is not None and yielding:
                if isinstance(record, Message):
                    found.messages += 1
                yield record
        offset = end


def _name(opcode: int, chunks: int) -> str:
    if opcode == Opcode.CHUNK:
        return f"chunk {chunks + 1}"
    if opcode == Opcode.MESSAGE_INDEX:
        return f"the message indexes of chunk {chunks}" if chunks else "a message index"
    return _NAMES.get(opcode, f"a record of opcode 0x{opcode:02x}")


def _cut(stream: BinaryIO, status: ReadStatus, cut: Cut, first: bool) -> None:
    """The file ends here: say so (where nothing stopped the pass before)."""
    status.integrity.cut = cut
    if first:
        status.stopped_at = cut.record_start if cut.record_start is not None else cut.size
        status.reason = cut.text()


def _tail_footer(stream: BinaryIO, size: int) -> int | None:
    """Offset of the footer record that ends the file (before the closing magic), or None."""
    if size < len(MAGIC) * 2 + _FOOTER_SIZE:
        return None
    at = size - len(MAGIC) - _FOOTER_SIZE
    here = stream.tell()
    stream.seek(at)
    tail = stream.read(_FOOTER_SIZE + len(MAGIC))
    stream.seek(here)
    opcode, length = _HEAD.unpack_from(tail)
    if opcode == Opcode.FOOTER and length == _FOOTER.size and tail[-len(MAGIC) :] == MAGIC:
        return at
    return None


def _summary(stream: BinaryIO, status: ReadStatus, start: int, chunk_offsets: list[int], size: int) -> None:
    """From the end of the data end record: the summary section, the footer and the closing magic."""
    footer_at = _tail_footer(stream, size)
    if footer_at is None or footer_at < start:
        _cut_in_summary(stream, status, start, size, chunk_offsets, "the data end record")
        return
    stream.seek(start)
    summary = stream.read(footer_at - start)
    indexes: list[ChunkIndex] = []
    problem = ""
    try:
        indexes = [record for record in _summary_records(summary) if isinstance(record, ChunkIndex)]
    except (ValueError, struct.error, UnicodeDecodeError, EOFError, McapError) as exc:
        problem = f"its records do not read ({exc})"
    _finish(stream, status, footer_at, indexes, problem, chunk_offsets)


def _summary_records(data: bytes) -> Iterator[McapRecord]:
    """The records of a summary section (those this module reads)."""
    at, end = 0, len(data)
    view = memoryview(data)
    while at < end:
        if at + _HEAD.size > end:
            raise ValueError("a record's opcode and length cut short")
        opcode, length = _HEAD.unpack_from(data, at)
        start = at + _HEAD.size
        at = start + length
        if at > end:
            raise ValueError(f"a record at byte {start - _HEAD.size} of the summary runs past the footer")
        if opcode in _PARSED:
            yield _parse(opcode, view[start:at])


def _finish(
    stream: BinaryIO,
    status: ReadStatus,
    footer_at: int,
    indexes: list[ChunkIndex] | None,
    problem: str,
    chunk_offsets: list[int],
) -> None:
    """The footer at ``footer_at``, followed by the closing magic: the summary's CRC and (given ``indexes``, the
    summary's chunk indexes) whether they point at the chunks."""
    found = status.integrity
    status.finished = True
    stream.seek(footer_at)
    summary_start, _, recorded = _FOOTER.unpack_from(stream.read(_FOOTER_SIZE), _HEAD.size)
    if summary_start == 0:
        found.summary = NO_SUMMARY
        return
    if summary_start > footer_at:
        found.summary = MISMATCH
        found.summary_detail = f"the footer's summary start ({summary_start}) lies past the footer"
        return
    if recorded:
        stream.seek(summary_start)
        computed = zlib.crc32(stream.read(footer_at - summary_start + _FOOTER_CRC_END))
        if computed != recorded:
            found.summary = MISMATCH
            found.summary_detail = f"recorded 0x{recorded:08x}, computed 0x{computed:08x}"
            return
    if problem:
        found.summary, found.summary_detail = INCONSISTENT, problem
        return
    if indexes is not None and sorted(index.chunk_start_offset for index in indexes) != chunk_offsets:
        found.summary = INCONSISTENT
        found.summary_detail = (
            f"its {len(indexes)} chunk indexes do not point at the {len(chunk_offsets)} chunks of the file"
        )
        return
    found.summary = OK if recorded else NO_CRC


def _cut_in_summary(
    stream: BinaryIO, status: ReadStatus, start: int, size: int, chunk_offsets: list[int], last: str
) -> None:
    """A file without a footer and closing magic at its end, from ``start`` (the end of its data section): where
    in the summary, the footer or the closing magic it ends."""
    chunks = len(chunk_offsets)
    offset = start
    stream.seek(start)
    while True:
        head = stream.read(_HEAD.size)
        if not head:
            cut = Cut(size, "", last, chunks=chunks)
            break
        if len(head) < _HEAD.size:
            cut = Cut(size, "the summary", last, offset, None, chunks)
            break
        opcode, length = _HEAD.unpack(head)
        end = offset + _HEAD.size + length
        if end > size:
            cut = Cut(size, "the footer" if opcode == Opcode.FOOTER else "the summary", last, offset,
                      _HEAD.size + length, chunks)
            break
        if opcode == Opcode.FOOTER:
            stream.seek(end)
            magic = stream.read(len(MAGIC))
            if magic == MAGIC:
                # A footer and its magic, with more bytes after them.
                _finish(stream, status, offset, None, "", chunk_offsets)
                status.integrity.faults.append(
                    Fault(end + len(MAGIC), "the end of the file", f"{size - end - len(MAGIC)} bytes follow the "
                          "closing magic")
                )
                return
            if len(magic) < len(MAGIC) and MAGIC.startswith(magic):
                cut = Cut(size, "the closing magic", "the footer", end, len(MAGIC), chunks)
                break
            fault = Fault(end, "the closing magic", "it is not the MCAP magic")
            status.integrity.faults.append(fault)
            if status.stopped_at is None:
                status.stopped_at, status.reason = fault.offset, fault.text()
            return
        last = "a record of the summary"
        stream.seek(end)
        offset = end
    _cut(stream, status, cut, status.stopped_at is None)
