"""Spoofed and garbage MAVLink datagrams from another UDP source, built by pymavlink.

Usage: flood.py HOST PORT COUNT RATE_HZ

Builds a pool of datagrams of three kinds, prints "ready", waits for a line on stdin,
then sends COUNT datagrams round-robin over the pool at about RATE_HZ from one
socket, and prints one JSON line: the datagrams sent per kind, the HEARTBEATs among
them that claim the autopilot's ids, and the receive-buffer drops of the target's
socket (/proc/net/udp, the kernel's count: datagrams that never reached it).

Kinds (as the bridge counts them):
- spoofed: frames with the autopilot's system id 1 and component id 1 (HEARTBEAT
  disarmed / armed in another mode than OFFBOARD, COMMAND_ACK, STATUSTEXT,
  HIGHRES_IMU with wrong values, TIMESYNC);
- other_ids: valid frames of other systems or components;
- malformed: no valid MAVLink 2 frame (random bytes, CRC broken, cut short,
  MAVLink 1).
"""
import json
import os
import random
import socket
import sys
import time

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import common as mav2  # noqa: E402
from pymavlink.dialects.v10 import common as mav1  # noqa: E402

AP_SYS, AP_COMP = 1, 1


def px4_mode(main, sub=0):
    return (main << 16) | (sub << 24)


POSCTL, OFFBOARD, AUTO_LAND, MANUAL = px4_mode(3), px4_mode(6), px4_mode(4, 6), px4_mode(1)
CUSTOM = mav2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
ARMED = mav2.MAV_MODE_FLAG_SAFETY_ARMED


def link(sysid, compid, v=mav2):
    m = v.MAVLink(None, srcSystem=sysid, srcComponent=compid)
    m.robust_parsing = True
    return m


def heartbeat(m, base_mode, custom_mode):
    return m.heartbeat_encode(
        mav2.MAV_TYPE_QUADROTOR, mav2.MAV_AUTOPILOT_PX4, base_mode, custom_mode,
        mav2.MAV_STATE_ACTIVE).pack(m)


def pool(rng):
    ap = link(AP_SYS, AP_COMP)
    spoofed, hb = [], []
    for _ in range(40):
        # "Not OFFBOARD" and "disarmed" in every combination the bridge could take
        # for a takeover.
        for base, mode in ((CUSTOM, OFFBOARD), (CUSTOM, POSCTL), (CUSTOM | ARMED, POSCTL),
                           (CUSTOM | ARMED, AUTO_LAND), (CUSTOM | ARMED, MANUAL), (0, 0)):
            b = heartbeat(ap, base, mode)
            spoofed.append(b)
            hb.append(b)
        spoofed.append(ap.command_ack_encode(mav2.MAV_CMD_DO_SET_MODE, mav2.MAV_RESULT_DENIED,
                                             0, 0, 0, 0).pack(ap))
        spoofed.append(ap.statustext_encode(mav2.MAV_SEVERITY_CRITICAL,
                                            b"Failsafe enabled: spoofed").pack(ap))
        spoofed.append(ap.highres_imu_encode(int(time.time() * 1e6), 50.0, -50.0, 9.81, 3.0, -3.0,
                                             3.0, 0, 0, 0, 0, 0, 0, 0, 0x1ff).pack(ap))
        spoofed.append(ap.timesync_encode(0, rng.randrange(1, 1 << 62)).pack(ap))
    others = []
    for sysid, compid in ((2, 1), (1, 2), (255, 190), (42, 1)):
        o = link(sysid, compid)
        for _ in range(20):
            others.append(heartbeat(o, CUSTOM | ARMED, POSCTL))
            others.append(o.command_ack_encode(mav2.MAV_CMD_COMPONENT_ARM_DISARM,
                                               mav2.MAV_RESULT_ACCEPTED, 0, 0, 1, 191).pack(o))
    malformed = []
    for i in range(200):
        good = spoofed[i % len(spoofed)]
        k = i % 5
        if k == 0:
            malformed.append(bytes(rng.randrange(256) for _ in range(rng.randrange(1, 280))))
        elif k == 1:
            b = bytearray(good)
            b[-1] ^= 0xA5  # CRC broken
            malformed.append(bytes(b))
        elif k == 2:
            malformed.append(good[: rng.randrange(1, len(good) - 1)])  # cut short
        elif k == 3:
            v1 = link(AP_SYS, AP_COMP, mav1)
            malformed.append(v1.heartbeat_encode(
                mav1.MAV_TYPE_QUADROTOR, mav1.MAV_AUTOPILOT_PX4, 0, POSCTL,
                mav1.MAV_STATE_ACTIVE).pack(v1))
        else:
            b = bytearray(good)
            b[1] = 255  # length past the end
            malformed.append(bytes(b))
    # Sanity: pymavlink itself parses the valid ones and rejects the broken ones.
    p = link(250, 1)
    for b in spoofed[:50] + others[:20]:
        assert p.parse_buffer(b), b
    return spoofed, set(hb), others, malformed


def udp_drops(port):
    """Receive-buffer drops of the socket bound to 127.0.0.1:port (None: not found)."""
    want = "0100007F:%04X" % port
    try:
        with open("/proc/net/udp") as f:
            for line in f.readlines()[1:]:
                cols = line.split()
                if cols[1] == want:
                    return int(cols[-1])
    except OSError:
        pass
    return None


def main():
    host, port, count, rate = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), float(sys.argv[4])
    rng = random.Random(14)
    spoofed, hb, others, malformed = pool(rng)
    kinds = [("spoofed", b) for b in spoofed] + [("other_ids", b) for b in others] + \
            [("malformed", b) for b in malformed]
    rng.shuffle(kinds)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    print(json.dumps({"ready": True, "source": "%s:%d" % sock.getsockname(),
                      "pool": len(kinds)}), flush=True)
    sys.stdin.readline()
    drops_before = udp_drops(port)
    sent = {"spoofed": 0, "other_ids": 0, "malformed": 0}
    heartbeats = 0
    errors = 0
    batch = 50
    period = batch / rate
    t0 = time.monotonic()
    i = 0
    while i < count:
        for _ in range(min(batch, count - i)):
            kind, b = kinds[i % len(kinds)]
            try:
                sock.sendto(b, (host, port))
                sent[kind] += 1
                heartbeats += b in hb
            except OSError:
                errors += 1
            i += 1
        ahead = t0 + (i / batch) * period - time.monotonic()
        if ahead > 0:
            time.sleep(ahead)
    took = time.monotonic() - t0
    time.sleep(0.2)  # let the target drain its buffer before the drops are read
    drops_after = udp_drops(port)
    drops = None if drops_before is None or drops_after is None else drops_after - drops_before
    print(json.dumps({"sent": sent, "total": sum(sent.values()), "autopilot_heartbeats": heartbeats,
                      "send_errors": errors, "seconds": took, "kernel_drops": drops}), flush=True)


if __name__ == "__main__":
    main()
