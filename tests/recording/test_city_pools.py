"""Recordings of a world that draws its city per episode: the 3D scene, the map and the video follow the city."""

from __future__ import annotations

import json

import cv2
import numpy as np

from swarm.cli import main
from swarm.recording.mcap_io import McapFileWriter, ReadStatus, RecordedMessage, read_messages
from swarm.recording.recorder import SessionRecorder
from swarm.recording.render import episode_paths
from swarm.recording.schemas import CITY_TOPIC, LIBRARY
from tests.recording.recording_support import synthetic_episodes, two_uav_world_config

RUN = "r1"
CITIES = {0: 1000, 1: 1001, 2: 1000}


def pooled_world_config() -> dict:
    """Two UAVs in the tiny field with a few blocks of buildings, which differ from city to city."""
    config = two_uav_world_config()
    config.update(blocks_x_m=[14.0, 40.0], block_m=8.0, road_m=3.0, city_seeds="1000-1001")
    return config


def recording(path):
    recorder = SessionRecorder(McapFileWriter(path, library=LIBRARY), RUN)
    messages = synthetic_episodes(RUN, 2, 4, episodes=3, world_config=pooled_world_config(), cities=CITIES)
    for t, (key, payload) in enumerate(messages):
        recorder.on_sample(key, payload, 1_700_000_000_000_000_000 + t * 10_000_000)
    recorder.finish()
    return path


def buildings_of(scene: dict) -> list:
    entity = next(e for e in scene["entities"] if e["id"] == "buildings")
    return [(c["pose"]["position"]["x"], c["pose"]["position"]["y"], c["size"]["x"]) for c in entity["cubes"]]


def test_the_city_scene_is_written_again_when_the_city_changes(tmp_path):
    path = recording(tmp_path / "pool.mcap")
    scenes = [json.loads(item.data) for item in read_messages(path, ReadStatus())
              if isinstance(item, RecordedMessage) and item.topic == CITY_TOPIC]
    from world import WorldConfig, generate_city

    config = WorldConfig().replace(**pooled_world_config())

    def centres(seed: int) -> list:
        city = generate_city(config.replace(city_seed=seed))
        return [tuple(round(float(v), 6) for v in ((lo + hi) / 2)[:2]) for lo, hi in zip(city.box_min, city.box_max,
                                                                                         strict=True)]

    written = [[(round(x, 6), round(y, 6)) for x, y, _ in buildings_of(scene)] for scene in scenes]
    assert centres(1000) != centres(1001)
    assert written[-1] == centres(1000), "the last episode flew city 1000: the scene shows it"
    assert centres(1001) in written, "episode 1's city was written when it began"


def test_the_map_of_an_episode_is_the_city_it_flew(tmp_path, capsys):
    path = recording(tmp_path / "pool.mcap")
    assert [episode_paths(path, episode=k).city_seed for k in range(3)] == [1000, 1001, 1000]
    pictures = []
    for episode in range(3):
        out = tmp_path / f"e{episode}.png"
        assert main(["replay", str(path), "--png", str(out), "--episode", str(episode)]) == 0
        pictures.append(cv2.imread(str(out)))
    # episodes 0 and 2 flew city 1000: same map under the trails; episode 1's city differs
    assert np.abs(pictures[0].astype(int) - pictures[1].astype(int)).sum() > np.abs(
        pictures[0].astype(int) - pictures[2].astype(int)).sum()
