"""A client of the Foxglove WebSocket protocol as foxglove-sdk serves it (subprotocol foxglove.sdk.v1), for `swarm bench
view` and the tests: JSON text frames (serverInfo, advertise, subscribe), binary data frames.

Binary server frames: opcode 1 message data (u32 subscription id, u64 log time ns, payload), 2 time (u64 ns),
5 playback state (u8 status, u64 current time, f32 speed, u8 did_seek, u32 length + request id).
Binary client frame: opcode 3 playback control request (u8 command 0 play / 1 pause, f32 speed, u8 has_seek,
u64 seek time, u32 length + request id). Integers little-endian.
"""

from __future__ import annotations

import contextlib
import json
import re
import struct
import time
from dataclasses import dataclass, field
from typing import Any

from websockets.sync.client import connect

SUBPROTOCOL = "foxglove.sdk.v1"
PLAY, PAUSE = 0, 1
STATUS = {0: "playing", 1: "paused", 2: "buffering", 3: "ended"}
STATUS_ERROR = 2
"""Level of an error in the server's status messages (0 info, 1 warning, 2 error)."""
RESUBSCRIBE_AFTER_S = 0.01
"""Pause before subscribing again to a channel the server refused as unknown."""


@dataclass(frozen=True)
class Data:
    topic: str
    log_time_ns: int
    payload: bytes

    def json(self) -> Any:
        return json.loads(self.payload)


@dataclass(frozen=True)
class PlaybackState:
    status: str
    current_time_ns: int
    speed: float
    did_seek: bool
    request_id: str


@dataclass
class FoxgloveClient:
    """One connection; ``channels`` by topic as advertised; ``poll`` returns the next data or playback frame."""

    url: str
    server_info: dict = field(default_factory=dict)
    channels: dict[str, dict] = field(default_factory=dict)
    _subscriptions: dict[int, str] = field(default_factory=dict)
    _subscribed_channels: set[int] = field(default_factory=set)
    wanted: set[str] = field(default_factory=set)
    """Topics to subscribe to once advertised ("*": every topic)."""

    def __enter__(self) -> FoxgloveClient:
        self._stack = contextlib.ExitStack()
        self._ws = self._stack.enter_context(
            connect(self.url, subprotocols=[SUBPROTOCOL], max_size=None, open_timeout=10)
        )
        first = json.loads(self._ws.recv(timeout=10))
        assert first["op"] == "serverInfo", first
        self.server_info = first
        return self

    def __exit__(self, *exc: object) -> None:
        self._stack.close()

    def subscribe(self, *topics: str) -> None:
        """Subscribe to each topic now if advertised, else as soon as it is."""
        self.wanted.update(topics)
        self._subscribe_advertised()

    def _subscribe_advertised(self) -> None:
        wanted = set(self.channels) if "*" in self.wanted else self.wanted
        # By channel id: a topic the server advertises again (a new channel id) is subscribed to again.
        new = [t for t in wanted if t in self.channels and self.channels[t]["id"] not in self._subscribed_channels]
        if not new:
            return
        subscriptions = []
        for topic in new:
            sub_id = len(self._subscriptions) + 1
            self._subscriptions[sub_id] = topic
            self._subscribed_channels.add(self.channels[topic]["id"])
            subscriptions.append({"id": sub_id, "channelId": self.channels[topic]["id"]})
        self._ws.send(json.dumps({"op": "subscribe", "subscriptions": subscriptions}))

    def _retry_refused(self, status: dict) -> None:
        """Subscribe again to a channel the server refused as unknown although it advertised it.

        foxglove-sdk sends a channel's advertisement before it records the channel as advertised to that client,
        so a subscription that arrives in between is refused with "Unknown channel ID: N" (seen on a loaded
        machine). While N is still advertised, the subscription is sent again.
        """
        found = re.fullmatch(r"Unknown channel ID: (\d+)", str(status.get("message", "")))
        if found is None or status.get("level") != STATUS_ERROR:
            return
        channel_id = int(found.group(1))
        if channel_id in self._subscribed_channels and any(c["id"] == channel_id for c in self.channels.values()):
            self._subscribed_channels.discard(channel_id)
            time.sleep(RESUBSCRIBE_AFTER_S)
            self._subscribe_advertised()

    def request(self, command: int, speed: float = 1.0, seek_ns: int | None = None, request_id: str = "r") -> None:
        frame = struct.pack("<BBfBQI", 3, command, speed, seek_ns is not None, seek_ns or 0, len(request_id))
        self._ws.send(frame + request_id.encode())

    def poll(self, timeout_s: float) -> Data | PlaybackState | None:
        """The next message data or playback state; None if none came within ``timeout_s``."""
        deadline = time.monotonic() + timeout_s
        while (left := deadline - time.monotonic()) > 0:
            try:
                frame = self._ws.recv(timeout=left)
            except TimeoutError:
                return None
            if isinstance(frame, str):
                message = json.loads(frame)
                if message["op"] == "advertise":
                    self.channels.update({c["topic"]: c for c in message["channels"]})
                    self._subscribe_advertised()
                elif message["op"] == "unadvertise":
                    gone = set(message["channelIds"])
                    self.channels = {t: c for t, c in self.channels.items() if c["id"] not in gone}
                elif message["op"] == "status":
                    self._retry_refused(message)
                continue
            opcode = frame[0]
            if opcode == 1:
                sub_id, log_time = struct.unpack_from("<IQ", frame, 1)
                return Data(self._subscriptions[sub_id], log_time, bytes(frame[13:]))
            if opcode == 5:
                status, current, speed, did_seek, length = struct.unpack_from("<BQfBI", frame, 1)
                request_id = bytes(frame[19 : 19 + length]).decode()
                return PlaybackState(STATUS[status], current, speed, bool(did_seek), request_id)
        return None
