"""Live view cost: steps/s of a fly-mode session with `swarm view` and a connected Foxglove client, over without.

Each repeat runs the same fly-mode session (scenario, seed, policies, steps) twice, without a viewer and with a
viewer started as `swarm launch --view` starts it (which of the two goes first alternates between repeats), and a
Foxglove WebSocket client (bench/foxglove_client.py) in this process subscribed to every channel it advertises. Both
sessions are recorded, as fly mode records by default, so the ratio is the viewer's own cost. steps/s is the world's
stepping rate between its first and last status messages that report steps. Reported: the median ``view_ratio``
(goal >= 0.95); ``latency_p50_ms`` and ``latency_p95_ms`` (goal <= 50) from the world's publication (the router's
timestamp of a camera frame, which the viewer serves as the frame's log time) to the frame's arrival at the client,
over every camera frame the client got, and ``viewer_send_p95_ms`` (worst repeat) to the frame's hand-over to the
server, as the viewer measures it; ``dropped_at_viewer`` (samples the viewer's bounded queue dropped, worst repeat);
then the last viewed session's recording is served as `swarm replay --view` serves it and sought ``--seeks`` times
to random times: ``seek_max_s`` and ``seek_p50_s`` (goal <= 1 s) from the seek request to the first message at or
after the time sought, at the client (the city scene, sent at once on a seek, is not counted).
``viewer_cpu_ms_per_step``: the viewer process's CPU time per world step while the world stepped, a cost that a busy
machine does not blur as it blurs rates.
"""

from __future__ import annotations

import argparse
import random
import re
import statistics
import tempfile
import threading
import time
from pathlib import Path
from typing import Any


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--scenario", default="s1", help="scenario (default: s1, 3 UAVs)")
    parser.add_argument("--steps", type=int, default=600, help="world steps per session")
    parser.add_argument("--repeats", type=int, default=4, help="pairs of sessions; the median ratio is reported")
    parser.add_argument("--seeks", type=int, default=20, help="seeks in the served recording")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--policy-dir", type=Path, default=None, help="folder with uav<i>.pt (default: untrained)")
    parser.add_argument("--out", type=Path, default=None, help="keep run folders and recordings here")


def run(args: argparse.Namespace) -> dict[str, Any]:
    from bench.record import _untrained_policies
    from world import load_scenario

    if args.steps < 10 or args.repeats < 1 or args.seeks < 1:
        raise ValueError("--steps must be >= 10, --repeats and --seeks >= 1")
    agents = load_scenario(args.scenario).n_uavs
    with tempfile.TemporaryDirectory(prefix="bench-view-") as scratch:
        work = Path(args.out or scratch)
        policies = args.policy_dir or _untrained_policies(work / "policies", args.scenario, args.seed)
        plain, viewed, ratios, latencies, dropped, send_p95, cpu = [], [], [], [], [], [], []
        for repeat in range(args.repeats):
            # Alternating which kind goes first, so that a drift in the machine's load favours neither.
            if repeat % 2:
                rate_view, seen = _session(args, agents, policies, work / f"view-{repeat}", view=True)
            rate_plain, _ = _session(args, agents, policies, work / f"plain-{repeat}", view=False)
            if not repeat % 2:
                rate_view, seen = _session(args, agents, policies, work / f"view-{repeat}", view=True)
            plain.append(rate_plain)
            viewed.append(rate_view)
            ratios.append(rate_view / rate_plain)
            latencies += seen["latencies_ms"]
            dropped.append(seen["dropped"])
            cpu.append(seen["cpu_ms_per_step"])
            if seen["send_p95_ms"] is not None:
                send_p95.append(seen["send_p95_ms"])
            print(
                f"repeat {repeat}: {rate_plain:.1f} steps/s plain, {rate_view:.1f} viewed, "
                f"{len(seen['latencies_ms'])} camera frames at the client, {seen['dropped']} dropped at the viewer, "
                f"viewer {seen['cpu_ms_per_step']:.2f} CPU ms/step",
                flush=True,
            )
        seeks = _seeks(work / f"view-{args.repeats - 1}" / "session.mcap", args.seeks, args.seed)
    latencies.sort()
    return {
        "view_ratio": round(statistics.median(ratios), 3),
        "steps_per_s_plain": round(statistics.median(plain), 2),
        "steps_per_s_viewed": round(statistics.median(viewed), 2),
        "latency_p50_ms": round(_quantile(latencies, 0.5), 2),
        "latency_p95_ms": round(_quantile(latencies, 0.95), 2),
        "camera_frames": len(latencies),
        "viewer_send_p95_ms": max(send_p95) if send_p95 else None,
        "dropped_at_viewer": max(dropped),
        "viewer_cpu_ms_per_step": round(statistics.median(cpu), 3),
        "seek_p50_s": round(statistics.median(seeks), 4),
        "seek_max_s": round(max(seeks), 4),
        "seeks": len(seeks),
        "scenario": args.scenario,
        "agents": agents,
        "steps": args.steps,
        "repeats": args.repeats,
    }


def _quantile(values: list[float], q: float) -> float:
    if not values:
        raise RuntimeError("the client got no camera frame")
    return values[min(len(values) - 1, int(q * len(values)))]


def _session(args: argparse.Namespace, agents: int, policies: Path, out: Path, *, view: bool) -> tuple[float, dict]:
    """One recorded fly-mode session: the world's steps/s, and with ``view`` what the client saw."""
    from bench.session import cpu_s, follow, steps_per_s
    from swarm.launcher import LaunchConfig, Launcher, free_port

    port = free_port()
    cfg = LaunchConfig(
        scenario=args.scenario,
        agents=agents,
        mode="fly",
        steps=args.steps,
        seed=args.seed,
        run="bench",
        out=out,
        policy_dir=policies,
        restart_agents=False,
        record=out / "session.mcap",
        view=f"127.0.0.1:{port}" if view else None,
    )
    launcher = Launcher(cfg, say=lambda line: None, progress=False)
    latencies: list[float] = []
    stop_client = threading.Event()
    client: list[threading.Thread] = []
    cpu = [0.0, 0.0]
    """The viewer's CPU seconds at the first status that reports steps, and once the world has stopped."""

    def each(status: dict, samples: list) -> None:
        viewer = launcher.children.get("viewer")
        if viewer is None:
            return
        if view and not client and viewer.ready.is_set():
            client.append(threading.Thread(target=_watch, args=(port, latencies, stop_client), daemon=True))
            client[0].start()
        if len(samples) == 1 and not cpu[0]:
            cpu[0] = cpu_s(viewer)
        if status.get("state") == "stopped" and not cpu[1] and viewer.alive():
            cpu[1] = cpu_s(viewer)

    try:
        _, samples = follow(launcher, out, each)
    finally:
        stop_client.set()
        if client:
            client[0].join(10.0)
    rate = steps_per_s(samples, out)
    (_, s0), (_, s1) = samples[0], samples[-1]
    seen: dict[str, Any] = {"latencies_ms": latencies, "dropped": 0, "send_p95_ms": None,
                            "cpu_ms_per_step": 1000.0 * (cpu[1] - cpu[0]) / (s1 - s0)}
    if view:
        log = (out / "logs" / "viewer.log").read_text()
        found = re.search(r"(\d+) dropped at the viewer", log)
        seen["dropped"] = int(found.group(1)) if found else -1
        found = re.search(r"publish to send p50 [\d.]+ ms, p95 ([\d.]+) ms", log)
        seen["send_p95_ms"] = float(found.group(1)) if found else None
    return rate, seen


def _watch(port: int, latencies: list[float], stop: threading.Event) -> None:
    """A Foxglove client subscribed to everything; camera frames' publish-to-arrival latency, in ms."""
    from websockets.exceptions import ConnectionClosed

    from bench.foxglove_client import Data, FoxgloveClient

    with FoxgloveClient(f"ws://127.0.0.1:{port}") as client:
        client.subscribe("*")
        while not stop.is_set():
            try:
                data = client.poll(0.2)
            except ConnectionClosed:
                return  # the viewer stopped with the session
            if isinstance(data, Data) and data.topic.endswith("/camera"):
                latencies.append((time.time_ns() - data.log_time_ns) / 1e6)


def _seeks(recording: Path, count: int, seed: int) -> list[float]:
    """Seconds from each seek request to the first message at or after the time sought, at the client."""
    from bench.foxglove_client import PAUSE, PLAY, Data, FoxgloveClient, PlaybackState
    from swarm.view.channels import LATCHED_TOPICS
    from swarm.view.served import RecordingServer, ServeConfig

    lines: list[str] = []
    server = RecordingServer(ServeConfig(recording=recording, listen="127.0.0.1:0"), announce=lines.append)
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    took = []
    try:
        deadline = time.monotonic() + 60.0
        while not lines and thread.is_alive() and time.monotonic() < deadline:
            time.sleep(0.05)
        port = int(re.search(r"ws://[^:]+:(\d+)", lines[0]).group(1))
        source = server.playback.source
        rng = random.Random(seed)
        with FoxgloveClient(f"ws://127.0.0.1:{port}") as client:
            client.subscribe("*")
            deadline = time.monotonic() + 30.0
            while (client.poll(0.5) is not None or not client.channels) and time.monotonic() < deadline:
                pass  # until the advertisements and the subscriptions' first answers are in
            for n in range(count):
                client.request(PAUSE, request_id=f"pause-{n}")
                while client.poll(0.3) is not None:
                    pass  # drained: nothing sent before the seek is left on the way
                target = rng.randint(source.start_ns, source.end_ns)
                started = time.monotonic()
                client.request(PLAY, speed=1.0, seek_ns=target, request_id=f"seek-{n}")
                while True:
                    got = client.poll(5.0)
                    if got is None:
                        raise RuntimeError(f"no message after a seek to {target}")
                    if isinstance(got, Data) and got.log_time_ns >= target and got.topic not in LATCHED_TOPICS:
                        took.append(time.monotonic() - started)
                        break
                    if isinstance(got, PlaybackState) and got.status == "ended":
                        took.append(time.monotonic() - started)
                        break
    finally:
        server.stop()
        thread.join(10.0)
    return took
