"""Independent NatNet clients check incline's NatNet server and golden packets.

Modes (each prints one JSON report on stdout):
  pynatnet HOST PORT N          PyPI `natnet` (unicast): connect, model defs, N frames
  libmotioncapture HOST PORT N  PyPI `motioncapture` (libmotioncapture, multicast only):
                                N frames of named rigid bodies
  decode VERSION HEXFILE        PyPI `natnet` decodes one golden FRAMEOFDATA packet
"""
import json
import sys
import threading
import time


def body_json(b):
    return {
        "id": b.id_num,
        "pos": list(b.pos),
        "rot": list(b.rot),
        "valid": b.tracking_valid,
        "err": b.marker_error,
    }


def frame_json(f):
    s = f.suffix
    return {
        "frame": f.prefix.frame_number,
        "bodies": [body_json(b) for b in f.rigid_bodies],
        "marker_sets": [[m.model_name, [list(p) for p in m.marker_pos_list]] for m in f.marker_sets],
        "legacy_markers": len(f.unlabeled_marker_pos),
        "skeletons": [[k.id_num, [body_json(b) for b in k.rigid_bodies]] for k in f.skeletons or ()],
        "assets": None if f.assets is None else [[a.asset_id, len(a.rigid_bodies), len(a.markers)] for a in f.assets],
        "labeled_markers": [[m.id_num, list(m.pos), m.size, m.param, m.residual] for m in f.labeled_markers or ()],
        "force_plates": [[p.id_num, [list(c) for c in p.channel_arrays]] for p in f.force_plates or ()],
        "devices": [[d.id_num, [list(c) for c in d.channel_arrays]] for d in f.devices or ()],
        "timecode": s.timecode,
        "timecode_sub": s.timecode_sub,
        "timestamp": s.timestamp,
        "mid_exposure": s.stamp_camera_mid_exposure,
        "data_received": s.stamp_data_received,
        "transmit": s.stamp_transmit,
    }


def pynatnet(host, port, n):
    from natnet import NatNetClient

    frames = []
    descs = []
    done = threading.Event()

    def on_frame(f):
        frames.append(frame_json(f))
        if len(frames) >= n:
            done.set()

    def on_desc(d):
        descs.append(
            [
                {"name": r.name, "id": r.id_num, "parent": r.parent_id, "pos": list(r.pos),
                 "markers": [list(m.pos) for m in r.markers]}
                for r in d.rigid_bodies
            ]
        )

    client = NatNetClient(server_ip_address=host, local_ip_address="127.0.0.1",
                          command_port=port, use_multicast=False)
    client.on_data_frame_received_event.handlers.append(on_frame)
    client.on_data_description_received_event.handlers.append(on_desc)
    client.connect(timeout=5.0)
    info = client.server_info
    client.request_modeldef()
    client.run_async()
    ok = done.wait(timeout=20.0)
    client.stop_async()
    client.shutdown()
    return {
        "ok": ok,
        "app": info.application_name,
        "app_version": list(info.server_version.components),
        "natnet_version": list(info.nat_net_protocol_version.components),
        "model_defs": descs[0] if descs else None,
        "frames": frames[:n],
    }


def libmotioncapture(host, port, n):
    import motioncapture

    mc = motioncapture.connect("optitrack", {"hostname": host, "port_command": str(port),
                                             "interface_ip": "0.0.0.0"})
    frames = []
    for _ in range(n):
        mc.waitForNextFrame()
        bodies = {}
        for name, rb in mc.rigidBodies.items():
            q = rb.rotation
            bodies[name] = {"pos": [float(x) for x in rb.position], "rot_wxyz": [q.w, q.x, q.y, q.z]}
        frames.append(bodies)
    return {"ok": True, "frames": frames}


def decode(version, path):
    from natnet.data_frame import DataFrame
    from natnet.packet_buffer import PacketBuffer
    from natnet.version import Version

    data = bytes.fromhex("".join(open(path).read().split()))
    buf = PacketBuffer(data)
    msg_id = buf.read_uint16()
    size = buf.read_uint16()
    v = Version(*map(int, version.split(".")))
    f = DataFrame.read_from_buffer(buf, v)
    out = frame_json(f)
    out.update({"msg_id": msg_id, "size": size, "len": len(data), "consumed": buf.pointer})
    return out


def exact(v):
    """Floats as their shortest round-trip text (JSON number parsers may round)."""
    if isinstance(v, float):
        return repr(v)
    if isinstance(v, dict):
        return {k: exact(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [exact(x) for x in v]
    return v


def main():
    mode = sys.argv[1]
    if mode == "pynatnet":
        r = pynatnet(sys.argv[2], int(sys.argv[3]), int(sys.argv[4]))
    elif mode == "libmotioncapture":
        r = libmotioncapture(sys.argv[2], int(sys.argv[3]), int(sys.argv[4]))
    elif mode == "decode":
        r = decode(sys.argv[2], sys.argv[3])
    else:
        raise SystemExit("unknown mode " + mode)
    print(json.dumps(exact(r)))
    sys.stdout.flush()
    return 0 if r.get("ok", True) else 1


if __name__ == "__main__":
    sys.exit(main())
