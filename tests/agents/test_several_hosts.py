"""Several hosts for real: the router and the world in one network namespace, the agent in another, joined by a
veth pair. A fly session on `tiny` completes across them, and the agent's identity is still refused another
UAV's key and the world's. Needs root (as CI runs); skips, saying why, where namespaces cannot be made."""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests.agents.test_fly_cli import moving_policy

ROOT = Path(__file__).resolve().parents[2]
RUN = "hosts"
EPISODES = 3
WAIT_S = 120.0

LISTENER = r"""
import json, sys, time
from pathlib import Path
import zenoh
from swarm.fabric import keyspace, open_session

run, endpoint, creds = sys.argv[1], sys.argv[2], Path(sys.argv[3])
fifo = lambda: zenoh.handlers.FifoChannel(64)
with open_session("uav0", run, [endpoint], creds) as uav0, open_session("uav1", run, [endpoint], creds) as uav1, \
        open_session("recorder", run, [endpoint], creds) as recorder:
    denied = {expr: uav0.declare_subscriber(expr, fifo()) for expr in
              (keyspace.obs_key(run, 1), keyspace.world_key(run, "status"), keyspace.run_keyexpr(run))}
    own = uav0.declare_subscriber(keyspace.obs_key(run, 0), fifo())
    uav1_own = uav1.declare_subscriber(keyspace.obs_key(run, 1), fifo())
    control = recorder.declare_subscriber(keyspace.run_keyexpr(run), fifo())
    print("subscribed", flush=True)
    got, deadline = [], time.monotonic() + 60
    while len(got) < 2 and time.monotonic() < deadline:
        sample = own.try_recv()
        if sample is None:
            time.sleep(0.01)
        else:
            got.append(sample.payload.to_bytes().decode())
    time.sleep(0.5)  # the controls' samples came before the markers; their callbacks may still be queueing them

    def keys(subscriber):
        found = []
        while (sample := subscriber.try_recv()) is not None:
            found.append(str(sample.key_expr))
        return sorted(set(found))

    print(json.dumps({"markers": got, "denied": {expr: keys(sub) for expr, sub in denied.items()},
                      "uav1": keys(uav1_own), "control": keys(control)}), flush=True)
"""

PUBLISHER = r"""
import sys
from pathlib import Path
import zenoh
from swarm.fabric import keyspace, open_session, wait_matched

run, endpoint, creds = sys.argv[1], sys.argv[2], Path(sys.argv[3])
options = {"congestion_control": zenoh.CongestionControl.BLOCK, "allowed_destination": zenoh.Locality.REMOTE}
with open_session("world", run, [endpoint], creds) as world:
    keys = [keyspace.obs_key(run, 1), keyspace.world_key(run, "status"), keyspace.obs_key(run, 0)]
    publishers = [world.declare_publisher(key, **options) for key in keys]
    for publisher in publishers:
        assert wait_matched(publisher, 30.0), publisher.key_expr
    publishers[0].put(b"not for uav0")
    publishers[1].put(b"not for uav0")
    publishers[2].put(b"marker-1")
    publishers[2].put(b"marker-2")
print("published", flush=True)
"""


def ip(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(["ip", *args], capture_output=True, text=True, timeout=30)


@pytest.fixture
def hosts():
    """Two namespaces joined by a veth pair: (name, address) of the router's host and of the agent's host."""
    if os.geteuid() != 0:
        pytest.skip("network namespaces need root")
    if shutil.which("ip") is None:
        pytest.skip("no `ip` command (iproute2) to make network namespaces")
    tag = os.getpid()
    a, b = f"swha{tag}", f"swhb{tag}"
    subnet = f"10.{200 + tag % 50}.{tag // 50 % 250}"
    made = []
    try:
        for name in (a, b):
            done = ip("netns", "add", name)
            if done.returncode != 0:
                pytest.skip(f"cannot make a network namespace: {done.stderr.strip()}")
            made.append(name)
        steps = [
            ("link", "add", f"swva{tag}", "type", "veth", "peer", "name", f"swvb{tag}"),
            ("link", "set", f"swva{tag}", "netns", a),
            ("link", "set", f"swvb{tag}", "netns", b),
            ("-n", a, "addr", "add", f"{subnet}.1/24", "dev", f"swva{tag}"),
            ("-n", b, "addr", "add", f"{subnet}.2/24", "dev", f"swvb{tag}"),
            ("-n", a, "link", "set", f"swva{tag}", "up"),
            ("-n", b, "link", "set", f"swvb{tag}", "up"),
            ("-n", a, "link", "set", "lo", "up"),
            ("-n", b, "link", "set", "lo", "up"),
        ]
        for step in steps:
            done = ip(*step)
            if done.returncode != 0:
                pytest.skip(f"cannot join the namespaces (ip {' '.join(step)}): {done.stderr.strip()}")
        yield (a, f"{subnet}.1"), (b, f"{subnet}.2")
    finally:
        for name in made:
            ip("netns", "del", name)  # its end of the veth pair goes with it


class Host:
    """Processes started in one namespace, stopped by their PIDs at the end."""

    def __init__(self, netns: str, logs: Path) -> None:
        self.netns, self.logs, self.started = netns, logs, []

    def start(self, name: str, *args: str) -> subprocess.Popen:
        log = open(self.logs / f"{name}.log", "w")  # noqa: SIM115 - closed with the process
        process = subprocess.Popen(["ip", "netns", "exec", self.netns, sys.executable, *args], cwd=ROOT,
                                   stdout=subprocess.PIPE, stderr=log, text=True)
        self.started.append((process, log))
        return process

    def swarm(self, name: str, *args: str) -> subprocess.Popen:
        return self.start(name, "-m", "swarm.cli", *args)

    def stop_all(self) -> None:
        for process, log in self.started:
            if process.poll() is None:
                process.send_signal(signal.SIGTERM)
                try:
                    process.wait(timeout=15)
                except subprocess.TimeoutExpired:
                    process.kill()
                    process.wait()
            log.close()


def read_until(process: subprocess.Popen, pattern: str, timeout: float = WAIT_S) -> tuple[str, list[str]]:
    """The first stdout line matching ``pattern`` (and the lines before it); fails if the process ends first."""
    lines, deadline = [], time.monotonic() + timeout
    while time.monotonic() < deadline:
        line = process.stdout.readline()
        if not line:
            break
        lines.append(line.rstrip("\n"))
        if re.search(pattern, line):
            return lines[-1], lines
    raise AssertionError(f"no line matching {pattern!r}; got {lines}, exit status {process.poll()}")


def test_a_fly_session_across_two_hosts_and_the_access_control_between_them(hosts, tmp_path):
    (router_ns, router_ip), (agent_ns, agent_ip) = hosts
    policy = moving_policy(tmp_path / "policies") / "uav0.pt"
    creds = tmp_path / "creds"
    endpoint = f"tcp/{router_ip}:7447"
    logs = tmp_path / "logs"
    logs.mkdir()
    world_host, agent_host = Host(router_ns, logs), Host(agent_ns, logs)
    try:
        router = world_host.swarm("router", "router", "--run", RUN, "--agents", "2", "--listen", endpoint,
                                  "--creds-dir", str(creds))
        read_until(router, r"^ready:", timeout=30)
        # The router's address is reachable only over the veth pair: the agent's host has no other way to it.
        route = ip("-n", agent_ns, "route", "get", router_ip).stdout
        assert re.search(rf"\bdev swvb{os.getpid()}\b.*\bsrc {re.escape(agent_ip)}\b", route), route
        connect = ["--connect", endpoint, "--creds-dir", str(creds)]
        agent = agent_host.swarm("agent", "agent", "--uav", "0", "--run", RUN, "--mode", "fly", "--policy",
                                 str(policy), "--world-timeout-s", "60", *connect)
        read_until(agent, r"^ready: agent uav0")
        world = world_host.swarm("world", "world", "serve", "--run", RUN, "--scenario", "tiny", "--episodes",
                                 str(EPISODES), *connect)
        end, _ = read_until(world, r"^world: \d+ steps")
        assert world.wait(timeout=30) == 0
        steps, episodes, missed = map(int, re.search(
            r"world: (\d+) steps, (\d+) episodes, \d+ successes, (\d+) missed actions", end).groups())
        assert episodes == EPISODES and steps >= EPISODES and missed == 0, end
        agent.send_signal(signal.SIGTERM)
        said, _ = read_until(agent, r"^agent uav0: ", timeout=30)
        assert agent.wait(timeout=30) == 0
        observations, actions = map(int, re.search(r"(\d+) observations, (\d+) actions", said).groups())
        assert (observations, actions) == (steps + EPISODES, steps)  # no action answers an episode's last frame

        # The access control holds across the hosts: uav0 gets nothing of uav1's key or of the world's.
        listener = agent_host.start("listener", "-c", LISTENER, RUN, endpoint, str(creds))
        read_until(listener, r"^subscribed", timeout=60)
        publisher = world_host.start("publisher", "-c", PUBLISHER, RUN, endpoint, str(creds))
        read_until(publisher, r"^published", timeout=60)
        result = json.loads(read_until(listener, r"^\{", timeout=90)[0])
        obs0, obs1 = f"swarm/{RUN}/uav/0/obs", f"swarm/{RUN}/uav/1/obs"
        status = f"swarm/{RUN}/world/status"
        assert result["markers"] == ["marker-1", "marker-2"]
        assert result["denied"] == {obs1: [], status: [], f"swarm/{RUN}/**": [obs0]}
        # The refused samples were really sent and routed: uav1 and the recorder got them.
        assert result["uav1"] == [obs1] and result["control"] == sorted([obs0, obs1, status])
    finally:
        agent_host.stop_all()
        world_host.stop_all()
