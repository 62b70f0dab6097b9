"""The run's Zenoh router: authenticates each role by user/password and enforces the access control.

Two processes can run it. `swarm router` runs it alone (every frame then crosses it between the world
and an agent: two hops), for deployments whose world is a client on another host. The world server runs
it in its own session (`open_router`): the world's publications leave its process straight for the
agents, one hop, and every other role still connects to a router that authenticates it and applies its
grant. Both build the same settings here, from the same grants, credentials and access control.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from swarm.fabric.acl import access_control, run_grants
from swarm.fabric.credentials import dictionary_file, ensure_credentials
from swarm.fabric.limits import DEFAULT_ACTION_MAX_BYTES, action_limits, env_action_rate_hz
from swarm.fabric.session import DEFAULT_ENDPOINT, router_config, zenoh_config
from swarm.fabric.tls import check_router, ensure_tls, listen_names, uses_tls

if TYPE_CHECKING:
    import zenoh

READY_PREFIX = "ready:"
"""Start of the line the router prints once it accepts connections."""


@dataclass(frozen=True)
class RouterConfig:
    run: str
    """Run name: the second chunk of every key the router lets through."""
    agents: int
    """Number of UAVs; roles uav0 .. uav<agents-1> (and gateways) are created."""
    creds_dir: Path
    """Folder of the run's credentials; missing ones are generated, existing ones are kept."""
    listen: tuple[str, ...] = field(default=(DEFAULT_ENDPOINT,))
    """Endpoints the router listens on, e.g. tcp/0.0.0.0:7447 to accept other hosts."""
    gateways: bool = False
    """Create a gateway<i> role per UAV (MAVLink bridges to real vehicles)."""
    central: bool = False
    """Create the central role of the shared-policy baseline, which sees every UAV."""
    lowlatency: bool = False
    """Offer clients the low-latency transport: only if no message of the run is ever longer than
    `LOWLATENCY_MAX_BYTES` (the world's own router knows its frames' size)."""
    action_rate_hz: float | None = None
    """Most actions per second taken from one client on one UAV's action key; the rest are dropped at the
    router (`swarm.fabric.limits`, e.g. its DEFAULT_ACTION_RATE_HZ). None: the environment's
    ``SWARM_ACTION_RATE_HZ``, else no rate limit; 0: no rate limit."""
    action_max_bytes: int | None = DEFAULT_ACTION_MAX_BYTES
    """Longest action message taken; longer ones are dropped at the router. None or 0: no size limit."""


def router_settings(cfg: RouterConfig) -> tuple[dict[str, Any], tuple[str, ...]]:
    """The router's Zenoh settings and the roles it admits; creates the credentials that are missing.

    With a ``tls/`` endpoint it also makes the run's CA and each role's certificate where they are missing
    (`swarm.fabric.tls.ensure_tls`; nothing with a bring-your-own ``tls.toml``), and checks its own (ValueError or
    FileNotFoundError, one line, before Zenoh is opened).
    """
    grants = run_grants(cfg.run, cfg.agents, gateways=cfg.gateways, central=cfg.central)
    roles = tuple(grant.role for grant in grants)
    ensure_credentials(cfg.creds_dir, cfg.run, roles)
    tls = None
    if uses_tls(cfg.listen):
        ensure_tls(cfg.creds_dir, cfg.run, roles, listen_names(cfg.listen))
        tls = check_router(cfg.creds_dir, cfg.run, cfg.listen)
    settings = router_config(
        listen=cfg.listen, dictionary_file=dictionary_file(cfg.creds_dir), access_control=access_control(grants),
        lowlatency=cfg.lowlatency, tls=tls,
    )
    rate = env_action_rate_hz() if cfg.action_rate_hz is None else cfg.action_rate_hz
    settings.update(action_limits(cfg.run, cfg.agents, rate_hz=rate, max_bytes=cfg.action_max_bytes))
    return settings, roles


def ready_line(who: str, cfg: RouterConfig, roles: tuple[str, ...]) -> str:
    """``ready: <who> router run=... listen=... roles=...``: printed once the router accepts connections."""
    return f"{READY_PREFIX} {who} router run={cfg.run} listen={','.join(cfg.listen)} roles={','.join(roles)}"


def open_router(cfg: RouterConfig) -> tuple[zenoh.Session, tuple[str, ...]]:
    """Open a session in router mode with the run's access control, and the roles it admits.

    The session's own publications and subscriptions are local to the router (no authentication, no
    hop); every other session reaches it as an authenticated client. Raises OSError when Zenoh cannot
    start it (an endpoint in use, an address not of this host).
    """
    import zenoh

    settings, roles = router_settings(cfg)
    try:
        return zenoh.open(zenoh_config(settings)), roles
    except zenoh.ZError as exc:
        raise OSError(f"cannot start the router on {', '.join(cfg.listen)}: {exc}") from None


def serve(cfg: RouterConfig, announce: Callable[[str], None], until: Callable[[], object]) -> None:
    """Run the router until ``until()`` returns; ``announce`` gets the ready line once it is listening."""
    session, roles = open_router(cfg)
    with session:
        announce(ready_line("swarm", cfg, roles))
        until()
