"""The gateway's Zenoh side: UAV i's actions in from ``swarm/<run>/uav/<i>/action``, its telemetry out on
``swarm/<run>/uav/<i>/telemetry``, as the router identity ``gateway<i>`` (which may also read the world's events:
its UAV's ``uav_done`` makes it hold until the ``episode_end``, after which it flies its vehicle back to its start).

Actions are decoded by the project's codec (``swarm.fabric.codec.action_intake``): malformed and stale messages are
dropped and counted there, out-of-range ones by the Gateway. Each (episode, step) moves the vehicle once: a
repeat of the last step's action (sent again, or sent by a restarted agent for the step its previous process
already answered) is dropped and counted under ``repeats``. Telemetry is a JSON message of kind ``telemetry``
whose body is ``Telemetry.to_dict()`` plus the intake's counts under ``action_intake``.
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from deploy.gateway import Gateway, GatewayConfig, Telemetry
from swarm.fabric import open_session
from swarm.fabric.acl import gateway_role
from swarm.fabric.codec import Action, DecodeError, Intake, action_intake, decode_json_message, encode_json_message
from swarm.fabric.keyspace import action_key, telemetry_key, world_key

TELEMETRY_KIND = "telemetry"


def run_gateway(
    config: GatewayConfig,
    *,
    run: str,
    connect: Sequence[str],
    creds_dir: Path,
    stop: threading.Event,
    announce: Callable[[str], None] | None = None,
    abort: threading.Event | None = None,
) -> Telemetry:
    """Fly UAV ``config.uav`` from its agent's actions until it lands, loses its link or ``stop`` is set (then it
    lands first, unless ``abort`` is set too); after each ``episode_end`` of the world it flies back to its start.

    Raises GatewayError when the start-up fails, ConnectionError when no router accepts the session,
    FileNotFoundError or ValueError for missing or bad credentials. Returns the last telemetry.
    """
    uav = config.uav
    intake = action_intake(run, once_per_step=True)
    with (
        open_session(gateway_role(uav), run, connect, creds_dir) as session,
        session.declare_publisher(telemetry_key(run, uav)) as publisher,
    ):

        announced = threading.Event()

        def publish(telemetry: Telemetry) -> None:
            publisher.put(encode_json_message(run, TELEMETRY_KIND, telemetry_body(telemetry, intake)))
            if announce is not None and telemetry.status == "flying" and not announced.is_set():
                announced.set()
                announce(f"ready: gateway {uav} run={run} flying, following uav/{uav}/action")

        gateway = Gateway(config, on_telemetry=publish)

        def steer(action: Action) -> None:
            gateway.on_action(action.step, action.action)

        def on_world_event(sample: Any) -> None:
            # Between episodes the world waits for every vehicle back at its start (status "returned").
            try:
                body = decode_json_message(sample.payload.to_bytes(), run=run).body
            except DecodeError:
                return
            episode = body.get("episode")
            if not isinstance(episode, int):
                return
            if body.get("event") == "uav_done" and body.get("uav") == uav:
                gateway.uav_done(episode)
            elif body.get("event") == "episode_end":
                gateway.return_to_start(episode)

        with (
            session.declare_subscriber(action_key(run, uav), intake.callback(steer)),
            session.declare_subscriber(world_key(run, "events"), on_world_event),
        ):
            return gateway.run(stop, abort)


def telemetry_body(telemetry: Telemetry, intake: Intake[Action]) -> dict[str, Any]:
    """The JSON body published on the telemetry key."""
    counts = intake.counts
    return {
        **telemetry.to_dict(),
        "action_intake": {
            "accepted": counts.accepted,
            "stale": counts.stale,
            "malformed": dict(counts.malformed),
            "restarts": counts.restarts,
            "repeats": counts.repeats,
        },
    }
