"""An independent DDS peer (Eclipse Cyclone DDS's Python binding) standing where the
uXRCE-DDS Agent exposes PX4: it reads the companion's rt/fmu/in topics and publishes
rt/fmu/out/vehicle_status(_v1) and sensor_combined.

Usage: peer.py SPEC.json. SPEC: {"domain", "duration_s", "status_topic",
"vehicle_status": {fields}, "sensor_combined": {fields}}. Prints JSON lines:
{"event": "ready"}, {"event": "sample", "topic", "type", "fields"} for the first sample
of each rt/fmu/in topic (and every VehicleCommand), {"event": "discovered", "topic",
"type"} for each remote writer, {"event": "done", "counts"}. Echoes every sample of
rt/incline_test/ping back on rt/incline_test/pong (latency). The caller sets
CYCLONEDDS_URI to keep discovery on loopback."""
import json
import sys
import time

sys.path.insert(0, __file__.rsplit("/", 1)[0])
from cyclonedds.builtin import BuiltinDataReader, BuiltinTopicDcpsPublication  # noqa: E402
from cyclonedds.core import Policy, Qos  # noqa: E402
from cyclonedds.domain import DomainParticipant  # noqa: E402
from cyclonedds.pub import DataWriter  # noqa: E402
from cyclonedds.sub import DataReader  # noqa: E402
from cyclonedds.topic import Topic  # noqa: E402

import px4_types as T  # noqa: E402


def say(**kw):
    print(json.dumps(kw), flush=True)


def main():
    spec = json.load(open(sys.argv[1]))
    qos = Qos(
        Policy.Reliability.BestEffort,
        Policy.Durability.Volatile,
        Policy.History.KeepLast(32),
        Policy.DataRepresentation(use_cdrv0_representation=True),
    )
    dp = DomainParticipant(spec["domain"])
    ins = {
        "rt/fmu/in/actuator_motors": T.ActuatorMotors_,
        "rt/fmu/in/offboard_control_mode": T.OffboardControlMode_,
        "rt/fmu/in/vehicle_command": T.VehicleCommand_,
    }
    readers = {n: DataReader(dp, Topic(dp, n, t, qos=qos), qos=qos) for n, t in ins.items()}
    status_w = DataWriter(dp, Topic(dp, spec["status_topic"], T.VehicleStatus_, qos=qos), qos=qos)
    sensor_w = DataWriter(dp, Topic(dp, "rt/fmu/out/sensor_combined", T.SensorCombined_, qos=qos), qos=qos)
    ping = DataReader(dp, Topic(dp, "rt/incline_test/ping", T.ActuatorMotors_, qos=qos), qos=qos)
    pong = DataWriter(dp, Topic(dp, "rt/incline_test/pong", T.ActuatorMotors_, qos=qos), qos=qos)
    pubs = BuiltinDataReader(dp, BuiltinTopicDcpsPublication)
    status = T.build("VehicleStatus", spec["vehicle_status"])
    sensor = T.build("SensorCombined", spec["sensor_combined"])
    say(event="ready")
    counts = {n: 0 for n in ins}
    counts["ping"] = 0
    seen = set()
    end = time.monotonic() + spec["duration_s"]
    next_pub = 0.0
    while time.monotonic() < end:
        for s in ping.take(N=64):
            pong.write(s)
            counts["ping"] += 1
        now = time.monotonic()
        if now >= next_pub:
            status_w.write(status)
            sensor_w.write(sensor)
            next_pub = now + 0.02
        for n, r in readers.items():
            for s in r.take(N=64):
                counts[n] += 1
                if counts[n] == 1 or n.endswith("vehicle_command"):
                    say(event="sample", topic=n, type=type(s).__idl_typename__, fields=T.to_json(s))
        for p in pubs.take(N=64):
            key = (p.topic_name, p.type_name)
            if key not in seen and p.topic_name.startswith("rt/"):
                seen.add(key)
                say(event="discovered", topic=p.topic_name, type=p.type_name)
        time.sleep(0.0005)
    say(event="done", counts=counts)


main()
