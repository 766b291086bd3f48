"""A Foxglove WebSocket protocol client for tests/live.rs (the protocol spec, no
Foxglove code; a lean variant of live/tests/ws_client.py for a whole `incline up` run).

Connects to URL, subscribes to every channel as it is advertised, decodes every
message (JSON channels with json, protobuf channels with foxglove-schemas-protobuf's
class of the schema name, whose FileDescriptorSet must define it) until the server
closes the connection or SECONDS pass. Keeps per channel: the count, the first and
last log time, the first and last receive time, and the last decoded message. Writes
a JSON summary to OUT.

usage: live_client.py URL SECONDS OUT
"""
import asyncio
import base64
import importlib
import json
import struct
import sys
import time

import websockets
from google.protobuf import descriptor_pb2, json_format

SUBPROTOCOLS = ["foxglove.sdk.v1", "foxglove.websocket.v1"]
OP_MESSAGE_DATA = 0x01


def proto_class(schema_name):
    pkg, _, name = schema_name.partition(".")
    if pkg != "foxglove" or not name:
        raise ValueError(f"not a Foxglove schema: {schema_name}")
    return getattr(importlib.import_module(f"foxglove_schemas_protobuf.{name}_pb2"), name)


def check_descriptor_set(schema_b64, schema_name):
    fds = descriptor_pb2.FileDescriptorSet()
    fds.ParseFromString(base64.b64decode(schema_b64))
    names = {f"{f.package}.{m.name}" for f in fds.file for m in f.message_type}
    if schema_name not in names:
        raise ValueError(f"advertised schema for {schema_name} defines only {sorted(names)}")


async def run(url, seconds, out):
    summary = {"channels": {}, "errors": [], "closed_by_server": False}
    deadline = time.monotonic() + seconds
    async with websockets.connect(
        url, subprotocols=SUBPROTOCOLS, max_size=2**26, open_timeout=10
    ) as ws:
        summary["subprotocol"] = ws.subprotocol
        channels, subs, classes = {}, {}, {}
        next_sub = 1
        while True:
            try:
                frame = await asyncio.wait_for(ws.recv(), max(0.0, deadline - time.monotonic()))
            except asyncio.TimeoutError:
                break
            except websockets.ConnectionClosed:
                summary["closed_by_server"] = True
                break
            if isinstance(frame, str):
                msg = json.loads(frame)
                if msg.get("op") == "serverInfo":
                    summary["server_name"] = msg.get("name")
                if msg.get("op") != "advertise":
                    continue
                new = []
                for ch in msg["channels"]:
                    channels[ch["id"]] = ch
                    if ch["encoding"] == "protobuf":
                        try:
                            check_descriptor_set(ch["schema"], ch["schemaName"])
                            classes[ch["id"]] = proto_class(ch["schemaName"])
                        except Exception as e:  # noqa: BLE001 - reported
                            summary["errors"].append(f"{ch['topic']}: {e!r}")
                    subs[next_sub] = ch["id"]
                    new.append({"id": next_sub, "channelId": ch["id"]})
                    next_sub += 1
                    summary["channels"][ch["topic"]] = {
                        "encoding": ch["encoding"], "schema_name": ch["schemaName"],
                        "schema_encoding": ch.get("schemaEncoding"), "count": 0,
                        "first_log_ns": None, "last_log_ns": None,
                        "first_recv_s": None, "last_recv_s": None, "last": None,
                    }
                await ws.send(json.dumps({"op": "subscribe", "subscriptions": new}))
                continue
            if not frame or frame[0] != OP_MESSAGE_DATA:
                continue
            sub_id, log_time = struct.unpack_from("<IQ", frame, 1)
            ch = channels[subs[sub_id]]
            entry = summary["channels"][ch["topic"]]
            payload = frame[13:]
            try:
                if ch["encoding"] == "json":
                    value = json.loads(payload)
                else:
                    m = classes[ch["id"]]()
                    m.ParseFromString(payload)
                    value = m
            except Exception as e:  # noqa: BLE001 - reported, the Rust test fails on it
                summary["errors"].append(f"{ch['topic']}: {e!r}")
                continue
            now = time.monotonic()
            entry["count"] += 1
            if entry["first_log_ns"] is None:
                entry["first_log_ns"], entry["first_recv_s"] = log_time, now
            entry["last_log_ns"], entry["last_recv_s"] = log_time, now
            entry["last"] = value
    for entry in summary["channels"].values():
        v = entry["last"]
        if v is not None and not isinstance(v, (dict, list)):
            entry["last"] = json_format.MessageToDict(v, preserving_proto_field_name=True)
    with open(out, "w") as f:
        json.dump(summary, f)


if __name__ == "__main__":
    url, seconds, out = sys.argv[1], float(sys.argv[2]), sys.argv[3]
    asyncio.run(run(url, seconds, out))
