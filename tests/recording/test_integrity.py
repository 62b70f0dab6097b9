"""Integrity of recordings: the writer's CRCs (each chunk's, the data section's, the summary's) are those the
`mcap` package's validating readers check; `swarm inspect` checks them all and names a damaged chunk, a damaged
summary and a file cut short (where it ends, what is readable) each in its own words; `swarm replay` plays what a
file cut short holds."""

from __future__ import annotations

import functools
import io
import json
import struct
import zlib
from pathlib import Path

import cv2
import pytest
import zstandard
from mcap.reader import NonSeekingReader, SeekingReader, make_reader
from mcap.records import Chunk, DataEnd, Footer, Message
from mcap.stream_reader import CRCValidationError, StreamReader, breakup_chunk

from swarm.cli import main
from swarm.fabric import codec, keyspace
from swarm.recording.inspection import inspect_recording
from swarm.recording.mcap_io import McapFileWriter, check_file
from swarm.recording.recorder import SessionRecorder
from swarm.recording.schemas import LIBRARY
from tests.recording.recording_support import synthetic_episodes

RUN = "r1"
T0 = 1_700_000_000_000_000_000
STEPS = 6
EPISODES = 3
FOOTER_SIZE = 1 + 8 + 20
MAGIC_SIZE = 8


def write_recording(path: Path) -> Path:
    """A recording as the recorder writes it: three episodes of two UAVs, in small chunks (about forty)."""
    recorder = SessionRecorder(McapFileWriter(path, library=LIBRARY, chunk_size=30_000), RUN, image_format="raw")
    for t, (key, payload) in enumerate(synthetic_episodes(RUN, 2, steps=STEPS, episodes=EPISODES)):
        recorder.on_sample(key, payload, T0 + t * 1_000_000)
    recorder.finish()
    return path


@pytest.fixture(scope="module")
def intact(tmp_path_factory) -> bytes:
    return write_recording(tmp_path_factory.mktemp("integrity") / "intact.mcap").read_bytes()


@functools.cache
def chunks_of(data: bytes) -> list[tuple[int, Chunk, list]]:
    """(offset, chunk, its records) of every chunk, read by the mcap package alone (offsets from its summary)."""
    reader = SeekingReader(io.BytesIO(data))
    indexes = reader.get_summary().chunk_indexes
    stream = io.BytesIO(data)
    chunks = [r for r in StreamReader(stream, emit_chunks=True).records if isinstance(r, Chunk)]
    assert len(chunks) == len(indexes)
    pairs = zip(indexes, chunks, strict=True)
    return [(index.chunk_start_offset, chunk, breakup_chunk(chunk)) for index, chunk in pairs]


def chunk_length(chunk: Chunk) -> int:
    """Bytes of a chunk record: opcode, length, times, uncompressed size, CRC, compression, its records."""
    return records_start(chunk) + len(chunk.data)


def records_start(chunk: Chunk) -> int:
    """Where a chunk's compressed records start, from the start of its record."""
    return 9 + 8 + 8 + 8 + 4 + 4 + len(chunk.compression) + 8


def footer_of(data: bytes) -> Footer:
    body = data[-MAGIC_SIZE - FOOTER_SIZE + 9 : -MAGIC_SIZE]
    return Footer(*struct.unpack("<QQI", body))


def run_inspect(capsys, path: Path, *flags: str) -> tuple[int, str]:
    status = main(["inspect", str(path), *flags])
    return status, capsys.readouterr().out


def test_the_mcap_package_readers_check_every_crc_of_a_recording(tmp_path, intact):
    path = tmp_path / "session.mcap"
    path.write_bytes(intact)
    chunks = chunks_of(intact)
    assert len(chunks) > 20
    for _, chunk, _ in chunks:
        records = zstandard.ZstdDecompressor().decompress(chunk.data, max_output_size=chunk.uncompressed_size)
        assert chunk.uncompressed_crc != 0 and chunk.uncompressed_crc == zlib.crc32(records)
    with open(path, "rb") as stream:
        data_end = [r for r in StreamReader(stream).records if isinstance(r, DataEnd)]
    data_end_at = footer_of(intact).summary_start - 9 - 4  # the data end record: opcode, length, CRC
    assert intact[data_end_at] == 0x0F
    assert data_end[0].data_section_crc != 0 and data_end[0].data_section_crc == zlib.crc32(intact[:data_end_at])
    # The summary's CRC: from the summary's start through the footer's summary offset field.
    footer = footer_of(intact)
    footer_at = len(intact) - MAGIC_SIZE - FOOTER_SIZE
    assert footer.summary_crc != 0 and footer.summary_crc == zlib.crc32(intact[footer.summary_start : footer_at + 25])

    expected = sum(1 for _, _, records in chunks for r in records if isinstance(r, Message))
    with open(path, "rb") as stream:
        reader = make_reader(stream, validate_crcs=True)
        assert isinstance(reader, SeekingReader)
        assert sum(1 for _ in reader.iter_messages()) == expected
    with open(path, "rb") as stream:
        # The non-seeking reader checks the chunks' CRCs and the data section's.
        assert sum(1 for _ in NonSeekingReader(stream, validate_crcs=True).iter_messages()) == expected
    with open(path, "rb") as stream:
        assert sum(1 for r in StreamReader(stream, validate_crcs=True).records if isinstance(r, Message)) == expected

    # The readers do check them: a CRC changed by one bit is refused by each.
    offset = chunks[1][0]
    crc_at = offset + 9 + 24  # opcode, length, start and end times, uncompressed size
    damaged = bytearray(intact)
    damaged[crc_at] ^= 0x01
    path.write_bytes(bytes(damaged))
    for read in (
        lambda s: list(make_reader(s, validate_crcs=True).iter_messages()),
        lambda s: list(NonSeekingReader(s, validate_crcs=True).iter_messages()),
    ):
        with open(path, "rb") as stream, pytest.raises(CRCValidationError):
            read(stream)
    damaged = bytearray(intact)
    damaged[data_end_at + 9] ^= 0x01
    path.write_bytes(bytes(damaged))
    with open(path, "rb") as stream, pytest.raises(CRCValidationError):
        list(NonSeekingReader(stream, validate_crcs=True).iter_messages())


def test_inspect_says_the_crcs_of_an_intact_recording_are_ok(tmp_path, capsys, intact):
    path = tmp_path / "intact.mcap"
    path.write_bytes(intact)
    chunks = len(chunks_of(intact))
    status, out = run_inspect(capsys, path)
    assert status == 0
    assert out.splitlines()[0].endswith(", finished")
    assert f"crc: {chunks} chunks ok, data section ok, summary ok" in out
    assert "readable:" not in out and "DAMAGED" not in out
    status, out = run_inspect(capsys, path, "--json")
    found = json.loads(out)["integrity"]
    assert status == 0 and found["intact"] and not found["damaged"] and found["chunks_ok"] == chunks


def test_inspect_names_a_chunk_whose_crc_does_not_match(tmp_path, capsys, intact):
    path = tmp_path / "chunk.mcap"
    chunks = chunks_of(intact)
    offset, chunk, _ = chunks[2]
    damaged = bytearray(intact)
    damaged[offset + 9 + 24] ^= 0x01  # the chunk's CRC field
    path.write_bytes(bytes(damaged))
    status, out = run_inspect(capsys, path)
    assert status == 1, out
    assert "finished, but DAMAGED" in out.splitlines()[0]
    assert (
        f"damaged: chunk 3 at byte {offset}: CRC mismatch (recorded 0x{chunk.uncompressed_crc ^ 1:08x}, "
        f"computed 0x{chunk.uncompressed_crc:08x})"
    ) in out
    assert f"crc: {len(chunks) - 1} of {len(chunks)} chunks ok, 1 chunk damaged, data section mismatch" in out
    before = sum(1 for _, _, records in chunks[:2] for r in records if isinstance(r, Message))
    assert f"readable: {before} messages before chunk 3 at byte {offset}, 0 whole episodes" in out


def test_inspect_names_a_chunk_whose_bytes_were_changed(tmp_path, capsys, intact):
    path = tmp_path / "bytes.mcap"
    chunks = chunks_of(intact)
    offset, chunk, _ = chunks[len(chunks) // 2]
    damaged = bytearray(intact)
    # A byte in the middle of the compressed records.
    damaged[offset + records_start(chunk) + len(chunk.data) // 2] ^= 0x20
    path.write_bytes(bytes(damaged))
    status, out = run_inspect(capsys, path)
    assert status == 1, out
    number = len(chunks) // 2 + 1
    line = next(line for line in out.splitlines() if line.startswith("  damaged:"))
    # Whichever notices first, the decompressor or the CRC, the chunk is named with its offset.
    assert line.startswith(f"  damaged: chunk {number} at byte {offset}: "), line
    assert "CRC mismatch" in line or "does not decompress" in line or "decompresses to" in line, line
    assert "data section mismatch" in out
    found = check_file(path).integrity
    assert [fault.chunk for fault in found.faults] == [number] and found.chunks_ok == len(chunks) - 1


def test_inspect_names_a_summary_whose_crc_does_not_match(tmp_path, capsys, intact):
    path = tmp_path / "summary.mcap"
    footer = footer_of(intact)
    chunks = len(chunks_of(intact))
    # A byte of the summary's first chunk index (its offsets): an indexed reader would seek to the wrong place.
    damaged = bytearray(intact)
    at = intact.index(b"\x08", footer.summary_start)  # a chunk index record's opcode
    damaged[at + 9 + 16] ^= 0x10
    path.write_bytes(bytes(damaged))
    status, out = run_inspect(capsys, path)
    assert status == 1, out
    assert "finished, but DAMAGED" in out.splitlines()[0]
    assert f"crc: {chunks} chunks ok, data section ok, summary mismatch (recorded 0x{footer.summary_crc:08x}" in out
    status, out = run_inspect(capsys, path, "--json")
    found = json.loads(out)
    assert found["integrity"]["summary"] == "mismatch" and found["integrity"]["damaged"]
    # The records themselves are intact: every message is read.
    assert found["messages"] == sum(1 for _, _, records in chunks_of(intact) for r in records if isinstance(r, Message))
    # The summary's CRC field itself changed: the same.
    damaged = bytearray(intact)
    damaged[-MAGIC_SIZE - 1] ^= 0x01
    path.write_bytes(bytes(damaged))
    status, out = run_inspect(capsys, path)
    assert status == 1 and "summary mismatch (recorded" in out and "data section ok" in out, out


def expected_readable(intact: bytes, whole_chunks: int) -> tuple[int, list[int]]:
    """Messages and ended episodes in the first ``whole_chunks`` chunks, read by the mcap package alone."""
    chunks = chunks_of(intact)
    reader = SeekingReader(io.BytesIO(intact))
    topics = {channel.id: channel.topic for channel in reader.get_summary().channels.values()}
    messages = [r for _, _, records in chunks[:whole_chunks] for r in records if isinstance(r, Message)]
    ended = []
    for message in messages:
        if topics[message.channel_id] == keyspace.world_key(RUN, "events"):
            body = codec.decode_json_message(message.data).body
            if body.get("event") == "episode_end":
                ended.append(body["episode"])
    return len(messages), ended


def middle_of_second_episode(intact: bytes) -> int:
    """A number of whole chunks that holds the first episode and about half of the second."""
    counts = range(len(chunks_of(intact)) + 1)
    first, second = (next(n for n in counts if len(expected_readable(intact, n)[1]) == k) for k in (1, 2))
    return (first + second) // 2


def test_inspect_says_where_a_file_cut_short_ends_and_what_is_readable(tmp_path, capsys, intact):
    chunks = chunks_of(intact)
    whole = middle_of_second_episode(intact)
    offset, chunk, _ = chunks[whole]  # the chunk the file ends inside
    length = chunk_length(chunk)
    size = offset + length // 2
    path = tmp_path / "cut.mcap"
    path.write_bytes(intact[:size])
    messages, ended = expected_readable(intact, whole)
    assert ended == [0] and messages > 0

    status, out = run_inspect(capsys, path)
    assert status == 0, out
    assert out.splitlines()[0].endswith(f"NOT finished: cut short at byte {size}, read up to the last complete chunk")
    assert (
        f"cut short: the file ends at byte {size}, inside chunk {whole + 1} (from byte {offset}, {length} bytes "
        f"long; {size - offset} of them are in the file)"
    ) in out
    assert (
        f"readable: {messages} messages in the {whole} whole chunks before the end, 1 whole episode (0); episode 1 "
        "is cut short"
    ) in out
    assert f"crc: {whole} chunks ok; no data end or summary to check" in out
    assert "unpack" not in out
    status, out = run_inspect(capsys, path, "--json")
    found = json.loads(out)
    assert found["messages"] == messages and found["whole_episodes"] == 1 and found["whole_episode_ids"] == [0]
    assert found["finished"] is False and not found["integrity"]["damaged"]
    assert found["integrity"]["cut"] == {
        "at": size,
        "inside": f"chunk {whole + 1}",
        "after": f"the message indexes of chunk {whole}",
        "record_start": offset,
        "record_length": length,
        "whole_chunks": whole,
    }


@pytest.mark.parametrize(
    "where",
    ["record-boundary", "length-field", "message-index", "summary", "footer", "closing-magic", "header"],
)
def test_each_place_a_file_can_be_cut_is_named(tmp_path, capsys, intact, where):
    chunks = chunks_of(intact)
    offset, chunk, _ = chunks[4]
    chunk_end = offset + chunk_length(chunk)
    footer_at = len(intact) - MAGIC_SIZE - FOOTER_SIZE
    size, expected = {
        # As a killed recorder leaves it: after a chunk and its message indexes.
        "record-boundary": (chunks[5][0], "after the message indexes of chunk 5, where the next record would start"),
        # In the eight bytes of a record's length (where the reader said 'unpack requires a buffer of 8 bytes').
        "length-field": (chunk_end + 4, "inside the message indexes of chunk 5 (its opcode and length)"),
        "message-index": (chunk_end + 12, f"inside the message indexes of chunk 5 (from byte {chunk_end}"),
        "summary": (footer_of(intact).summary_start + 5, "inside the summary"),
        "footer": (footer_at + 10, f"inside the footer (from byte {footer_at}, 29 bytes long; 10 of them"),
        "closing-magic": (len(intact) - 3, f"inside the closing magic (from byte {footer_at + 29}, 8 bytes long"),
        "header": (20, "inside the header (from byte 8"),
    }[where]
    path = tmp_path / f"{where}.mcap"
    path.write_bytes(intact[:size])
    if where == "header":
        assert main(["inspect", str(path)]) == 2
        err = capsys.readouterr().err
        assert "is not a readable MCAP file" in err and f"the file ends at byte 20, {expected}" in err, err
        return
    status, out = run_inspect(capsys, path)
    assert status == 0 and f"cut short: the file ends at byte {size}, {expected}" in out, out
    assert "NOT finished" in out and "unpack" not in out
    whole = {"record-boundary": 5, "length-field": 5, "message-index": 5}.get(where, len(chunks))
    messages, ended = expected_readable(intact, whole)
    plural = "" if len(ended) == 1 else "s"
    readable = f"readable: {messages} messages in the {whole} whole chunks before the end, {len(ended)} whole episode"
    assert readable + plural in out, out
    if where in ("summary", "footer", "closing-magic"):
        # Past the data section: its CRC was checked.
        assert f"crc: {len(chunks)} chunks ok, data section ok, summary not in the file (cut short)" in out


def test_replay_plays_the_readable_episodes_of_a_file_cut_short(tmp_path, capsys, intact):
    chunks = chunks_of(intact)
    whole = middle_of_second_episode(intact)
    offset = chunks[whole][0]
    path = tmp_path / "cut.mcap"
    path.write_bytes(intact[: offset + 100])
    _, ended = expected_readable(intact, whole)
    assert ended == [0]

    assert main(["replay", str(path), "--png", str(tmp_path / "map.png")]) == 0
    captured = capsys.readouterr()
    note = [line for line in captured.err.splitlines() if "note:" in line]
    assert note == [
        f"swarm replay: note: {path} is cut short: the file ends at byte {offset + 100}, inside chunk {whole + 1} "
        f"(from byte {offset}, {chunk_length(chunks[whole][1])} bytes long; 100 of them are in the file); playing "
        "what is readable before it"
    ], captured.err
    # The last episode that ended before the cut.
    assert "episode 0 (failure, 6 steps)" in captured.out

    # One video frame per world step that is readable: the steps of episode 0 and those of episode 1 before the cut.
    reader = SeekingReader(io.BytesIO(intact))
    target = next(c.id for c in reader.get_summary().channels.values() if c.topic == keyspace.world_key(RUN, "target"))
    steps = sum(
        1 for _, _, records in chunks[:whole] for r in records if isinstance(r, Message) and r.channel_id == target
    )
    assert STEPS < steps < 2 * STEPS
    video = tmp_path / "cut.mp4"
    assert main(["replay", str(path), "--video", str(video), "--scale", "1"]) == 0
    captured = capsys.readouterr()
    assert f"{steps} frames" in captured.out and "is cut short" in captured.err
    capture = cv2.VideoCapture(str(video))
    frames = 0
    while capture.read()[0]:
        frames += 1
    capture.release()
    assert frames == steps


def test_inspect_of_the_damaged_or_cut_file_agrees_with_inspect_recording(tmp_path, intact):
    # The same words in the object that scripts use.
    path = tmp_path / "cut.mcap"
    path.write_bytes(intact[: len(intact) // 2])
    found = inspect_recording(path)
    assert not found.finished and found.integrity.cut is not None and not found.integrity.damaged
    assert found.integrity.messages == sum(c["messages"] for c in found.channels.values())
