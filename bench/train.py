"""Training speed: steps/s of the serial and the pipelined in-process trainer and of a distributed launch.

Each repeat measures, one after the other on the same machine, C51-Duel-IP training on ``--scenario`` with
the ``cpu`` preset, learning from ``--learning-starts`` steps on (not 2,000, so that the timed window comes
soon), over ``--steps`` world steps once learning has started:

- ``serial``: ``swarm train``'s trainer with every update inline (``update_lag = 0``, the paper's schedule);
- ``pipelined``: the same trainer with ``update_lag = --update-lag``: each learner updates on its own thread
  while the world steps in a child process;
- ``distributed``: ``swarm launch --mode train`` with the same learners (pipelined alike): the world server
  and one agent process per UAV over Zenoh; its rate is read from the world's status messages.

``--update-priority`` and ``--update-stagger`` set the pipelined and distributed learners' ``update_priority`` and
``update_stagger`` (the serial arm keeps the defaults: it is the baseline). Several priorities
(``--update-priority normal,low``) give a pipelined and a distributed arm each, ``<kind>_<priority>``, all
run in every repeat, so that the priorities are compared within the same repeats. ``--render-workers 0,1``
gives a distributed arm per count of the world's render workers (``swarm launch --render-workers``), named
``distributed_rw<K>`` (after the priority where there are several), and ``--world-restarts N`` sets the
launch's world restarts (a training world releases frames early either way).

The arms run in the order serial, pipelined, distributed in even repeats and the reverse in odd ones
(``bench.cpu.arm_order``), so that none always goes first. Reported: the median steps/s of each; the median
over repeats of each repeat's paired ratios ``pipelined_ratio`` (pipelined / serial of the same repeat, goal
>= 1.5) and ``distributed_ratio`` (goal >= 1.6), with their spread (``*_ratio_min``, ``*_ratio_max``) and
every repeat's (``*_ratios``); and ``cpu_busy``, the busy fraction of each core (from /proc/stat, every
process on the machine) over each arm's timed window, per repeat, with its median per arm and core
(``cpu_busy_median``). Fewer than 5 repeats give a smoke figure (a note says so).

``--pair`` adds the arm ``serial_pair``: two serial trainers in two processes at once (run seeds ``--seed`` and
``--seed + 1``), their timed windows started together. Its rate is the mean of the two, and
``two_core_ceiling`` (the median over repeats of 2 x that rate over the same repeat's serial rate) is what any
split of the serial work over both cores could reach with no cost of its own: the bound of the distributed ratio
on this machine. It falls below 2 where two busy cores each run slower than one alone (shared caches, memory
bandwidth, the host's scheduling of virtual cores).
"""

from __future__ import annotations

import argparse
import queue
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from bench.cpu import (
    MIN_REPEATS,
    CpuMeter,
    WindowMeter,
    arm_figures,
    arm_order,
    format_busy,
    median_busy,
    paired,
    ratio_figures,
    repeats_note,
)
from training.config import UPDATE_PRIORITIES

KINDS = ("pipelined", "distributed")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--scenario", default="s1", help="scenario (default s1, 3 UAVs)")
    parser.add_argument("--steps", type=int, default=1500, help="world steps timed once learning has started")
    parser.add_argument("--learning-starts", type=int, default=400, help="steps before the first update")
    parser.add_argument("--update-lag", type=int, default=2, help="steps an update's weights act later, pipelined")
    parser.add_argument("--update-priority", type=_priorities, default=("normal",), metavar="P[,P...]",
                        help="the pipelined and distributed learners' update threads: normal, low or idle "
                        "(default: normal); several, comma-separated: a pipelined and a distributed arm each, "
                        "named <kind>_<priority>, all in every repeat")
    parser.add_argument("--update-stagger", action="store_true",
                        help="the pipelined and distributed learners update at staggered steps (update_stagger)")
    parser.add_argument("--render-workers", type=_counts, default=(0,), metavar="K[,K...]",
                        help="render workers of the distributed launch's world (swarm launch --render-workers; "
                        "default 0); several, comma-separated: a distributed arm each, named distributed_rw<K>")
    parser.add_argument("--world-restarts", type=int, default=None, metavar="N",
                        help="the distributed launch's --world-restarts (default: the launcher's; 0: a world "
                        "that dies ends the session)")
    parser.add_argument("--pair", action="store_true",
                        help="also time two serial trainers at once (arm serial_pair) and report two_core_ceiling: "
                        "what a split over both cores could reach with no overhead")
    parser.add_argument("--repeats", type=int, default=MIN_REPEATS,
                        help=f"repeats, arms alternated; medians are reported (default {MIN_REPEATS})")
    parser.add_argument("--seed", type=int, default=0)


def _priorities(text: str) -> tuple[str, ...]:
    names = tuple(name.strip() for name in text.split(",") if name.strip())
    bad = [name for name in names if name not in UPDATE_PRIORITIES]
    if not names or bad or len(set(names)) != len(names):
        raise argparse.ArgumentTypeError(f"{text!r}: give one or more of {', '.join(UPDATE_PRIORITIES)}, "
                                         "comma-separated, each once")
    return names


def _counts(text: str) -> tuple[int, ...]:
    try:
        counts = tuple(int(part) for part in text.split(",") if part.strip())
    except ValueError:
        counts = ()
    if not counts or any(not 0 <= count <= 16 for count in counts) or len(set(counts)) != len(counts):
        raise argparse.ArgumentTypeError(f"{text!r}: give one or more counts in 0..16, comma-separated, each once")
    return counts


Arm = tuple[str, "str | None", int]


def arms_of(priorities: tuple[str, ...], render_workers: tuple[int, ...] = (0,), pair: bool = False) -> dict[str, Arm]:
    """Each arm's name and (kind, update priority, render workers): serial, then a pipelined arm per priority and
    a distributed arm per priority and count of render workers (``pipelined`` and ``distributed`` where there is
    one of each, ``<kind>_<priority>`` where there are several priorities, ``_rw<K>`` after it where there are
    several counts); with ``pair``, ``serial_pair`` after serial."""
    arms: dict[str, Arm] = {"serial": ("serial", None, 0)}
    if pair:
        arms["serial_pair"] = ("serial_pair", None, 0)
    for priority in priorities:
        base = {kind: kind if len(priorities) == 1 else f"{kind}_{priority}" for kind in KINDS}
        arms[base["pipelined"]] = ("pipelined", priority, 0)
        for workers in render_workers:
            name = base["distributed"] if len(render_workers) == 1 else f"{base['distributed']}_rw{workers}"
            arms[name] = ("distributed", priority, workers)
    return arms


def run(args: argparse.Namespace) -> dict[str, Any]:
    if args.steps < 100 or args.repeats < 1 or args.learning_starts < 0 or args.update_lag < 1:
        raise ValueError("--steps must be >= 100, --repeats >= 1, --learning-starts >= 0 and --update-lag >= 1")
    if args.world_restarts is not None and args.world_restarts < 0:
        raise ValueError("--world-restarts must be >= 0")
    if note := repeats_note(args.repeats):
        print(note, file=sys.stderr, flush=True)
    arms = arms_of(args.update_priority, args.render_workers, args.pair)
    names = tuple(arms)
    rates: dict[str, list[float]] = {arm: [] for arm in names}
    busy: dict[str, list[list[float] | None]] = {arm: [] for arm in names}
    with tempfile.TemporaryDirectory(prefix="swarm-bench-train-") as tmp:
        for repeat in range(args.repeats):
            folder = Path(tmp) / f"repeat{repeat}"
            for arm in arm_order(names, repeat):
                kind, priority, workers = arms[arm]
                if kind == "distributed":
                    rate, cores = _distributed(args, priority, folder / arm, workers)
                elif kind == "serial_pair":
                    rate, cores = _serial_pair(args, folder / arm)
                else:
                    rate, cores = _in_process(args, priority, folder / arm)
                rates[arm].append(rate)
                busy[arm].append(cores)
            print(f"repeat {repeat} ({'-'.join(arm_order(names, repeat))}): "
                  + ", ".join(f"{arm} {rates[arm][-1]:.1f} steps/s ({format_busy(busy[arm][-1])})" for arm in names)
                  + "; ratios " + ", ".join(f"{arm} {rates[arm][-1] / rates['serial'][-1]:.3f}"
                                            for arm in names[1:]),
                  file=sys.stderr, flush=True)
    ratios = {arm: paired(rates[arm], rates["serial"]) for arm in names[1:]}
    for arm in names[1:]:
        print(f"{arm}/serial: median {ratios[arm]['median']} (min {ratios[arm]['min']}, max {ratios[arm]['max']}, "
              f"{args.repeats} repeats); {arm} {format_busy(median_busy(busy[arm]))}", file=sys.stderr, flush=True)
    ceiling = {}
    if args.pair:
        pairs = paired([2 * r for r in rates["serial_pair"]], rates["serial"])
        ceiling = {"two_core_ceiling": pairs["median"], "two_core_ceilings": pairs["ratios"]}
        print(f"two cores' ceiling (2 x serial_pair / serial): median {pairs['median']} (min {pairs['min']}, "
              f"max {pairs['max']})", file=sys.stderr, flush=True)
    return {
        **{f"{arm}_steps_per_s": round(statistics.median(rates[arm]), 1) for arm in names},
        **ceiling,
        **{key: value for arm in names[1:] for key, value in ratio_figures(arm, ratios[arm]).items()},
        **arm_figures(rates, busy, names, args.repeats),
        "scenario": args.scenario,
        "steps": args.steps,
        "update_lag": args.update_lag,
        "update_priority": args.update_priority[0] if len(args.update_priority) == 1 else list(args.update_priority),
        "update_stagger": args.update_stagger,
        "render_workers": args.render_workers[0] if len(args.render_workers) == 1 else list(args.render_workers),
        "world_restarts": args.world_restarts,
        "repeats": args.repeats,
        "goal_pipelined_ratio": 1.5,
        "goal_distributed_ratio": 1.6,
        "goal_cpu_busy": 0.9,
    }


def _overrides(args: argparse.Namespace, priority: str | None) -> dict[str, Any]:
    """The learners' settings: serial (``priority`` None) inline with the defaults, else pipelined as asked."""
    if priority is None:
        return {"learning_starts": args.learning_starts, "log_every": 10**6, "update_lag": 0}
    return {"learning_starts": args.learning_starts, "log_every": 10**6, "update_lag": args.update_lag,
            "update_priority": priority, "update_stagger": args.update_stagger}


def _in_process(args: argparse.Namespace, priority: str | None, run_dir: Path, seed: int | None = None,
                together: Any = None) -> tuple[float, list[float] | None]:
    """Steps/s of the in-process trainer over the timed window, and the cores' busy fractions over it; with
    ``together`` (a barrier), the window starts when every process waiting on it is ready."""
    from training.config import make_config
    from training.trainer import Trainer

    config = make_config("c51-duel", "cpu", scenario=args.scenario, seed=args.seed if seed is None else seed,
                         steps=args.learning_starts + args.steps + 1, **_overrides(args, priority))
    trainer = Trainer(config, run_dir)
    meter = CpuMeter()
    try:
        while trainer.step < args.learning_starts:
            trainer.act_and_step()
        if together is not None:
            together.wait()
        meter.start()
        first, start = trainer.step, time.perf_counter()
        while trainer.step < first + args.steps:
            trainer.act_and_step()
        rate = (trainer.step - first) / (time.perf_counter() - start)
        return rate, meter.stop()
    finally:
        trainer.close()


def _pair_member(args: argparse.Namespace, run_dir: Path, seed: int, together: Any, results: Any) -> None:
    results.put((seed, _in_process(args, None, run_dir, seed, together)))


def _serial_pair(args: argparse.Namespace, out: Path) -> tuple[float, list[float] | None]:
    """The mean steps/s of two serial trainers timed at once in two processes (spawned, so that neither
    inherits this one's state), and the cores' busy fractions over the first one's window."""
    import multiprocessing

    context = multiprocessing.get_context("spawn")
    args = argparse.Namespace(**{k: v for k, v in vars(args).items() if not callable(v)})  # the CLI's handler stays
    together, results = context.Barrier(2), context.Queue()
    members = [context.Process(target=_pair_member, args=(args, out / f"seed{seed}", seed, together, results))
               for seed in (args.seed, args.seed + 1)]
    for member in members:
        member.start()
    got: list[tuple[int, tuple[float, list[float] | None]]] = []
    try:
        while len(got) < len(members):
            try:
                got.append(results.get(timeout=1.0))
            except queue.Empty:
                failed = [m.exitcode for m in members if m.exitcode not in (None, 0)]
                if failed:
                    raise RuntimeError(f"a serial trainer of the pair ended with exit code {failed[0]}") from None
    finally:
        for member in members:
            member.join(timeout=60)
            if member.is_alive():
                member.kill()
    got.sort(key=lambda item: item[0])
    return statistics.fmean(rate for _, (rate, _) in got), got[0][1][1]


def _distributed(args: argparse.Namespace, priority: str, out: Path,
                 render_workers: int = 0) -> tuple[float, list[float] | None]:
    """Steps/s of the launch after learning began (from the world's statuses), and the cores' busy fractions
    between the first and the last of those statuses."""
    from bench.session import follow, steps_per_s
    from swarm.launcher import LaunchConfig, Launcher
    from world import load_scenario

    steps = args.learning_starts + args.steps
    cfg = LaunchConfig(scenario=args.scenario, agents=load_scenario(args.scenario).n_uavs, mode="train", steps=steps,
                       seed=args.seed, run="bench-train", out=out, restart_agents=False,
                       render_workers=render_workers, train_overrides=_overrides(args, priority),
                       **({} if args.world_restarts is None else {"world_restarts": args.world_restarts}))
    meter = WindowMeter()
    _, samples = follow(Launcher(cfg, say=lambda line: None, progress=False), out, meter,
                        min_steps=max(1, args.learning_starts), poll_s=0.01)
    cores = meter.cores
    return steps_per_s(samples, out, "launch, after learning began,"), cores
