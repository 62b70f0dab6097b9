"""Zenoh configurations of the router and of its clients, and opening a session as a role.

The router is either the world server's own session (one hop: the world's samples go straight to each
client) or a separate `swarm router`. Every other process is a Zenoh client of that one router: it never
listens and never meets another process directly, so all its traffic passes the router's access control.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from swarm.fabric.credentials import Credentials, load_credentials
from swarm.fabric.tls import TlsFiles, check_client, connect_settings, listen_settings, uses_tls

if TYPE_CHECKING:
    import zenoh

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
"""Where the router listens and clients connect unless told otherwise (loopback: a single host)."""
LOWLATENCY_MAX_BYTES = 60_000
"""Largest message a low-latency link carries: it has no fragmentation, and a longer message would be dropped
(a Zenoh batch is at most 65,535 bytes, headers included). A router turns it on only when nothing longer is
ever sent."""
_LOWLATENCY = {"lowlatency": True, "qos": {"enabled": False}}
"""Zenoh's low-latency unicast transport: each message is written to the link by the thread that puts it, with
no batching task between (it needs QoS off; no key of the run uses priorities). Both ends must ask for it."""


RECONNECT = {"period_init_ms": 250, "period_max_ms": 1000, "period_increase_factor": 2}
"""How a client session retries its router's endpoints once its link is lost."""


def _endpoints(endpoints: Sequence[str]) -> list[str]:
    if isinstance(endpoints, str) or not endpoints:
        raise ValueError(f"expected a non-empty list of endpoints, got {endpoints!r}")
    for endpoint in endpoints:
        protocol, _, address = endpoint.partition("/")
        if not protocol or not address:
            raise ValueError(f"endpoint {endpoint!r} is not of the form PROTOCOL/ADDRESS, e.g. {DEFAULT_ENDPOINT}")
    return list(endpoints)


def lowlatency_fits(frame_shape: Sequence[int]) -> bool:
    """Whether observations of ``frame_shape`` (the longest messages of a run) fit a low-latency link."""
    from swarm.fabric.codec import MESSAGE_SLACK_BYTES

    frame = 1
    for side in frame_shape:
        frame *= int(side)
    return MESSAGE_SLACK_BYTES + frame <= LOWLATENCY_MAX_BYTES


def router_config(
    *, listen: Sequence[str], dictionary_file: Path, access_control: Mapping[str, Any], lowlatency: bool = False,
    tls: TlsFiles | None = None,
) -> dict[str, Any]:
    """Settings of the router: listens, authenticates every client by user/password, applies the ACL.

    ``lowlatency``: offer the low-latency transport to clients, only where no message of the run is longer than
    LOWLATENCY_MAX_BYTES (the world's router knows its frame size; a separate router does not).
    ``tls``: the router's certificate for its ``tls/`` endpoints, on which it requires a client certificate of
    the same CA (mutual TLS); user/password and the access control apply on top.
    """
    settings = {
        "mode": "router",
        "listen": {"endpoints": _endpoints(listen)},
        "connect": {"endpoints": []},
        # No multicast discovery and no gossip: the router never introduces two sessions to each other,
        # so no pair of processes can open a link that bypasses the access control.
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        "transport": {"auth": {"usrpwd": {"dictionary_file": str(Path(dictionary_file).resolve())}}},
        "access_control": dict(access_control),
    }
    if lowlatency:
        settings["transport"]["unicast"] = json.loads(json.dumps(_LOWLATENCY))
    if tls is not None:
        settings["transport"]["link"] = {"tls": listen_settings(tls)}
    return settings


def client_config(*, connect: Sequence[str], credentials: Credentials, tls: TlsFiles | None = None) -> dict[str, Any]:
    """Settings of a process that joins the router as ``credentials.role``.

    It asks for the low-latency transport, which the link uses only where the router offers it too. ``tls``: its
    role's certificate, for ``tls/`` endpoints (the router's certificate must be of the same CA).
    """
    settings = {
        "mode": "client",
        # A session that lost its router tries its endpoints again, at most a second apart (Zenoh's default is up
        # to 4 s): a restarted world, the run's router, has its clients back within about a second.
        "connect": {"endpoints": _endpoints(connect), "retry": dict(RECONNECT)},
        "scouting": {"multicast": {"enabled": False}},
        "transport": {
            "auth": {"usrpwd": {"user": credentials.user, "password": credentials.password}},
            "unicast": json.loads(json.dumps(_LOWLATENCY)),
        },
    }
    if tls is not None:
        settings["transport"]["link"] = {"tls": connect_settings(tls)}
    return settings


def zenoh_config(settings: Mapping[str, Any]) -> zenoh.Config:
    """A zenoh.Config from settings; raises ValueError where Zenoh refuses them."""
    import zenoh  # here, not at the top, so that the command line can build settings without loading Zenoh

    try:
        return zenoh.Config.from_json5(json.dumps(settings))
    except zenoh.ZError as exc:
        raise ValueError(f"invalid Zenoh configuration: {exc}") from None


def open_client(settings: Mapping[str, Any]) -> zenoh.Session:
    """Open a client session; raises ConnectionError if no router accepts it (unreachable or refused)."""
    import zenoh

    try:
        return zenoh.open(zenoh_config(settings))
    except zenoh.ZError as exc:
        endpoints = settings["connect"]["endpoints"]
        hint = ""
        if uses_tls(endpoints):
            hint = (" (TLS: the router refuses a certificate its CA did not sign, e.g. one of another run, and this "
                    "side refuses a router certificate not of its CA or not naming the host it connects to)")
        detail = str(exc).split(" at /", 1)[0].strip()
        raise ConnectionError(f"no router at {', '.join(endpoints)} accepted the session: {detail}{hint}") from None


def open_session(role: str, run: str, connect: Sequence[str], creds_dir: Path) -> zenoh.Session:
    """Open a Zenoh client session for ``role`` of ``run`` with its credentials from ``creds_dir``.

    A ``tls/`` endpoint connects with the role's certificate (`swarm.fabric.tls`), checked first. Raises
    FileNotFoundError or ValueError for missing or bad credentials or certificates, ConnectionError when the
    router is unreachable or refuses them. Close the session (``with`` or ``close()``) when done.
    """
    credentials = load_credentials(creds_dir, role, run)
    tls = check_client(creds_dir, role, run) if uses_tls(connect) else None
    return open_client(client_config(connect=connect, credentials=credentials, tls=tls))


def wait_matched(publisher: zenoh.Publisher, timeout_s: float, stop: Callable[[], bool] = lambda: False) -> bool:
    """Wait until a declared publisher knows a subscriber of its key: what it puts before that is dropped.

    Returns whether it matched within ``timeout_s`` (or before ``stop()`` turned true).
    """
    deadline = time.monotonic() + timeout_s
    while not publisher.matching_status.matching:
        if time.monotonic() > deadline or stop():
            return False
        time.sleep(0.001)
    return True
