"""`swarm record`, `swarm inspect`, `swarm replay`: a session to an MCAP file, what it holds, playing it back."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from swarm.commands.tls_options import add_tls_argument, client_endpoints
from swarm.fabric import DEFAULT_ENDPOINT


def register(subparsers: argparse._SubParsersAction) -> None:
    _register_record(subparsers)
    _register_inspect(subparsers)
    _register_replay(subparsers)


def _register_record(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "record",
        help="record a whole run to one MCAP file (Foxglove-ready, every frame and action kept exactly)",
        description=(
            "Connect as the read-only recorder role, subscribe to every key of the run and write one chunked, "
            "zstd-compressed MCAP file: each UAV's camera (foxglove.RawImage or CompressedImage), poses and target "
            "(foxglove.FrameTransform), the city (foxglove.SceneUpdate), actions, rewards, events and status (JSON), "
            "and the raw observation and action bytes (lossless). Prints a line starting with 'ready:' once "
            "subscribed. SIGINT or SIGTERM finishes the file and prints per-channel counts and dropped sequence "
            "numbers; after a SIGKILL the file is readable up to its last complete chunk."
        ),
    )
    parser.add_argument("--run", required=True, help="run name (second chunk of every key)")
    parser.add_argument("--out", type=Path, required=True, help="the MCAP file to write")
    parser.add_argument("--creds-dir", type=Path, required=True, help="folder of the run's credentials")
    parser.add_argument(
        "--connect",
        action="append",
        default=None,
        metavar="ENDPOINT",
        help=f"router endpoint (repeatable), default {DEFAULT_ENDPOINT}",
    )
    parser.add_argument(
        "--image",
        choices=("raw", "png"),
        default="raw",
        help="camera channels: raw = foxglove.RawImage rgb8 (default: zstd over a chunk also exploits the "
        "likeness of consecutive frames, so it is smaller and cheaper than png); png = foxglove.CompressedImage "
        "(each message small on its own)",
    )
    parser.add_argument("--scenario", default=None, help="scenario name or .toml: the city is known from the start")
    parser.add_argument(
        "--agents",
        type=int,
        default=None,
        help="number of UAVs, to subscribe to their actions from the start (default: as they appear)",
    )
    parser.add_argument(
        "--chunk-size",
        type=int,
        default=None,
        metavar="BYTES",
        help="bytes of messages per chunk before compression (default 1 MiB)",
    )
    parser.add_argument(
        "--chunk-interval-s",
        type=float,
        default=None,
        help="longest time a chunk stays open, i.e. the most a SIGKILL loses (default 1 s)",
    )
    parser.add_argument("--overwrite", action="store_true", help="replace an existing file")
    parser.add_argument("--json", action="store_true", help="print the final report as one JSON object last")
    parser.add_argument(
        "--nice", type=int, default=10, help="lower the recorder's CPU priority by this much (0: as it is)"
    )
    add_tls_argument(parser)
    parser.set_defaults(handler=_record)


def _record(args: argparse.Namespace) -> int:
    import os

    from swarm.processes import install_stop_handlers
    from swarm.recording.process import Recorder, RecorderConfig

    connect = client_endpoints(args.connect, args.tls, DEFAULT_ENDPOINT, creds_dir=args.creds_dir, role="recorder",
                               run=args.run)
    if args.nice:
        # The recorder is not in the control loop: on a busy machine, the world and the agents go first, and
        # reliable delivery queues the messages for it meanwhile.
        os.nice(args.nice)

    extra = {}
    if args.chunk_size is not None:
        extra["chunk_size"] = args.chunk_size
    if args.chunk_interval_s is not None:
        extra["chunk_interval_s"] = args.chunk_interval_s
    cfg = RecorderConfig(
        run=args.run,
        out=args.out,
        creds_dir=args.creds_dir,
        connect=connect,
        image_format=args.image,
        scenario=args.scenario,
        agents=args.agents,
        overwrite=args.overwrite,
        **extra,
    )
    recorder = Recorder(cfg, announce=lambda line: print(line, flush=True))
    install_stop_handlers(recorder.stop)
    try:
        report = recorder.run()
    except ConnectionError as exc:
        print(f"swarm record: error: {exc}", file=sys.stderr)
        return 1
    print("\n".join(report.lines()), flush=True)
    if args.json:
        print(json.dumps(report.to_dict(), sort_keys=True), flush=True)
    return 0


def _register_inspect(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "inspect",
        help="what a recording holds: duration, channels, episodes, success rate, drops, finished or not",
        description=(
            "Read a recording made by `swarm record` and print its duration, channels with message counts, "
            "episodes with their outcome, the success rate, dropped sequence numbers and whether the recorder "
            "finished the file. It checks every CRC in the file (each chunk's, the data section's, the summary's) "
            "and says what it found ('crc: 42 chunks ok, data section ok, summary ok', or which record is damaged, "
            "at which byte). A file cut short (a killed recorder, an interrupted copy) is read up to its last "
            "complete chunk: it says where the file ends (inside which record, at which byte) and how many "
            "messages and whole episodes are readable. Exit status 1 for a damaged file (a CRC that does not "
            "match), 0 otherwise, cut short included."
        ),
    )
    parser.add_argument("file", type=Path, help="the MCAP file")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.set_defaults(handler=_inspect)


def _inspect(args: argparse.Namespace) -> int:
    from swarm.recording.inspection import inspect_recording

    found = inspect_recording(args.file)
    print(json.dumps(found.to_dict(), sort_keys=True) if args.json else found.text())
    return 1 if found.integrity.damaged else 0


def _register_replay(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "replay",
        help="a recording as a video, a summary picture of the trails, or published back on Zenoh",
        description=(
            "--video: an mp4 with every UAV's camera side by side and a top-down map with the trails and the "
            "moving target, one frame per world step. --png: one episode's trails on the city map. --republish: "
            "publish the recorded observations and world messages on the keys of --run as the world role, with "
            "their recorded timing (divided by --speed), so that agents in fly mode can run against the recording; "
            "prints a line starting with 'ready:' once the agents are present."
        ),
    )
    parser.add_argument("file", type=Path, help="the MCAP file")
    parser.add_argument("--video", type=Path, default=None, metavar="OUT.mp4", help="write a video")
    parser.add_argument("--fps", type=float, default=10.0, help="video frames (world steps) per second")
    parser.add_argument("--scale", type=int, default=4, help="camera enlargement in the video")
    parser.add_argument("--png", type=Path, default=None, metavar="OUT.png", help="write a summary picture")
    parser.add_argument("--episode", type=int, default=None, help="episode of the picture (default: the last ended)")
    parser.add_argument("--republish", action="store_true", help="publish the recording back on Zenoh")
    parser.add_argument("--speed", type=float, default=1.0, help="republish time scale (inf: as fast as possible)")
    parser.add_argument("--run", default=None, help="republish: run name (default: the recorded run)")
    parser.add_argument(
        "--connect",
        action="append",
        default=None,
        metavar="ENDPOINT",
        help=f"republish: router endpoint (repeatable), default {DEFAULT_ENDPOINT}",
    )
    parser.add_argument("--creds-dir", type=Path, default=None, help="republish: folder of the run's credentials")
    parser.add_argument(
        "--wait-agents-s", type=float, default=30.0, help="republish: longest wait for the agents of the recorded UAVs"
    )
    parser.add_argument(
        "--view",
        action="store_true",
        help="serve the recording to Foxglove over its WebSocket protocol, with play, pause, seek and speed "
        "(the live view's topics: docs/foxglove-layout.json applies)",
    )
    parser.add_argument(
        "--listen", default="127.0.0.1:8765", metavar="HOST:PORT", help="view: where Foxglove connects"
    )
    parser.set_defaults(handler=_replay)


def _replay(args: argparse.Namespace) -> int:
    from swarm.recording.render import write_summary_png, write_video

    if not (args.video or args.png or args.republish or args.view):
        raise ValueError("nothing to do: give --video, --png, --republish and/or --view")
    if args.view and args.republish:
        raise ValueError("--view and --republish each run until stopped: give one of them")
    if args.republish and args.creds_dir is None:
        raise ValueError("--republish needs --creds-dir")
    _note_cut_short(args.file)
    if args.video:
        done = write_video(args.file, args.video, fps=args.fps, scale=args.scale)
        if done["undecodable"]:
            print(
                f"swarm replay: warning: {done['undecodable']} observations did not decode; their cameras are "
                "not shown (see swarm inspect)",
                file=sys.stderr,
            )
        print(f"video {done['video']}: {done['frames']} frames, {done['width']}x{done['height']}, {done['fps']:g} fps")
    if args.png:
        done = write_summary_png(args.file, args.png, episode=args.episode)
        print(f"picture {done['png']}: episode {done['episode']} ({done['outcome']}, {done['steps']} steps)")
        for line in done["paths"]:
            print(f"  {line}")
    if args.republish:
        return _republish(args)
    if args.view:
        return _serve(args)
    return 0


def _note_cut_short(path: Path) -> None:
    """One line on stderr for a recording cut short, or whose summary is damaged: what is played is what reads."""
    from swarm.recording.inspection import require_recording
    from swarm.recording.mcap_io import MISMATCH, scan_file

    require_recording(path)
    status = scan_file(path)
    check = status.integrity
    if check.cut is not None:
        print(f"swarm replay: note: {path} is cut short: {check.cut.text()}; playing what is readable before it",
              file=sys.stderr, flush=True)
    elif check.summary == MISMATCH:
        print(f"swarm replay: note: {path} has a damaged summary ({check.summary_detail}; see swarm inspect)",
              file=sys.stderr, flush=True)


def _serve(args: argparse.Namespace) -> int:
    from swarm.processes import install_stop_handlers
    from swarm.view.served import RecordingServer, ServeConfig

    cfg = ServeConfig(recording=args.file, listen=args.listen, speed=args.speed)
    server = RecordingServer(cfg, announce=lambda line: print(line, flush=True))
    install_stop_handlers(server.stop)
    try:
        done = server.run()
    except OSError as exc:
        print(f"swarm replay: error: {exc}", file=sys.stderr)
        return 1
    print(f"served {sum(done['sent'].values())} messages, {len(done['seeks'])} seeks", flush=True)
    return 0


def _republish(args: argparse.Namespace) -> int:
    import threading

    from swarm.processes import install_stop_handlers
    from swarm.recording.inspection import require_recording
    from swarm.recording.playback import RepublishConfig, republish

    run = args.run or require_recording(args.file)["run"]
    cfg = RepublishConfig(
        recording=args.file,
        run=run,
        creds_dir=args.creds_dir,
        connect=tuple(args.connect or [DEFAULT_ENDPOINT]),
        speed=args.speed,
        wait_agents_s=args.wait_agents_s,
    )
    stop = threading.Event()
    install_stop_handlers(stop.set)
    try:
        sent = republish(cfg, stop, announce=lambda line: print(line, flush=True))
    except ConnectionError as exc:
        print(f"swarm replay: error: {exc}", file=sys.stderr)
        return 1
    print(
        f"republished {sent['observations']} observations and {sent['world_messages']} world messages "
        f"in {sent['duration_s']} s",
        flush=True,
    )
    return 0
