"""Draws the 3D scene of an incline recording to a PNG with matplotlib.

Not a Foxglove screenshot: an independent rendering of the same scene messages
(`/scene/*`, `/tf`: foxglove.SceneUpdate and foxglove.FrameTransform, decoded with
foxglove-schemas-protobuf) that Foxglove's 3D panel draws.

usage: render_scene.py SCENE.mcap OUT.png [T_SECONDS ...]
  (one view per time; default: three times spread over the run)
"""
import sys

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from mcap.reader import make_reader  # noqa: E402
from mpl_toolkits.mplot3d.art3d import Line3DCollection, Poly3DCollection  # noqa: E402

from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform  # noqa: E402
from foxglove_schemas_protobuf.Log_pb2 import Log  # noqa: E402
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate  # noqa: E402

CLASSES = {"foxglove.SceneUpdate": SceneUpdate, "foxglove.FrameTransform": FrameTransform,
           "foxglove.Log": Log}


def quat_matrix(q):
    x, y, z, w = q.x, q.y, q.z, q.w
    n = (x * x + y * y + z * z + w * w) ** 0.5 or 1.0
    x, y, z, w = x / n, y / n, z / n, w / n
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def pose_rt(p):
    return quat_matrix(p.orientation), np.array([p.position.x, p.position.y, p.position.z])


def rgba(c):
    return (c.r, c.g, c.b, c.a)


def load(path):
    msgs = []
    with open(path, "rb") as f:
        for schema, channel, message in make_reader(f).iter_messages():
            cls = CLASSES.get(schema.name if schema else "")
            if cls is None:
                continue
            m = cls()
            m.ParseFromString(message.data)
            msgs.append((message.log_time, channel.topic, m))
    msgs.sort(key=lambda x: x[0])
    return msgs


def state_at(msgs, t_ns):
    """Latest entity per (topic, id), the latest /tf, the path so far, the phase."""
    entities, tf, path, phase = {}, None, [], "?"
    for t, topic, m in msgs:
        if t > t_ns:
            break
        if topic == "/tf":
            tf = m
            path.append([m.translation.x, m.translation.y, m.translation.z])
        elif topic == "/phase/log":
            phase = m.message
        elif isinstance(m, SceneUpdate):
            for e in m.entities:
                entities[(topic, e.id)] = e
    return entities, tf, np.array(path), phase


def draw_entity(ax, e, world_from_frame, max_alpha=1.0):
    R0, p0 = world_from_frame

    def rgba(c):
        return (c.r, c.g, c.b, min(c.a, max_alpha))

    def w(v):
        return R0 @ np.asarray(v) + p0

    for c in e.cubes:
        R, p = pose_rt(c.pose)
        s = np.array([c.size.x, c.size.y, c.size.z]) / 2
        corners = [w(p + R @ (s * np.array([sx, sy, sz])))
                   for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]
        faces = [[0, 1, 3, 2], [4, 5, 7, 6], [0, 1, 5, 4], [2, 3, 7, 6], [0, 2, 6, 4], [1, 3, 7, 5]]
        ax.add_collection3d(Poly3DCollection([[corners[i] for i in f] for f in faces],
                                             facecolor=rgba(c.color), edgecolor=(0, 0, 0, 0.15)))
    for c in e.cylinders:
        R, p = pose_rt(c.pose)
        a = np.linspace(0, 2 * np.pi, 40)
        ring = [w(p + R @ np.array([c.size.x / 2 * np.cos(t), c.size.y / 2 * np.sin(t), 0])) for t in a]
        ax.add_collection3d(Poly3DCollection([ring], facecolor=rgba(c.color), edgecolor="none"))
    for s in e.spheres:
        _, p = pose_rt(s.pose)
        q = w(p)
        ax.scatter([q[0]], [q[1]], [q[2]], s=60 * max(s.size.x / 0.05, 0.5), color=rgba(s.color),
                   depthshade=False)
    for ln in e.lines:
        R, p = pose_rt(ln.pose)
        pts = [w(p + R @ np.array([q.x, q.y, q.z])) for q in ln.points]
        if ln.type == 2:  # LINE_LIST
            segs = [[pts[i], pts[i + 1]] for i in range(0, len(pts) - 1, 2)]
        else:
            segs = [[pts[i], pts[i + 1]] for i in range(len(pts) - 1)]
        width = ln.thickness if ln.scale_invariant else max(ln.thickness * 150, 1.0)
        ax.add_collection3d(Line3DCollection(segs, colors=[rgba(ln.color)], linewidths=width))
    for tx in e.texts:
        _, p = pose_rt(tx.pose)
        q = w(p)
        ax.text(q[0], q[1], q[2], tx.text, fontsize=8, color="black", zorder=10)


def draw(ax, msgs, t_ns):
    entities, tf, path, phase = state_at(msgs, t_ns)
    world = (np.eye(3), np.zeros(3))
    body = world
    if tf is not None:
        body = (quat_matrix(tf.rotation), np.array([tf.translation.x, tf.translation.y, tf.translation.z]))
    # Painter's order (matplotlib does not depth-sort across artists): the slope
    # first and see-through, the vehicle last.
    order = ["/scene/slope", "/scene/landing", "/scene/reference", "/scene/tether", "/scene/vehicle"]
    for (topic, _), e in sorted(entities.items(), key=lambda kv: order.index(kv[0][0])
                                if kv[0][0] in order else len(order)):
        draw_entity(ax, e, body if e.frame_id == "body" else world,
                    max_alpha=0.45 if topic == "/scene/slope" else 1.0)
    if len(path) > 1:
        ax.plot(path[:, 0], path[:, 1], path[:, 2], color=(0.3, 0.3, 0.3, 0.5), lw=0.8)
    ax.set_title(f"t = {t_ns / 1e9:.1f} s, {phase}", fontsize=10)
    ax.set_xlim(-1.3, 1.0)
    ax.set_ylim(-1.15, 1.15)
    ax.set_zlim(-0.6, 1.4)
    ax.set_box_aspect((2.3, 2.3, 2.0))
    ax.set_xlabel("x_W (m)")
    ax.set_ylabel("y_W (m)")
    ax.set_zlabel("z_W (m)")
    ax.view_init(elev=22, azim=-72)


def main():
    path, out = sys.argv[1], sys.argv[2]
    msgs = load(path)
    t_end = msgs[-1][0]
    times = [float(x) * 1e9 for x in sys.argv[3:]] or [0.3 * t_end, 0.6 * t_end, 0.9 * t_end]
    fig = plt.figure(figsize=(6 * len(times), 6.4), dpi=110)
    for i, t in enumerate(times):
        ax = fig.add_subplot(1, len(times), i + 1, projection="3d", computed_zorder=False)
        draw(ax, msgs, int(t))
    fig.suptitle("incline 3D scene (slope, anchor, landing point, vehicle on /tf, tether coloured by "
                 "tension, reference trail)\nRendered with matplotlib from the recorded /scene/* and /tf "
                 "Foxglove messages: NOT a Foxglove screenshot", fontsize=10)
    fig.tight_layout()
    fig.savefig(out)


if __name__ == "__main__":
    main()
