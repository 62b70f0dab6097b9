"""Flood while it is sent: the world's steps/s while one agent's credentials flood its own action key.

A `swarm launch --mode fly` session (lockstep, the shipped policies) runs while a driver measures the world's
steps/s over windows in turn: quiet, then flooded by a separate process that logs in as ``uav<--flood-uav>``
and puts valid actions for future steps on that UAV's own key as fast as it can, at nice 19 (a stand-in for a
sender on another host, whose CPU is not this machine's), then quiet again, then flooded by the same sender at
normal priority (nice 0: part of the slowdown is the sender's own CPU, taken from the world on this machine).
The sender runs in a session of its own at that nice (``at_nice``): where Linux shares the CPU between sessions
(autogroup), a process's nice counts only against its own session's threads.
The router drops on ingress what exceeds the per-key action rate limit (`swarm.fabric.limits`); the world's
``actions_received`` counts what reached it.

Goal: ``ratio_nice19`` (median over rounds of steps/s during the nice-19 flood over the quiet window before it)
>= 0.9; ``ratio_nice0`` is printed beside it.

A control window follows each nice-19 flood: a process at nice 19 that only spins on the CPU, as the sender
does, and sends nothing (``ratio_spin_nice19``, over the same quiet window). What the flood costs beyond what
any nice-19 process that busy costs the world on these cores is ``flood_over_spin_nice19``, the median of each
round's flood over spin: the share a sender on another host, whose CPU is not this machine's, would leave.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

from bench.cpu import process_cpu_s
from bench.session import wait_for

FLOODER = """
import sys, time
from pathlib import Path
import zenoh
from swarm.fabric import codec, keyspace, open_session
run, uav, endpoint, creds = sys.argv[1], int(sys.argv[2]), sys.argv[3], Path(sys.argv[4])
import signal
stop = []
signal.signal(signal.SIGTERM, lambda *_: stop.append(1))
with open_session(f"uav{uav}", run, [endpoint], creds) as session:
    pub = session.declare_publisher(keyspace.action_key(run, uav), congestion_control=zenoh.CongestionControl.DROP)
    stream, seq = codec.new_stream_id(), 0
    while not stop:
        seq += 1
        pub.put(codec.encode_action(codec.Action(run, stream, 0, 1_000_000 + seq, seq, 0)))
    print(seq, flush=True)
"""

SPINNER = """
import signal
stop = []
signal.signal(signal.SIGTERM, lambda *_: stop.append(1))
spins = 0
while not stop:
    spins += 1
print(spins, flush=True)
"""
"""The control: a nice-19 process as busy as the sender, with no Zenoh session and nothing sent."""


def at_nice(nice: int) -> None:
    """Run the calling (just forked) process at ``nice`` as the kernel weighs it against the swarm's processes.

    Where the kernel groups each session's threads and shares the CPU fairly between the groups (Linux's
    autogroup, ``/proc/sys/kernel/sched_autogroup_enabled``), a thread's nice value only counts against the
    threads of its own session: a nice-19 process in the bench's session gets its session's whole share against
    the world's session (each child of the launcher has its own). So the sender gets a session of its own, and
    that session's nice (``/proc/self/autogroup``) is set as well as the process's own.
    """
    os.setsid()
    try:
        with open("/proc/self/autogroup", "w") as group:
            group.write(str(nice))
    except OSError:  # no autogroup here (or not Linux): the process's nice alone counts
        pass
    os.nice(nice)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--scenario", default="s1", help="scenario (default: s1, 3 UAVs)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--window-s", type=float, default=8.0, help="length of each steps/s window")
    parser.add_argument("--rounds", type=int, default=2,
                        help="rounds of (quiet, nice-19 flood, nice-19 spin, quiet, nice-0 flood)")
    parser.add_argument("--flood-uav", type=int, default=0, help="the agent whose key is flooded")
    parser.add_argument("--warmup-steps", type=int, default=200, help="world steps before the first window")
    parser.add_argument("--action-rate-hz", type=float, default=None, help="the router's limit on actions a second "
                        "per UAV (default: swarm.fabric.limits.DEFAULT_ACTION_RATE_HZ; 0: no limit, the baseline)")
    parser.add_argument("--router", action="store_true", help="a separate `swarm router` process (two hops), so "
                        "that the router's work on the flood is not done in the world's process")
    parser.add_argument("--out", type=Path, default=None, help="keep the run folder here")


def run(args: argparse.Namespace) -> dict[str, Any]:
    from swarm.fabric.limits import DEFAULT_ACTION_RATE_HZ

    if args.action_rate_hz is None:
        args.action_rate_hz = DEFAULT_ACTION_RATE_HZ
    if args.rounds < 1 or args.window_s <= 0:
        raise ValueError("--rounds must be >= 1 and --window-s > 0")
    with tempfile.TemporaryDirectory(prefix="bench-flood-") as scratch:
        return Flood(args, Path(args.out or scratch)).run()


class Flood:
    def __init__(self, args: argparse.Namespace, work: Path) -> None:
        from swarm.launcher import LaunchConfig, Launcher
        from world import load_scenario

        self.args = args
        self.agents = load_scenario(args.scenario).n_uavs
        if not 0 <= args.flood_uav < self.agents:
            raise ValueError(f"--flood-uav {args.flood_uav} is not a UAV of {args.scenario} (0..{self.agents - 1})")
        self.out = work / "run"
        self.cfg = LaunchConfig(scenario=args.scenario, agents=self.agents, mode="fly", seed=args.seed, run="flood",
                                out=self.out, router=args.router)
        self.launcher = Launcher(self.cfg, say=lambda line: None, progress=False)

    def _steps(self) -> int:
        return int(self.launcher.status.get("total_steps") or 0)

    def _wait(self, condition, timeout_s: float, what: str, thread: threading.Thread) -> None:
        wait_for(condition, timeout_s, what, thread, self.out)

    def _rate_over(self, seconds: float, thread: threading.Thread) -> float:
        """The world's steps/s over the next ``seconds``, from the steps its status messages report."""
        self._wait(lambda: True, 1.0, "", thread)
        t0, s0 = time.monotonic(), self._steps()
        last = (t0, s0)
        end_at = t0 + seconds
        while time.monotonic() < end_at:
            if not thread.is_alive():
                raise RuntimeError(f"the session ended during a window; see {self.out / 'logs'}")
            steps = self._steps()
            if steps != last[1]:
                last = (time.monotonic(), steps)
            time.sleep(0.02)
        (t1, s1) = last
        return (s1 - s0) / (t1 - t0) if t1 > t0 else 0.0

    def _cpu_s(self, flooder: subprocess.Popen | None = None) -> dict[str, float]:
        """CPU seconds (user + system) used so far by the world, the router (when separate) and the sender."""
        pids = {name: child.process.pid for name, child in self.launcher.children.items()
                if name in ("world", "router") and getattr(child, "process", None) is not None}
        if flooder is not None:
            pids["sender"] = flooder.pid
        return {name: seconds for name, pid in pids.items() if (seconds := process_cpu_s(pid)) is not None}

    def _quiet(self, thread: threading.Thread) -> tuple[float, dict[str, float]]:
        before, t0 = self._cpu_s(), time.monotonic()
        rate = self._rate_over(self.args.window_s, thread)
        return rate, cpu_shares(before, self._cpu_s(), time.monotonic() - t0)

    def _flooded(self, nice: int, thread: threading.Thread,
                 spin: bool = False) -> tuple[float, int, dict[str, float], float | None]:
        """The world's steps/s while the sender floods at ``nice`` (or, with ``spin``, while the control only
        spins), the actions that reached the world, each process's cores and the sender's puts a second."""
        root = Path(__file__).resolve().parent.parent
        env = {**os.environ, "PYTHONPATH": f"{root}{os.pathsep}{os.environ.get('PYTHONPATH', '')}"}
        received0 = int(self.launcher.status.get("actions_received") or 0)
        argv = ([sys.executable, "-c", SPINNER] if spin else
                [sys.executable, "-c", FLOODER, self.cfg.run, str(self.args.flood_uav), self.launcher.connect,
                 str(self.launcher.creds)])
        flooder = subprocess.Popen(
            argv, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, preexec_fn=lambda: at_nice(nice),
        )
        sent_rate = None
        try:
            time.sleep(1.0)  # its session opens and its publisher matches the world's subscriber
            before, t0 = self._cpu_s(flooder), time.monotonic()
            rate = self._rate_over(self.args.window_s, thread)
            shares = cpu_shares(before, self._cpu_s(flooder), time.monotonic() - t0)
        finally:
            flooder.terminate()
            try:
                out, _ = flooder.communicate(timeout=10.0)
                words = out.split()
                if words and words[-1].isdigit():
                    # Everything it put, from its start (1 s before the window) to its stop: a lower bound
                    # of its rate while it floods.
                    sent_rate = int(words[-1]) / max(time.monotonic() - t0 + 1.0, 1e-9)
            except subprocess.TimeoutExpired:
                flooder.kill()
                flooder.wait()
        return rate, int(self.launcher.status.get("actions_received") or 0) - received0, shares, sent_rate

    def run(self) -> dict[str, Any]:
        from swarm.fabric.limits import RATE_ENV

        # The router (the world's session, or `swarm router`) reads its action rate limit from its environment.
        os.environ[RATE_ENV] = str(self.args.action_rate_hz)
        thread = threading.Thread(target=self.launcher.run, daemon=True, name="launcher")
        thread.start()
        nices = (19, 0)
        # Per sender priority: the quiet window before its flood, the flood's own window, what reached the world
        # and what the sender put a second.
        quiet: dict[int, list[float]] = {nice: [] for nice in nices}
        during: dict[int, list[float]] = {nice: [] for nice in nices}
        received: dict[int, list[int]] = {nice: [] for nice in nices}
        sent: dict[int, list[float | None]] = {nice: [] for nice in nices}
        cpu: dict[str, list[dict[str, float]]] = {"quiet": [], **{f"nice{nice}": [] for nice in nices},
                                                  "spin_nice19": []}
        spun: list[float] = []  # the control's window after each nice-19 flood
        try:
            warmup = self.args.warmup_steps
            self._wait(lambda: self._steps() >= warmup, 600.0, f"the session's first {warmup} steps", thread)
            for _ in range(self.args.rounds):
                for nice in nices:
                    rate, shares = self._quiet(thread)
                    quiet[nice].append(rate)
                    cpu["quiet"].append(shares)
                    rate, count, shares, puts = self._flooded(nice, thread)
                    during[nice].append(rate)
                    received[nice].append(count)
                    cpu[f"nice{nice}"].append(shares)
                    sent[nice].append(puts)
                    if nice == 19:
                        rate, _, shares, _ = self._flooded(19, thread, spin=True)
                        spun.append(rate)
                        cpu["spin_nice19"].append(shares)
            after = self._rate_over(self.args.window_s, thread)
        finally:
            self.launcher.stop()
            thread.join(120.0)
        status = dict(self.launcher.status)

        def ratio(nice: int) -> float | None:
            return paired_median(quiet[nice], during[nice])

        quiet_all = [rate for nice in nices for rate in quiet[nice]]
        figures = {
            "steps_per_s_quiet": round(statistics.median(quiet_all), 2),
            **{f"steps_per_s_flood_nice{nice}": round(statistics.median(during[nice]), 2) for nice in nices},
            "steps_per_s_after": round(after, 2),
            **{f"ratio_nice{nice}": ratio(nice) for nice in nices},
            "steps_per_s_spin_nice19": round(statistics.median(spun), 2),
            "ratio_spin_nice19": paired_median(quiet[19], spun),
            "flood_over_spin_nice19": paired_median(spun, during[19]),
            "windows": {"quiet": [round(r, 2) for r in quiet_all],
                        **{f"nice{nice}": [round(r, 2) for r in during[nice]] for nice in nices},
                        "spin_nice19": [round(r, 2) for r in spun]},
            # Action messages that reached the world during each flood window (its status period's resolution),
            # all UAVs: the router lets at most action_rate_hz a second through per UAV.
            **{f"actions_received_flood_nice{nice}": received[nice] for nice in nices},
            # What the sender put a second (from its own count), and each process's CPU (cores, median over
            # windows) in the quiet windows and during each flood: where the flood's cost lands.
            **{f"sender_puts_per_s_nice{nice}": [None if r is None else round(r) for r in sent[nice]]
               for nice in nices},
            "cpu_cores": {window: median_shares(rows) for window, rows in cpu.items()},
            "action_rate_hz": self.args.action_rate_hz,
            "missed_actions": status.get("missed_actions"),
            "total_steps": status.get("total_steps"),
            "separate_router": self.args.router,
            "scenario": self.args.scenario,
            "agents": self.agents,
            "cpus": os.cpu_count(),
            "goal_ratio_nice19": 0.9,
        }
        print(
            f"steps/s quiet {figures['steps_per_s_quiet']}, during the flood at nice 19 "
            f"{figures['steps_per_s_flood_nice19']} (ratio {figures['ratio_nice19']}), at nice 0 "
            f"{figures['steps_per_s_flood_nice0']} (ratio {figures['ratio_nice0']}); a nice-19 process that only "
            f"spins: {figures['steps_per_s_spin_nice19']} (ratio {figures['ratio_spin_nice19']}), the flood over it "
            f"{figures['flood_over_spin_nice19']}",
            flush=True,
        )
        return figures


def paired_median(base: list[float], arm: list[float]) -> float | None:
    """The median over rounds of ``arm / base``, round by round."""
    ratios = [a / b for b, a in zip(base, arm, strict=True) if b > 0]
    return round(statistics.median(ratios), 3) if ratios else None


def cpu_shares(before: dict[str, float], after: dict[str, float], seconds: float) -> dict[str, float]:
    """Cores each process used between two readings of `Flood._cpu_s` ``seconds`` apart."""
    return {name: (after[name] - before[name]) / seconds for name in before if name in after and seconds > 0}


def median_shares(rows: list[dict[str, float]]) -> dict[str, float]:
    names = sorted({name for row in rows for name in row})
    return {name: round(statistics.median(row[name] for row in rows if name in row), 3) for name in names}
