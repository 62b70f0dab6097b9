"""Chaos: a lockstep training session under faults and a flood, and the exactly-once invariants after it.

A `swarm launch --mode train` session (the launcher's processes, recorded) runs while a driver, in order:
measures the world's steps/s with no fault (``before``), then while it floods one agent's own action key,
with that agent's credentials, with valid actions for future steps and with garbage (``during``),
``--rounds`` times in turn; measures again (``after``); then SIGKILLs agents at random steps (``--kills``
times; the launcher restarts each from its checkpoint and it rejoins) and kills the recorder once (a
second recorder, started at once, goes on into a second file); then SIGKILLs the world at random steps
(``--world-kills`` times): the launcher restarts it from its own checkpoint at the step it died at, every
client reconnects to it (by default it is the run's router too) and the agents re-synchronise. After each
restart the driver waits until every agent answers again (a restarted agent first catches up on the learner
updates due while it was away).

Checked once the session is over, from each agent's final checkpoint, the recordings and the world's trace:

- ``duplicates``: each agent's replay holds each (episode, step) at most once (a restarted world has a new
  stream: the same step from two streams is a duplicate too);
- ``lost_steps``: steps the world took after the agent kills (from just before the first world kill on) that
  an agent's replay lacks, or holds without their outcome (only the frame after the last step may wait for its
  own); an agent restarted from its checkpoint loses the steps since, which is why the check starts there;
- ``wrong_actions``: every stored action whose outcome is known equals the action the world applied, as the
  world's trace says and as the recorded observation of the next step says;
- ``recording_drops``: sequence numbers of the world's and the agents' messages missing from both
  recordings, outside the recorder's own downtime and the world's (the flood's own messages are not counted: a
  router may drop a flooder's messages; while the world, which is the router, is down, an agent's action sent
  then reaches no one, and the agent sends it again to the restarted world);
- ``crashes``: processes that exited on their own with an error, or tracebacks in their logs.

Goals: 0 violations, 0 crashes, ``flood_ratio`` (the median over rounds of steps/s during the flood over
steps/s just before it) >= 0.9.
"""

from __future__ import annotations

import argparse
import json
import random
import signal
import statistics
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

from bench.session import wait_for


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--scenario", default="s1", help="scenario (default: s1, 3 UAVs)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--kills", type=int, default=5, help="agents SIGKILLed at random steps (default 5)")
    parser.add_argument("--window-s", type=float, default=10.0, help="length of each steps/s window (before, "
                        "during and after the flood)")
    parser.add_argument("--rounds", type=int, default=3, help="pairs of windows (quiet, then flooded); the medians "
                        "and the median ratio of each pair are reported")
    parser.add_argument("--flood-rate", type=float, default=2000.0,
                        help="flood messages per second, half valid future actions, half garbage")
    parser.add_argument("--flood-uav", type=int, default=0, help="the agent whose key is flooded")
    parser.add_argument("--world-kills", type=int, default=2,
                        help="world SIGKILLs at random steps after the agent kills (default 2); each is restarted by "
                        "the launcher from its checkpoint")
    parser.add_argument("--lockstep-timeout-s", type=float, default=2.0)
    parser.add_argument("--checkpoint-every", type=int, default=200, help="agent checkpoints, in transitions")
    parser.add_argument("--warmup-steps", type=int, default=300,
                        help="world steps before the first window (learning has started, rates have settled)")
    parser.add_argument("--max-steps", type=int, default=1_000_000, help="world steps at most (the session ends "
                        "when the driver is done)")
    parser.add_argument("--train-every", type=int, default=None,
                        help="environment steps between learner updates (default: the preset's); a restarted agent "
                        "catches up on the updates due while it was away before it answers again")
    parser.add_argument("--buffer-size", type=int, default=20_000,
                        help="each learner's replay (the check covers what it holds at the end)")
    parser.add_argument("--out", type=Path, default=None, help="keep the run folder here")


def run(args: argparse.Namespace) -> dict[str, Any]:
    if args.kills < 0 or args.world_kills < 0 or args.rounds < 1 or args.window_s <= 0 or args.flood_rate <= 0:
        raise ValueError("--kills and --world-kills must be >= 0, --rounds >= 1, --window-s and --flood-rate > 0")
    with tempfile.TemporaryDirectory(prefix="bench-chaos-") as scratch:
        work = Path(args.out or scratch)
        return Chaos(args, work).run()


class Chaos:
    def __init__(self, args: argparse.Namespace, work: Path) -> None:
        from swarm.launcher import LaunchConfig, Launcher
        from world import load_scenario

        self.args = args
        self.work = work
        self.rng = random.Random(args.seed)
        self.agents = load_scenario(args.scenario).n_uavs
        if not 0 <= args.flood_uav < self.agents:
            raise ValueError(f"--flood-uav {args.flood_uav} is not a UAV of {args.scenario} (0..{self.agents - 1})")
        self.out = work / "run"
        self.recordings = [self.out / "session.mcap", self.out / "session-2.mcap"]
        self.trace = self.out / "trace.jsonl"
        self.cfg = LaunchConfig(
            scenario=args.scenario, agents=self.agents, mode="train", steps=args.max_steps, seed=args.seed,
            run="chaos", out=self.out, lockstep_timeout_s=args.lockstep_timeout_s,
            checkpoint_every=args.checkpoint_every, restart_agents=True, record=self.recordings[0], trace=self.trace,
            world_restarts=args.world_kills,
            train_overrides={"learning_starts": 50, "buffer_size": args.buffer_size, "torch_threads": 1,
                             **({} if args.train_every is None else {"train_every": args.train_every})},
        )
        self.launcher = Launcher(self.cfg, say=lambda line: None, progress=False)
        self.samples: list[tuple[float, int]] = []
        self.flood_streams: set[int] = set()
        self.flood_sent = {"valid": 0, "garbage": 0}
        self.killed: list[dict[str, Any]] = []
        self.recorder_kills = 0
        self.world_killed: list[dict[str, Any]] = []
        self.world_downtime: list[tuple[int, int]] = []
        """Unix ns from each world kill to a while after its successor was ready (the clients reconnect)."""
        self.world_phase_step: int | None = None
        """The world's step count just before its first kill: from there on no step may be lost."""

    # --- the session ---------------------------------------------------------------------------------

    def run(self) -> dict[str, Any]:
        failure: list[BaseException] = []

        def session() -> None:
            try:
                self.launcher.run()
            except BaseException as exc:  # noqa: BLE001 - reported as a crash
                failure.append(exc)

        thread = threading.Thread(target=session, daemon=True, name="launcher")
        thread.start()
        before: list[float] = []
        during: list[float] = []
        cpu_quiet: dict[str, list[float]] = {}
        cpu_flood: dict[str, list[float]] = {}
        after = 0.0
        try:
            warmup = self.args.warmup_steps
            self._wait(lambda: self._steps() >= warmup, 600.0, f"the session's first {warmup} steps", thread)
            # Quiet and flooded windows alternate, so that a drift of the machine's load weighs on both alike.
            for _ in range(self.args.rounds):
                before.append(self._rate_over(self.args.window_s, thread, cpu_quiet))
                flooding = threading.Event()
                flooder = threading.Thread(target=self._flood, args=(flooding,), daemon=True, name="flood")
                flooding.set()
                flooder.start()
                try:
                    during.append(self._rate_over(self.args.window_s, thread, cpu_flood))
                finally:
                    flooding.clear()
                    flooder.join(30.0)
            after = self._rate_over(self.args.window_s, thread)
            self._faults(thread)
            self._wait_steps(30, thread)
        finally:
            self.launcher.stop()
            thread.join(120.0)
        status = dict(self.launcher.status)
        checks = self._check(failure, status)
        ratios = [d / b for b, d in zip(before, during, strict=False) if b > 0]
        violations = checks["duplicates"] + checks["wrong_actions"] + checks["recording_drops"] + checks["lost_steps"]
        figures = {
            "steps_per_s_before": round(statistics.median(before), 2) if before else None,
            "steps_per_s_during_flood": round(statistics.median(during), 2) if during else None,
            "steps_per_s_after": round(after, 2),
            "flood_ratio": round(statistics.median(ratios), 3) if ratios else None,
            "windows": {"before": [round(r, 2) for r in before], "during": [round(r, 2) for r in during]},
            # Share of a core each process took, median over the quiet and over the flooded windows.
            "cores_quiet": _medians(cpu_quiet),
            "cores_flood": _medians(cpu_flood),
            "flood_sent": dict(self.flood_sent),
            "future_actions_dropped": status.get("future_actions_dropped"),
            "world_dropped": status.get("dropped"),
            "late_actions": status.get("late_actions"),
            "missed_actions": status.get("missed_actions"),
            "total_steps": status.get("total_steps"),
            "episodes": status.get("episodes_done"),
            "kills": len(self.killed),
            "restarts": self.launcher.restarts,
            "recorder_kills": self.recorder_kills,
            "world_kills": len(self.world_killed),
            "world_restarts": self.launcher.world_restarts,
            "world_killed": self.world_killed,
            # From each kill to every agent answering its successor again (10 steps without a miss).
            "world_downtime_s": [round((end - start) / 1e9, 2) for start, end in self.world_downtime],
            "violations": violations,
            **checks,
            "scenario": self.args.scenario,
            "agents": self.agents,
            "goal_flood_ratio": 0.9,
        }
        print(
            f"steps/s before {figures['steps_per_s_before']}, during the flood {figures['steps_per_s_during_flood']}, "
            f"after {figures['steps_per_s_after']}; "
            f"{len(self.killed)} agent kills, {self.recorder_kills} recorder kill, "
            f"{len(self.world_killed)} world kills ({self.launcher.world_restarts} restarts); {violations} violations, "
            f"{checks['crashes']} crashes",
            file=sys.stderr, flush=True,  # stdout keeps the figures alone (one JSON object with --json)
        )
        return figures

    def _steps(self) -> int:
        return int(self.launcher.status.get("total_steps") or 0)

    def _sample(self) -> None:
        steps = self._steps()
        if steps and (not self.samples or self.samples[-1][1] != steps):
            self.samples.append((time.monotonic(), steps))

    def _wait(self, condition, timeout_s: float, what: str, thread: threading.Thread) -> None:
        wait_for(condition, timeout_s, what, thread, self.out, each=self._sample)
        self._sample()

    def _wait_steps(self, steps: int, thread: threading.Thread) -> None:
        target = self._steps() + steps
        self._wait(lambda: self._steps() >= target, 300.0, f"{steps} more steps", thread)

    def _rate_over(self, seconds: float, thread: threading.Thread, cpu: dict[str, list[float]] | None = None) -> float:
        """The world's steps/s over the next ``seconds``, from its status messages; each process's share of a
        core over the window is appended to ``cpu``."""
        self._wait(lambda: True, 1.0, "", thread)
        start = len(self.samples) - 1
        end_at = time.monotonic() + seconds
        cpu_start, clock_start = self._cpu_s(), time.monotonic()
        self._wait(lambda: time.monotonic() >= end_at, seconds + 60.0, "the end of a window", thread)
        cpu_end, elapsed = self._cpu_s(), time.monotonic() - clock_start
        if cpu is not None:
            for name in cpu_start.keys() & cpu_end.keys():
                cpu.setdefault(name, []).append((cpu_end[name] - cpu_start[name]) / elapsed)
        (t0, s0), (t1, s1) = self.samples[start], self.samples[-1]
        return (s1 - s0) / (t1 - t0) if t1 > t0 else 0.0

    def _cpu_s(self) -> dict[str, float]:
        """CPU seconds so far of each process of the session (and of this driver, which floods)."""
        import os

        import psutil

        out = {}
        for name, child in list(self.launcher.children.items()):
            try:
                times = psutil.Process(child.pid).cpu_times()
            except (psutil.Error, TypeError):
                continue
            out[f"{name}:{child.pid}"] = times.user + times.system
        times = psutil.Process(os.getpid()).cpu_times()
        out["driver"] = times.user + times.system
        return out

    # --- faults --------------------------------------------------------------------------------------

    def _flood(self, flooding: threading.Event) -> None:
        """Valid future actions and garbage on one agent's own action key, with that agent's credentials."""
        import zenoh

        from swarm.fabric import codec, keyspace, open_session

        run, uav = self.cfg.run, self.args.flood_uav
        stream = codec.new_stream_id()
        self.flood_streams.add(stream)
        rng = random.Random(self.args.seed + 1)
        batch = 50
        period = batch / self.args.flood_rate
        with open_session(f"uav{uav}", run, [self.launcher.connect], self.launcher.creds) as session:
            publisher = session.declare_publisher(
                keyspace.action_key(run, uav), congestion_control=zenoh.CongestionControl.DROP
            )
            seq = ahead = 0
            next_at = time.monotonic()
            while flooding.is_set():
                status = self.launcher.status
                episode, step = int(status.get("episode") or 0), int(status.get("step") or 0)
                for k in range(batch):
                    if k % 2 == 0:
                        seq += 1
                        # Steps beyond the next one, rising, so that the world's intake does not drop them as stale.
                        ahead = max(ahead + 1, step + 3 + rng.randrange(100))
                        message = codec.Action(run, stream, episode, ahead, seq, rng.randrange(7))
                        publisher.put(codec.encode_action(message))
                        self.flood_sent["valid"] += 1
                    else:
                        publisher.put(rng.randbytes(rng.randrange(1, 300)))
                        self.flood_sent["garbage"] += 1
                next_at += period
                time.sleep(max(0.0, next_at - time.monotonic()))

    def _faults(self, thread: threading.Thread) -> None:
        """SIGKILL agents at random steps, each restarted before the next; the recorder once, after the second."""
        for k in range(self.args.kills):
            self._wait_steps(self.rng.randrange(10, 60), thread)
            name = f"uav{self.rng.randrange(self.agents)}" if self.cfg.policy == "ip" else "central"
            child = self.launcher.children[name]
            old_pid, restarts = child.pid, self.launcher.restarts
            child.signal(signal.SIGKILL)
            self.killed.append({"agent": name, "pid": old_pid, "step": self._steps()})
            self._wait(lambda r=restarts, c=child, p=old_pid: self.launcher.restarts > r and c.pid != p, 60.0,
                       f"{name}'s restart", thread)
            self._wait(child.ready.is_set, 120.0, f"{name} to be ready again", thread)
            self._wait_answering(thread)
            if k == 1:
                self._kill_recorder(thread)
        if self.args.kills < 2:
            self._kill_recorder(thread)
        for _ in range(self.args.world_kills):
            self._kill_world(thread)

    def _kill_world(self, thread: threading.Thread) -> None:
        """SIGKILL the world at a random step; wait for the launcher's restart and every agent answering again."""
        self._wait_steps(self.rng.randrange(10, 60), thread)
        if self.world_phase_step is None:
            self.world_phase_step = self._steps()
        world = self.launcher.children["world"]
        old_pid, restarts = world.pid, self.launcher.world_restarts
        killed_ns = time.time_ns()
        world.signal(signal.SIGKILL)
        self.world_killed.append({"pid": old_pid, "step": self._steps()})
        self._wait(lambda: self.launcher.world_restarts > restarts and world.pid != old_pid and world.ready.is_set(),
                   120.0, "the world's restart", thread)
        self._wait_answering(thread)
        self.world_downtime.append((killed_ns, time.time_ns()))

    def _wait_answering(self, thread: threading.Thread) -> None:
        """Until every agent answers again: 10 world steps without a missed action."""
        mark: list[tuple[int, int]] = []

        def settled() -> bool:
            steps, missed = self._steps(), int(self.launcher.status.get("missed_actions") or 0)
            if not mark or missed != mark[0][1]:
                mark[:] = [(steps, missed)]
                return False
            return steps - mark[0][0] >= 10

        self._wait(settled, 600.0, "every agent to answer again", thread)

    def _kill_recorder(self, thread: threading.Thread) -> None:
        from swarm.processes import Child

        first = self.launcher.children["recorder"]
        first.signal(signal.SIGKILL)
        first.process.wait(30.0)
        self.recorder_kills += 1
        args = list(first.args)
        args[args.index("--out") + 1] = str(self.recordings[1])
        second = Child("recorder-2", args, self.out / "logs" / "recorder-2.log")
        self.launcher.children[second.name] = second  # stopped with the others at the end
        second.start()
        self._wait(second.ready.is_set, 60.0, "the second recorder", thread)

    # --- the invariants ------------------------------------------------------------------------------

    def _check(self, failure: list[BaseException], status: dict[str, Any]) -> dict[str, Any]:
        crashes = len(failure)
        crash_lines = [f"launcher: {exc}" for exc in failure]
        for child in self.launcher.children.values():
            text = child.log_path.read_text(errors="replace") if child.log_path.exists() else ""
            tracebacks = text.count("Traceback (most recent call last)")
            if tracebacks:
                crashes += tracebacks
                crash_lines.append(f"{child.name}: {tracebacks} traceback(s) in {child.log_path}")
        for name, child in self.launcher.children.items():
            # Every process alive at the end was stopped by the launcher, and must have exited cleanly.
            killed_first = name == "recorder"
            if not killed_first and child.returncode() != 0:
                crash_lines.append(f"{name} exited with status {child.returncode()}: {child.last_lines(3)}")
                crashes += 1
        applied_wire, seqs, downtime = self._read_recordings()
        applied_trace, order = self._read_trace()
        # The run's last step may wait for its outcome: the session ended as it was sent.
        after = set(order[self.world_phase_step:-1]) if self.world_phase_step is not None else set()
        duplicates = wrong = checked = unverified = lost = 0
        stored = {}
        for uav in range(self.agents):
            path = self.out / "agents" / f"uav{uav}" / "learner.pt"
            if not path.exists():
                crash_lines.append(f"uav{uav} left no checkpoint")
                crashes += 1
                continue
            d, w, c, u, n, complete = _check_replay(path, uav, applied_wire, applied_trace)
            duplicates, wrong, checked, unverified = duplicates + d, wrong + w, checked + c, unverified + u
            acted = {(e, t) for (i, e, t) in applied_trace if i == uav and (e, t) in after}
            lost += len(acted - complete)
            stored[f"uav{uav}"] = n
        drops, in_downtime, in_world_downtime = _drops(seqs, self.world_downtime, self.flood_streams)
        return {
            "duplicates": duplicates,
            "lost_steps": lost,
            "wrong_actions": wrong,
            "actions_checked": checked,
            "actions_unverified": unverified,
            "stored_frames": stored,
            "recording_drops": drops,
            "drops_in_recorder_downtime": in_downtime,
            "drops_in_world_downtime": in_world_downtime,
            "crashes": crashes,
            "crash_details": crash_lines,
        }

    def _read_recordings(self):
        """From both recordings: the applied action of each (uav, episode, step), and the sequence numbers seen
        per (key, stream) in each file, with the time each was recorded."""
        from swarm.fabric import codec
        from swarm.recording.mcap_io import ReadStatus, RecordedMessage, read_messages
        from swarm.recording.schemas import CODEC_ENCODING, parse_key

        run = self.cfg.run
        applied: dict[tuple[int, int, int], int] = {}
        seqs: list[dict[tuple[str, int], dict[int, int]]] = []
        for path in self.recordings:
            seen: dict[tuple[str, int], dict[int, int]] = {}
            seqs.append(seen)
            if not path.exists():
                continue
            for item in read_messages(path, ReadStatus()):
                if not isinstance(item, RecordedMessage):
                    continue
                parsed = parse_key(item.topic, run)
                if parsed is None:
                    continue
                area, uav, name = parsed
                try:
                    if item.message_encoding == CODEC_ENCODING and name == "obs":
                        msg = codec.decode_observation(item.data)
                        if msg.applied is not None:
                            applied[(uav, msg.episode, msg.step - 1)] = msg.applied
                        stream, seq = msg.stream, msg.seq
                    elif item.message_encoding == CODEC_ENCODING and name == "action":
                        msg = codec.decode_action(item.data)
                        stream, seq = msg.stream, msg.seq
                    elif area == "world":
                        body = json.loads(item.data)["body"]
                        stream, seq = body["stream"], body["seq"]
                    else:
                        continue
                except (codec.DecodeError, ValueError, KeyError, TypeError):
                    continue
                seen.setdefault((item.topic, stream), {})[seq] = item.log_time_ns
        return applied, seqs, None

    def _read_trace(self) -> tuple[dict[tuple[int, int, int], int], list[tuple[int, int]]]:
        """The world's own record: the action applied to each UAV at each (episode, step); the (episode, step)
        of each world step in the run's order (a step a killed world wrote but had not checkpointed is written
        again by its successor: counted once)."""
        out: dict[tuple[int, int, int], int] = {}
        order: list[tuple[int, int]] = []
        if not self.trace.exists():
            return out, order
        for line in self.trace.read_text().splitlines():
            try:
                record = json.loads(line)
            except ValueError:
                continue  # the last line of a world that was stopped mid-write
            key = (record["episode"], record["step"])
            if not order or key > order[-1]:
                order.append(key)
            for agent, action in record["actions"].items():
                out[(int(agent.rsplit("_", 1)[1]), *key)] = action
        return out, order


def _medians(cpu: dict[str, list[float]]) -> dict[str, float]:
    by_name: dict[str, list[float]] = {}
    for key, values in cpu.items():
        by_name.setdefault(key.split(":")[0], []).extend(values)
    return {name: round(statistics.median(values), 3) for name, values in sorted(by_name.items())}


def _check_replay(
    path: Path, uav: int, applied_wire: dict, applied_trace: dict
) -> tuple[int, int, int, int, int, set[tuple[int, int]]]:
    """(duplicates, wrong actions, actions checked, actions not verifiable, tagged frames, the (episode, step)
    of every stored action whose outcome is known) of one replay. A duplicate is an (episode, step) stored
    twice, from one world stream or two (a world restarted from its checkpoint has a new one)."""
    import numpy as np

    from training.checkpoint import read_learner_file
    from training.replay import COMPLETE, HAS_ACTION

    arrays = read_learner_file(path)["replay_arrays"]
    origins = arrays["origins"].numpy()
    flags = arrays["flags"].numpy()
    actions = arrays["actions"].numpy()
    tagged = np.flatnonzero(origins[:, 0] >= 0)
    keys = [tuple(int(v) for v in origins[s]) for s in tagged]
    duplicates = len(keys) - len({key[1:] for key in keys})
    wrong = checked = unverified = 0
    complete: set[tuple[int, int]] = set()
    for slot, (_stream, episode, step) in zip(tagged, keys, strict=True):
        if not (flags[slot] & HAS_ACTION and flags[slot] & COMPLETE):
            continue
        complete.add((episode, step))
        truths = [t for t in (applied_trace.get((uav, episode, step)),
                              applied_wire.get((uav, episode, step))) if t is not None]
        if not truths:
            unverified += 1
            continue
        checked += 1
        wrong += any(int(actions[slot]) != t for t in truths)
    return duplicates, wrong, checked, unverified, len(keys), complete


def _drops(
    seqs: list[dict[tuple[str, int], dict[int, int]]], world_downtime: list[tuple[int, int]], flood_streams: set[int]
) -> tuple[int, int, int]:
    """Sequence numbers missing from both files (but the flood's): (outside any downtime, inside the recorder's,
    inside the world's).

    A number missing between a sender's last one in the first file and its first one in the second lies in
    the recorder's downtime, as does one before a sender's first number when that sender first shows in the
    second file (it started while no recorder ran). One missing between two numbers recorded on either side of
    a world's downtime (``world_downtime``: unix ns from its kill to its successor's clients answering again) lies
    in the world's: the world is the router, and what was sent then reached no one.
    """
    first, second = seqs[0], seqs[1] if len(seqs) > 1 else {}
    outside = inside = in_world = 0
    for key in set(first) | set(second):
        if key[1] in flood_streams:
            continue
        a, b = first.get(key, {}), second.get(key, {})
        seen = {**a, **b}
        numbers = sorted(seen)
        missing = [s for s in range(1, numbers[-1] + 1) if s not in seen]
        for s in missing:
            if (a and b and max(a) < s < min(b)) or (not a and s < min(b)):
                inside += 1
                continue
            before = [n for n in numbers if n < s]
            after = [n for n in numbers if n > s]
            if before and after and any(
                seen[before[-1]] <= end and seen[after[0]] >= start for start, end in world_downtime
            ):
                in_world += 1
            else:
                outside += 1
    return outside, inside, in_world
