"""`swarm replay --video` and `--png` on a recording: files opencv reads back, one video frame per world step."""

from __future__ import annotations

import cv2
import numpy as np

from swarm.cli import main
from swarm.recording.mcap_io import McapFileWriter
from swarm.recording.recorder import SessionRecorder
from swarm.recording.schemas import LIBRARY
from tests.recording.recording_support import synthetic_episodes

RUN = "r1"
STEPS = 6
EPISODES = 2


def recording(path):
    recorder = SessionRecorder(McapFileWriter(path, library=LIBRARY), RUN)
    for t, (key, payload) in enumerate(synthetic_episodes(RUN, 2, STEPS, episodes=EPISODES)):
        recorder.on_sample(key, payload, 1_700_000_000_000_000_000 + t * 10_000_000)
    recorder.finish()
    return path


def test_video_has_one_frame_per_step_with_cameras_and_map(tmp_path, capsys):
    path = recording(tmp_path / "run.mcap")
    out = tmp_path / "run.mp4"
    assert main(["replay", str(path), "--video", str(out), "--scale", "2"]) == 0
    assert f"{EPISODES * STEPS} frames" in capsys.readouterr().out
    video = cv2.VideoCapture(str(out))
    frames = []
    while True:
        ok, frame = video.read()
        if not ok:
            break
        frames.append(frame)
    video.release()
    assert len(frames) == EPISODES * STEPS
    height, width, _ = frames[0].shape
    # Two 168-pixel cameras side by side, then the map (the tiny city is twice as wide as it is deep).
    assert height == 168 and width > 2 * 168 + 168
    camera = frames[-1][:, :168]
    assert camera.std() > 10, "the camera panel shows the frame"
    assert not np.array_equal(frames[0][:, 2 * 168 :], frames[-1][:, 2 * 168 :]), "the trails grow on the map"


def test_png_summary_of_an_episode(tmp_path, capsys):
    path = recording(tmp_path / "run.mcap")
    out = tmp_path / "trails.png"
    assert main(["replay", str(path), "--png", str(out)]) == 0
    assert "episode 1 (success" in capsys.readouterr().out
    picture = cv2.imread(str(out))
    assert picture is not None and picture.shape[0] > 400 and picture.std() > 10
    assert main(["replay", str(path), "--png", str(out), "--episode", "7"]) == 2
    assert "episode 7 has no poses" in capsys.readouterr().err
