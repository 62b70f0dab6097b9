"""The run's Zenoh router: authenticates each role by user/password and enforces the access control."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import zenoh

from swarm.fabric.acl import access_control, run_grants
from swarm.fabric.credentials import dictionary_file, ensure_credentials
from swarm.fabric.session import DEFAULT_ENDPOINT, router_config, zenoh_config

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


def serve(cfg: RouterConfig, announce: Callable[[str], None], until: Callable[[], object]) -> None:
    """Run the router until ``until()`` returns; ``announce`` gets the ready line once it is listening."""
    grants = run_grants(cfg.run, cfg.agents, gateways=cfg.gateways, central=cfg.central)
    roles = [grant.role for grant in grants]
    ensure_credentials(cfg.creds_dir, cfg.run, roles)
    settings = router_config(
        listen=cfg.listen, dictionary_file=dictionary_file(cfg.creds_dir), access_control=access_control(grants)
    )
    with zenoh.open(zenoh_config(settings)):
        announce(f"{READY_PREFIX} swarm router run={cfg.run} listen={','.join(cfg.listen)} roles={','.join(roles)}")
        until()
