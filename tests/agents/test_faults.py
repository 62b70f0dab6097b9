"""Faults: an agent killed mid-episode, the world killed, and bad messages injected on the keys."""

from __future__ import annotations

import re
import signal
import threading
import time

import numpy as np
import pytest

from swarm.fabric import codec, keyspace, open_session
from swarm.launcher import LaunchConfig, Launcher, free_port
from swarm.processes import Child
from training.config import make_config

WAIT_S = 60.0


def wait_for(condition, timeout_s: float = WAIT_S, what: str = "condition") -> None:
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.05)


def final_counts(child: Child, pattern: str) -> tuple[int, ...]:
    text = child.log_path.read_text()
    found = re.findall(pattern, text)
    assert found, f"no final line in {child.log_path}: {child.last_lines()}"
    return tuple(int(v) for v in found[-1])


@pytest.fixture
def session_parts(tmp_path):
    """A router for one UAV on a free port, and a factory for the world and agent processes of that run."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    creds = tmp_path / "creds"
    started: list[Child] = []

    def start(name: str, args: list[str], wait_ready: bool = True) -> Child:
        child = Child(name, args, tmp_path / "logs" / f"{name}.log").start()
        started.append(child)
        if wait_ready:
            child.wait_ready(WAIT_S)
        return child

    start("router", ["router", "--run", "faults", "--agents", "1", "--listen", endpoint, "--creds-dir", str(creds)])
    train = tmp_path / "train.toml"
    make_config("c51-duel", "cpu", scenario="tiny", learning_starts=50, buffer_size=1000).write_toml(train)
    common = ["--run", "faults", "--connect", endpoint, "--creds-dir", str(creds)]
    parts = {"start": start, "common": common, "train": train, "endpoint": endpoint, "creds": creds}
    yield parts
    for child in reversed(started):
        child.stop()


def test_agent_killed_mid_episode_hovers_then_restarts_from_its_checkpoint_and_rejoins(tmp_path):
    launch = LaunchConfig(
        scenario="s1", agents=3, mode="train", steps=100_000, seed=1, run="kill", out=tmp_path / "run",
        lockstep_timeout_s=2.0, checkpoint_every=40, train_overrides={"learning_starts": 30, "buffer_size": 2000},
    )
    launcher = Launcher(launch, say=lambda line: None, progress=False)
    runner = threading.Thread(target=launcher.run, daemon=True)
    runner.start()
    try:
        wait_for(lambda: launcher.status.get("total_steps", 0) > 100, what="100 world steps")
        victim = launcher.children["uav1"]
        first_pid = victim.pid
        victim.signal(signal.SIGKILL)
        killed_at = launcher.status.get("total_steps", 0)
        wait_for(lambda: launcher.restarts == 1 and victim.pid != first_pid, what="the agent's restart")
        victim.wait_ready(WAIT_S)
        assert "resumed from checkpoint" in victim.ready_line
        # The world did not wait for the dead agent: it kept stepping with uav_1 hovering.
        assert launcher.status.get("missed_actions", 0) > 0
        assert launcher.status.get("total_steps", 0) > killed_at
        # It rejoined: the world sees it present again and no longer has to hover it.
        wait_for(lambda: 1 in launcher.status.get("present", []), what="uav1 present again")
        missed = launcher.status.get("missed_actions", 0)
        steps = launcher.status.get("total_steps", 0)
        wait_for(lambda: launcher.status.get("total_steps", 0) > steps + 100, what="100 more steps")
        assert launcher.status.get("missed_actions", 0) - missed < 10
    finally:
        launcher.stop()
        runner.join(timeout=WAIT_S)
    assert not runner.is_alive()
    assert all(not child.alive() for child in launcher.children.values())


def test_world_killed_agent_waits_carries_on_with_a_new_world_then_gives_up(session_parts):
    start, common = session_parts["start"], session_parts["common"]
    agent = start("uav0", ["agent", "--uav", "0", "--mode", "train", "--train-config", str(session_parts["train"]),
                           "--world-timeout-s", "12", "--checkpoint-dir", str(session_parts["creds"].parent / "ck"),
                           *common])
    world = start("world", ["world", "serve", "--scenario", "tiny", "--lockstep-timeout-s", "5", *common])
    world.signal(signal.SIGKILL)
    world.process.wait(timeout=WAIT_S)
    assert agent.alive()
    # The agent's patience (12 s without an observation) has to outlast a new world's start on a loaded machine.
    second = start("world2", ["world", "serve", "--scenario", "tiny", "--seed", "5", "--steps", "150",
                              "--lockstep-timeout-s", "5", *common])
    second.process.wait(timeout=WAIT_S)
    steps, _, _, missed, _ = final_counts(
        second, r"world: (\d+) steps, (\d+) episodes, (\d+) successes, (\d+) missed actions, (\d+) dropped"
    )
    assert agent.process.wait(timeout=WAIT_S) == 3  # then, with no world, it gave up on its own
    assert "no observation from the world for 12 s" in agent.log_path.read_text()
    # The agent answered every step of the new world. The one exception: where the killed world had sent its
    # first frame before it died, the new world's first frame (the same episode and step, from a new stream, not
    # flagged re-sent) is a repeat the agent drops by design (`codec.Intake`), and that step waits out the
    # lockstep timeout (a missed action: the UAV hovers that step). So every missed step is a repeat it counted.
    _, repeats = final_counts(agent, r"agent uav0: \d+ observations, (\d+) actions, \d+ dropped \w+ \((\d+) repeats")
    assert steps == 150 and missed == repeats <= 1


def test_bad_messages_on_the_keys_are_dropped_and_counted(session_parts):
    start, common = session_parts["start"], session_parts["common"]
    endpoint, creds = [session_parts["endpoint"]], session_parts["creds"]
    # The world first, alone: it subscribes to the action key and waits for its agent.
    world = start("world", ["world", "serve", "--scenario", "tiny", "--wait-agents-s", "60", *common], wait_ready=False)
    good = codec.Action("faults", 77, 10**6, 0, 10, 6)
    wrong_version = bytearray(codec.encode_action(good))
    wrong_version[4] = 9
    out_of_range = bytearray(codec.encode_action(codec.Action("faults", 78, 10**6, 0, 1, 6)))
    out_of_range[14 + 20] = 7  # action 7, where 0..6 are allowed
    bad_actions = [
        b"",
        b"not a message at all",
        codec.encode_action(good)[:-3],  # truncated
        bytes(wrong_version),
        codec.encode_action(codec.Action("faults", 77, 10**6, 0, 11, 6))[:-1] + b"x",  # bad CRC
        codec.encode_action(codec.Action("other-run", 77, 10**6, 0, 12, 6)),  # another run's
        reseal(out_of_range),
        codec.encode_action(good),  # valid (for a step far ahead, never used) ...
        codec.encode_action(codec.Action("faults", 77, 10**6, 0, 5, 6)),  # ... then stale: an older sequence
    ]
    with open_session("uav0", "faults", endpoint, creds) as injector:
        publisher = injector.declare_publisher(keyspace.action_key("faults", 0))
        wait_for(lambda: bool(getattr(publisher.matching_status, "matching", publisher.matching_status)),
                 what="the world's subscription")
        for data in bad_actions:
            publisher.put(data)
    # Then the agent: the world starts stepping with it; bad observations are injected on its key meanwhile.
    agent = start("uav0", ["agent", "--uav", "0", "--mode", "train", "--train-config", str(session_parts["train"]),
                           "--checkpoint-dir", str(creds.parent / "ck"), *common])
    world.wait_ready(WAIT_S)
    bad_obs = [
        b"\x00" * 10,
        codec.encode_observation(codec.Observation("faults", 77, 10**6, 0, 1, 0.0, False, False,
                                                   np.zeros((84, 84, 3), np.uint8)))[:100],
        codec.encode_observation(codec.Observation("faults", 77, 10**6, 0, 2, 0.0, False, False,
                                                   np.zeros((10, 10, 3), np.uint8))),  # wrong frame shape
    ]
    status: dict = {}

    def on_status(sample) -> None:
        status.update(codec.decode_json_message(sample.payload.to_bytes()).body)

    with open_session("recorder", "faults", endpoint, creds) as watcher:
        watcher.declare_subscriber(keyspace.world_key("faults", "status"), on_status)
        wait_for(lambda: status.get("total_steps", 0) > 0, what="the world's status")
        with open_session("world", "faults", endpoint, creds) as injector:
            for data in bad_obs:
                injector.put(keyspace.obs_key("faults", 0), data)
        # Both keep working after the bad messages: the world takes many more lockstep steps with the agent.
        after = status["total_steps"]
        wait_for(lambda: status.get("total_steps", 0) > after + 100, what="100 more steps")
        assert status.get("missed_actions", 0) == 0
    world.stop()
    agent.stop()
    steps, _, _, _, dropped = final_counts(
        world, r"world: (\d+) steps, (\d+) episodes, (\d+) successes, (\d+) missed actions, (\d+) dropped"
    )
    assert steps > 0  # it kept stepping
    assert dropped == len(bad_actions) - 1  # every bad action message, the stale one included; the valid one kept
    (agent_dropped,) = final_counts(agent, r"agent uav0: \d+ observations, \d+ actions, (\d+) dropped")
    assert agent_dropped == len(bad_obs)


def reseal(data: bytearray) -> bytes:
    """Recompute the CRC of a message edited in place, so that only the edited field is wrong."""
    import zlib

    body = bytes(data[14:])
    crc = zlib.crc32(body, zlib.crc32(bytes(data[:10])))
    data[10:14] = crc.to_bytes(4, "little")
    return bytes(data)
