#!/usr/bin/env python3
"""Independent check of incline's MAVLink bytes with pymavlink (nobody here wrote it).

Used by bridge/tests/pymavlink.rs. Two modes, both print one JSON report on stdout and
exit 0 when every check passed, 1 when one failed (the reason is in the report and on
stderr), 2 when pymavlink is missing.

  decode.py frames --expect EXPECT.json [--key HEX] [--reject]
      EXPECT.json: [{"name", "hex", "msg", "sysid", "compid", "seq", "signed",
      "fields": {field: value}}]. Each frame is parsed on its own; checks: valid CRC,
      message type, header ids and sequence, field values (floats to 1e-6 relative).
      With --key: signing with that 32-byte key (hex) is required; with --reject every
      frame must instead be refused (wrong key, or unsigned frames with a key).

  decode.py udp --port P [--key HEX] [--also-key HEX] [--duration S] [--idle S]
      Listens on 127.0.0.1:P (prints READY on stderr once bound), parses everything
      until S seconds passed or nothing arrived for --idle seconds after the first
      datagram, and reports per message type: count, rate (Hz, from receive times),
      ids seen, and sequence gaps per (sysid, compid); plus bad-CRC and bad-signature
      counts. With --also-key, a second parser with that key reads the same datagrams
      (report "also_key": accepted frames, bad signatures), e.g. a wrong key. The
      caller judges the numbers.
"""

import argparse
import json
import math
import os
import socket
import sys
import time

os.environ["MAVLINK20"] = "1"
try:
    from pymavlink.dialects.v20 import common as mavlink2
except ImportError:  # pragma: no cover - the message is the point
    print(
        "pymavlink is not installed: run `python3 -m pip install pymavlink` "
        "(.ci/run installs it)",
        file=sys.stderr,
    )
    sys.exit(2)


def new_parser(key_hex):
    mav = mavlink2.MAVLink(None, srcSystem=255, srcComponent=190)
    mav.robust_parsing = True
    if key_hex is not None:
        mav.signing.secret_key = bytes.fromhex(key_hex)
        mav.signing.sign_outgoing = False
        mav.signing.timestamp = 0
        mav.signing.allow_unsigned_callback = None
    return mav


def values_equal(got, want):
    if isinstance(want, list):
        return isinstance(got, (list, tuple)) and len(got) == len(want) and all(
            values_equal(g, w) for g, w in zip(got, want)
        )
    if isinstance(want, float):
        if math.isnan(want):
            return isinstance(got, float) and math.isnan(got)
        return abs(got - want) <= 1e-6 * max(1.0, abs(want))
    return got == want


def check_frames(args):
    with open(args.expect) as f:
        expected = json.load(f)
    failures = []
    unchecked = []
    accepted = 0
    # One parser for all frames, like a receiver on one link (signing time stamps
    # must increase per stream).
    mav = new_parser(args.key)
    for exp in expected:
        data = bytes.fromhex(exp["hex"])
        msgs = mav.parse_buffer(data) or []
        good = [m for m in msgs if m.get_type() != "BAD_DATA"]
        bad = [m for m in msgs if m.get_type() == "BAD_DATA"]
        name = exp["name"]
        if args.reject:
            if good:
                failures.append(f"{name}: accepted although it must be refused")
            continue
        if bad or len(good) != 1:
            reasons = [getattr(m, "reason", "?") for m in bad]
            failures.append(f"{name}: {len(good)} good frames, bad: {reasons}")
            continue
        m = good[0]
        accepted += 1
        h = m.get_header()
        if m.get_type() != exp["msg"]:
            failures.append(f"{name}: type {m.get_type()} != {exp['msg']}")
        for attr, key in (("srcSystem", "sysid"), ("srcComponent", "compid"), ("seq", "seq")):
            if getattr(h, attr) != exp[key]:
                failures.append(f"{name}: {key} {getattr(h, attr)} != {exp[key]}")
        if bool(getattr(m, "_signed", False)) != exp["signed"]:
            failures.append(f"{name}: signed {getattr(m, '_signed', False)} != {exp['signed']}")
        for field, want in exp["fields"].items():
            if field not in m.get_fieldnames():
                # An extension field newer than pymavlink's copy of common.xml (e.g.
                # TIMESYNC.target_system): the frame is still valid, the field unchecked.
                unchecked.append(f"{name}.{field}")
                continue
            got = getattr(m, field, None)
            if got is None or not values_equal(got, want):
                failures.append(f"{name}: {field} = {got!r}, expected {want!r}")
    report = {
        "mode": "frames",
        "frames": len(expected),
        "accepted": accepted,
        "badsig_count": mav.signing.badsig_count,
        "unchecked_fields": unchecked,
        "failures": failures,
    }
    return report, not failures


def listen_udp(args):
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)
    sock.bind(("127.0.0.1", args.port))
    sock.settimeout(0.05)
    print("READY", file=sys.stderr, flush=True)
    mav = new_parser(args.key)
    also = new_parser(args.also_key) if args.also_key is not None else None
    also_accepted = 0
    start = time.monotonic()
    first = last = None
    per_type = {}
    last_seq = {}
    gaps = 0
    bad_crc = 0
    bad_other = []
    datagrams = 0
    while True:
        now = time.monotonic()
        if now - start > args.duration:
            break
        if last is not None and now - last > args.idle:
            break
        try:
            data = sock.recv(65536)
        except socket.timeout:
            continue
        t = time.monotonic()
        datagrams += 1
        first = t if first is None else first
        last = t
        if also is not None:
            also_accepted += sum(
                1 for m in also.parse_buffer(data) or [] if m.get_type() != "BAD_DATA"
            )
        for m in mav.parse_buffer(data) or []:
            if m.get_type() == "BAD_DATA":
                reason = getattr(m, "reason", "")
                if "crc" in reason.lower():
                    bad_crc += 1
                else:
                    bad_other.append(reason)
                continue
            h = m.get_header()
            key = (h.srcSystem, h.srcComponent)
            if key in last_seq and (last_seq[key] + 1) % 256 != h.seq:
                gaps += 1
            last_seq[key] = h.seq
            e = per_type.setdefault(
                m.get_type(), {"count": 0, "first": t, "last": t, "ids": set(), "signed": 0}
            )
            e["count"] += 1
            e["last"] = t
            e["ids"].add(f"{h.srcSystem}/{h.srcComponent}")
            e["signed"] += int(bool(getattr(m, "_signed", False)))
    types = {}
    for name, e in per_type.items():
        span = e["last"] - e["first"]
        types[name] = {
            "count": e["count"],
            "rate_hz": (e["count"] - 1) / span if span > 0 else 0.0,
            "ids": sorted(e["ids"]),
            "signed": e["signed"],
        }
    report = {
        "mode": "udp",
        "datagrams": datagrams,
        "types": types,
        "sequence_gaps": gaps,
        "bad_crc": bad_crc,
        "bad_other": len(bad_other),
        "bad_other_reasons": sorted(set(bad_other))[:5],
        "badsig_count": mav.signing.badsig_count,
        "goodsig_count": mav.signing.goodsig_count,
        "failures": [],
    }
    if also is not None:
        report["also_key"] = {
            "accepted": also_accepted,
            "badsig_count": also.signing.badsig_count,
            "goodsig_count": also.signing.goodsig_count,
        }
    return report, True


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    sub = ap.add_subparsers(dest="mode", required=True)
    fr = sub.add_parser("frames")
    fr.add_argument("--expect", required=True)
    fr.add_argument("--key")
    fr.add_argument("--reject", action="store_true")
    ud = sub.add_parser("udp")
    ud.add_argument("--port", type=int, required=True)
    ud.add_argument("--key")
    ud.add_argument("--also-key")
    ud.add_argument("--duration", type=float, default=10.0)
    ud.add_argument("--idle", type=float, default=0.5)
    args = ap.parse_args()
    report, ok = check_frames(args) if args.mode == "frames" else listen_udp(args)
    print(json.dumps(report))
    if not ok:
        for f in report["failures"]:
            print(f, file=sys.stderr)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
