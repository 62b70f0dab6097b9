"""Helpers of the recorder, inspect and replay tests: synthetic world traffic, a recorder process, polling."""

from __future__ import annotations

import signal
import subprocess
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import TypeVar

import numpy as np
import zenoh

from swarm.fabric import codec, keyspace
from swarm.processes import Child
from swarm.recording.mcap_io import ReadStatus, RecordedMessage, read_messages
from tests.fabric.router_harness import WAIT_S, Router, subscribe, wait_matched

T = TypeVar("T")
RELIABLE = {"congestion_control": zenoh.CongestionControl.BLOCK, "express": True}
WORLD_STREAM = 4242


def wait_until(condition: Callable[[], T], what: str | Callable[[], str], timeout: float = WAIT_S) -> T:
    """Poll ``condition`` until it returns something truthy; fail with ``what`` (or what it returns, said at
    the time of failure) after ``timeout``."""
    deadline = time.monotonic() + timeout
    while True:
        value = condition()
        if value:
            return value
        if time.monotonic() > deadline:
            said = what() if callable(what) else what
            raise AssertionError(f"timed out after {timeout:g} s waiting for {said}")
        time.sleep(0.05)


def two_uav_world_config() -> dict:
    """The tiny scenario with a second UAV: a small city for the scene and the map."""
    from world import load_scenario

    return load_scenario("tiny").replace(starts=((4.0, 8.0, 8.0), (4.0, 16.0, 8.0))).to_dict()


def frame_for(episode: int, step: int, uav: int) -> np.ndarray:
    """A camera-like frame (a gradient and a noisy patch) that differs for every (episode, step, uav)."""
    rng = np.random.default_rng([episode, step, uav])
    frame = np.empty((84, 84, 3), dtype=np.uint8)
    frame[..., 0] = np.arange(84, dtype=np.uint8)[:, None] * 2
    frame[..., 1] = np.uint8(40 + 30 * uav)
    frame[..., 2] = np.uint8(step % 256)
    frame[10:26, 10:26] = rng.integers(0, 256, (16, 16, 3), dtype=np.uint8)
    return frame


def json_message(run: str, topic: str, body: dict, seq: int) -> bytes:
    return codec.encode_json_message(run, topic, {**body, "seq": seq, "stream": WORLD_STREAM})


@dataclass
class Traffic:
    """What a synthetic run sent, by key, in order."""

    sent: dict[str, list[bytes]] = field(default_factory=dict)

    def add(self, key: str, payload: bytes) -> bytes:
        self.sent.setdefault(key, []).append(payload)
        return payload


def synthetic_episodes(
    run: str, n_uavs: int, steps: int, episodes: int = 1, world_config: dict | None = None,
    cities: dict[int, int] | None = None,
) -> Iterator[tuple[str, bytes]]:
    """(key, payload) of a lockstep run as the world and the agents send it: world_start, then per step the
    observations, the actions, poses and target; uav_done and episode_end at the end of each episode.
    ``cities``: episode -> city seed, said in the poses as a world with a pool of cities does."""
    world_seq: dict[str, int] = {}
    obs_seq = dict.fromkeys(range(n_uavs), 0)
    action_seq = dict.fromkeys(range(n_uavs), 0)

    def world(topic: str, body: dict) -> tuple[str, bytes]:
        world_seq[topic] = world_seq.get(topic, 0) + 1
        return keyspace.world_key(run, topic), json_message(run, topic, body, world_seq[topic])

    def observation(uav: int, episode: int, step: int, reward: float, done: bool) -> tuple[str, bytes]:
        obs_seq[uav] += 1
        msg = codec.Observation(
            run, 77, episode, step, obs_seq[uav], reward, done, False, frame_for(episode, step, uav)
        )
        return keyspace.obs_key(run, uav), codec.encode_observation(msg)

    def action(uav: int, episode: int, step: int) -> tuple[str, bytes]:
        action_seq[uav] += 1
        msg = codec.Action(run, 100 + uav, episode, step, action_seq[uav], (step + uav) % codec.N_ACTIONS)
        return keyspace.action_key(run, uav), codec.encode_action(msg)

    yield world(
        "events",
        {
            "event": "world_start",
            "scenario": "tiny",
            "world_config": world_config or two_uav_world_config(),
            "server_config": {},
        },
    )
    for episode in range(episodes):
        for uav in range(n_uavs):
            yield observation(uav, episode, 0, 0.0, False)
        for step in range(1, steps + 1):
            for uav in range(n_uavs):
                yield action(uav, episode, step - 1)
            last = step == steps
            for uav in range(n_uavs):
                yield observation(uav, episode, step, 0.25 * step - uav, last)
            yield world(
                "poses",
                {
                    "episode": episode,
                    "step": step,
                    "uavs": {f"uav_{i}": [4.0 + 3.0 * step, 8.0 + 8.0 * i, 8.0] for i in range(n_uavs)},
                    **({"city_seed": cities[episode]} if cities else {}),
                },
            )
            yield world("target", {"episode": episode, "step": step, "xy": [42.0, 6.0 + 0.5 * step]})
        for uav in range(n_uavs):
            yield world(
                "events",
                {
                    "event": "uav_done",
                    "episode": episode,
                    "step": steps,
                    "uav": uav,
                    "outcome": "arrived" if uav == 0 or episode % 2 else "collision",
                    "path_length_m": 3.0 * steps,
                    "reward": 1.0,
                },
            )
        yield world(
            "events",
            {
                "event": "episode_end",
                "episode": episode,
                "steps": steps,
                "success": episode % 2 == 1 or n_uavs == 1,
                "outcomes": {f"uav_{i}": "arrived" if i == 0 or episode % 2 else "collision" for i in range(n_uavs)},
                "reward": float(n_uavs),
            },
        )
        yield world(
            "status", {"episode": episode, "step": steps, "total_steps": steps * (episode + 1), "state": "running"}
        )


def publish_lockstep(router: Router, n_uavs: int, steps: int) -> Traffic:
    """Send a synthetic run over the router in lockstep: the world sends step t to every UAV, each agent
    session receives it and answers, and the world waits for every action before the next step."""
    run = router.run
    traffic = Traffic()
    with router.session("world") as world, router.session("uav0") as uav0, router.session("uav1") as uav1:
        agents = [uav0, uav1][:n_uavs]
        inboxes = [subscribe(agent, keyspace.obs_key(run, i)) for i, agent in enumerate(agents)]
        action_pubs = [
            agent.declare_publisher(keyspace.action_key(run, i), **RELIABLE) for i, agent in enumerate(agents)
        ]
        answers = [subscribe(world, keyspace.action_key(run, i)) for i in range(n_uavs)]
        publishers = {
            keyspace.obs_key(run, i): world.declare_publisher(keyspace.obs_key(run, i), **RELIABLE)
            for i in range(n_uavs)
        }
        for topic in keyspace.WORLD_TOPICS:
            publishers[keyspace.world_key(run, topic)] = world.declare_publisher(
                keyspace.world_key(run, topic), **RELIABLE
            )
        for publisher in [*publishers.values(), *action_pubs]:
            wait_matched(publisher)
        for key, payload in synthetic_episodes(run, n_uavs, steps):
            traffic.add(key, payload)
            parsed = key.removeprefix(keyspace.run_prefix(run) + "/").split("/")
            if parsed[0] == "uav" and parsed[2] == "action":
                uav = int(parsed[1])
                # The agent answers only the observation it has received; the world waits for the answer.
                assert inboxes[uav].next()[0] == keyspace.obs_key(run, uav)
                action_pubs[uav].put(payload)
                assert answers[uav].next() == (key, payload)
            else:
                publishers[key].put(payload)
    return traffic


def recorder_child(router: Router, out: Path, log: Path, *flags: str) -> Child:
    """A `swarm record` process on the router, started and ready."""
    args = [
        "record",
        "--run",
        router.run,
        "--out",
        str(out),
        "--creds-dir",
        str(router.creds_dir),
        "--connect",
        router.endpoint,
        "--chunk-interval-s",
        "0.1",
        *flags,
    ]
    child = Child("recorder", args, log).start()
    child.wait_ready(WAIT_S * 2)
    return child


@contextmanager
def stopped_at_exit(child: Child) -> Iterator[Child]:
    """Kill the child at the end if the test did not stop it."""
    try:
        yield child
    finally:
        if child.alive():
            child.signal(signal.SIGKILL)
            child.process.wait()


def end(child: Child, signum: int) -> int:
    """Send ``signum`` and wait for the exit status."""
    child.signal(signum)
    try:
        return child.process.wait(timeout=WAIT_S * 2)
    except subprocess.TimeoutExpired:
        child.signal(signal.SIGKILL)
        raise


def recorded(path: Path) -> tuple[list[RecordedMessage], ReadStatus]:
    status = ReadStatus()
    messages = [m for m in read_messages(path, status) if isinstance(m, RecordedMessage)]
    return messages, status


def by_topic(messages: list[RecordedMessage]) -> dict[str, list[RecordedMessage]]:
    out: dict[str, list[RecordedMessage]] = {}
    for message in messages:
        out.setdefault(message.topic, []).append(message)
    return out


def collect(session: zenoh.Session, key: str) -> list[bytes]:
    """The payloads a new subscriber on ``key`` gets, appended as they come (declared until the session closes)."""
    got: list[bytes] = []
    session.declare_subscriber(key, lambda sample: got.append(sample.payload.to_bytes()))
    return got
