"""The real router between real client sessions: what each role receives and what is denied.

Each test runs twice (see conftest.py): against a `swarm router` subprocess, whose "world" is one more
client, and against the world's own router session (one hop), whose "world" is the router itself.

How "receives nothing" is proven: a denied subscriber (a Probe) shares its session (one TCP link, one
FIFO per priority) with an allowed listener. After the forbidden samples, the same publisher sends two
markers that the allowed listener must get; the router forwards the samples of one link in order, and
the session's network thread queues each sample into every matching probe before it handles the next,
so once the second marker is in, a forbidden sample that had been let through would already be in the
probe. A control listener (the recorder, or the UAV the data is for) proves that every forbidden sample
was really sent and routed.

A session hands each sample it receives to every local subscriber whose key expression matches, so a
refused wildcard subscription (``swarm/**``) still sees the session's own allowed samples, and only those.
"""

from __future__ import annotations

import queue
import signal
import subprocess
import sys
from contextlib import ExitStack

import numpy as np
import pytest
import zenoh

from swarm.fabric import client_config, codec, open_client
from swarm.fabric.credentials import Credentials, load_credentials
from swarm.fabric.keyspace import (
    action_key,
    every_uav_keyexpr,
    obs_key,
    presence_key,
    presence_keyexpr,
    run_keyexpr,
    telemetry_key,
    world_key,
)
from tests.fabric.router_harness import (
    OUTBOUND,
    WAIT_S,
    WorldRouter,
    flush,
    launch_router,
    outbound_publisher,
    probe,
    probe_tokens,
    received_keys,
    subscribe,
    wait_matched,
    watch,
)


def sessions(router, *roles: str) -> tuple[ExitStack, list[zenoh.Session]]:
    stack = ExitStack()
    return stack, [stack.enter_context(router.session(role)) for role in roles]


def test_world_and_agent_exchange_observations_and_actions(start_router):
    router = start_router(2)
    run = router.run
    assert router.ready_line.split()[1:] == [
        "world" if isinstance(router, WorldRouter) else "swarm",
        "router",
        f"run={run}",
        f"listen={router.endpoint}",
        "roles=world,uav0,uav1,recorder",
    ]
    stack, (world, uav0) = sessions(router, "world", "uav0")
    with stack:
        observations: queue.Queue[codec.Observation] = queue.Queue()
        intake = codec.observation_intake(run)
        uav0.declare_subscriber(obs_key(run, 0), intake.callback(observations.put))
        actions = subscribe(world, action_key(run, 0))

        obs_publisher = outbound_publisher(world, obs_key(run, 0))
        wait_matched(obs_publisher)
        frame = np.random.default_rng(0).integers(0, 256, size=(84, 84, 3), dtype=np.uint8)
        sent = codec.Observation(run, 5, 0, 3, 3, 1.5, False, False, frame)
        obs_publisher.put(codec.encode_observation(sent))
        got = observations.get(timeout=WAIT_S)
        assert (got.episode, got.step, got.seq, got.reward) == (0, 3, 3, 1.5)
        np.testing.assert_array_equal(got.frame, frame)

        action_publisher = outbound_publisher(uav0, action_key(run, 0))
        wait_matched(action_publisher)
        action_publisher.put(codec.encode_action(codec.Action(run, 8, 0, 3, 0, 4)))
        key, data = actions.next()
        assert key == action_key(run, 0)
        assert codec.decode_action(data, run=run) == codec.Action(run, 8, 0, 3, 0, 4)
        assert intake.counts.accepted == 1 and intake.counts.dropped == 0


def test_an_agent_receives_nothing_of_another_uav_or_of_the_world(start_router):
    router = start_router(2)
    run = router.run
    stack, (world, uav0, uav1, recorder) = sessions(router, "world", "uav0", "uav1", "recorder")
    with stack:
        forbidden = [obs_key(run, 0), action_key(run, 0), world_key(run, "status")]
        denied = {
            expr: probe(uav1, expr)
            for expr in ["swarm/**", run_keyexpr(run), every_uav_keyexpr(run, "obs"), *forbidden]
        }
        own = subscribe(uav1, obs_key(run, 1))
        marker_publisher = outbound_publisher(world, obs_key(run, 1))
        wait_matched(marker_publisher)  # only uav1's own subscription can match it so far
        uav0_obs = subscribe(uav0, obs_key(run, 0))
        control = subscribe(recorder, run_keyexpr(run))
        publishers = [outbound_publisher(world, key) for key in forbidden]
        for publisher in publishers:
            wait_matched(publisher)

        for publisher in publishers:
            publisher.put(b"not for uav1")
        flush(marker_publisher, str(marker_publisher.key_expr), own)

        mine = {obs_key(run, 1)}  # its own observations, which reach the session anyway
        assert received_keys(denied) == {
            "swarm/**": mine,
            run_keyexpr(run): mine,
            every_uav_keyexpr(run, "obs"): mine,
            **{key: set() for key in forbidden},
        }
        assert uav0_obs.next() == (obs_key(run, 0), b"not for uav1")
        assert [control.next() for _ in range(5)] == [
            *((key, b"not for uav1") for key in forbidden),
            (obs_key(run, 1), b"marker-1"),
            (obs_key(run, 1), b"marker-2"),
        ]


def test_an_agent_cannot_publish_for_another_uav_or_the_world(start_router):
    router = start_router(2)
    run = router.run
    # "uav0" declares publishers as agents do; "uav0 raw" only calls session.put, which a client sends to
    # the router whatever it knows of subscribers, so that the router's own refusal is exercised.
    stack, (world, uav0, raw, uav1) = sessions(router, "world", "uav0", "uav0", "uav1")
    with stack:
        forbidden = [action_key(run, 1), obs_key(run, 1), obs_key(run, 0), world_key(run, "status")]
        # The world listens on concrete keys, as it does for real; uav1 listens on its own observations.
        heard = {key: probe(world, key) for key in forbidden}
        heard["uav1 " + obs_key(run, 1)] = probe(uav1, obs_key(run, 1))
        own = subscribe(world, action_key(run, 0))
        spies = [outbound_publisher(uav0, key) for key in forbidden]
        own_publisher = outbound_publisher(uav0, action_key(run, 0))
        wait_matched(own_publisher)
        # No UAV learns of another's subscriptions (uav1's, or the world's on uav1's keys): the spies were
        # declared before own_publisher on the same link, so had the router shown them one, they would know.
        assert [spy.matching_status.matching for spy in spies] == [False] * len(spies)

        for key, spy in zip(forbidden, spies, strict=True):
            spy.put(b"forged")
            uav0.put(key, b"forged", **OUTBOUND)
            raw.put(key, b"forged", **OUTBOUND)
        flush(own_publisher, action_key(run, 0), own)
        flush(raw, action_key(run, 0), own)
        assert received_keys(heard) == {name: set() for name in heard}


def test_presence_tokens_reach_the_world_and_the_recorder_only(start_router):
    router = start_router(2)
    run = router.run
    stack, (world, uav0, uav1, recorder) = sessions(router, "world", "uav0", "uav1", "recorder")
    with stack:
        up = uav0.liveliness().declare_token(presence_key(run, 0))
        present = watch(world, presence_keyexpr(run))
        assert present.next() == (presence_key(run, 0), b"")  # declared before the world watched
        assert watch(recorder, presence_keyexpr(run)).next() == (presence_key(run, 0), b"")

        denied = {expr: probe_tokens(uav1, expr) for expr in ["swarm/**", presence_keyexpr(run), presence_key(run, 0)]}
        own = subscribe(uav1, obs_key(run, 1))
        marker_publisher = outbound_publisher(world, obs_key(run, 1))
        wait_matched(marker_publisher)  # the router has handled uav1's declarations before this one

        forged = uav0.liveliness().declare_token(presence_key(run, 1))
        up.undeclare()
        assert present.next() == (presence_key(run, 0), None)  # sent after the forged token, on the same link
        # Had uav1's watchers been accepted, the router would have answered them with uav0's token before
        # handling uav1's later subscription, hence before the world matched it and sent the markers.
        flush(marker_publisher, str(marker_publisher.key_expr), own)
        assert present.drained() == []
        assert received_keys(denied) == {expr: set() for expr in denied}
        forged.undeclare()


def test_a_wrong_password_an_unknown_user_and_no_credentials_are_refused(start_router):
    router = start_router(2)
    run = router.run
    real = load_credentials(router.creds_dir, "uav0", run)
    world = load_credentials(router.creds_dir, "world", run)
    for creds in [
        Credentials(run, "uav0", "uav0", real.password + "x"),
        Credentials(run, "uav0", "uav0", world.password),
        Credentials(run, "uav7", "uav7", real.password),
    ]:
        with pytest.raises(ConnectionError):
            open_client(client_config(connect=[router.endpoint], credentials=creds))
    anonymous = client_config(connect=[router.endpoint], credentials=real)
    del anonymous["transport"]
    with pytest.raises(ConnectionError):
        open_client(anonymous)
    with open_client(client_config(connect=[router.endpoint], credentials=real)):
        pass


def test_the_recorder_reads_everything_and_cannot_publish(start_router):
    router = start_router(2)
    run = router.run
    settings = client_config(connect=[router.endpoint], credentials=load_credentials(router.creds_dir, "recorder", run))
    # Without QoS the link has one FIFO, so the subscription below reaches the router after the puts.
    settings["transport"]["unicast"] = {"qos": {"enabled": False}}
    stack, (world, uav0) = sessions(router, "world", "uav0")
    with stack, open_client(settings) as recorder:
        world_status = probe(world, world_key(run, "status"))
        world_actions = subscribe(world, action_key(run, 0))
        uav0_obs = subscribe(uav0, obs_key(run, 0))
        obs_publisher = outbound_publisher(world, obs_key(run, 0))
        action_publisher = outbound_publisher(uav0, action_key(run, 0))
        barrier = outbound_publisher(world, world_key(run, "events"))
        for publisher in (obs_publisher, action_publisher):
            wait_matched(publisher)

        present = probe_tokens(world, presence_keyexpr(run))
        for key in [obs_key(run, 0), action_key(run, 0), world_key(run, "status")]:
            recorder.put(key, b"forged", **OUTBOUND)
        forged = recorder.liveliness().declare_token(presence_key(run, 0))
        everything = subscribe(recorder, run_keyexpr(run))
        wait_matched(barrier)  # the router has handled the recorder's subscription, so its puts too

        obs_publisher.put(b"marker")
        assert uav0_obs.next() == (obs_key(run, 0), b"marker")
        action_publisher.put(b"marker")
        assert world_actions.next() == (action_key(run, 0), b"marker")
        assert uav0_obs.drained() == []
        assert received_keys({"status": world_status, "presence": present}) == {"status": set(), "presence": set()}
        forged.undeclare()
        # Two senders: the router may hand these to the recorder in either order.
        assert {everything.next() for _ in range(2)} == {(obs_key(run, 0), b"marker"), (action_key(run, 0), b"marker")}


def test_a_gateway_reads_its_uavs_actions_and_writes_its_telemetry_only(start_router):
    router = start_router(2, "--gateways")
    run = router.run
    stack, (world, uav0, gateway0, recorder) = sessions(router, "world", "uav0", "gateway0", "recorder")
    with stack:
        forbidden = [action_key(run, 1), obs_key(run, 0), telemetry_key(run, 0), world_key(run, "status")]
        denied = {expr: probe(gateway0, expr) for expr in [*forbidden, run_keyexpr(run)]}
        actions = subscribe(gateway0, action_key(run, 0))
        marker_publisher = outbound_publisher(world, action_key(run, 0))
        wait_matched(marker_publisher)  # only the gateway's own subscription can match it so far
        control = subscribe(recorder, run_keyexpr(run))
        publishers = [outbound_publisher(world, key) for key in forbidden]
        for publisher in publishers:
            wait_matched(publisher)
        for publisher in publishers:
            publisher.put(b"not for gateway0")
        flush(marker_publisher, str(marker_publisher.key_expr), actions)
        assert received_keys(denied) == {run_keyexpr(run): {action_key(run, 0)}, **{key: set() for key in forbidden}}
        assert [control.next()[0] for _ in range(4)] == forbidden

        action_publisher = outbound_publisher(uav0, action_key(run, 0))
        wait_matched(action_publisher)
        action_publisher.put(b"action of uav0")
        assert actions.next() == (action_key(run, 0), b"action of uav0")

        writes = [action_key(run, 0), telemetry_key(run, 1), obs_key(run, 0), world_key(run, "status")]
        heard = {key: probe(world, key) for key in writes}
        telemetry = subscribe(world, telemetry_key(run, 0))
        telemetry_publisher = outbound_publisher(gateway0, telemetry_key(run, 0))
        wait_matched(telemetry_publisher)
        for key in writes:
            gateway0.put(key, b"forged", **OUTBOUND)
        flush(telemetry_publisher, str(telemetry_publisher.key_expr), telemetry)
        assert received_keys(heard) == {key: set() for key in writes}


def test_central_sees_every_uav_only_when_enabled(start_router):
    router = start_router(2, "--central")
    run = router.run
    stack, (world, central, recorder) = sessions(router, "world", "central", "recorder")
    with stack:
        forbidden = [world_key(run, "status"), action_key(run, 0), telemetry_key(run, 1)]
        denied = {expr: probe(central, expr) for expr in [*forbidden, run_keyexpr(run)]}
        every_obs = subscribe(central, every_uav_keyexpr(run, "obs"))
        obs_publishers = [outbound_publisher(world, obs_key(run, i)) for i in range(2)]
        for publisher in obs_publishers:
            wait_matched(publisher)  # only central's subscription can match them so far
        control = subscribe(recorder, run_keyexpr(run))
        publishers = [outbound_publisher(world, key) for key in forbidden]
        for publisher in publishers:
            wait_matched(publisher)
        for publisher in publishers:
            publisher.put(b"not for central")
        obs_publishers[1].put(b"frame of uav1")
        assert every_obs.next() == (obs_key(run, 1), b"frame of uav1")
        flush(obs_publishers[0], str(obs_publishers[0].key_expr), every_obs)
        every_uav = {obs_key(run, 0), obs_key(run, 1)}
        assert received_keys(denied) == {run_keyexpr(run): every_uav, **{key: set() for key in forbidden}}
        assert every_obs.drained() == []
        assert [control.next()[0] for _ in range(4)] == [*forbidden, obs_key(run, 1)]

        world_actions = subscribe(world, action_key(run, 1))
        action_publisher = outbound_publisher(central, action_key(run, 1))
        wait_matched(action_publisher)
        action_publisher.put(b"action for uav1")
        assert world_actions.next() == (action_key(run, 1), b"action for uav1")

        present = watch(world, presence_keyexpr(run))
        tokens = [central.liveliness().declare_token(presence_key(run, i)) for i in range(2)]
        assert {present.next() for _ in tokens} == {(presence_key(run, i), b"") for i in range(2)}
        for token in tokens:
            token.undeclare()

    # The same credentials folder, now without --central: central's file is still there, but refused.
    assert router.stop() == 0
    plain = start_router(2, creds_dir=router.creds_dir)
    assert "central" not in plain.ready_line
    with pytest.raises(ConnectionError):
        plain.session("central")
    with plain.session("uav0"):
        pass


def test_router_exits_0_on_sigint(start_router_process):
    router = start_router_process(1)
    assert router.stop(signal.SIGINT) == 0


def test_router_reports_a_busy_port(start_router_process, tmp_path):
    router = start_router_process(1)
    port = int(router.endpoint.rsplit(":", 1)[1])
    with pytest.raises(RuntimeError, match="cannot start the router"):
        launch_router("t1", tmp_path / "other", 1, port=port)


def test_the_command_line_starts_no_thread_before_a_command_runs():
    # The router masks SIGINT/SIGTERM before Zenoh starts its threads; a thread started earlier (numpy's,
    # foxglove-sdk's, by an import while the parser is built) would take the signal instead, and the router
    # would exit 130 rather than 0.
    code = ("import os; from swarm.cli import build_parser; build_parser(); "
            "print(len(os.listdir('/proc/self/task')))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "1"
