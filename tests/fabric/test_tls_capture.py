"""What an eavesdropper on the link between two hosts sees: the router (and the world) in one network namespace, a
UAV's agent in another, joined by a veth pair, and a raw capture of every frame on the agent's end of the pair. Over
plain TCP the capture holds the camera frame's bytes and the run's keys; with --tls it holds none of them, nor the
agent's password, though the encrypted frame crossed. Needs root (as CI runs); skips, saying why, where namespaces
cannot be made."""

from __future__ import annotations

import json
import os
import struct
from pathlib import Path

import numpy as np

from tests.agents.test_several_hosts import Host, hosts, read_until  # noqa: F401 - hosts is a fixture

RUN = "cap"
FRAME_SHAPE = (84, 84, 3)
SLICES = 24
"""Pieces of the frame looked for in the capture, 48 bytes each, spread over it."""

CAPTURE = r"""
import signal, socket, struct, sys
iface, out = sys.argv[1], sys.argv[2]
sock = socket.socket(socket.AF_PACKET, socket.SOCK_RAW, socket.htons(0x0003))  # every frame, both ways
sock.bind((iface, 0))
sock.settimeout(0.1)
stopped = []
signal.signal(signal.SIGTERM, lambda *_: stopped.append(1))
print("capturing", flush=True)
with open(out, "wb") as file:
    while not stopped:
        try:
            packet = sock.recv(1 << 18)
        except (TimeoutError, InterruptedError):
            continue
        file.write(struct.pack("!I", len(packet)) + packet)
"""

SUBSCRIBER = r"""
import sys, time
from pathlib import Path
import zenoh
from swarm.fabric import keyspace, open_session
run, endpoint, creds = sys.argv[1], sys.argv[2], Path(sys.argv[3])
with open_session("uav0", run, [endpoint], creds) as uav0:
    frames = uav0.declare_subscriber(keyspace.obs_key(run, 0), zenoh.handlers.FifoChannel(8))
    print("subscribed", flush=True)
    sample = frames.recv()
    print(f"received {len(sample.payload.to_bytes())}", flush=True)
"""

PUBLISHER = r"""
import sys
from pathlib import Path
import numpy as np
import zenoh
from swarm.fabric import codec, keyspace, open_session, wait_matched
run, endpoint, creds, frame_file = sys.argv[1], sys.argv[2], Path(sys.argv[3]), sys.argv[4]
frame = np.load(frame_file)
with open_session("world", run, [endpoint], creds) as world:
    publisher = world.declare_publisher(keyspace.obs_key(run, 0), congestion_control=zenoh.CongestionControl.BLOCK)
    assert wait_matched(publisher, 30.0)
    publisher.put(codec.encode_observation(codec.Observation(run, 1, 0, 0, 1, 0.0, False, False, frame, run_step=0)))
print("published", flush=True)
"""


def packets(path: Path) -> list[bytes]:
    data, found, at = path.read_bytes(), [], 0
    while at + 4 <= len(data):
        (size,) = struct.unpack_from("!I", data, at)
        found.append(data[at + 4: at + 4 + size])
        at += 4 + size
    return found


def send_a_frame(router_host: Host, agent_host: Host, router_ip: str, agent_iface: str, folder: Path,
                 tls: bool) -> tuple[list[bytes], bytes, str]:
    """Route one observation from the world (router's host) to uav0 (agent's host) over plain TCP or mutual TLS,
    capturing the agent's end of the link; the captured frames, the frame sent, uav0's password."""
    folder.mkdir()
    creds, flags = folder / "creds", ["--tls"] if tls else []
    endpoint = f"{'tls' if tls else 'tcp'}/{router_ip}:7447"
    frame = np.random.default_rng(7).integers(0, 256, FRAME_SHAPE, dtype=np.uint8)
    np.save(folder / "frame.npy", frame)
    router = router_host.swarm(f"router-{tls}", "router", "--run", RUN, "--agents", "1", "--listen", endpoint,
                               "--creds-dir", str(creds), *flags)
    read_until(router, r"^ready:", timeout=30)
    capture = agent_host.start(f"capture-{tls}", "-c", CAPTURE, agent_iface, str(folder / "capture.bin"))
    read_until(capture, r"^capturing", timeout=30)
    subscriber = agent_host.start(f"subscriber-{tls}", "-c", SUBSCRIBER, RUN, endpoint, str(creds))
    read_until(subscriber, r"^subscribed", timeout=60)
    publisher = router_host.start(f"publisher-{tls}", "-c", PUBLISHER, RUN, endpoint, str(creds),
                                  str(folder / "frame.npy"))
    read_until(publisher, r"^published", timeout=60)
    received, _ = read_until(subscriber, r"^received \d+", timeout=60)
    assert int(received.split()[1]) > frame.nbytes
    for process in (subscriber, publisher):
        assert process.wait(timeout=30) == 0
    capture.terminate()
    capture.wait(timeout=30)
    password = json.loads((creds / "uav0.json").read_text())["password"]
    return packets(folder / "capture.bin"), frame.tobytes(), password


def pieces(frame: bytes) -> list[bytes]:
    step = len(frame) // SLICES
    return [frame[i * step: i * step + 48] for i in range(SLICES)]


def test_a_capture_between_two_hosts_shows_frames_without_tls_and_nothing_with_it(hosts, tmp_path):  # noqa: F811
    (router_ns, router_ip), (agent_ns, _) = hosts
    agent_iface = f"swvb{os.getpid()}"
    logs = tmp_path / "logs"
    logs.mkdir()
    router_host, agent_host = Host(router_ns, logs), Host(agent_ns, logs)
    key = f"swarm/{RUN}/uav/0/obs".encode()
    try:
        plain, frame, _ = send_a_frame(router_host, agent_host, router_ip, agent_iface, tmp_path / "plain", False)
        router_host.stop_all()
        agent_host.stop_all()
        router_host.started, agent_host.started = [], []
        # The control: over plain TCP an eavesdropper reads the frame and the keys.
        found = [piece for piece in pieces(frame) if any(piece in packet for packet in plain)]
        assert len(found) >= SLICES // 2, f"only {len(found)} of {SLICES} pieces of the frame in the plain capture"
        assert any(key in packet for packet in plain)

        secret, frame, password = send_a_frame(router_host, agent_host, router_ip, agent_iface, tmp_path / "tls",
                                               True)
        assert sum(len(packet) for packet in secret) > len(frame)  # the frame crossed, encrypted
        assert not [piece for piece in pieces(frame) if any(piece in packet for packet in secret)]
        assert not any(key in packet for packet in secret)
        assert not any(password.encode() in packet for packet in secret)
    finally:
        agent_host.stop_all()
        router_host.stop_all()
