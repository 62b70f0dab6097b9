"""`swarm bench-pong`: the responder of `swarm bench transport`, an agent that answers every frame at once."""

from __future__ import annotations

import argparse
from pathlib import Path


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "bench-pong",
        help="(benchmark helper) answer every observation of uav0 with 'hover' at once",
        description="Connect as uav0 and answer each observation with an action, without any policy: "
        "the far end of the transport benchmark's round trips.",
    )
    parser.add_argument("--run", required=True)
    parser.add_argument("--connect", required=True)
    parser.add_argument("--creds-dir", type=Path, required=True)
    parser.set_defaults(handler=_pong)


def _pong(args: argparse.Namespace) -> int:
    import threading

    import zenoh

    from swarm.fabric import codec, keyspace, open_session
    from swarm.processes import install_stop_handlers

    stop = threading.Event()
    install_stop_handlers(stop.set)
    stream = codec.new_stream_id()
    with open_session("uav0", args.run, [args.connect], args.creds_dir) as session:
        publisher = session.declare_publisher(
            keyspace.action_key(args.run, 0), congestion_control=zenoh.CongestionControl.BLOCK, express=True
        )
        intake = codec.observation_intake(args.run)

        def answer(msg: codec.Observation) -> None:
            publisher.put(codec.encode_action(codec.Action(args.run, stream, msg.episode, msg.step, msg.seq, 6)))

        session.declare_subscriber(keyspace.obs_key(args.run, 0), intake.callback(answer))
        session.liveliness().declare_token(keyspace.presence_key(args.run, 0))
        print("ready: bench-pong", flush=True)
        stop.wait()
    return 0
