"""The --tls option of the commands that open Zenoh links (launch, world serve, agent, record, view, gateway, router).

With --tls every endpoint must be ``tls/HOST:PORT`` (the default becomes tls/127.0.0.1:7447), and the process's
certificate files are checked before anything heavier is loaded, so a bad file is a one-line error at once. A
``tls/`` endpoint given without --tls is TLS all the same; --tls makes sure none is plain TCP.
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from pathlib import Path

TLS_HELP = (
    "TLS with client certificates (mutual TLS) on every link: endpoints tls/HOST:PORT (default "
    "tls/127.0.0.1:7447); the certificates are the run's, in CREDS_DIR/tls/ (made by the router with the "
    "credentials) or named in CREDS_DIR/tls.toml (bring your own); user/password and the access control stay"
)


def add_tls_argument(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--tls", action="store_true", help=TLS_HELP)


def client_endpoints(connect: Sequence[str] | None, tls: bool, default: str, *, creds_dir: Path, role: str,
                     run: str) -> tuple[str, ...]:
    """The endpoints a client connects to; with a TLS one, its role's certificate files checked first."""
    from swarm.fabric.tls import check_client, tls_endpoints, uses_tls

    endpoints = tls_endpoints(connect, tls, default, "--connect")
    if uses_tls(endpoints):
        check_client(creds_dir, role, run)
    return endpoints


def listen_endpoints(listen: Sequence[str] | None, tls: bool, default: str) -> tuple[str, ...]:
    """The endpoints a router listens on (its certificates are made and checked when it starts)."""
    from swarm.fabric.tls import tls_endpoints

    return tls_endpoints(listen, tls, default, "--listen")
