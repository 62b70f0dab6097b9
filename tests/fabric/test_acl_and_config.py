"""Grants, the router's ACL section, credentials on disk and the Zenoh settings (no router started)."""

from __future__ import annotations

import os
import stat
import subprocess
import sys
from pathlib import Path

import pytest
import zenoh

from swarm import fabric
from swarm.fabric import acl, credentials
from swarm.fabric.session import lowlatency_fits

ROOT = Path(__file__).resolve().parents[2]


def grants_by_role(**flags) -> dict[str, acl.Grant]:
    return {grant.role: grant for grant in acl.run_grants("r1", 3, **flags)}


def test_roles_of_a_run():
    assert list(grants_by_role()) == ["world", "uav0", "uav1", "uav2", "recorder"]
    assert list(grants_by_role(gateways=True, central=True))[-4:] == ["gateway0", "gateway1", "gateway2", "central"]
    with pytest.raises(ValueError):
        acl.run_grants("r1", 0)


def test_grants():
    grants = grants_by_role(gateways=True, central=True)
    presence = ("swarm/r1/uav/*/presence",)
    assert grants["world"] == acl.Grant("world", ("swarm/r1/**",), ("swarm/r1/**",), watch=presence)
    assert grants["uav1"] == acl.Grant(
        "uav1", ("swarm/r1/uav/1/obs",), ("swarm/r1/uav/1/action",), token=("swarm/r1/uav/1/presence",)
    )
    assert grants["recorder"] == acl.Grant("recorder", ("swarm/r1/**",), (), watch=presence)
    assert grants["gateway2"] == acl.Grant(
        "gateway2", ("swarm/r1/uav/2/action", "swarm/r1/world/events"), ("swarm/r1/uav/2/telemetry",)
    )
    assert grants["central"] == acl.Grant(
        "central", ("swarm/r1/uav/*/obs",), ("swarm/r1/uav/*/action",), token=presence
    )


def test_access_control_section_translates_each_grant_into_flows():
    section = acl.access_control(acl.run_grants("r1", 2))
    assert section["enabled"] is True and section["default_permission"] == "deny"
    rules = {rule["id"]: rule for rule in section["rules"]}
    assert all(rule["permission"] == "allow" for rule in rules.values())
    flows = {
        (rule["flows"][0], rule["messages"][0], key)
        for rule_id in next(p["rules"] for p in section["policies"] if p["subjects"] == ["uav0"])
        for rule in [rules[rule_id]]
        for key in rule["key_exprs"]
    }
    assert flows == {
        ("ingress", "declare_subscriber", "swarm/r1/uav/0/obs"),  # its subscription is accepted
        ("egress", "put", "swarm/r1/uav/0/obs"),  # its observations are forwarded to it
        ("ingress", "put", "swarm/r1/uav/0/action"),  # its actions are accepted
        ("egress", "declare_subscriber", "swarm/r1/uav/0/action"),  # it learns the world listens
        ("ingress", "liveliness_token", "swarm/r1/uav/0/presence"),  # it shows it is up
    }
    recorder = next(p["rules"] for p in section["policies"] if p["subjects"] == ["recorder"])
    assert {rules[r]["flows"][0] + " " + rules[r]["messages"][0] for r in recorder} == {
        "ingress declare_subscriber",
        "egress put",
        "ingress declare_liveliness_subscriber",
        "egress liveliness_token",
    }
    assert {s["id"]: s["usernames"] for s in section["subjects"]} == {
        "world": ["world"],
        "uav0": ["uav0"],
        "uav1": ["uav1"],
        "recorder": ["recorder"],
    }


def test_matrix():
    table = acl.access_matrix("r1", acl.run_grants("r1", 2, central=True), acl.matrix_keys("r1", 2))
    rows = {row[0]: dict(zip(table[0][1:], row[1:], strict=True)) for row in table[1:]}
    assert rows["uav/0/obs"] == {"world": "pub+sub", "uav0": "sub", "uav1": "-", "recorder": "sub", "central": "sub"}
    assert rows["uav/1/action"] == {"world": "pub+sub", "uav0": "-", "uav1": "pub", "recorder": "sub", "central": "pub"}
    assert rows["world/status"] == {"world": "pub+sub", "uav0": "-", "uav1": "-", "recorder": "sub", "central": "-"}
    assert rows["uav/1/presence"] == {
        "world": "pub+sub+watch",
        "uav0": "-",
        "uav1": "token",
        "recorder": "sub+watch",
        "central": "token",
    }


def test_print_acl_command():
    out = subprocess.run(
        [sys.executable, "-m", "swarm.cli", "router", "--print-acl", "--agents", "3", "--gateways"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        check=True,
    ).stdout
    lines = out.splitlines()
    assert lines[1].split() == ["key", "world", "uav0", "uav1", "uav2", "recorder", "gateway0", "gateway1", "gateway2"]
    assert lines[3].split() == ["uav/0/action", "pub+sub", "pub", "-", "-", "sub", "sub", "-", "-"]
    assert lines[4].split() == ["uav/0/telemetry", "pub+sub", "-", "-", "-", "sub", "pub", "-", "-"]
    assert len(lines) == 2 + 3 * 4 + 4


def mode(path) -> int:
    return stat.S_IMODE(os.stat(path).st_mode)


def test_credentials_are_private_and_kept(tmp_path):
    folder = tmp_path / "run" / "creds"
    first = credentials.ensure_credentials(folder, "r1", ["world", "uav0", "uav1"])
    assert mode(folder) == 0o700
    assert sorted(p.name for p in folder.iterdir()) == ["uav0.json", "uav1.json", "usrpwd.txt", "world.json"]
    assert all(mode(p) == 0o600 for p in folder.iterdir())
    assert first["uav0"].user == "uav0" and len(first["uav0"].password) >= 32
    assert len({c.password for c in first.values()}) == 3
    lines = credentials.dictionary_file(folder).read_text().splitlines()
    assert lines == [f"{c.user}:{c.password}" for c in first.values()]

    again = credentials.ensure_credentials(folder, "r1", ["world", "uav0"])
    assert again == {role: first[role] for role in ("world", "uav0")}
    assert len(credentials.dictionary_file(folder).read_text().splitlines()) == 2  # uav1 is left out
    assert credentials.load_credentials(folder, "uav1", "r1") == first["uav1"]


def test_credentials_refuse_other_runs_and_open_files(tmp_path):
    credentials.ensure_credentials(tmp_path, "r1", ["uav0"])
    with pytest.raises(ValueError, match="belongs to run"):
        credentials.ensure_credentials(tmp_path, "r2", ["uav0"])
    with pytest.raises(FileNotFoundError):
        credentials.load_credentials(tmp_path, "uav1", "r1")
    os.chmod(credentials.role_file(tmp_path, "uav0"), 0o644)
    with pytest.raises(ValueError, match="chmod 600"):
        credentials.load_credentials(tmp_path, "uav0", "r1")


def test_router_and_client_settings(tmp_path):
    router = fabric.router_config(
        listen=["tcp/127.0.0.1:7447"], dictionary_file=tmp_path / "usrpwd.txt", access_control={"enabled": True}
    )
    assert router["mode"] == "router"
    assert router["listen"]["endpoints"] == ["tcp/127.0.0.1:7447"]
    assert router["scouting"]["multicast"]["enabled"] is False
    assert router["transport"]["auth"]["usrpwd"] == {"dictionary_file": str((tmp_path / "usrpwd.txt").resolve())}
    assert router["access_control"] == {"enabled": True}

    creds = credentials.Credentials(run="r1", role="uav0", user="uav0", password="p")
    client = fabric.client_config(connect=["tcp/10.0.0.2:7447"], credentials=creds)
    assert client["mode"] == "client"
    assert client["connect"]["endpoints"] == ["tcp/10.0.0.2:7447"]
    assert client["scouting"]["multicast"]["enabled"] is False
    assert client["transport"]["auth"]["usrpwd"] == {"user": "uav0", "password": "p"}
    assert isinstance(fabric.zenoh_config(client), zenoh.Config)


def test_the_low_latency_transport_is_asked_for_by_clients_and_offered_by_a_router_whose_frames_fit(tmp_path):
    creds = credentials.Credentials(run="r1", role="uav0", user="uav0", password="p")
    low = {"lowlatency": True, "qos": {"enabled": False}}
    assert fabric.client_config(connect=["tcp/10.0.0.2:7447"], credentials=creds)["transport"]["unicast"] == low
    plain = fabric.router_config(listen=["tcp/127.0.0.1:7447"], dictionary_file=tmp_path / "d", access_control={})
    assert "unicast" not in plain["transport"]
    offered = fabric.router_config(listen=["tcp/127.0.0.1:7447"], dictionary_file=tmp_path / "d", access_control={},
                                   lowlatency=True)
    assert offered["transport"]["unicast"] == low and isinstance(fabric.zenoh_config(offered), zenoh.Config)
    # No fragmentation on such a link: only frames that fit one batch with room for the header.
    assert lowlatency_fits((84, 84, 3)) and lowlatency_fits((128, 128, 3))
    assert not lowlatency_fits((160, 160, 3))


def test_full_router_settings_are_accepted_by_zenoh(tmp_path):
    section = acl.access_control(acl.run_grants("r1", 3, gateways=True, central=True))
    settings = fabric.router_config(listen=["tcp/127.0.0.1:0"], dictionary_file=tmp_path / "d", access_control=section)
    assert isinstance(fabric.zenoh_config(settings), zenoh.Config)


@pytest.mark.parametrize("endpoints", [[], "tcp/127.0.0.1:7447", ["127.0.0.1:7447"], ["tcp/"]])
def test_bad_endpoints_are_refused(endpoints):
    creds = credentials.Credentials(run="r1", role="uav0", user="uav0", password="p")
    with pytest.raises(ValueError):
        fabric.client_config(connect=endpoints, credentials=creds)
