"""Ray's cost to a sweep's trial: the same `swarm train` run alone and as the one trial of a `swarm sweep` (on its own
local Ray instance), side by side, each pinned to a core of its own, then again with the cores swapped.

    swarm bench sweep --scenario s1 --steps 3000 --log-every 500 --out runs/bench-sweep

The sweep's core holds everything Ray runs (its driver, GCS, raylet, the worker) besides the trial. The run alone
gets OMP_NUM_THREADS=1, as Ray gives a one-CPU task (without it, its libraries' thread pools share its one core:
``--alone-threads-as-is``), so that the ratio is Ray's own cost. Each side's
steps/s is taken over its metrics.csv rows after the first (the first holds the start-up), as total steps over
total time; the ratio is the trial's over the run's alone, ``sweep_ratio`` the median over repeats (goal >= 0.95).
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Any


def rate(metrics: Path) -> float:
    """Steps per second over the rows after the first: total steps over total time."""
    with open(metrics, newline="") as stream:
        rows = [r for r in csv.DictReader(stream) if r]
    if len(rows) < 2:
        raise RuntimeError(f"{metrics} has {len(rows)} rows: give --steps several --log-every")
    steps = [int(r["step"]) for r in rows]
    seconds = sum((b - a) / float(r["steps_per_s"]) for a, b, r in zip(steps, steps[1:], rows[1:], strict=False))
    return (steps[-1] - steps[0]) / seconds


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--scenario", default="s1")
    parser.add_argument("--algo", default="c51-duel")
    parser.add_argument("--steps", type=int, default=3000)
    parser.add_argument("--log-every", type=int, default=500)
    parser.add_argument("--repeats", type=int, default=2, help="side-by-side runs, the cores swapped each time")
    parser.add_argument("--out", type=Path, default=Path("runs/bench-sweep"))
    parser.add_argument("--alone-threads-as-is", action="store_true",
                        help="leave OMP_NUM_THREADS of the run alone as it is (default: 1, as Ray sets it)")


def run(args: argparse.Namespace) -> dict[str, Any]:
    from bench.cpu import paired, ratio_figures

    cores = sorted(os.sched_getaffinity(0))
    if len(cores) < 2:
        raise SystemExit("needs two cores: one for the run alone, one for the sweep")
    if args.out.exists():
        shutil.rmtree(args.out)
    args.out.mkdir(parents=True)
    settings = ["--scenario", args.scenario, "--algo", args.algo, "--steps", str(args.steps), "--log-every",
                str(args.log_every), "--seed", "0"]
    repeats = []
    for k in range(args.repeats):
        alone_core, sweep_core = (cores[0], cores[1]) if k % 2 == 0 else (cores[1], cores[0])
        alone = args.out / f"alone-{k}"
        spec = args.out / f"sweep-{k}.toml"
        spec.write_text(f'command = "train"\nout = "{args.out / f"sweep-{k}"}"\n[base]\nscenario = "{args.scenario}"\n'
                        f'algo = "{args.algo}"\nsteps = {args.steps}\nlog-every = {args.log_every}\n'
                        '[grid]\nseed = [0]\n')
        swarm = [sys.executable, "-m", "swarm.cli"]
        run_alone = subprocess.Popen(["taskset", "-c", str(alone_core), *swarm, "train", *settings, "--out",
                                      str(alone), "--no-progress"], stdout=subprocess.DEVNULL,
                                     env=os.environ if args.alone_threads_as_is else {**os.environ,
                                                                                     "OMP_NUM_THREADS": "1"})
        run_sweep = subprocess.Popen(["taskset", "-c", str(sweep_core), *swarm, "sweep", str(spec), "--cpus", "1",
                                      "--progress-every", "600"], stdout=subprocess.DEVNULL)
        if run_alone.wait() != 0 or run_sweep.wait() != 0:
            raise SystemExit(f"repeat {k}: the run alone or the sweep failed (see {args.out})")
        alone_rate = rate(alone / "metrics.csv")
        trial_rate = rate(args.out / f"sweep-{k}" / "seed-0" / "run" / "metrics.csv")
        repeats.append({"alone_core": alone_core, "sweep_core": sweep_core, "alone_steps_per_s": round(alone_rate, 2),
                        "trial_steps_per_s": round(trial_rate, 2), "ratio": round(trial_rate / alone_rate, 4)})
        print(f"repeat {k}: alone on core {alone_core} {alone_rate:.2f} steps/s, sweep trial on core {sweep_core} "
              f"{trial_rate:.2f} steps/s, ratio {trial_rate / alone_rate:.3f}", flush=True)
    pairs = paired([r["trial_steps_per_s"] for r in repeats], [r["alone_steps_per_s"] for r in repeats])
    return {"scenario": args.scenario, "algo": args.algo, "steps": args.steps,
            "alone_omp_threads": "as is" if args.alone_threads_as_is else 1, "repeats": repeats,
            **ratio_figures("sweep", pairs), "goal_sweep_ratio": 0.95}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    add_arguments(parser)
    print(json.dumps(run(parser.parse_args(argv))))
    return 0


if __name__ == "__main__":
    sys.exit(main())
