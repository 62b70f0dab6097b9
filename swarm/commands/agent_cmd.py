"""`swarm agent --uav I`: one UAV's learner or greedy policy, as its own process on the router."""

from __future__ import annotations

import argparse
from pathlib import Path

from swarm.commands.tls_options import add_tls_argument, client_endpoints


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "agent",
        help="run one UAV's agent: its own learner (train) or greedy policy (fly) over Zenoh",
        description=(
            "Connect as role uav<I>, subscribe to that UAV's observations only, answer each with an action. "
            "Train mode runs its own learner and checkpoints to --checkpoint-dir/uav<I>/ (read back on restart); "
            "fly mode runs a greedy policy from --policy (a learner checkpoint or an exported policy file). "
            "--central acts for every UAV with one learner (the shared-policy baseline, role 'central')."
        ),
    )
    parser.add_argument("--uav", type=int, default=0, help="index of the UAV this agent flies")
    parser.add_argument("--run", default="default", help="run name (second chunk of every key)")
    parser.add_argument("--mode", choices=("train", "fly"), default="train")
    parser.add_argument("--train-config", type=Path, default=None, help="learner TOML (train mode)")
    parser.add_argument("--policy", type=Path, default=None, help="checkpoint or exported policy (fly mode)")
    parser.add_argument("--checkpoint-dir", type=Path, default=Path("runs/default/agents"))
    parser.add_argument("--checkpoint-every", type=int, default=5000, help="transitions between checkpoints")
    parser.add_argument(
        "--world-timeout-s",
        type=float,
        default=60.0,
        help="exit with a clear message after this long without an observation",
    )
    parser.add_argument("--central", action="store_true", help="shared-policy baseline: act for every UAV")
    parser.add_argument("--num-uavs", type=int, default=1, help="central agent: how many UAVs")
    parser.add_argument(
        "--connect",
        action="append",
        default=None,
        metavar="ENDPOINT",
        help="router endpoint (repeatable), default tcp/127.0.0.1:7447",
    )
    parser.add_argument("--creds-dir", type=Path, required=True, help="folder of the run's credentials")
    add_tls_argument(parser)
    parser.set_defaults(handler=_agent)


def _agent(args: argparse.Namespace) -> int:
    import sys

    from swarm.fabric import DEFAULT_ENDPOINT

    role = "central" if args.central else f"uav{args.uav}"
    connect = client_endpoints(args.connect, args.tls, DEFAULT_ENDPOINT, creds_dir=args.creds_dir, role=role,
                               run=args.run)
    from agents.agent import EXIT_WORLD_SILENT, Agent, AgentConfig, WorldSilent
    from swarm.processes import install_stop_handlers

    cfg = AgentConfig(
        run=args.run,
        uav=args.uav,
        mode=args.mode,
        train_config=args.train_config,
        policy=args.policy,
        checkpoint_dir=args.checkpoint_dir,
        checkpoint_every=args.checkpoint_every,
        world_timeout_s=args.world_timeout_s,
        central=args.central,
        num_uavs=args.num_uavs,
        connect=connect,
        creds_dir=args.creds_dir,
    )
    agent = Agent(cfg, announce=lambda line: print(line, flush=True))
    install_stop_handlers(agent.stop)
    try:
        agent.run()
    except WorldSilent as exc:
        print(f"swarm agent: {exc}", file=sys.stderr, flush=True)
        code = EXIT_WORLD_SILENT
    else:
        code = 0
    stats = agent.stats  # what it handled, also when it gave up on a silent world
    print(
        f"agent {cfg.role}: {stats.observations} observations, {stats.actions} actions, "
        f"{stats.dropped} dropped messages ({stats.repeats} repeats), {stats.resumes} resumes",
        flush=True,
    )
    return code
