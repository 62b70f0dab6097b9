"""Recording cost: steps/s of a fly-mode `swarm launch` session recorded by `swarm record`, over steps/s without.

Each repeat runs the same fly-mode session (scenario, seed, policies, steps) twice, without and with a
recorder on the run (which of the two goes first alternates between repeats), started as `swarm launch
--record` starts it: its own `swarm record` process, ready before the world steps. steps/s is the world's
stepping rate, from the first to the last of its status messages that report steps, so start-up and shut-down
are left out. Reported: the median ``record_ratio`` over repeats of each repeat's paired ratio (goal >= 0.95),
its spread (``record_ratio_min``, ``_max``) and each repeat's (``record_ratios``); ``cpu_busy``, the busy
fraction of each core (from /proc/stat, every process on the machine) while each session's world stepped, per
repeat (``cpu_busy_median``: its median per kind); the median steps/s of each kind; ``bytes_per_step`` of the
recordings; ``recorder_cpu_ms_per_step`` (the recorder process's CPU time per world step while the world
stepped: a cost figure that a busy machine does not blur as it blurs rates), on Linux split by thread into
``recorder_python_cpu_ms_per_step`` (the thread that records) and ``recorder_zenoh_cpu_ms_per_step`` (Zenoh's
own threads, which receive); the same two parts measured without the session (``_offline``: the samples of the
first recording through SessionRecorder and the MCAP writer in this process, the writer also without its CRCs:
``offline_writer_no_crc_ms_per_step``); and ``dropped`` (sequence numbers the recorder never saw, worst repeat;
goal 0). Fewer than 5 repeats give a smoke figure (a note says so). The policies are untrained learner
checkpoints that fly (not hover) unless --policy-dir is given: speed does not depend on what a policy learnt.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path
from typing import Any

from bench.cpu import MIN_REPEATS, WindowMeter, arm_order, format_busy, median_busy, paired, ratio_figures, repeats_note


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--scenario", default="s1", help="scenario (default: s1, 3 UAVs)")
    parser.add_argument("--steps", type=int, default=1000, help="world steps per session")
    parser.add_argument("--repeats", type=int, default=MIN_REPEATS,
                        help=f"pairs of sessions, order alternated; the median ratio is reported "
                        f"(default {MIN_REPEATS})")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--policy-dir", type=Path, default=None, help="folder with uav<i>.pt (default: untrained)")
    parser.add_argument("--lockstep-timeout-s", type=float, default=5.0, help="the world's wait for an action")
    parser.add_argument("--out", type=Path, default=None, help="keep run folders and recordings here")


def run(args: argparse.Namespace) -> dict[str, Any]:
    from world import load_scenario

    if args.steps < 10 or args.repeats < 1:
        raise ValueError("--steps must be >= 10 and --repeats >= 1")
    if note := repeats_note(args.repeats):
        print(note, flush=True)
    agents = load_scenario(args.scenario).n_uavs
    with tempfile.TemporaryDirectory(prefix="bench-record-") as scratch:
        work = Path(args.out or scratch)
        policies = args.policy_dir or _untrained_policies(work / "policies", args.scenario, args.seed)
        plain, recorded, ratios, sizes, dropped, cpu = [], [], [], [], [], []
        by_thread: dict[str, list[float]] = {}
        busy: dict[str, list[list[float] | None]] = {"plain": [], "record": []}
        for repeat in range(args.repeats):
            path = work / f"record-{repeat}" / "session.mcap"
            # Alternating which kind goes first, so that a drift in the machine's speed favours neither.
            for kind in arm_order(("plain", "record"), repeat):
                if kind == "plain":
                    rate_plain, _, _, _, cores = _session(args, agents, policies, work / f"plain-{repeat}", None)
                else:
                    rate_record, steps, cpu_per_step, threads, cores = _session(
                        args, agents, policies, work / f"record-{repeat}", path
                    )
                busy[kind].append(cores)
            found = _inspect(path)
            plain.append(rate_plain)
            recorded.append(rate_record)
            ratios.append(rate_record / rate_plain)
            sizes.append(path.stat().st_size / max(steps, 1))
            dropped.append(found["dropped"])
            cpu.append(cpu_per_step * 1000.0)
            for kind, seconds in threads.items():
                by_thread.setdefault(kind, []).append(seconds * 1000.0)
            print(
                f"repeat {repeat}: {rate_plain:.1f} steps/s plain ({format_busy(busy['plain'][-1])}), "
                f"{rate_record:.1f} recorded ({format_busy(busy['record'][-1])}), ratio {ratios[-1]:.3f}, "
                f"{sizes[-1]:.0f} bytes/step, recorder {cpu[-1]:.2f} CPU ms/step, dropped {dropped[-1]}",
                flush=True,
            )
        offline = _offline(work / "record-0" / "session.mcap", args.repeats)
    pairs = paired(recorded, plain)
    print(f"record ratio: median {pairs['median']} (min {pairs['min']}, max {pairs['max']}, {args.repeats} repeats); "
          f"recorded {format_busy(median_busy(busy['record']))}", flush=True)
    return {
        **ratio_figures("record", pairs),
        "cpu_busy": busy,
        "cpu_busy_median": {kind: median_busy(cores) for kind, cores in busy.items()},
        "steps_per_s_plain": round(statistics.median(plain), 2),
        "steps_per_s_recorded": round(statistics.median(recorded), 2),
        "bytes_per_step": round(statistics.median(sizes)),
        "recorder_cpu_ms_per_step": round(statistics.median(cpu), 3),
        **{f"recorder_{kind}_cpu_ms_per_step": round(statistics.median(v), 3) for kind, v in sorted(by_thread.items())},
        **offline,
        "dropped": max(dropped),
        "scenario": args.scenario,
        "agents": agents,
        "steps": args.steps,
        "repeats": args.repeats,
    }


def _untrained_policies(folder: Path, scenario: str, seed: int) -> Path:
    """An untrained learner checkpoint per UAV whose first greedy action is a move: hovering UAVs would see a
    still picture, which compresses far better than a flight does."""
    from training.checkpoint import save_learner
    from training.config import make_config
    from training.learner import Learner
    from world import HOVER, make_env

    env = make_env(scenario)
    first_views, _ = env.reset(seed=seed)
    names = list(env.possible_agents)
    env.close()
    config = make_config("c51-duel", "cpu", buffer_size=64, batch_size=8, learning_starts=10)
    candidate = seed
    for uav, agent in enumerate(names):
        while (learner := Learner(config, seed=candidate)).greedy_action(first_views[agent]) == HOVER:
            candidate += 1
        save_learner(learner, folder / f"uav{uav}.pt", run_dir=folder, frames_dir=Path("replay"), segments=[])
        candidate += 1
    return folder


def _session(
    args: argparse.Namespace, agents: int, policies: Path, out: Path, record: Path | None
) -> tuple[float, int, float, dict[str, float], list[float] | None]:
    """One fly-mode session: the world's steps/s, its steps, the recorder's CPU seconds per step (0 without),
    the same by kind of thread (``_thread_cpu_s``; empty where threads cannot be told apart) and the cores'
    busy fractions while the world stepped."""
    from bench.session import cpu_s, follow, steps_per_s
    from swarm.launcher import LaunchConfig, Launcher
    from swarm.processes import Child

    cfg = LaunchConfig(
        scenario=args.scenario,
        agents=agents,
        mode="fly",
        steps=args.steps,
        seed=args.seed,
        run="bench",
        out=out,
        policy_dir=policies,
        lockstep_timeout_s=args.lockstep_timeout_s,
        restart_agents=False,
        record=record,
    )
    launcher = Launcher(cfg, say=lambda line: None, progress=False)
    recorder: list[Child] = []
    # The recorder's CPU seconds (all, and by kind of thread) at the first status that reports steps, and once
    # the world has stopped.
    first: list[tuple[float, dict[str, float]]] = []
    last: list[tuple[float, dict[str, float]]] = []
    meter = WindowMeter()

    def each(status: dict, samples: list) -> None:
        meter(status, samples)
        if record is not None and not recorder and "recorder" in launcher.children:
            recorder.append(launcher.children["recorder"])
        if not recorder:
            return
        if samples and not first:
            first.append((cpu_s(recorder[0]), _thread_cpu_s(recorder[0])))
        if status.get("state") == "stopped" and recorder[0].alive() and not last:
            # The world's last message is in: stop the recorder before the launcher stops the router.
            last.append((cpu_s(recorder[0]), _thread_cpu_s(recorder[0])))
            recorder[0].stop()

    try:
        _, samples = follow(launcher, out, each)
    finally:
        if recorder and recorder[0].alive() and not last:
            last.append((cpu_s(recorder[0]), _thread_cpu_s(recorder[0])))
    if record is not None and not recorder:
        raise RuntimeError("the launcher started no recorder")
    rate = steps_per_s(samples, out)
    (_, s0), (_, s1) = samples[0], samples[-1]
    cpu_first, threads_first = first[0] if first else (0.0, {})
    cpu_last, threads_last = last[0] if last else (0.0, {})
    threads = {kind: (threads_last[kind] - threads_first.get(kind, 0.0)) / (s1 - s0) for kind in threads_last}
    return rate, s1, (cpu_last - cpu_first) / (s1 - s0), threads, meter.cores


class _Discard:
    """The writer side of McapFileWriter that SessionRecorder uses, keeping what it is given."""

    path, finished, bytes_written = "discard", False, 0

    def __init__(self) -> None:
        self.counts: dict[str, int] = {}
        self.calls: list[tuple] = []

    def channel(self, topic: str, schema: Any, encoding: str, metadata: dict | None = None) -> int:
        self.calls.append(("channel", topic, schema, encoding, metadata))
        return 0

    def write(self, topic: str, log_time_ns: int, data: bytes, *, sequence: int = 0, publish_time_ns: Any = None):
        self.calls.append(("write", topic, log_time_ns, data, sequence))

    def metadata(self, name: str, values: dict) -> None:
        self.calls.append(("metadata", name, values))

    def tick(self) -> None:
        pass

    def finish(self) -> None:
        self.finished = True


def _offline(path: Path, repeats: int) -> dict[str, float]:
    """The recorder's two parts in this process, on the samples of a recording (its observations, actions and
    world messages, with their times): ``offline_recorder_ms_per_step`` is SessionRecorder (decoding, the
    derived channels, the camera messages) writing nowhere, ``offline_writer_ms_per_step`` the MCAP writer
    (records, chunks, compression) given what SessionRecorder wrote. CPU time per world step, the least of
    ``repeats`` passes: what a session's other processes do not blur. ``offline_writer_no_crc_ms_per_step`` is the
    same writer without its chunk and data-section CRCs (0 in the file): what computing them costs is the
    difference."""
    from swarm.recording.inspection import require_recording
    from swarm.recording.mcap_io import McapFileWriter, ReadStatus, RecordedMessage, read_messages
    from swarm.recording.recorder import SessionRecorder
    from swarm.recording.schemas import LIBRARY, parse_key

    run = require_recording(path)["run"]
    samples = [
        (item.topic, item.data, item.log_time_ns)
        for item in read_messages(path, ReadStatus())
        if isinstance(item, RecordedMessage) and parse_key(item.topic, run) is not None
    ]
    steps = max(1, sum(1 for topic, _, _ in samples if topic.endswith("/world/target")))
    recorder_s, writer_s, no_crc_s = [], [], []
    with tempfile.TemporaryDirectory(prefix="bench-record-offline-") as scratch:
        for attempt in range(max(repeats, 3)):
            discard = _Discard()
            recorder = SessionRecorder(discard, run, image_format="raw")
            start = time.process_time()
            for key, payload, log_time_ns in samples:
                recorder.on_sample(key, payload, log_time_ns)
            recorder_s.append(time.process_time() - start)
            # With and without CRCs by turns, so that a drift of the machine's speed favours neither.
            for crcs in (True, False) if attempt % 2 == 0 else (False, True):
                writer = McapFileWriter(Path(scratch) / f"{attempt}-{crcs}.mcap", library=LIBRARY, crcs=crcs)
                start = time.process_time()
                for call in discard.calls:
                    if call[0] == "write":
                        writer.write(call[1], call[2], call[3], sequence=call[4])
                    elif call[0] == "channel":
                        writer.channel(*call[1:])
                    else:
                        writer.metadata(*call[1:])
                writer.finish()
                (writer_s if crcs else no_crc_s).append(time.process_time() - start)
    return {
        "offline_recorder_ms_per_step": round(min(recorder_s) * 1000.0 / steps, 3),
        "offline_writer_ms_per_step": round(min(writer_s) * 1000.0 / steps, 3),
        "offline_writer_no_crc_ms_per_step": round(min(no_crc_s) * 1000.0 / steps, 3),
    }


def _thread_cpu_s(child: Any) -> dict[str, float]:
    """CPU seconds of the process's threads by kind: 'python' (threads Python started, named after the program)
    and 'zenoh' (the threads of Zenoh's runtime, named by it). Empty where thread names cannot be read."""
    import psutil

    out: dict[str, float] = {}
    try:
        threads = psutil.Process(child.pid).threads()
    except (psutil.Error, AttributeError):
        return out
    for thread in threads:
        try:
            name = Path(f"/proc/{child.pid}/task/{thread.id}/comm").read_text().strip()
        except OSError:
            return {}
        kind = "python" if name.startswith("python") else "zenoh"
        out[kind] = out.get(kind, 0.0) + thread.user_time + thread.system_time
    return out


def _inspect(path: Path) -> dict[str, Any]:
    from swarm.recording.inspection import inspect_recording

    return inspect_recording(path).to_dict()
