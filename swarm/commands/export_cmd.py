"""`swarm export`: one UAV's trained policy as a self-contained TorchScript file for onboard flight."""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def register(subparsers: argparse._SubParsersAction) -> None:
    export = subparsers.add_parser(
        "export",
        help="write a UAV's greedy policy as a self-contained TorchScript file (frames in, actions out), or with "
        "--all every UAV's into a policy folder that swarm launch --mode fly flies",
        description=(
            "Exports the greedy policy of a run's latest checkpoint (or of one learner checkpoint file) as a "
            "TorchScript file that `swarm agent --mode fly --policy FILE` or any torch.jit.load flies without the "
            "training code: uint8 frames (84, 84, 3) or (N, 84, 84, 3) in, int64 actions out. The file carries its "
            "metadata (algorithm, scenario, UAV, frame shape, action names, software version), printed as JSON; "
            "--info prints it again from an exported file."
        ),
    )
    export.add_argument("source", type=Path, nargs="+",
                        help="run folder or learner checkpoint; with --info, an exported policy; with --all, several "
                        "run, snapshot or policy folders make an ensemble: each UAV's file flies the mean of their "
                        "move probabilities (softmax of Q) for that UAV")
    export.add_argument(
        "--uav",
        type=int,
        metavar="I",
        help="UAV whose policy to export: required for an ip run folder, optional otherwise",
    )
    export.add_argument("--out", type=Path, metavar="FILE", help="TorchScript file to write, e.g. policy.pt")
    export.add_argument("--info", action="store_true", help="print the metadata of an exported policy and exit")
    export.add_argument(
        "--all",
        type=Path,
        metavar="DIR",
        help="export every policy of a run folder into DIR (uav<i>.pt, or central.pt for sp) with a manifest.json, "
        "the folder `swarm launch --mode fly --policy-dir DIR` flies",
    )
    export.add_argument(
        "--eval",
        type=int,
        default=0,
        metavar="N",
        help="with --all: also fly N greedy evaluation episodes and keep the summary in the manifest",
    )
    export.add_argument(
        "--eval-city-seeds",
        action="append",
        default=None,
        metavar="POOL",
        help="with --eval: fly N episodes in cities drawn from POOL ('A-B', 'A,B,C', 'fresh'), each POOL its own "
        "condition in the manifest (e.g. 0-999, the held-out cities); default: the run's own scenario",
    )
    export.add_argument(
        "--eval-max-steps",
        type=int,
        default=None,
        metavar="N",
        help="with --eval: time limit of an evaluation episode (default: the scenario's); kept in the manifest",
    )
    export.set_defaults(handler=_export)


def _export(args: argparse.Namespace) -> int:
    from deploy.export import export_policy, read_policy_info, run_learner

    if len(args.source) > 1 and args.all is None:
        raise ValueError(f"{len(args.source)} sources make an ensemble, which goes with --all DIR")
    if args.all is not None:
        return _export_all(args)
    args.source = args.source[0]
    if args.info:
        if args.out is not None or args.uav is not None:
            raise ValueError("--info reads an exported policy: it takes no --out or --uav")
        print(json.dumps(read_policy_info(args.source), sort_keys=True))
        return 0
    if args.eval:
        raise ValueError("--eval goes with --all")
    if args.out is None:
        raise ValueError("--out FILE is required (or --all DIR for every policy of a run, or --info)")
    if not args.source.exists():
        raise FileNotFoundError(f"{args.source} does not exist: give a run folder or a learner checkpoint")
    from swarm.fabric.actions import ACTION_NAMES
    from training.levels import run_flight_levels

    checkpoint = args.source
    if args.source.is_dir():
        from training.trainer import read_run

        config, record = read_run(args.source)
        checkpoint = run_learner(args.source, config, record, args.uav)
        levels = run_flight_levels(args.source)
    else:  # a learner file of a run: RUN/checkpoints/<file> or RUN/snapshots/<step>/<file>
        levels = run_flight_levels(checkpoint.parent) or run_flight_levels(checkpoint.parent.parent)
    print(json.dumps(export_policy(checkpoint, args.out, uav=args.uav, action_names=ACTION_NAMES,
                                   flight_levels=levels), sort_keys=True))
    return 0


def _export_all(args: argparse.Namespace) -> int:
    from deploy.export import export_ensemble, export_run, write_manifest
    from swarm.fabric.actions import ACTION_NAMES

    if args.out is not None or args.uav is not None or args.info:
        raise ValueError("--all DIR exports every UAV of a run: it takes no --out, --uav or --info")
    for source in args.source:
        if not source.is_dir():
            raise ValueError(f"--all needs a run folder, and {source} is not a folder")
    if args.eval < 0:
        raise ValueError(f"--eval {args.eval} is out of range: 0 or more episodes")
    if (args.eval_city_seeds or args.eval_max_steps is not None) and not args.eval:
        raise ValueError("--eval-city-seeds and --eval-max-steps go with --eval N")
    evaluation = None
    if args.eval:
        from training.evaluate import evaluate, parse_condition

        conditions = [parse_condition(text) for text in args.eval_city_seeds or []]
        overrides = {} if args.eval_max_steps is None else {"max_steps": args.eval_max_steps}

        def evaluated(source: Path) -> dict:
            return evaluate(source, episodes=args.eval, conditions=conditions, overrides=overrides)

    if len(args.source) > 1:
        manifest = export_ensemble(args.source, args.all, action_names=ACTION_NAMES)
        if args.eval:  # the ensemble is flown as written
            manifest["evaluation"] = evaluated(args.all)
            write_manifest(args.all, manifest)
        print(json.dumps(manifest, sort_keys=True))
        return 0
    if args.eval:
        evaluation = evaluated(args.source[0])
    print(json.dumps(export_run(args.source[0], args.all, action_names=ACTION_NAMES, evaluation=evaluation),
                     sort_keys=True))
    return 0
