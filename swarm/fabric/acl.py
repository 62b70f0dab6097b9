"""Who may publish and subscribe to which keys of a run, and the Zenoh router access control that enforces it.

One role per process identity; its user name in the router's password dictionary is the role name.

    world        publishes and subscribes every key of the run; sees every agent's presence token
    uav<i>       subscribes to uav/<i>/obs, publishes uav/<i>/action, holds the token uav/<i>/presence
    recorder     subscribes to every key of the run, sees every presence token; publishes nothing
    gateway<i>   subscribes to uav/<i>/action and world/events, publishes uav/<i>/telemetry
    central      subscribes to every UAV's obs, publishes every UAV's action and holds every UAV's token
                 (shared-policy baseline only)

How a grant becomes Zenoh rules, as the router sees the traffic of one client:

    subscribe K   ingress declare_subscriber on K   (the client's subscription is accepted)
                  egress  put on K                  (samples on K are forwarded to the client)
    publish K     ingress put on K                  (the client's samples on K are accepted)
                  egress  declare_subscriber on K   (the client learns of subscribers on K; without
                                                     it a declared publisher believes nobody listens
                                                     and never sends)
    token K       ingress liveliness_token on K     (the client may show it is up under K)
    watch K       ingress declare_liveliness_subscriber on K, egress liveliness_token on K
                                                    (the client sees the tokens under K come and go)

A rule applies to a message whose key expression the rule's key expression includes. So a restricted
role's wildcard subscription (``swarm/**``) is refused as a whole, and a wildcard subscription of
another process is never shown to a restricted publisher, which therefore sends nothing for it: whoever
wants a restricted role's publications (the world: uav/<i>/action and uav/<i>/telemetry; the recorder,
if it must record them while the world is away) subscribes to the concrete keys. Showing wider
subscriptions would let one UAV see another's declarations come and go, a channel between them.
Everything else (queries, liveliness queries, deletes, other declarations) is denied.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Any

from swarm.fabric.keyspace import (
    UAV_CHANNELS,
    WORLD_TOPICS,
    action_key,
    every_uav_keyexpr,
    obs_key,
    presence_key,
    presence_keyexpr,
    run_keyexpr,
    run_prefix,
    telemetry_key,
    uav_key,
    world_key,
)

WORLD_ROLE = "world"
RECORDER_ROLE = "recorder"
CENTRAL_ROLE = "central"


def uav_role(uav: int) -> str:
    """Role (and user name) of the agent that flies UAV ``uav``."""
    return f"uav{uav}"


def gateway_role(uav: int) -> str:
    """Role (and user name) of the MAVLink gateway of UAV ``uav``."""
    return f"gateway{uav}"


@dataclass(frozen=True)
class Grant:
    """What one role may do, as key expressions."""

    role: str
    subscribe: tuple[str, ...] = ()
    publish: tuple[str, ...] = ()
    token: tuple[str, ...] = ()
    """Where it may declare liveliness tokens."""
    watch: tuple[str, ...] = ()
    """Where it may see liveliness tokens."""


def run_grants(run: str, agents: int, *, gateways: bool = False, central: bool = False) -> tuple[Grant, ...]:
    """The grants of every role of a run with ``agents`` UAVs; gateways and central only when asked for."""
    if isinstance(agents, bool) or not isinstance(agents, int) or agents < 1:
        raise ValueError(f"agents must be an integer >= 1, got {agents!r}")
    everything = (run_keyexpr(run),)
    presence = (presence_keyexpr(run),)
    grants = [Grant(WORLD_ROLE, subscribe=everything, publish=everything, watch=presence)]
    grants += [
        Grant(uav_role(i), subscribe=(obs_key(run, i),), publish=(action_key(run, i),), token=(presence_key(run, i),))
        for i in range(agents)
    ]
    grants.append(Grant(RECORDER_ROLE, subscribe=everything, watch=presence))
    if gateways:
        grants += [
            Grant(gateway_role(i), subscribe=(action_key(run, i), world_key(run, "events")),
                  publish=(telemetry_key(run, i),))
            for i in range(agents)
        ]
    if central:
        grants.append(
            Grant(
                CENTRAL_ROLE,
                subscribe=(every_uav_keyexpr(run, "obs"),),
                publish=(every_uav_keyexpr(run, "action"),),
                token=presence,
            )
        )
    return tuple(grants)


def _rule(rule_id: str, flow: str, message: str, key_exprs: Sequence[str]) -> dict[str, Any]:
    return {
        "id": rule_id,
        "permission": "allow",
        "flows": [flow],
        "messages": [message],
        "key_exprs": list(key_exprs),
    }


def access_control(grants: Iterable[Grant]) -> dict[str, Any]:
    """The router's ``access_control`` section: deny by default, then each role's grant by user name."""
    rules: list[dict[str, Any]] = []
    subjects: list[dict[str, Any]] = []
    policies: list[dict[str, Any]] = []
    for grant in grants:
        own: list[dict[str, Any]] = []
        if grant.subscribe:
            own.append(_rule(f"{grant.role}-sub-declare", "ingress", "declare_subscriber", grant.subscribe))
            own.append(_rule(f"{grant.role}-sub-deliver", "egress", "put", grant.subscribe))
        if grant.publish:
            own.append(_rule(f"{grant.role}-pub-accept", "ingress", "put", grant.publish))
            own.append(_rule(f"{grant.role}-pub-match", "egress", "declare_subscriber", grant.publish))
        if grant.token:
            own.append(_rule(f"{grant.role}-token", "ingress", "liveliness_token", grant.token))
        if grant.watch:
            own.append(_rule(f"{grant.role}-watch-declare", "ingress", "declare_liveliness_subscriber", grant.watch))
            own.append(_rule(f"{grant.role}-watch-deliver", "egress", "liveliness_token", grant.watch))
        rules += own
        subjects.append({"id": grant.role, "usernames": [grant.role]})
        policies.append({"id": grant.role, "rules": [rule["id"] for rule in own], "subjects": [grant.role]})
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    }


def matrix_keys(run: str, agents: int) -> tuple[str, ...]:
    """The concrete keys of a run, one UAV after another, then the world's."""
    keys = [uav_key(run, i, channel) for i in range(agents) for channel in UAV_CHANNELS]
    return (*keys, *(world_key(run, topic) for topic in WORLD_TOPICS))


def access_matrix(run: str, grants: Sequence[Grant], keys: Sequence[str]) -> list[list[str]]:
    """A header row of roles, then one row per key; a cell joins pub, sub, token, watch with '+', or is '-'."""
    import zenoh  # only here: the grant inclusion is decided by Zenoh's own key-expression semantics

    def allowed(patterns: Sequence[str], key: str) -> bool:
        return any(zenoh.KeyExpr(pattern).includes(key) for pattern in patterns)

    prefix = f"{run_prefix(run)}/"
    table = [["key", *(grant.role for grant in grants)]]
    for key in keys:
        row = [key.removeprefix(prefix)]
        for grant in grants:
            verbs = (("pub", grant.publish), ("sub", grant.subscribe), ("token", grant.token), ("watch", grant.watch))
            modes = [verb for verb, patterns in verbs if allowed(patterns, key)]
            row.append("+".join(modes) or "-")
        table.append(row)
    return table


def format_table(table: Sequence[Sequence[str]]) -> str:
    """Left-aligned columns separated by two spaces."""
    widths = [max(len(row[col]) for row in table) for col in range(len(table[0]))]
    return "\n".join("  ".join(cell.ljust(w) for cell, w in zip(row, widths, strict=True)).rstrip() for row in table)
