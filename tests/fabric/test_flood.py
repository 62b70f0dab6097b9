"""A flood of one agent's own action key is dropped at the router: what reaches the world stays within the limit.

A router as the world runs it (its own session, the run's access control and action limits) takes actions on
the world's own intake; a separate process with uav0's credentials floods valid actions on its own key as fast
as it can for a fixed time and exits; uav1 sends at a legitimate rate meanwhile. The world's intake counts what
reached it. The speed of the world under a flood is `swarm bench chaos`'s, not a test's.
"""

from __future__ import annotations

import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from swarm.fabric import codec, keyspace, open_session
from swarm.fabric.limits import DEFAULT_ACTION_MAX_BYTES, DEFAULT_ACTION_RATE_HZ, RATE_ENV, action_limits
from swarm.fabric.router import RouterConfig, open_router, router_settings
from tests.fabric.router_harness import OUTBOUND, free_port, wait_matched

RUN = "floodrun"
RATE_HZ = 50.0
FLOOD_S = 1.5
LEGIT_HZ = 20.0

FLOODER = textwrap.dedent("""
    import sys, time
    from pathlib import Path
    import zenoh
    from swarm.fabric import codec, keyspace, open_session
    run, endpoint, creds, seconds = sys.argv[1], sys.argv[2], Path(sys.argv[3]), float(sys.argv[4])
    with open_session("uav0", run, [endpoint], creds) as session:
        pub = session.declare_publisher(keyspace.action_key(run, 0), congestion_control=zenoh.CongestionControl.BLOCK)
        deadline = time.monotonic() + 5.0
        while not pub.matching_status.matching and time.monotonic() < deadline:
            time.sleep(0.01)
        sent, end = 0, time.monotonic() + seconds
        while time.monotonic() < end:
            sent += 1
            pub.put(codec.encode_action(codec.Action(run=run, stream=7, episode=0, step=sent, seq=sent, action=0)))
        print(sent, flush=True)
""")


def test_action_limits_sections() -> None:
    limits = action_limits(RUN, 2)
    rules = limits["downsampling"][0]["rules"]
    assert [rule["key_expr"] for rule in rules] == [keyspace.action_key(RUN, i) for i in range(2)]
    assert {rule["freq"] for rule in rules} == {DEFAULT_ACTION_RATE_HZ}
    assert limits["low_pass_filter"][0]["size_limit"] == DEFAULT_ACTION_MAX_BYTES
    assert action_limits(RUN, 1, rate_hz=0, max_bytes=None) == {}
    with pytest.raises(ValueError):
        action_limits(RUN, 1, rate_hz=-1.0)


def test_the_rate_limit_is_asked_for_and_the_size_limit_is_on(tmp_path: Path, monkeypatch) -> None:
    monkeypatch.delenv(RATE_ENV, raising=False)
    settings, _ = router_settings(RouterConfig(run=RUN, agents=1, creds_dir=tmp_path))
    assert "downsampling" not in settings
    assert settings["low_pass_filter"][0]["size_limit"] == DEFAULT_ACTION_MAX_BYTES
    monkeypatch.setenv(RATE_ENV, "250")
    settings, _ = router_settings(RouterConfig(run=RUN, agents=1, creds_dir=tmp_path))
    assert settings["downsampling"][0]["rules"][0]["freq"] == 250.0
    settings, _ = router_settings(RouterConfig(run=RUN, agents=1, creds_dir=tmp_path, action_rate_hz=0))
    assert "downsampling" not in settings
    monkeypatch.setenv(RATE_ENV, "fast")
    with pytest.raises(ValueError, match=RATE_ENV):
        router_settings(RouterConfig(run=RUN, agents=1, creds_dir=tmp_path))


def test_flood_is_dropped_at_the_router(tmp_path: Path) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    cfg = RouterConfig(run=RUN, agents=2, creds_dir=tmp_path, listen=(endpoint,), action_rate_hz=RATE_HZ)
    world, _ = open_router(cfg)
    with world:
        intakes = [codec.action_intake(RUN) for _ in range(2)]
        subs = [world.declare_subscriber(keyspace.action_key(RUN, i), intakes[i].callback(lambda msg: None))
                for i in range(2)]
        flooder = subprocess.Popen(
            [sys.executable, "-c", FLOODER, RUN, endpoint, str(tmp_path), str(FLOOD_S)],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        )
        with open_session("uav1", RUN, [endpoint], tmp_path) as agent:
            pub = agent.declare_publisher(keyspace.action_key(RUN, 1), **OUTBOUND)
            wait_matched(pub)
            legit = 0
            end = time.monotonic() + FLOOD_S
            while time.monotonic() < end:
                legit += 1
                action = codec.Action(run=RUN, stream=3, episode=0, step=legit, seq=legit, action=1)
                pub.put(codec.encode_action(action))
                time.sleep(1.0 / LEGIT_HZ)
            out, err = flooder.communicate(timeout=20)
            assert flooder.returncode == 0, err
            time.sleep(0.3)
        sent = int(out.split()[-1])
        flood, normal = intakes[0].counts, intakes[1].counts
        for sub in subs:
            sub.undeclare()
    # The flood did flood (far above the limit), and what reached the world is within the limit: at most one
    # message per 1/RATE_HZ of the sender's connected time, which is at most its flood time plus its start.
    assert sent > 10 * RATE_HZ * FLOOD_S, sent
    assert 0 < flood.received <= RATE_HZ * (FLOOD_S + 1.0), (flood, sent)
    assert flood.accepted == flood.received
    # The legitimate sender, below the limit, lost nothing.
    assert normal.received == normal.accepted == legit


def test_oversized_action_is_dropped_at_the_router(tmp_path: Path) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    cfg = RouterConfig(run=RUN, agents=1, creds_dir=tmp_path, listen=(endpoint,), action_max_bytes=200)
    world, _ = open_router(cfg)
    with world:
        intake = codec.action_intake(RUN)
        sub = world.declare_subscriber(keyspace.action_key(RUN, 0), intake.callback(lambda msg: None))
        with open_session("uav0", RUN, [endpoint], tmp_path) as agent:
            pub = agent.declare_publisher(keyspace.action_key(RUN, 0), **OUTBOUND)
            wait_matched(pub)
            pub.put(b"x" * 400)
            time.sleep(0.05)  # past the rate limit's minimum gap, which the long message may have started
            pub.put(codec.encode_action(codec.Action(run=RUN, stream=1, episode=0, step=0, seq=1, action=0)))
            deadline = time.monotonic() + 5.0
            while intake.counts.received < 1 and time.monotonic() < deadline:
                time.sleep(0.01)
            time.sleep(0.2)
        counts = intake.counts
        sub.undeclare()
    assert counts.received == counts.accepted == 1, counts
