"""A Foxglove WebSocket protocol test client (no Foxglove code: the protocol spec).

Connects to URL, waits for serverInfo and advertise, subscribes to every advertised
channel, and records every binary messageData (opcode 0x01: u32 subscription id, u64
log time, payload) for SECONDS. JSON channels are parsed; protobuf channels are
decoded with the class of their schema name from foxglove-schemas-protobuf (and the
advertised FileDescriptorSet must define that name). Writes a JSON summary to OUT.

usage: ws_client.py URL SECONDS OUT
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

# The SDK's server speaks the v1 protocol under the name foxglove.sdk.v1 (the same
# protocol as foxglove.websocket.v1, renamed); offer both.
SUBPROTOCOLS = ["foxglove.sdk.v1", "foxglove.websocket.v1"]
OP_MESSAGE_DATA = 0x01


def proto_class(schema_name):
    """foxglove.SceneUpdate -> foxglove_schemas_protobuf.SceneUpdate_pb2.SceneUpdate."""
    pkg, _, name = schema_name.partition(".")
    if pkg != "foxglove" or not name:
        raise ValueError(f"not a Foxglove schema: {schema_name}")
    mod = importlib.import_module(f"foxglove_schemas_protobuf.{name}_pb2")
    return getattr(mod, name)


def check_descriptor_set(schema_b64, schema_name):
    fds = descriptor_pb2.FileDescriptorSet()
    fds.ParseFromString(base64.b64decode(schema_b64))
    names = {
        f"{f.package}.{m.name}" for f in fds.file for m in f.message_type
    }
    if schema_name not in names:
        raise ValueError(f"advertised schema for {schema_name} defines only {sorted(names)}")


async def run(url, seconds, out):
    summary = {"server_info": None, "channels": {}, "errors": []}
    async with websockets.connect(
        url, subprotocols=SUBPROTOCOLS, max_size=2**26, open_timeout=10
    ) as ws:
        summary["subprotocol"] = ws.subprotocol
        channels = {}
        subs = {}
        next_sub = 1
        deadline = None
        while True:
            timeout = 10.0 if deadline is None else max(0.0, deadline - time.monotonic())
            try:
                frame = await asyncio.wait_for(ws.recv(), timeout=timeout)
            except asyncio.TimeoutError:
                break
            except websockets.ConnectionClosed:
                summary["errors"].append("connection closed by the server")
                break
            if isinstance(frame, str):
                msg = json.loads(frame)
                op = msg.get("op")
                if op == "serverInfo":
                    summary["server_info"] = msg
                elif op == "advertise":
                    new = []
                    for ch in msg["channels"]:
                        channels[ch["id"]] = ch
                        if ch["encoding"] == "protobuf":
                            check_descriptor_set(ch["schema"], ch["schemaName"])
                        sub_id = next_sub
                        next_sub += 1
                        subs[sub_id] = ch["id"]
                        new.append({"id": sub_id, "channelId": ch["id"]})
                        summary["channels"][ch["topic"]] = {
                            "encoding": ch["encoding"],
                            "schema_name": ch["schemaName"],
                            "schema_encoding": ch.get("schemaEncoding"),
                            "received": [],
                        }
                    await ws.send(json.dumps({"op": "subscribe", "subscriptions": new}))
                    if deadline is None:
                        deadline = time.monotonic() + seconds
                continue
            if not frame or frame[0] != OP_MESSAGE_DATA:
                continue
            sub_id, log_time = struct.unpack_from("<IQ", frame, 1)
            payload = frame[13:]
            ch = channels[subs[sub_id]]
            entry = summary["channels"][ch["topic"]]
            item = {"log_time": log_time, "recv_s": time.monotonic()}
            try:
                if ch["encoding"] == "json":
                    item["value"] = json.loads(payload)
                elif ch["encoding"] == "protobuf":
                    m = proto_class(ch["schemaName"])()
                    m.ParseFromString(payload)
                    item["value"] = json_format.MessageToDict(
                        m, preserving_proto_field_name=True
                    )
                    item["raw_b64"] = base64.b64encode(payload).decode()
                else:
                    item["raw_b64"] = base64.b64encode(payload).decode()
            except Exception as e:  # noqa: BLE001 - reported, the Rust test fails on it
                summary["errors"].append(f"{ch['topic']}: {e!r}")
            entry["received"].append(item)
    with open(out, "w") as f:
        json.dump(summary, f)


if __name__ == "__main__":
    url, seconds, out = sys.argv[1], float(sys.argv[2]), sys.argv[3]
    asyncio.run(run(url, seconds, out))
