"""docs/foxglove-layout.json shows topics the live view serves."""

from __future__ import annotations

import json
import re
from pathlib import Path

from swarm.recording.recorder import SessionRecorder
from swarm.view.channels import LiveChannels
from tests.recording.recording_support import synthetic_episodes

LAYOUT = Path(__file__).resolve().parents[2] / "docs" / "foxglove-layout.json"


def layout_topics() -> set[str]:
    """Every topic a panel of the layout reads (image topics, 3D topics, the topics of message paths)."""
    config = json.loads(LAYOUT.read_text())["configById"]
    topics = set()
    for panel in config.values():
        topics.update(filter(None, [panel.get("imageMode", {}).get("imageTopic")]))
        topics.update(panel.get("topics", {}))
        paths = [p["value"] for p in panel.get("paths", [])] + [panel.get("topicPath", "")]
        topics.update(re.match(r"(/[^.{]*)", p).group(1) for p in paths if p)
    return topics


def test_every_topic_of_the_layout_is_served_for_a_three_uav_session():
    import foxglove as fox

    from world import load_scenario

    channels = LiveChannels(fox.Context(), "lay")
    recorder = SessionRecorder(channels, "lay")
    for i, (key, payload) in enumerate(
        synthetic_episodes("lay", 3, 3, world_config=load_scenario("s1").to_dict())
    ):
        recorder.on_sample(key, payload, 1_700_000_000 * 10**9 + i)
    wanted = layout_topics()
    assert {"/uav_0/camera", "/uav_2/camera", "/city", "/trails", "/world/status", "/uav_1/reward"} <= wanted
    served = {topic for topic, count in channels.counts.items() if count}
    assert wanted <= served, wanted - served
