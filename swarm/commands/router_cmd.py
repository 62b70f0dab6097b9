"""`swarm router`: the run's Zenoh router with per-role authentication and access control."""

from __future__ import annotations

import argparse
import signal
import sys
from pathlib import Path

from swarm.commands.tls_options import add_tls_argument, listen_endpoints
from swarm.fabric import DEFAULT_ENDPOINT


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "router",
        help="run the Zenoh router of a run (authentication + access control), or print who may do what",
        description=(
            "Runs a Zenoh router for one run. Each role (world, uav<i>, recorder, gateway<i>, central) "
            "authenticates with its own user and password, generated into --creds-dir if missing, and "
            "may only use its own keys. Prints a line starting with 'ready:' once it accepts "
            "connections; stops on SIGINT or SIGTERM. On one host the world server runs this same router "
            "itself (swarm world serve --listen, the default of swarm launch), so that frames and actions "
            "cross one hop; a separate router is for a world that must be a client, e.g. on another host "
            "than the one the agents reach (swarm world serve --connect)."
        ),
    )
    parser.add_argument("--run", help="run name (required unless --print-acl)")
    parser.add_argument("--agents", type=int, required=True, help="number of UAVs (roles uav0 .. uav<N-1>)")
    parser.add_argument(
        "--listen",
        action="append",
        metavar="ENDPOINT",
        help=f"endpoint to listen on, repeatable (default {DEFAULT_ENDPOINT}; tcp/0.0.0.0:7447 for other hosts)",
    )
    parser.add_argument("--creds-dir", type=Path, help="credentials folder of the run (default runs/RUN/creds)")
    parser.add_argument("--gateways", action="store_true", help="add a gateway<i> role for every UAV")
    parser.add_argument("--central", action="store_true", help="add the central role (shared-policy baseline)")
    parser.add_argument("--print-acl", action="store_true", help="print the matrix of who may do what, and exit")
    add_tls_argument(parser)
    parser.set_defaults(handler=_handle)


def _handle(args: argparse.Namespace) -> int:
    if args.print_acl:
        return _print_acl(args)
    if not args.run:
        raise ValueError("--run is required")
    listen = listen_endpoints(args.listen, args.tls, DEFAULT_ENDPOINT)
    stop_signals = {signal.SIGINT, signal.SIGTERM}
    # Blocked before Zenoh starts its threads, which inherit the mask: the signal then waits for sigwait
    # here, whereas a Python handler may never run if a Zenoh thread takes the signal while this one sleeps.
    signal.pthread_sigmask(signal.SIG_BLOCK, stop_signals)
    from swarm.fabric.router import RouterConfig, serve

    cfg = RouterConfig(
        run=args.run,
        agents=args.agents,
        creds_dir=args.creds_dir or Path("runs") / args.run / "creds",
        listen=listen,
        gateways=args.gateways,
        central=args.central,
    )
    try:
        serve(cfg, announce=lambda line: print(line, flush=True), until=lambda: signal.sigwait(stop_signals))
    except OSError as exc:
        print(f"swarm router: error: {exc}", file=sys.stderr)
        return 1
    return 0


def _print_acl(args: argparse.Namespace) -> int:
    from swarm.fabric.acl import access_matrix, format_table, matrix_keys, run_grants

    run = args.run or "RUN"
    grants = run_grants(run, args.agents, gateways=args.gateways, central=args.central)
    print(
        f"Keys under swarm/{run}/. pub: may publish; sub: may subscribe; token: may declare a liveliness "
        "token; watch: sees liveliness tokens; -: denied."
    )
    print(format_table(access_matrix(run, grants, matrix_keys(run, args.agents))))
    return 0
