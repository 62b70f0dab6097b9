"""`swarm inspect` and `swarm replay` on files they cannot read: clear errors, exit status 2."""

from __future__ import annotations

import pytest
from mcap.writer import Writer

from swarm.cli import main
from swarm.recording.mcap_io import McapFileWriter
from swarm.recording.recorder import SessionRecorder
from swarm.recording.schemas import LIBRARY


def other_programs_mcap(path):
    with open(path, "wb") as stream:
        writer = Writer(stream)
        writer.start(profile="ros2", library="some-other-logger")
        schema = writer.register_schema("std_msgs/String", "ros2msg", b"string data")
        channel = writer.register_channel("/chatter", "cdr", schema)
        writer.add_message(channel, 1, b"\x00\x01\x00\x00", 1)
        writer.finish()
    return path


def swarm_recording(path):
    SessionRecorder(McapFileWriter(path, library=LIBRARY), "r1").finish()
    return path


@pytest.mark.parametrize(
    ("make", "message"),
    [
        (lambda p: p, "no such file"),
        (lambda p: (p.write_text("just some text, long enough to hold a magic\n"), p)[1], "is not an MCAP file"),
        (lambda p: (p.write_bytes(b""), p)[1], "is not an MCAP file"),
        (lambda p: (p.mkdir(), p)[1], "is not a file"),
        (other_programs_mcap, "not a swarm recording (written by 'some-other-logger"),
        (lambda p: (p.write_bytes(swarm_recording(p).read_bytes()[:20]), p)[1], "is not a readable MCAP file"),
    ],
    ids=["missing", "text", "empty", "folder", "other-program", "cut-in-header"],
)
def test_bad_files_are_named_with_what_is_wrong(tmp_path, capsys, make, message):
    path = make(tmp_path / "input.mcap")
    for argv in (["inspect", str(path)], ["replay", str(path), "--png", str(tmp_path / "out.png")]):
        assert main(argv) == 2
        err = capsys.readouterr().err
        assert message in err and str(path) in err, err
    assert not (tmp_path / "out.png").exists()


def test_replay_needs_something_to_do_and_credentials_to_republish(tmp_path, capsys):
    path = swarm_recording(tmp_path / "empty.mcap")
    assert main(["replay", str(path)]) == 2
    assert "nothing to do" in capsys.readouterr().err
    assert main(["replay", str(path), "--republish"]) == 2
    assert "--creds-dir" in capsys.readouterr().err
    assert main(["replay", str(path), "--video", str(tmp_path / "v.mp4")]) == 2
    assert "no world config" in capsys.readouterr().err
    assert not (tmp_path / "v.mp4").exists()


def test_a_recording_of_another_codec_version_is_refused_where_frames_are_needed(tmp_path, capsys):
    path = tmp_path / "old.mcap"
    recorder = SessionRecorder(McapFileWriter(path, library=LIBRARY), "r1")
    old = {**read_header_metadata(recorder), "codec_version": "0"}
    recorder.writer.metadata("swarm", old)
    recorder.finish()
    assert main(["replay", str(path), "--video", str(tmp_path / "v.mp4")]) == 2
    assert "codec version 0" in capsys.readouterr().err
    assert main(["inspect", str(path), "--json"]) == 0
    assert '"codec_version": "0"' in capsys.readouterr().out


def read_header_metadata(recorder: SessionRecorder) -> dict:
    from swarm.recording.mcap_io import read_header

    return read_header(recorder.writer.path).metadata["swarm"]
