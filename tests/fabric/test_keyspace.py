from __future__ import annotations

import pytest
import zenoh

from swarm.fabric import keyspace


def test_keys_of_a_run():
    assert keyspace.obs_key("r1", 0) == "swarm/r1/uav/0/obs"
    assert keyspace.action_key("r1", 2) == "swarm/r1/uav/2/action"
    assert keyspace.telemetry_key("r1", 1) == "swarm/r1/uav/1/telemetry"
    assert keyspace.world_key("r1", "status") == "swarm/r1/world/status"
    assert keyspace.run_keyexpr("r1") == "swarm/r1/**"
    assert keyspace.every_uav_keyexpr("r1", "obs") == "swarm/r1/uav/*/obs"
    assert keyspace.presence_key("r1", 4) == "swarm/r1/uav/4/presence"
    assert keyspace.presence_keyexpr("r1") == "swarm/r1/uav/*/presence"


@pytest.mark.parametrize(
    "key, uav",
    [
        ("swarm/r1/uav/4/presence", 4),
        ("swarm/r1/uav/04/presence", None),
        ("swarm/r1/uav/x/presence", None),
        ("swarm/r1/uav/4/obs", None),
        ("swarm/r2/uav/4/presence", None),
        ("xswarm/r1/uav/4/presence", None),
        ("swarm/r1/uav/4/presence/more", None),
    ],
)
def test_parse_presence_key(key, uav):
    assert keyspace.parse_presence_key(key, "r1") == uav


def test_every_key_is_a_canonical_zenoh_key_inside_its_run():
    run = "exp-1.b_2"
    keys = [keyspace.uav_key(run, i, ch) for i in range(3) for ch in keyspace.UAV_CHANNELS]
    keys += [keyspace.world_key(run, topic) for topic in keyspace.WORLD_TOPICS]
    everything = zenoh.KeyExpr(keyspace.run_keyexpr(run))
    for key in keys:
        assert str(zenoh.KeyExpr(key)) == key
        assert everything.includes(key)
    assert not everything.includes(keyspace.obs_key("other", 0))
    assert zenoh.KeyExpr(keyspace.every_uav_keyexpr(run, "action")).includes(keyspace.action_key(run, 7))


@pytest.mark.parametrize(
    "run", ["", "a/b", "a*", "a$b", "what?", "#1", "@admin", "a b", "tab\t", "new\nline", ".", "..", "x" * 65]
)
def test_bad_run_names_are_refused(run):
    with pytest.raises(ValueError):
        keyspace.validate_run_name(run)
    with pytest.raises(ValueError):
        keyspace.obs_key(run, 0)


def test_a_leading_at_would_hide_the_run_from_wildcards():
    # The reason '@' is refused: Zenoh treats such a chunk as verbatim.
    assert not zenoh.KeyExpr("swarm/**").includes("swarm/@admin/uav/0/obs")


@pytest.mark.parametrize("uav", [-1, True, 1.0, "0"])
def test_bad_uav_indices_are_refused(uav):
    with pytest.raises(ValueError):
        keyspace.obs_key("r1", uav)


def test_unknown_channels_and_topics_are_refused():
    with pytest.raises(ValueError):
        keyspace.uav_key("r1", 0, "secret")
    with pytest.raises(ValueError):
        keyspace.world_key("r1", "uav")
    with pytest.raises(ValueError):
        keyspace.every_uav_keyexpr("r1", "**")
