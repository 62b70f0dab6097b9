"""Training speed: steps/s of the serial and the pipelined in-process trainer and of a distributed launch.

Each repeat measures, one after the other on the same machine, C51-Duel-IP training on ``--scenario`` with
the ``cpu`` preset, learning from ``--learning-starts`` steps on (not 2,000, so that the timed window comes
soon), over ``--steps`` world steps once learning has started:

- ``serial``: ``swarm train``'s trainer with every update inline (``update_lag = 0``, the paper's schedule);
- ``pipelined``: the same trainer with ``update_lag = --update-lag``: each learner updates on its own thread
  while the world steps in a child process;
- ``distributed``: ``swarm launch --mode train`` with the same learners (pipelined alike): the world server
  and one agent process per UAV over Zenoh; its rate is read from the world's status messages.

Reported: the median steps/s of each and the median over repeats of each repeat's ratios
``pipelined_ratio`` (pipelined / serial, goal >= 1.5) and ``distributed_ratio`` (distributed / serial, goal
>= 1.6).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--scenario", default="s1", help="scenario (default s1, 3 UAVs)")
    parser.add_argument("--steps", type=int, default=1500, help="world steps timed once learning has started")
    parser.add_argument("--learning-starts", type=int, default=400, help="steps before the first update")
    parser.add_argument("--update-lag", type=int, default=2, help="steps an update's weights act later, pipelined")
    parser.add_argument("--repeats", type=int, default=3, help="repeats; medians are reported")
    parser.add_argument("--seed", type=int, default=0)


def run(args: argparse.Namespace) -> dict[str, Any]:
    if args.steps < 100 or args.repeats < 1 or args.learning_starts < 0 or args.update_lag < 1:
        raise ValueError("--steps must be >= 100, --repeats >= 1, --learning-starts >= 0 and --update-lag >= 1")
    rates: dict[str, list[float]] = {"serial": [], "pipelined": [], "distributed": []}
    with tempfile.TemporaryDirectory(prefix="swarm-bench-train-") as tmp:
        for repeat in range(args.repeats):
            folder = Path(tmp) / f"repeat{repeat}"
            rates["serial"].append(_in_process(args, 0, folder / "serial"))
            rates["pipelined"].append(_in_process(args, args.update_lag, folder / "pipelined"))
            rates["distributed"].append(_distributed(args, folder / "distributed"))
            print(f"repeat {repeat}: " + ", ".join(f"{k} {v[-1]:.1f}" for k, v in rates.items()) + " steps/s",
                  file=sys.stderr, flush=True)
    ratios = {kind: [r / s for r, s in zip(rates[kind], rates["serial"], strict=True)]
              for kind in ("pipelined", "distributed")}
    return {
        "serial_steps_per_s": round(statistics.median(rates["serial"]), 1),
        "pipelined_steps_per_s": round(statistics.median(rates["pipelined"]), 1),
        "distributed_steps_per_s": round(statistics.median(rates["distributed"]), 1),
        "pipelined_ratio": round(statistics.median(ratios["pipelined"]), 3),
        "distributed_ratio": round(statistics.median(ratios["distributed"]), 3),
        "pipelined_ratios": [round(r, 3) for r in ratios["pipelined"]],
        "distributed_ratios": [round(r, 3) for r in ratios["distributed"]],
        "scenario": args.scenario,
        "steps": args.steps,
        "update_lag": args.update_lag,
        "repeats": args.repeats,
        "goal_pipelined_ratio": 1.5,
        "goal_distributed_ratio": 1.6,
    }


def _overrides(args: argparse.Namespace, lag: int) -> dict[str, Any]:
    return {"learning_starts": args.learning_starts, "log_every": 10**6, "update_lag": lag}


def _in_process(args: argparse.Namespace, lag: int, run_dir: Path) -> float:
    from training.config import make_config
    from training.trainer import Trainer

    config = make_config("c51-duel", "cpu", scenario=args.scenario, seed=args.seed,
                         steps=args.learning_starts + args.steps + 1, **_overrides(args, lag))
    trainer = Trainer(config, run_dir)
    try:
        while trainer.step < args.learning_starts:
            trainer.act_and_step()
        first, start = trainer.step, time.perf_counter()
        while trainer.step < first + args.steps:
            trainer.act_and_step()
        return (trainer.step - first) / (time.perf_counter() - start)
    finally:
        trainer.close()


def _distributed(args: argparse.Namespace, out: Path) -> float:
    from bench.session import follow, steps_per_s
    from swarm.launcher import LaunchConfig, Launcher
    from world import load_scenario

    steps = args.learning_starts + args.steps
    cfg = LaunchConfig(scenario=args.scenario, agents=load_scenario(args.scenario).n_uavs, mode="train", steps=steps,
                       seed=args.seed, run="bench-train", out=out, restart_agents=False,
                       train_overrides=_overrides(args, args.update_lag))
    _, samples = follow(Launcher(cfg, say=lambda line: None, progress=False), out,
                        min_steps=max(1, args.learning_starts), poll_s=0.01)
    return steps_per_s(samples, out, "launch, after learning began,")
