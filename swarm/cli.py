"""The `swarm` command: one entry point, one sub-command per verb.

Each area of the project contributes its verbs through a small module with a
``register(subparsers)`` function; heavy imports (torch, pybullet, zenoh) happen
inside the handlers, so ``swarm --help`` stays fast.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from swarm import __version__

# Modules that add verbs to the command line, in the order they appear in --help.
COMMAND_MODULES = (
    "swarm.commands.world_cmd",
    "swarm.commands.bench_cmd",
    "swarm.commands.training_cmd",
    "swarm.commands.router_cmd",
    "swarm.commands.deploy_cmd",
    "swarm.commands.export_cmd",
    "swarm.commands.agent_cmd",
    "swarm.commands.launch_cmd",
    "swarm.commands.bench_pong_cmd",
    "swarm.commands.record_cmd",
    "swarm.commands.view_cmd",
    "swarm.commands.sweep_cmd",
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="swarm",
        description=(
            "Decentralized multi-UAV reinforcement learning with no communication between UAVs: "
            "a PyBullet city, C51-Duel learners, one process per UAV over Zenoh."
        ),
    )
    parser.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    subparsers = parser.add_subparsers(dest="verb", metavar="VERB", required=True)
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(subparsers)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.handler(args) or 0)
    except KeyboardInterrupt:
        return 130
    except (ValueError, FileNotFoundError, KeyError) as exc:
        print(f"swarm {args.verb}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
