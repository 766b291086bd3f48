#!/usr/bin/env python3
"""Checks an `incline sim --record` or `incline up --record` MCAP file with Python's
independent `mcap` reader.

Usage: python3 tests/mcap_check.py [--profile sim|up] run.mcap

Every expected topic of the profile must be present, carry a JSON Schema
(`jsonschema`) and JSON messages that satisfy it, have non-decreasing log times, a
publish time equal to the message header's, and arrive at its nominal rate: (count -
1) / (last - first log time) within ±5 %. `up` recordings start before the mission
(the estimator warm-up, the controller's pre-mission commands): their rates count
only the messages from the metadata's `time_origin_ns` (the mission start) on. The
table also shows the gaps in each topic's header sequence numbers (samples the
recorder did not write). Exit status 0 when all hold, 1 when a check fails, 2 when
the `mcap` package is missing (install it with `python3 scripts/python_deps.py`).
"""
import json
import sys

try:
    from mcap.reader import make_reader
except ImportError:
    print(
        "mcap_check: the Python package 'mcap' is missing; install it with "
        "`python3 scripts/python_deps.py` (pip install mcap)",
        file=sys.stderr,
    )
    sys.exit(2)

# topic -> nominal rate, Hz (None: published on change; ("min", r): at least r).
EXPECTED_SIM = {
    "/truth": 500.0,
    "/truth/flat": 500.0,
    "/estimate": 500.0,
    "/motor_command": 500.0,
    "/control": 500.0,
    "/reference": 500.0,
    "/tether": 500.0,
    "/timing": 500.0,
    "/imu": 500.0,
    "/mocap": 120.0,
    "/phase": None,
}
# `incline up`: what the processes publish on shared memory (the ground truth at the
# sim's 1 kHz tick, the bridge's IMU from the autopilot stand-in, the link status at
# 10 Hz and on change, the controller's status) and what the recorder derives from
# it: /reference while the controller flies on the tether (not after the motor cut,
# hence a lower bound); no /timing (sim only).
EXPECTED_UP = {
    "/truth": 1000.0,
    "/truth/flat": 1000.0,
    "/tether": 1000.0,
    "/estimate": 500.0,
    "/motor_command": 500.0,
    "/control": 500.0,
    "/imu": 500.0,
    # The stand-in's HIGHRES_IMU stream, as PX4's: each mavlink loop (every 1.5 ms,
    # run by the sim's wall-clock ticks) sends the newest IMU sample when the 2 ms
    # stream is due, and a late loop skips samples (counted by the stand-in): a
    # wall-clock outcome (458-470 Hz with the sim preempted on one shared CPU, as
    # in CI), so a gross bound here; tests/live.rs checks that the file holds every
    # sample the bridge published.
    "/autopilot/imu": ("min", 400.0),
    "/mocap": 120.0,
    "/link_status": ("min", 9.5),
    "/controller_status": 500.0,
    "/reference": ("min", 250.0),
    "/phase": None,
}
PROFILES = {"sim": EXPECTED_SIM, "up": EXPECTED_UP}
TOLERANCE = 0.05
VALIDATE_PER_TOPIC = 200


def type_ok(value, t):
    if isinstance(t, list):
        return any(type_ok(value, x) for x in t)
    if t == "number":
        return isinstance(value, (int, float)) and not isinstance(value, bool)
    if t == "integer":
        return isinstance(value, int) and not isinstance(value, bool)
    if t == "boolean":
        return isinstance(value, bool)
    if t == "string":
        return isinstance(value, str)
    if t == "array":
        return isinstance(value, list)
    if t == "object":
        return isinstance(value, dict)
    if t == "null":
        return value is None
    raise ValueError(f"schema type {t!r} not handled")


def validate(value, schema, path="$"):
    """The subset of JSON Schema the recorder writes; returns a list of errors."""
    errors = []
    if not type_ok(value, schema["type"]):
        return [f"{path}: {value!r} is not {schema['type']}"]
    if isinstance(value, dict):
        props = schema.get("properties", {})
        for key in schema.get("required", []):
            if key not in value:
                errors.append(f"{path}: missing {key}")
        for key, v in value.items():
            if key not in props:
                errors.append(f"{path}: {key} not in the schema")
            else:
                errors += validate(v, props[key], f"{path}.{key}")
    if isinstance(value, list):
        n = len(value)
        if n < schema.get("minItems", 0) or n > schema.get("maxItems", n):
            errors.append(f"{path}: {n} items")
        for i, v in enumerate(value):
            errors += validate(v, schema.get("items", {"type": ["number"]}), f"{path}[{i}]")
    if isinstance(value, int) and not isinstance(value, bool) and value < schema.get("minimum", value):
        errors.append(f"{path}: {value} below minimum")
    return errors


def main(path, profile):
    expected = PROFILES[profile]
    failures = []
    stats = {}
    other = {}
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        if summary is None:
            print(f"mcap_check: {path} has no summary section", file=sys.stderr)
            return 1
        params = {}
        for record in reader.iter_metadata():
            if record.name == "incline.params":
                params = dict(record.metadata)
        origin = int(params.get("time_origin_ns", "0"))
        if profile == "up" and origin == 0:
            failures.append("metadata incline.params has no mission start (time_origin_ns)")
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            if channel.message_encoding != "json":
                # The 3D scene (Foxglove protobuf schemas): live/tests/mcap_check.py.
                other[channel.topic] = other.get(channel.topic, 0) + 1
                continue
            s = stats.setdefault(
                channel.topic,
                {"n": 0, "first": None, "last": None, "schema": schema, "channel": channel,
                 "errors": [], "all": 0, "seq": None, "gaps": 0},
            )
            s["all"] += 1
            validate_this = s["all"] <= VALIDATE_PER_TOPIC and schema is not None
            if validate_this or profile == "up":
                value = json.loads(message.data)
                header = value.get("header", {})
                if validate_this:
                    s["errors"] += validate(value, json.loads(schema.data))
                    if header.get("publish_time_ns") != message.publish_time:
                        s["errors"].append("publish_time differs from header.publish_time_ns")
                seq = header.get("seq")
                if seq is not None and s["seq"] is not None and seq > s["seq"] + 1:
                    s["gaps"] += seq - s["seq"] - 1
                s["seq"] = seq
            if message.log_time < origin:
                continue
            s["n"] += 1
            if s["last"] is not None and message.log_time < s["last"]:
                s["errors"].append(f"log time goes back at message {s['n']}")
            if s["first"] is None:
                s["first"] = message.log_time
            s["last"] = message.log_time

    if origin:
        print(f"rates from the mission start (time_origin_ns {origin})")
    print(f"{'topic':<16} {'schema':<28} {'count':>6} {'rate Hz':>9} {'nominal':>8} {'seq gaps':>8}")
    for topic, nominal in expected.items():
        s = stats.get(topic)
        minimum = nominal[1] if isinstance(nominal, tuple) else None
        shown = f">={minimum}" if minimum is not None else (nominal or "change")
        if s is None or s["n"] == 0:
            failures.append(f"{topic}: missing")
            print(f"{topic:<16} {'-':<28} {0:>6} {'-':>9} {shown:>8}")
            continue
        schema, channel = s["schema"], s["channel"]
        if schema is None or schema.encoding != "jsonschema" or not schema.data:
            failures.append(f"{topic}: no JSON Schema")
        if channel.message_encoding != "json":
            failures.append(f"{topic}: message encoding {channel.message_encoding!r}")
        failures += [f"{topic}: {e}" for e in s["errors"][:5]]
        span_s = (s["last"] - s["first"]) * 1e-9
        rate = (s["n"] - 1) / span_s if span_s > 0 else float("nan")
        name = schema.name if schema else "-"
        # /phase copies the headers of the commands it marks: its gaps mean nothing.
        gaps = s["gaps"] if profile == "up" and nominal is not None else "-"
        print(f"{topic:<16} {name:<28} {s['n']:>6} {rate:>9.2f} {shown:>8} {gaps:>8}")
        if nominal is None:
            if s["n"] < 2:
                failures.append(f"{topic}: {s['n']} messages, expected a change of phase")
        elif minimum is not None:
            if not rate >= minimum:
                failures.append(f"{topic}: {rate:.2f} Hz, expected at least {minimum} Hz")
        elif not abs(rate - nominal) <= TOLERANCE * nominal:
            failures.append(f"{topic}: {rate:.2f} Hz, expected {nominal} Hz ± {TOLERANCE:.0%}")
    for topic in sorted(set(stats) - set(expected)):
        print(f"{topic:<16} (not checked) {stats[topic]['n']:>6}")
    for topic in sorted(other):
        print(f"{topic:<16} (not JSON, not checked here) {other[topic]:>6}")
    if failures:
        print("mcap_check: FAILED", file=sys.stderr)
        for f in failures:
            print("  " + f, file=sys.stderr)
        return 1
    print(f"mcap_check: ok ({len(expected)} topics, profile {profile})")
    return 0


if __name__ == "__main__":
    args = sys.argv[1:]
    profile = "sim"
    if len(args) == 3 and args[0] == "--profile" and args[1] in PROFILES:
        profile, args = args[1], args[2:]
    if len(args) != 1:
        print(__doc__, file=sys.stderr)
        sys.exit(2)
    sys.exit(main(args[0], profile))
