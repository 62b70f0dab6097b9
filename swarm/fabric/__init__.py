"""The wire: keyspace, codec, action set, access control, credentials, TLS, Zenoh sessions and the router.

It imports nothing of ``world``, ``training``, ``agents`` or ``deploy``; the world server, the agents and the
gateways depend on it and on nothing else of ``swarm``. Zenoh itself is loaded only when a session or the
router is opened, so the keyspace, codec and action set can be used without it. A ``tls/`` endpoint makes a
link mutual TLS (`swarm.fabric.tls`: the run's CA and a certificate per role, next to the credentials).
"""

from swarm.fabric.session import (
    DEFAULT_ENDPOINT,
    client_config,
    open_client,
    open_session,
    router_config,
    wait_matched,
    zenoh_config,
)

__all__ = [
    "DEFAULT_ENDPOINT",
    "client_config",
    "open_client",
    "open_session",
    "router_config",
    "wait_matched",
    "zenoh_config",
]
