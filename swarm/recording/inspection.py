"""`swarm inspect`: what a recording holds: duration, channels, episodes and their outcome, drops, finished or not,
and whether its bytes are those that were written.

It reads the file in one pass that checks every CRC the file has (each chunk's, the data section's, the
summary's) and stops counting at the first damaged or cut-short record, so a recording whose recorder was killed
is read up to its last complete chunk and reported as not finished, with where the file ends and how many
messages and whole episodes are readable. Drops are counted again from the sequence numbers in the file, the
same way the recorder counts them.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from swarm.fabric import codec
from swarm.recording.mcap_io import Integrity, ReadStatus, RecordedMessage, read_header, read_messages
from swarm.recording.recorder import SequenceTracker
from swarm.recording.schemas import CODEC_ENCODING, MALFORMED_TOPIC, READ_VERSIONS, RECORDING_FORMAT, parse_key


def require_recording(path: Path) -> dict[str, str]:
    """The ``swarm`` metadata of a recording; FileNotFoundError or ValueError naming what is wrong."""
    header = read_header(path)
    meta = header.metadata.get("swarm")
    if meta is None or meta.get("format") != RECORDING_FORMAT:
        writer = header.library or "an unnamed writer"
        raise ValueError(
            f"{path} is an MCAP file but not a swarm recording (written by {writer!r}, "
            "without the recorder's 'swarm' metadata)"
        )
    if meta.get("format_version") not in {str(version) for version in READ_VERSIONS}:
        raise ValueError(
            f"{path} is a swarm recording of format version {meta.get('format_version')!r}; "
            f"this software reads versions {', '.join(map(str, READ_VERSIONS))}"
        )
    return meta


def require_codec(meta: dict[str, str], path: Path) -> None:
    """ValueError if the recording's lossless channels use another version of the wire codec than this software."""
    recorded = meta.get("codec_version")
    if recorded is not None and recorded != str(codec.VERSION):
        raise ValueError(
            f"{path} holds observations and actions of codec version {recorded}; this software "
            f"decodes version {codec.VERSION}"
        )


@dataclass
class Inspection:
    path: str
    run: str
    version: str
    codec_version: str
    finished: bool
    stopped_reason: str
    start_unix_ns: int | None = None
    end_unix_ns: int | None = None
    channels: dict[str, dict[str, Any]] = field(default_factory=dict)
    episodes: list[dict[str, Any]] = field(default_factory=list)
    dropped: dict[str, int] = field(default_factory=dict)
    before_start: dict[str, int] = field(default_factory=dict)
    malformed: int = 0
    """Messages the recorder could not decode or that were too large (kept clipped under /malformed)."""
    undrawn: int = 0
    """Messages recorded on their key whose derived channels the recorder could not write (its notes)."""
    undecodable: int = 0
    """Observations and actions on the lossless channels that this software's codec cannot decode."""
    world_config: bool = False
    stopped_at: int | None = None
    """Byte offset where the count stopped early (a damaged record, or the one the file ends inside)."""
    integrity: Integrity = field(default_factory=Integrity)
    """The CRCs found and checked, and where a file cut short ends."""
    started: set[int] = field(default_factory=set)
    """Episodes whose first step is in the recording (a reset observation, or the world's step 1)."""
    world_restarts: list[dict[str, Any]] = field(default_factory=list)
    """The world's ``world_restart`` events: where a world died (episode, step) and where the next went on."""

    @property
    def whole_episodes(self) -> list[int]:
        """Episodes read from their first step to their end."""
        return [e["episode"] for e in self.episodes if e.get("ended") and e["episode"] in self.started]

    @property
    def duration_s(self) -> float:
        if self.start_unix_ns is None or self.end_unix_ns is None:
            return 0.0
        return (self.end_unix_ns - self.start_unix_ns) / 1e9

    @property
    def ended_episodes(self) -> list[dict[str, Any]]:
        return [e for e in self.episodes if e.get("ended")]

    @property
    def success_rate(self) -> float | None:
        ended = self.ended_episodes
        return sum(1 for e in ended if e.get("success")) / len(ended) if ended else None

    def to_dict(self) -> dict[str, Any]:
        return {
            "path": self.path,
            "run": self.run,
            "version": self.version,
            "codec_version": self.codec_version,
            "finished": self.finished,
            "stopped_reason": self.stopped_reason,
            "duration_s": round(self.duration_s, 6),
            "messages": sum(c["messages"] for c in self.channels.values()),
            "channels": self.channels,
            "episodes": self.episodes,
            "episodes_ended": len(self.ended_episodes),
            "success_rate": self.success_rate,
            "dropped": sum(self.dropped.values()),
            "dropped_by_key": self.dropped,
            "before_start": sum(self.before_start.values()),
            "malformed": self.malformed,
            "undrawn": self.undrawn,
            "undecodable": self.undecodable,
            "world_config": self.world_config,
            "whole_episodes": len(self.whole_episodes),
            "whole_episode_ids": self.whole_episodes,
            "integrity": self.integrity.to_dict(),
            "world_restarts": self.world_restarts,
        }

    def text(self) -> str:
        check = self.integrity
        if self.finished and not check.damaged:
            state = "finished"
        elif self.finished:
            state = "finished, but DAMAGED (see crc below)"
        elif check.cut is not None and not check.faults:
            state = f"NOT finished: cut short at byte {check.cut.size}, read up to the last complete chunk"
        else:
            state = f"NOT finished (read up to the last complete chunk: {self.stopped_reason})"
        lines = [
            f"{self.path}: swarm recording of run {self.run!r} (software {self.version}), {state}",
            check.text(),
            *(f"  damaged: {fault.text()}" for fault in check.faults),
        ]
        if check.cut is not None:
            lines.append(f"cut short: {check.cut.text()}")
        if not check.intact:
            lines.append(self._readable_text())
        lines += [
            f"duration {self.duration_s:.3f} s, {sum(c['messages'] for c in self.channels.values())} messages",
            "channels:",
        ]
        width = max((len(topic) for topic in self.channels), default=5)
        for topic, info in sorted(self.channels.items()):
            lines.append(f"  {topic:<{width}}  {info['messages']:>8}  {info['schema'] or '-'} ({info['encoding']})")
        ended = self.ended_episodes
        rate = "-" if self.success_rate is None else f"{self.success_rate:.2f}"
        lines.append(f"episodes: {len(ended)} ended, success rate {rate}")
        for episode in self.episodes:
            if episode.get("ended"):
                outcomes = ", ".join(f"{k}={v}" for k, v in sorted(episode.get("outcomes", {}).items()))
                verdict = "success" if episode.get("success") else "failure"
                lines.append(f"  episode {episode['episode']}: {verdict} in {episode.get('steps')} steps ({outcomes})")
            else:
                lines.append(f"  episode {episode['episode']}: not ended in the recording ({episode['steps']} steps)")
        if self.world_restarts:
            lines.append(f"world restarts: {len(self.world_restarts)} (a gap where the world was down)")
        for restart in self.world_restarts:
            lines.append(f"  {restart_text(restart)}")
        lines.append(
            f"dropped {sum(self.dropped.values())} (sequence numbers never seen), before start "
            f"{sum(self.before_start.values())}, malformed {self.malformed}, not drawn {self.undrawn}"
        )
        if self.undecodable:
            lines.append(
                f"{self.undecodable} observations and actions do not decode with this software's codec "
                f"(version {codec.VERSION}; the recorder's was {self.codec_version})"
            )
        return "\n".join(lines)

    def _readable_text(self) -> str:
        """What can be read of a file cut short or damaged: its messages and whole episodes, up to where."""
        check = self.integrity
        messages = sum(c["messages"] for c in self.channels.values())
        first_fault = check.faults[0] if check.faults and check.faults[0].offset == self.stopped_at else None
        if first_fault is not None:
            where = f"before {first_fault.record} at byte {first_fault.offset}"
        elif check.cut is not None:
            chunks = check.cut.chunks
            where = f"in the {chunks} whole chunk{'s' if chunks != 1 else ''} before the end"
        else:
            where = "in the file"
        whole = self.whole_episodes
        ids = f" ({', '.join(map(str, whole))})" if whole else ""
        ended = {e["episode"] for e in self.episodes if e.get("ended")}
        cut_episodes = sorted(({e["episode"] for e in self.episodes} | self.started) - ended)
        unfinished = f"; episode {cut_episodes[-1]} is cut short" if cut_episodes else ""
        plural = "" if len(whole) == 1 else "s"
        return f"readable: {messages} messages {where}, {len(whole)} whole episode{plural}{ids}{unfinished}"

def inspect_recording(path: Path) -> Inspection:
    """Read a recording; FileNotFoundError or ValueError if it is missing, not MCAP, or not a swarm recording."""
    meta = require_recording(path)
    run = meta.get("run", "")
    status = ReadStatus()
    found = Inspection(
        path=str(path),
        run=run,
        version=meta.get("version", ""),
        codec_version=meta.get("codec_version", "unknown"),
        finished=False,
        stopped_reason="",
    )
    found.integrity = status.integrity
    sequences = SequenceTracker()
    episodes: dict[int, dict[str, Any]] = {}
    for item in read_messages(path, status, check_all=True):
        if not isinstance(item, RecordedMessage):
            found.world_config = found.world_config or item[0].startswith("world_config.")
            continue
        _count(found, item)
        if item.topic == MALFORMED_TOPIC:
            _count_malformed(found, item)
            continue
        parsed = parse_key(item.topic, run) if run else None
        if parsed is None:
            continue
        area, _, name = parsed
        if item.message_encoding == CODEC_ENCODING:
            found.undecodable += not _track_binary(sequences, item, name, found.started)
        elif area == "world":
            _track_world(sequences, episodes, item, name, found.started, found.world_restarts)
    found.finished = status.finished
    found.stopped_reason = status.reason
    found.stopped_at = status.stopped_at
    found.episodes = [episodes[k] for k in sorted(episodes)]
    found.dropped = sequences.dropped
    found.before_start = sequences.before_start
    return found


def _count_malformed(found: Inspection, item: RecordedMessage) -> None:
    """A /malformed message: a note about a message recorded on its key (fault 'derived'), or a malformed one."""
    try:
        fault = json.loads(item.data).get("fault")
    except (ValueError, AttributeError):
        fault = None
    if fault == "derived":
        found.undrawn += 1
    else:
        found.malformed += 1


def _count(found: Inspection, item: RecordedMessage) -> None:
    info = found.channels.setdefault(
        item.topic, {"messages": 0, "schema": item.schema_name, "encoding": item.message_encoding}
    )
    info["messages"] += 1
    if found.start_unix_ns is None or item.log_time_ns < found.start_unix_ns:
        found.start_unix_ns = item.log_time_ns
    if found.end_unix_ns is None or item.log_time_ns > found.end_unix_ns:
        found.end_unix_ns = item.log_time_ns


def _track_binary(sequences: SequenceTracker, item: RecordedMessage, name: str, started: set[int]) -> bool:
    """Count the message's sequence number (and an episode's reset observation); False if it does not decode."""
    decode = codec.decode_observation if name == "obs" else codec.decode_action
    try:
        msg = decode(item.data)
    except codec.DecodeError:
        return False
    sequences.see(item.topic, msg.stream, msg.seq)
    if msg.step == 0:
        started.add(msg.episode)
    return True


def restart_text(restart: dict[str, Any]) -> str:
    """One line on a ``world_restart`` event: where the world died, and where its successor went on."""
    how = "the same step" if restart.get("resume") == "step" else "the next episode"
    return (f"restart {restart.get('restarts', '?')}: the world died in episode {restart.get('interrupted_episode')} "
            f"at step {restart.get('interrupted_step')}; it went on at {how}, episode {restart.get('episode')} "
            f"step {restart.get('step')}")


def _track_world(
    sequences: SequenceTracker, episodes: dict[int, dict[str, Any]], item: RecordedMessage, topic: str,
    started: set[int], restarts: list[dict[str, Any]],
) -> None:
    try:
        body = json.loads(item.data)["body"]
    except (ValueError, KeyError, TypeError):
        return
    seq, stream = body.get("seq"), body.get("stream")
    if isinstance(seq, int) and isinstance(stream, int):
        sequences.see(item.topic, stream, seq)
    if topic == "events" and isinstance(body, dict) and body.get("event") == "world_restart":
        keys = ("restarts", "resume", "interrupted_episode", "interrupted_step", "episode", "step")
        restarts.append({k: body.get(k) for k in keys} | {"log_time_ns": item.log_time_ns})
    episode = body.get("episode")
    if not isinstance(episode, int):
        return
    entry = episodes.setdefault(episode, {"episode": episode, "ended": False, "steps": 0})
    if topic in ("poses", "target") and isinstance(body.get("step"), int):
        entry["steps"] = max(entry["steps"], body["step"])
        if body["step"] <= 1:
            started.add(episode)
    elif topic == "events" and body.get("event") == "uav_done":
        entry.setdefault("uavs", {})[f"uav_{body.get('uav')}"] = body.get("outcome")
    elif topic == "events" and body.get("event") == "episode_end":
        entry.update(
            ended=True,
            steps=body.get("steps", entry["steps"]),
            success=bool(body.get("success")),
            outcomes=body.get("outcomes", {}),
            reward=body.get("reward"),
        )
