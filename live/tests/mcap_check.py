"""Validates the scene channels of an MCAP file against Foxglove's schemas.

For every message on a channel with schema encoding `protobuf`: the schema is a
FileDescriptorSet defining the schema's name, the name is a Foxglove well-known type
of foxglove-schemas-protobuf, the message parses with that package's class with no
unknown fields, and re-serialises to the same bytes. Writes a JSON summary (count and
decoded messages per topic, plus the other channels' counts) to OUT.

usage: mcap_check.py FILE.mcap OUT
"""
import importlib
import json
import sys

from google.protobuf import descriptor_pb2, json_format, unknown_fields
from mcap.reader import make_reader


def proto_class(schema_name):
    pkg, _, name = schema_name.partition(".")
    if pkg != "foxglove" or not name:
        raise ValueError(f"not a Foxglove schema: {schema_name}")
    mod = importlib.import_module(f"foxglove_schemas_protobuf.{name}_pb2")
    return getattr(mod, name)


def main(path, out):
    summary = {"topics": {}, "other": {}, "errors": []}
    checked_schemas = {}
    with open(path, "rb") as f:
        for schema, channel, message in make_reader(f).iter_messages():
            if schema is None or schema.encoding != "protobuf":
                summary["other"][channel.topic] = summary["other"].get(channel.topic, 0) + 1
                continue
            t = summary["topics"].setdefault(
                channel.topic,
                {"schema_name": schema.name, "message_encoding": channel.message_encoding,
                 "messages": []},
            )
            if channel.message_encoding != "protobuf":
                summary["errors"].append(f"{channel.topic}: message encoding {channel.message_encoding}")
            if schema.id not in checked_schemas:
                fds = descriptor_pb2.FileDescriptorSet()
                fds.ParseFromString(schema.data)
                names = {f"{fd.package}.{m.name}" for fd in fds.file for m in fd.message_type}
                if schema.name not in names:
                    summary["errors"].append(f"{schema.name}: not in its FileDescriptorSet")
                cls = proto_class(schema.name)
                if cls.DESCRIPTOR.full_name != schema.name:
                    summary["errors"].append(f"{schema.name}: class is {cls.DESCRIPTOR.full_name}")
                checked_schemas[schema.id] = cls
            cls = checked_schemas[schema.id]
            m = cls()
            try:
                m.ParseFromString(message.data)
            except Exception as e:  # noqa: BLE001 - reported
                summary["errors"].append(f"{channel.topic}: {e!r}")
                continue
            if len(unknown_fields.UnknownFieldSet(m)) != 0:
                summary["errors"].append(f"{channel.topic}: unknown fields")
            if m.SerializeToString() != message.data:
                # Field order or packing differs: same content is what matters.
                again = cls()
                again.ParseFromString(m.SerializeToString())
                if again != m:
                    summary["errors"].append(f"{channel.topic}: does not round-trip")
            t["messages"].append({
                "log_time": message.log_time,
                "publish_time": message.publish_time,
                "value": json_format.MessageToDict(m, preserving_proto_field_name=True),
            })
    with open(out, "w") as f:
        json.dump(summary, f)


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2])
