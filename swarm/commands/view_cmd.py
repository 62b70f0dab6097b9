"""`swarm view`: a running session served live to Foxglove over its WebSocket protocol."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from swarm.commands.tls_options import add_tls_argument, client_endpoints
from swarm.fabric import DEFAULT_ENDPOINT


def register(subparsers: argparse._SubParsersAction) -> None:
    from swarm.view import DEFAULT_LISTEN

    parser = subparsers.add_parser(
        "view",
        help="serve a running session live to Foxglove (cameras, 3D city with trails, rewards, events)",
        description=(
            "Connect as the read-only recorder role and serve the run over the Foxglove WebSocket protocol "
            "(foxglove-sdk): each UAV's camera (foxglove.RawImage), the city and the trails (foxglove.SceneUpdate), "
            "UAV and target transforms, rewards, actions, presence, and the world's events and status as "
            "/world/<topic>. In Foxglove: Open connection, Foxglove WebSocket, ws://HOST:PORT; the layout "
            "docs/foxglove-layout.json shows the cameras, the scene and plots of reward and success. A slow or absent "
            "client loses frames at the viewer, never at the world. Prints a line starting with 'ready:' once serving."
        ),
    )
    parser.add_argument("--run", required=True, help="run name (second chunk of every key)")
    parser.add_argument("--creds-dir", type=Path, required=True, help="folder of the run's credentials")
    parser.add_argument(
        "--listen",
        default=DEFAULT_LISTEN,
        metavar="HOST:PORT",
        help=f"where Foxglove connects (default {DEFAULT_LISTEN}; port 0: a free one)",
    )
    parser.add_argument(
        "--connect",
        action="append",
        default=None,
        metavar="ENDPOINT",
        help=f"router endpoint (repeatable), default {DEFAULT_ENDPOINT}",
    )
    parser.add_argument("--scenario", default=None, help="scenario name or .toml: the city is shown from the start")
    parser.add_argument("--agents", type=int, default=None, help="number of UAVs (default: as they appear)")
    parser.add_argument(
        "--nice", type=int, default=10, help="lower the viewer's CPU priority by this much (0: as it is)"
    )
    add_tls_argument(parser)
    parser.set_defaults(handler=_view)


def _view(args: argparse.Namespace) -> int:
    import os

    connect = client_endpoints(args.connect, args.tls, DEFAULT_ENDPOINT, creds_dir=args.creds_dir, role="recorder",
                               run=args.run)

    from swarm.processes import install_stop_handlers
    from swarm.view.live import Viewer, ViewerConfig

    if args.nice:
        os.nice(args.nice)  # the viewer is not in the control loop: the world and the agents go first
    cfg = ViewerConfig(
        run=args.run,
        creds_dir=args.creds_dir,
        connect=connect,
        listen=args.listen,
        scenario=args.scenario,
        agents=args.agents,
    )
    viewer = Viewer(cfg, announce=lambda line: print(line, flush=True))
    install_stop_handlers(viewer.stop)
    try:
        report = viewer.run()
    except (ConnectionError, OSError) as exc:
        print(f"swarm view: error: {exc}", file=sys.stderr)
        return 1
    print(report.line(), flush=True)
    return 0
