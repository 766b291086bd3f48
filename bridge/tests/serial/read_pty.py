"""Reads MAVLink 2 from a pseudo-terminal with pymavlink's own parser, at a limited
byte rate, and prints a JSON report: frames per message id, sequence gaps, CRC
errors. Usage: read_pty.py DEVICE EXPECTED_FRAMES BYTES_PER_S TIMEOUT_S"""

import json
import os
import sys
import time
import tty

from pymavlink.dialects.v20 import common as mavlink2

dev, expected, rate, timeout = sys.argv[1], int(sys.argv[2]), float(sys.argv[3]), float(sys.argv[4])
fd = os.open(dev, os.O_RDONLY | os.O_NOCTTY)
tty.setraw(fd)
mav = mavlink2.MAVLink(None)
mav.robust_parsing = True
frames, bad, ids, seqs = 0, 0, {}, []
start = time.monotonic()
print("ready", flush=True)
budget, last = 0.0, start
while frames < expected and time.monotonic() - start < timeout:
    now = time.monotonic()
    budget = min(budget + (now - last) * rate, 4096)
    last = now
    if budget < 64:
        time.sleep(0.002)
        continue
    chunk = os.read(fd, int(budget))
    budget -= len(chunk)
    try:
        msgs = mav.parse_buffer(chunk) or []
    except mavlink2.MAVError:
        bad += 1
        msgs = []
    for m in msgs:
        if m.get_type() == "BAD_DATA":
            bad += 1
            continue
        frames += 1
        ids[m.get_msgId()] = ids.get(m.get_msgId(), 0) + 1
        seqs.append(m.get_seq())
gaps = sum(1 for a, b in zip(seqs, seqs[1:]) if (a + 1) % 256 != b)
print(json.dumps({"frames": frames, "bad": bad, "ids": ids, "seq_gaps": gaps,
                  "crc_errors": mav.total_receive_errors}), flush=True)
