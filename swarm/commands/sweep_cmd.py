"""`swarm sweep`, `swarm results`: a grid of runs on Ray, and its figures over seeds."""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def register(subparsers: argparse._SubParsersAction) -> None:
    sweep = subparsers.add_parser(
        "sweep",
        help="run a grid of trials (swarm train, distill, launch --mode train or eval) on Ray; resumable",
        description="Run every trial of a sweep spec (a TOML file: the command, [base] settings, a [grid] of "
        "settings whose every combination is a trial, an optional [eval] after each) as Ray tasks, each holding its "
        "CPUs and writing its own run folder under the sweep's folder. Without --address, a local Ray instance is "
        "started and stopped; --address auto|HOST:PORT joins a cluster (ray start --head; ray start --address "
        "HOST:PORT on the other machines; the sweep's folder on a file system they all see). Running the same spec "
        "again skips the finished trials and resumes the others from their checkpoints. Progress every "
        "--progress-every seconds; at the end OUT/results.csv and OUT/results.json, every trial's settings and "
        "final figures. Ctrl-C stops every trial at a checkpoint (a second Ctrl-C at once).",
        epilog="example spec: command = \"train\" / [base] scenario = \"s1\", steps = 200000 / [grid] algo = "
        "[\"c51-duel\", \"dqn\"], seed = [0, 1, 2] / [eval] episodes = 200   (README: Sweeps)",
    )
    sweep.add_argument("spec", type=Path, help="sweep spec, a TOML file")
    sweep.add_argument("--out", type=Path, default=None, help="the sweep's folder (default: the spec's out, else "
                       "runs/sweeps/<spec name>)")
    sweep.add_argument("--address", default=None, metavar="auto|HOST:PORT",
                       help="join this Ray cluster instead of starting a local instance")
    sweep.add_argument("--cpus", type=int, default=None, metavar="N",
                       help="CPUs of the local Ray instance (default: every core of this machine)")
    sweep.add_argument("--progress-every", type=float, default=30.0, metavar="S",
                       help="seconds between progress lines (default 30)")
    sweep.add_argument("--check", action="store_true",
                       help="check the spec and list its trials (and what each would do), run nothing")
    sweep.set_defaults(handler=_sweep)

    results = subparsers.add_parser(
        "results",
        help="a sweep's figures over seeds: interquartile means with 95%% stratified bootstrap intervals, a "
        "performance profile and learning curves with bands",
        description="Group a sweep's trials by their settings but the seed (and the task, --task, e.g. the "
        "scenario), and give each group's interquartile mean of final greedy success over its seeds with a 95% "
        "stratified bootstrap interval (seeds drawn within each task, then each seed's evaluation episodes), as "
        "rliable does; draw a performance profile (the share of runs above each success threshold, with its band) "
        "and learning curves (success rate against steps from each trial's metrics.csv: the IQM over seeds, with "
        "its band). Writes SWEEP/aggregate.csv, aggregate.json, profile.png and curves.png.",
    )
    results.add_argument("sweep", type=Path, help="a swarm sweep folder (with results.json)")
    results.add_argument("--seed-key", default=None, help="the setting that is the seed (default: the spec's, seed)")
    results.add_argument("--task", default=None, metavar="SETTING",
                         help="the setting that is the task, aggregated over (default: scenario where it varies)")
    results.add_argument("--score", choices=("eval", "train"), default="eval",
                         help="eval: final greedy success (the sweep's [eval]); train: the last training window's "
                         "success (default eval, train where no trial was evaluated)")
    results.add_argument("--resamples", type=int, default=10_000, help="bootstrap resamples (default 10000)")
    results.add_argument("--json", action="store_true", help="print one JSON object")
    results.set_defaults(handler=_results)


def _sweep(args: argparse.Namespace) -> int:
    from swarm.sweep import load_spec, plan, read_trial, run_sweep

    spec = load_spec(args.spec, args.out)
    if args.cpus is not None and args.cpus < 1:
        raise ValueError(f"--cpus {args.cpus} must be at least 1")
    if args.progress_every <= 0:
        raise ValueError(f"--progress-every {args.progress_every} must be above 0")
    if args.check:
        done = {t.name for t in spec.trials if (read_trial(t) or {}).get("state") == "done"}
        print(f"sweep {spec.out}: {len(spec.trials)} trials of swarm {spec.command}, {len(done)} done, "
              f"{len(spec.trials) - len(done)} to run")
        for trial in spec.trials:
            if trial.name in done:
                print(f"  {trial.name} ({trial.cpus:g} CPUs): done, skipped")
                continue
            how = plan(trial)
            print(f"  {trial.name} ({trial.cpus:g} CPUs): swarm {' '.join(how['argv'] or ['(nothing: complete)'])}"
                  + (f"; then swarm {' '.join(how['eval_argv'])}" if how["eval_argv"] else ""))
        return 0
    summary = run_sweep(spec, address=args.address, cpus=args.cpus, say=lambda line: print(line, flush=True),
                        progress_every_s=args.progress_every)
    if summary["interrupted"]:
        return 130
    return 1 if summary["failed"] else 0


def _results(args: argparse.Namespace) -> int:
    from training.results import aggregate_sweep

    report = aggregate_sweep(args.sweep, seed_key=args.seed_key, task_key=args.task, score=args.score,
                             resamples=args.resamples, say=None if args.json else print)
    if args.json:
        print(json.dumps(report, sort_keys=True, default=str))
    return 0
