"""Reads MAVLink 2 from a pseudo-terminal (the relay's tap of the bridge's serial
stream, tests/fly_serial.rs) with pymavlink's own parser until the relay closes the
other end, and prints one JSON report: frames per message name, bytes, frames that
failed (bad CRC, truncated, BAD_DATA), sequence gaps per (system, component).
Usage: serial_tap.py DEVICE TIMEOUT_S"""

import errno
import json
import os
import select
import sys
import time
import tty

from pymavlink.dialects.v20 import common as mavlink2

dev, timeout = sys.argv[1], float(sys.argv[2])
fd = os.open(dev, os.O_RDONLY | os.O_NOCTTY | os.O_NONBLOCK)
tty.setraw(fd)
mav = mavlink2.MAVLink(None)
mav.robust_parsing = True
frames, bad, nbytes, names, last_seq, gaps = 0, 0, 0, {}, {}, 0
print("ready", flush=True)
start = time.monotonic()
while time.monotonic() - start < timeout:
    r, _, _ = select.select([fd], [], [], 0.2)
    if not r:
        continue
    try:
        chunk = os.read(fd, 65536)
    except OSError as e:
        if e.errno == errno.EAGAIN:
            continue
        if e.errno == errno.EIO:  # the relay closed the master: end of the stream
            break
        raise
    if not chunk:
        break
    nbytes += len(chunk)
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
        names[m.get_type()] = names.get(m.get_type(), 0) + 1
        key = (m.get_srcSystem(), m.get_srcComponent())
        if key in last_seq and (last_seq[key] + 1) % 256 != m.get_seq():
            gaps += 1
        last_seq[key] = m.get_seq()
# Bytes left in pymavlink's buffer: a frame cut at the end.
left = len(mav.buf) - mav.buf_index if hasattr(mav, "buf_index") else len(mav.buf)
print(json.dumps({"frames": frames, "bad": bad, "bytes": nbytes, "names": names,
                  "seq_gaps": gaps, "crc_errors": mav.total_receive_errors,
                  "bytes_left_unparsed": left,
                  "elapsed_s": time.monotonic() - start}), flush=True)
