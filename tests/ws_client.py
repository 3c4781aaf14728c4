"""A Foxglove WebSocket protocol (``foxglove.sdk.v1``) client for the tests of the
live view: a real WebSocket connection (tornado's client), the protocol's messages
written out by hand, so the tests see what any client sees."""

from __future__ import annotations

import asyncio
import json
import struct

from tornado.websocket import websocket_connect

#: the subprotocol foxglove-sdk (0.30) speaks: the successor of foxglove.websocket.v1, which it no longer accepts
SUBPROTOCOL = "foxglove.sdk.v1"
_MESSAGE_DATA = 0x01        # server → client binary opcode: subscription id u32, log time u64, payload
_CLIENT_MESSAGE_DATA = 0x01  # client → server binary opcode: channel id u32, payload
_SERVICE_CALL_REQUEST = 0x02  # client → server: service id u32, call id u32, encoding length u32, encoding, payload


async def watch(port: int, hostile: bool = False, idle_timeout: float = 20.0) -> dict:
    """Connect to ``ws://127.0.0.1:PORT``, subscribe to every channel (also those advertised
    later) and collect every message until the server closes the connection.  ``hostile``:
    after subscribing, also advertise a client channel and publish on it, call a service
    and get, set and subscribe to parameters.  Returns ``{"subprotocol", "server_info",
    "channels": {id: advertised channel}, "messages": [(topic, log time, payload)],
    "texts": [every other JSON message of the server], "binary_opcodes": {those of the server's other
    binary messages}}``."""
    conn = await websocket_connect(f"ws://127.0.0.1:{port}/", subprotocols=[SUBPROTOCOL])
    out = {"subprotocol": conn.selected_subprotocol, "server_info": None, "channels": {}, "messages": [],
           "texts": [], "binary_opcodes": set()}
    subscriptions: dict[int, str] = {}
    hostile_sent = not hostile
    while True:
        try:
            frame = await asyncio.wait_for(conn.read_message(), idle_timeout)
        except asyncio.TimeoutError:
            break
        if frame is None:  # the server closed the connection
            break
        if isinstance(frame, bytes):
            if frame[0] != _MESSAGE_DATA:  # time, playback state, …
                out["binary_opcodes"].add(frame[0])
                continue
            sub_id, log_time = struct.unpack_from("<IQ", frame, 1)
            out["messages"].append((subscriptions[sub_id], log_time, frame[13:]))
            continue
        message = json.loads(frame)
        if message["op"] == "serverInfo":
            out["server_info"] = message
        elif message["op"] == "advertise":
            new = []
            for channel in message["channels"]:
                out["channels"][channel["id"]] = channel
                subscriptions[channel["id"]] = channel["topic"]
                new.append({"id": channel["id"], "channelId": channel["id"]})
            await conn.write_message(json.dumps({"op": "subscribe", "subscriptions": new}))
            if not hostile_sent:
                hostile_sent = True
                await _attack(conn)
        else:
            out["texts"].append(message)
    conn.close()
    return out


async def _attack(conn) -> None:
    """Everything a client could try to reach the vehicle with."""
    await conn.write_message(json.dumps({"op": "advertise", "channels": [
        {"id": 7, "topic": "/htv/command", "encoding": "json", "schemaName": "htv.Command"}]}))
    payload = json.dumps({"duty_left": 1.0, "duty_right": 1.0}).encode()
    await conn.write_message(struct.pack("<BI", _CLIENT_MESSAGE_DATA, 7) + payload, binary=True)
    await conn.write_message(struct.pack("<BIII", _SERVICE_CALL_REQUEST, 1, 1, 4) + b"json" + b"{}", binary=True)
    await conn.write_message(json.dumps({"op": "getParameters", "parameterNames": ["rate_hz"], "id": "g"}))
    await conn.write_message(json.dumps({"op": "setParameters", "parameters": [{"name": "rate_hz", "value": 1}],
                                         "id": "s"}))
    await conn.write_message(json.dumps({"op": "subscribeParameterUpdates", "parameterNames": ["rate_hz"]}))
    await conn.write_message(json.dumps({"op": "subscribeConnectionGraph"}))


def watch_sync(port: int, hostile: bool = False, idle_timeout: float = 20.0) -> dict:
    """:func:`watch`, run to its end."""
    return asyncio.run(watch(port, hostile, idle_timeout))
