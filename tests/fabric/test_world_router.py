"""The real world server as the run's router (`swarm world serve --listen`, one hop): the agents' access control
holds against it as against `swarm router`, frames and actions go through, and a taken endpoint is an error."""

from __future__ import annotations

import json
import queue
import time
from contextlib import ExitStack

import zenoh

from swarm.fabric import codec, open_session
from swarm.fabric.actions import ACTION_NAMES, HOVER
from swarm.fabric.keyspace import action_key, obs_key, presence_key, run_keyexpr, world_key
from swarm.processes import Child
from tests.fabric.router_harness import OUTBOUND, WAIT_S, Probe, free_port, launch_router

RUN = "wr"
STEPS = 30
FRONT = ACTION_NAMES.index("front")
LEFT = ACTION_NAMES.index("left")
CAPACITY = 10_000
"""More than a whole run sends to one probe: a full FIFO channel would block Zenoh's network thread."""


def probe(session: zenoh.Session, key_expr: str) -> Probe:
    return Probe(session.declare_subscriber(key_expr, zenoh.handlers.FifoChannel(CAPACITY)))


def world_child(tmp_path, endpoint: str, *flags: str) -> Child:
    args = ["world", "serve", "--run", RUN, "--scenario", "s1", "--listen", endpoint, "--creds-dir",
            str(tmp_path / "creds"), *flags]
    return Child("world", args, tmp_path / "world.log")


class FakeAgent:
    """A client as role uav<i>: answers each of its frames with ``action``, and (a forger) also for ``forge``."""

    def __init__(self, session: zenoh.Session, uav: int, action: int, forge: int | None = None) -> None:
        self.frames: queue.Queue = queue.Queue()
        # To other sessions only: what this session's own probes get is then only what the router sent it.
        publisher = session.declare_publisher(action_key(RUN, uav), **OUTBOUND)
        stream = codec.new_stream_id()

        def answer(msg: codec.Observation) -> None:
            self.frames.put(msg.step)
            publisher.put(codec.encode_action(codec.Action(RUN, stream, msg.episode, msg.step, msg.seq, action)))
            if forge is not None:
                forged = codec.Action(RUN, stream, msg.episode, msg.step, msg.seq, LEFT)
                session.put(action_key(RUN, forge), codec.encode_action(forged), **OUTBOUND)

        self.subscriber = session.declare_subscriber(obs_key(RUN, uav), codec.observation_intake(RUN).callback(answer))
        self.token = session.liveliness().declare_token(presence_key(RUN, uav))

    def leave(self) -> None:
        self.token.undeclare()
        self.subscriber.undeclare()


def test_a_uav_of_the_world_router_gets_only_its_frames_and_cannot_act_for_another(tmp_path):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    trace = tmp_path / "trace.jsonl"
    # uav2 never comes: after the wait the world starts with uav0 and uav1, and uav2 hovers.
    world = world_child(tmp_path, endpoint, "--steps", str(STEPS), "--wait-agents-s", "5", "--trace", str(trace),
                        "--linger-s", "10").start()
    try:
        ready = world.wait_ready(60)
        assert ready.startswith(f"ready: world router run={RUN} listen={endpoint} roles=world,uav0,uav1,uav2,")
        with ExitStack() as stack:
            uav0, uav1, recorder = (stack.enter_context(open_session(role, RUN, [endpoint], tmp_path / "creds"))
                                    for role in ("uav0", "uav1", "recorder"))
            denied = {expr: probe(uav0, expr) for expr in
                      (obs_key(RUN, 1), action_key(RUN, 1), world_key(RUN, "status"), run_keyexpr(RUN))}
            control = probe(recorder, run_keyexpr(RUN))
            first = FakeAgent(uav0, 0, FRONT, forge=1)  # acts for itself, and forges uav1's actions
            second = FakeAgent(uav1, 1, HOVER)
            deadline = time.monotonic() + 120
            while not any(line.startswith("world: ") for line in list(world.tail)) and time.monotonic() < deadline:
                assert world.alive(), world.last_lines()
                time.sleep(0.1)
            assert first.frames.qsize() > STEPS // 2 and second.frames.qsize() > STEPS // 2
            seen = {name: found.keys() for name, found in denied.items()}
            recorded = control.keys()
            for agent in (first, second):
                agent.leave()
        assert world.stop() == 0
        # uav0's own frames reach its session (so its wildcard sees them); nothing of uav1's or the world's does.
        assert seen == {obs_key(RUN, 1): set(), action_key(RUN, 1): set(), world_key(RUN, "status"): set(),
                        run_keyexpr(RUN): {obs_key(RUN, 0)}}
        # The refused keys were really there: the recorder saw uav1's frames and the world's status.
        assert {obs_key(RUN, 1), world_key(RUN, "status"), obs_key(RUN, 0)} <= recorded
        steps = [json.loads(line) for line in trace.read_text().splitlines()]
        assert len(steps) == STEPS
        # Never uav0's forged "left" for uav1: the world applied uav1's own hover (or hover for a missed action).
        assert {step["actions"].get("uav_1") for step in steps} <= {HOVER, None}
        assert any(step["actions"].get("uav_0") == FRONT for step in steps)
    finally:
        world.stop()


def test_the_world_router_reports_a_taken_endpoint(tmp_path):
    router = launch_router(RUN, tmp_path / "other", 1)
    try:
        world = world_child(tmp_path, router.endpoint, "--steps", "1").start()
        deadline = time.monotonic() + WAIT_S * 6
        while world.alive() and time.monotonic() < deadline:
            time.sleep(0.05)
        assert world.returncode() == 1
        time.sleep(0.2)  # the log pump reads the last line
        assert "cannot start the router" in world.last_lines(), world.last_lines()
    finally:
        world.stop()
        router.stop()
