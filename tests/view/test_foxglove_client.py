"""The Foxglove protocol client of the benches and tests, against a scripted server on loopback."""

from __future__ import annotations

import contextlib
import json
import struct
import threading
from collections.abc import Callable, Iterator

from websockets.sync.server import serve

from bench.foxglove_client import SUBPROTOCOL, Data, FoxgloveClient

CAMERA = {"id": 4, "topic": "/uav_0/camera", "encoding": "json", "schemaName": "foxglove.RawImage", "schema": "{}"}


@contextlib.contextmanager
def scripted_client(session: Callable) -> Iterator[FoxgloveClient]:
    """A client connected to a loopback server that runs ``session`` for its connection, stopped afterwards."""
    with serve(session, "127.0.0.1", 0, subprotocols=[SUBPROTOCOL]) as server:
        thread = threading.Thread(target=server.serve_forever, daemon=True)
        thread.start()
        port = server.socket.getsockname()[1]
        try:
            with FoxgloveClient(f"ws://127.0.0.1:{port}") as client:
                yield client
        finally:
            server.shutdown()
            thread.join(5)


def test_a_subscription_refused_as_unknown_is_sent_again_while_the_channel_is_advertised():
    """foxglove-sdk records a channel as advertised to a client only after sending the advertisement, so the
    client's first subscription can be refused as unknown; the client subscribes again and gets the data."""
    subscribes: list[list[dict]] = []

    def session(ws) -> None:
        ws.send(json.dumps({"op": "serverInfo", "name": "scripted", "capabilities": []}))
        ws.send(json.dumps({"op": "advertise", "channels": [CAMERA]}))
        for text in ws:
            message = json.loads(text)
            if message["op"] != "subscribe":
                continue
            subscribes.append(message["subscriptions"])
            if len(subscribes) == 1:
                ws.send(json.dumps({"op": "status", "level": 2, "message": f"Unknown channel ID: {CAMERA['id']}"}))
            else:
                sub_id = message["subscriptions"][0]["id"]
                ws.send(struct.pack("<BIQ", 1, sub_id, 123) + b'{"frame": 1}')

    with scripted_client(session) as client:
        client.subscribe("/uav_0/camera")
        got = None
        for _ in range(20):
            got = client.poll(0.5)
            if isinstance(got, Data):
                break
    assert isinstance(got, Data), got
    assert (got.topic, got.log_time_ns, got.json()) == ("/uav_0/camera", 123, {"frame": 1})
    assert [[s["channelId"] for s in subs] for subs in subscribes] == [[CAMERA["id"]], [CAMERA["id"]]]


def test_an_error_about_another_channel_or_a_gone_one_sends_nothing_again():
    subscribes: list[list[dict]] = []
    done = threading.Event()

    def session(ws) -> None:
        ws.send(json.dumps({"op": "serverInfo", "name": "scripted", "capabilities": []}))
        ws.send(json.dumps({"op": "advertise", "channels": [CAMERA]}))
        for text in ws:
            message = json.loads(text)
            if message["op"] == "subscribe":
                subscribes.append(message["subscriptions"])
                ws.send(json.dumps({"op": "status", "level": 2, "message": "Unknown channel ID: 99"}))
                ws.send(json.dumps({"op": "status", "level": 1, "message": f"Unknown channel ID: {CAMERA['id']}"}))
                ws.send(json.dumps({"op": "unadvertise", "channelIds": [CAMERA["id"]]}))
                ws.send(json.dumps({"op": "status", "level": 2, "message": f"Unknown channel ID: {CAMERA['id']}"}))
                done.set()

    with scripted_client(session) as client:
        client.subscribe("/uav_0/camera")
        assert client.poll(1.0) is None  # reads the statuses and the unadvertisement; no data comes
        assert done.is_set()
        assert "/uav_0/camera" not in client.channels
    assert len(subscribes) == 1
