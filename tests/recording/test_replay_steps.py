"""`swarm replay --png` counts an episode's steps as `swarm launch` and `swarm inspect` do."""

from __future__ import annotations

import re

from swarm.cli import main
from swarm.fabric import codec, keyspace
from swarm.recording.inspection import inspect_recording
from swarm.recording.mcap_io import McapFileWriter
from swarm.recording.recorder import SessionRecorder
from swarm.recording.render import episode_paths
from swarm.recording.schemas import LIBRARY
from tests.recording.recording_support import synthetic_episodes

RUN = "r1"


def with_start_poses(traffic):
    """The synthetic run with the poses the world publishes at each reset (step 0, every UAV at its start)."""
    started = set()
    for key, payload in traffic:
        if key.endswith("/obs"):
            obs = codec.decode_observation(payload)
            if obs.episode not in started:
                started.add(obs.episode)
                body = {"episode": obs.episode, "step": 0, "seq": obs.episode + 1, "stream": 999,
                        "uavs": {"uav_0": [4.0, 8.0, 8.0], "uav_1": [4.0, 16.0, 8.0]}}
                yield keyspace.world_key(RUN, "poses"), codec.encode_json_message(RUN, "poses", body)
        yield key, payload


def test_png_says_as_many_steps_as_inspect(tmp_path, capsys):
    path = tmp_path / "s.mcap"
    recorder = SessionRecorder(McapFileWriter(path, library=LIBRARY), RUN)
    for t, (key, payload) in enumerate(with_start_poses(synthetic_episodes(RUN, 2, steps=5, episodes=2))):
        recorder.on_sample(key, payload, 1_700_000_000_000_000_000 + t * 1_000_000)
    recorder.finish()
    inspected = [e["steps"] for e in inspect_recording(path).to_dict()["episodes"]]
    assert inspected == [5, 5]
    assert episode_paths(path).steps == 5
    assert main(["replay", str(path), "--png", str(tmp_path / "p.png")]) == 0
    said = re.search(r"episode 1 \(\w+, (\d+) steps\)", capsys.readouterr().out)
    assert said and int(said.group(1)) == 5
