"""Per-key rate and size limits the router puts on what each agent publishes (Zenoh's ingress interceptors).

The access control keeps a UAV's process to its own action key, but not from flooding that key: every message
it sends would reach the world, which must at least decode it to drop it. The router therefore also limits,
on ingress, each UAV's action key ``swarm/<run>/uav/<i>/action``:

    rate   Zenoh's ``downsampling``: on each client link, a message on the key is let through only if at least
           1/``action_rate_hz`` seconds have passed since the last one let through; the others are dropped at
           the router and never reach the world (nor the recorder, nor a gateway).
    size   Zenoh's ``low_pass_filter``: a message on the key longer than ``action_max_bytes`` is dropped at the
           router (an action is at most `swarm.fabric.codec.MESSAGE_SLACK_BYTES` long).

In lockstep an agent answers once per frame and the world publishes the next frame only once it has every
action of the step, so two legitimate actions of one UAV are at least one world step apart: the default rate
(`DEFAULT_ACTION_RATE_HZ`, a minimum gap of 1 ms) is several times the fastest world step rate measured here
(about 260 steps/s, 3.8 ms a step).

The size limit is on by default. The rate limit is off unless asked for (``RouterConfig.action_rate_hz``, or the
environment variable ``SWARM_ACTION_RATE_HZ`` of the process that runs the router: the world server, or `swarm
router`, which the launcher's children inherit), because Zenoh's downsampling is a minimum gap, not a bucket with
room for a burst: an agent that answers a frame within 1/rate of its previous answer (a late answer to a step the
world gave up on, followed at once by the answer to the frame already waiting) has that second answer dropped,
and the world waits out its lockstep timeout for it.
"""

from __future__ import annotations

import os
from typing import Any

from swarm.fabric.keyspace import action_key

DEFAULT_ACTION_RATE_HZ = 1000.0
"""Most actions per second the router takes from one client on one UAV's action key."""
DEFAULT_ACTION_MAX_BYTES = 1024
"""Longest action message the router takes (the world's intake takes no longer one either)."""


RATE_ENV = "SWARM_ACTION_RATE_HZ"
"""Environment variable with the action rate limit of a router whose configuration names none (unset or 0: off)."""


def env_action_rate_hz() -> float | None:
    """The action rate limit the environment asks for (``SWARM_ACTION_RATE_HZ``), None when unset or 0."""
    text = os.environ.get(RATE_ENV, "").strip()
    if not text:
        return None
    try:
        rate = float(text)
    except ValueError:
        raise ValueError(f"{RATE_ENV}={text!r} is not a number of actions per second (0: no limit)") from None
    if not rate >= 0:
        raise ValueError(f"{RATE_ENV}={text!r}: the action rate limit must be >= 0 (0: no limit)")
    return rate or None


def action_limits(
    run: str, agents: int, *, rate_hz: float | None = DEFAULT_ACTION_RATE_HZ,
    max_bytes: int | None = DEFAULT_ACTION_MAX_BYTES,
) -> dict[str, Any]:
    """The router's ``downsampling`` and ``low_pass_filter`` sections for the action keys of ``agents`` UAVs.

    ``rate_hz`` or ``max_bytes`` None (or 0) leaves that limit out; the result may be empty.
    """
    if isinstance(agents, bool) or not isinstance(agents, int) or agents < 1:
        raise ValueError(f"agents must be an integer >= 1, got {agents!r}")
    if rate_hz is not None and not rate_hz >= 0:
        raise ValueError(f"the action rate limit must be >= 0 Hz (0: none), got {rate_hz!r}")
    if max_bytes is not None and (isinstance(max_bytes, bool) or not isinstance(max_bytes, int) or max_bytes < 0):
        raise ValueError(f"the action size limit must be an integer >= 0 bytes (0: none), got {max_bytes!r}")
    keys = [action_key(run, i) for i in range(agents)]
    out: dict[str, Any] = {}
    if rate_hz:
        out["downsampling"] = [{
            "id": "action-rate",
            "messages": ["put"],
            "flows": ["ingress"],
            "rules": [{"key_expr": key, "freq": float(rate_hz)} for key in keys],
        }]
    if max_bytes:
        out["low_pass_filter"] = [{
            "id": "action-size",
            "messages": ["put"],
            "flows": ["ingress"],
            "key_exprs": keys,
            "size_limit": int(max_bytes),
        }]
    return out
