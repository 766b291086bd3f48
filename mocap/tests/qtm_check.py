"""Qualisys' own Python SDK (PyPI qtm-rt) checks incline's QTM RT server.

  qtm_check.py HOST PORT N COMPONENT   connect (protocol 1.25), read the 6D parameters,
                                       stream N frames of COMPONENT (6d or 6dres)
Prints one JSON report (floats as exact text).
"""
import asyncio
import json
import sys
import xml.etree.ElementTree as ET

import qtm_rt


def exact(v):
    if isinstance(v, float):
        return repr(v)
    if isinstance(v, dict):
        return {k: exact(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [exact(x) for x in v]
    return v


async def run(host, port, n, component):
    conn = await qtm_rt.connect(host, port=port, version="1.25", timeout=5)
    if conn is None:
        return {"ok": False, "error": "connect failed"}
    version = (await conn.qtm_version()).decode()
    xml = await conn.get_parameters(parameters=["6d"])
    names = [b.text for b in ET.fromstring(xml).findall("*/Body/Name")]
    frames = []
    done = asyncio.get_running_loop().create_future()

    def on_packet(p):
        if component == "6dres":
            info, bodies = p.get_6d_residual()
            bs = [{"pos": list(pos), "rot": list(rot.matrix), "res": res.residual} for pos, rot, res in bodies]
        else:
            info, bodies = p.get_6d()
            bs = [{"pos": list(pos), "rot": list(rot.matrix)} for pos, rot in bodies]
        frames.append({"frame": p.framenumber, "timestamp": p.timestamp, "count": info.body_count, "bodies": bs})
        if len(frames) >= n and not done.done():
            done.set_result(True)

    await conn.stream_frames(components=[component], on_packet=on_packet)
    await asyncio.wait_for(done, timeout=20)
    await conn.stream_frames_stop()
    conn.disconnect()
    return {"ok": True, "qtm_version": version, "names": names, "frames": frames[:n]}


def main():
    r = asyncio.run(run(sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), sys.argv[4]))
    print(json.dumps(exact(r)))
    return 0 if r["ok"] else 1


if __name__ == "__main__":
    sys.exit(main())
