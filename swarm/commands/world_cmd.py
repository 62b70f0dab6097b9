"""`swarm world list | show`: the scenarios, and pictures of a world."""

from __future__ import annotations

import argparse
from pathlib import Path


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "world",
        help="the city world: list scenarios, draw a scenario's map and cameras",
        description="The PyBullet city world shared by every process.",
    )
    verbs = parser.add_subparsers(dest="world_verb", metavar="VERB", required=True)

    listing = verbs.add_parser("list", help="list the scenarios", description="List the shipped scenarios.")
    listing.set_defaults(handler=_list)

    show = verbs.add_parser(
        "show",
        help="write a top-down map and each UAV's first-person view at the start (PNG)",
        description=(
            "Write a top-down map of the scenario's city (buildings shaded by height, the target zone, the "
            "start positions, the ceiling) and each UAV's first-person camera frame at the start, as PNG files."
        ),
    )
    show.add_argument("--scenario", default="s1", help="scenario name or .toml path (default: s1)")
    show.add_argument("--out", type=Path, default=Path("out/world"), help="folder for the PNG files")
    show.add_argument("--seed", type=int, default=0, help="episode seed: start jitter and target phase")
    show.add_argument("--renderer", choices=("tiny", "egl"), default="tiny", help="camera renderer")
    show.set_defaults(handler=_show)


def _list(args: argparse.Namespace) -> int:
    from world import list_scenarios, load_scenario

    for name in list_scenarios():
        cfg = load_scenario(name)
        sx, sy = cfg.city_size_m
        print(f"{name:<6} {cfg.n_uavs} UAV(s)  {sx:g} m x {sy:g} m  {cfg.max_steps} steps  {cfg.description}")
    return 0


def _show(args: argparse.Namespace) -> int:
    from world import make_env
    from world.show import show

    env = make_env(args.scenario, renderer=args.renderer)
    try:
        paths = show(env, args.out, seed=args.seed)
    finally:
        env.close()
    for path in paths:
        print(path)
    return 0
