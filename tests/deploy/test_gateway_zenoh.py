"""The gateway's Zenoh side behind the run's real router (ACL + passwords): actions in as gateway0, telemetry out."""

from __future__ import annotations

import queue
import socket
import threading
from collections.abc import Iterator
from pathlib import Path

import pytest

from deploy.gateway import GatewayConfig, Telemetry
from deploy.gateway_zenoh import TELEMETRY_KIND, run_gateway
from deploy.px4_emulator import EmulatorConfig, Px4Emulator
from swarm.fabric import open_session
from swarm.fabric.codec import Action, decode_json_message, encode_action, encode_json_message, new_stream_id
from swarm.fabric.keyspace import action_key, telemetry_key, world_key
from swarm.fabric.router import RouterConfig, serve
from tests.deploy.conftest import FAST_EMULATOR, FAST_GATEWAY, WAIT_S, free_udp_port, near, wait_for

RUN = "hitl"
ALTITUDE = FAST_GATEWAY["mission_altitude_m"]


@pytest.fixture
def router(tmp_path: Path) -> Iterator[RouterConfig]:
    """The run's router, in a thread, with a gateway role per UAV."""
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    config = RouterConfig(
        run=RUN, agents=1, creds_dir=tmp_path / "creds", listen=(f"tcp/127.0.0.1:{port}",), gateways=True
    )
    stop, ready = threading.Event(), threading.Event()
    thread = threading.Thread(target=serve, args=(config, lambda line: ready.set(), stop.wait), daemon=True)
    thread.start()
    assert ready.wait(WAIT_S), "the router did not start"
    yield config
    stop.set()
    thread.join(WAIT_S)


def test_actions_in_and_telemetry_out_through_the_router(router):
    port = free_udp_port()
    emulator = Px4Emulator(EmulatorConfig(mavlink_url=f"udpout:127.0.0.1:{port}", **FAST_EMULATOR)).start()
    # No failsafe landing during the test, however slowly a loaded machine runs it.
    config = GatewayConfig(mavlink_url=f"udpin:127.0.0.1:{port}", **{**FAST_GATEWAY, "land_after_s": 60.0})
    stop = threading.Event()
    finals: queue.Queue[Telemetry] = queue.Queue()
    fly = threading.Thread(
        target=lambda: finals.put(
            run_gateway(config, run=RUN, connect=list(router.listen), creds_dir=router.creds_dir, stop=stop)
        ),
        daemon=True,
    )
    bodies: queue.Queue[dict] = queue.Queue()

    def on_telemetry(sample) -> None:
        bodies.put(decode_json_message(sample.payload.to_bytes(), run=RUN, kind=TELEMETRY_KIND).body)

    def next_body(condition) -> dict:
        while True:
            body = bodies.get(timeout=WAIT_S)
            if condition(body):
                return body

    try:
        with (
            open_session("world", RUN, list(router.listen), router.creds_dir) as world,
            open_session("uav0", RUN, list(router.listen), router.creds_dir) as agent,
            world.declare_subscriber(telemetry_key(RUN, 0), on_telemetry),
            agent.declare_publisher(action_key(RUN, 0)) as actions,
            world.declare_publisher(world_key(RUN, "events")) as events,
        ):
            fly.start()
            next_body(lambda body: body["status"] == "flying")
            wait_for(lambda: actions.matching_status.matching, "the gateway's subscription to the action key")
            stream = new_stream_id()
            actions.put(encode_action(Action(run=RUN, stream=stream, episode=0, step=1, seq=1, action=2)))
            wait_for(
                lambda: near(emulator.snapshot().position_ned_m, (0.0, 4.0, -ALTITUDE)), "the vehicle to fly front"
            )
            actions.put(b"not an action")
            actions.put(encode_action(Action(run=RUN, stream=stream, episode=0, step=1, seq=1, action=4)))  # replayed
            # The same step again from a restarted agent (a new stream): a repeat, the vehicle moves once.
            actions.put(encode_action(Action(run=RUN, stream=stream ^ 1, episode=0, step=1, seq=1, action=2)))
            body = next_body(lambda body: body["action_intake"]["repeats"] == 1 and body["action_intake"]["malformed"])
            assert body["action_intake"] == {
                "accepted": 1, "stale": 1, "malformed": {"truncated": 1}, "restarts": 0, "repeats": 1
            }
            assert body["last_step"] == 1 and body["counters"]["actions_applied"] == 1
            assert body["mode"] == "OFFBOARD" and body["uav"] == 0
            assert body["offset_world_m"] == pytest.approx([4.0, 0.0, ALTITUDE], abs=0.05)
            # The world's episode_end (gateways may read the world's events) sends the vehicle back to its start.
            wait_for(lambda: events.matching_status.matching, "the gateway's subscription to the world's events")
            events.put(encode_json_message(RUN, "events", {"event": "uav_done", "episode": 0, "uav": 1}))  # another
            events.put(encode_json_message(RUN, "events", {"event": "uav_done", "episode": 0, "uav": 0}))
            next_body(lambda body: body["status"] == "done")
            events.put(encode_json_message(RUN, "events", {"event": "episode_end", "episode": 0, "success": True}))
            body = next_body(lambda body: body["status"] == "returned")
            assert body["returned_episode"] == 0 and body["counters"]["returns"] == 1
            assert emulator.snapshot().position_ned_m == pytest.approx((0.0, 0.0, -ALTITUDE), abs=0.35)
            actions.put(encode_action(Action(run=RUN, stream=stream, episode=1, step=1, seq=2, action=2)))
            next_body(lambda body: body["status"] == "flying" and body["last_step"] == 1 and
                      body["counters"]["actions_applied"] == 2)
    finally:
        stop.set()
        fly.join(WAIT_S)
        emulator.stop()
    # Stopped, the gateway landed its vehicle and waited for the disarm before it returned.
    assert finals.get_nowait().status == "landed"
    state = emulator.snapshot()
    assert not state.armed and state.position_ned_m[2] == pytest.approx(0.0, abs=0.05)
