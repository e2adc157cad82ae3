"""Robot data in and out: simulated episodes as ROS 2 bags (rosbag2, MCAP storage), and recorded
bags replayed through :class:`covg_jax.export.OnlineController` (docs/bags.md).

    write_episode_bag(path, cfg, scene, traj, obs)   # covg run --bag (sim.record: covg sweep --bag-episodes)
    data = read_bag(path)                           # BagError on a bad bag; a cut one reads up to the cut
    # deploy.replay.replay(data, controller)        # covg replay

The format is written by ``rosbags`` (rosbag2 folder: ``metadata.yaml`` + one ``.mcap``) and read
back with the ``mcap`` library's record stream (so a truncated file yields every message before the
cut) and ``rosbags``' CDR deserializer; none of the format is written here. Topics and types are
those of ``experiments/ros2_node_example.py`` (:data:`TOPICS`). Timestamps are simulated time (the
bag's log time, ns); the replay uses log times, i.e. receive times, as the ROS 2 node does.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import json
import math
import os
import shutil
from pathlib import Path

import numpy as np

#: role -> default topic name (``covg replay --topic ROLE=NAME`` changes one)
TOPICS = {
    "features": "/covg/features",
    "scan": "/scan",
    "joints": "/joint_states",
    "odom": "/odom",
    "cmd_vel": "/cmd_vel",
    "gimbal_cmd": "/gimbal/rate_cmd",
    "status": "/covg/status",
    "obstacles": "/covg/obstacles",
}
#: role -> ROS 2 message type
TYPES = {
    "features": "std_msgs/msg/Float64MultiArray",
    "scan": "sensor_msgs/msg/LaserScan",
    "joints": "sensor_msgs/msg/JointState",
    "odom": "nav_msgs/msg/Odometry",
    "cmd_vel": "geometry_msgs/msg/Twist",
    "gimbal_cmd": "std_msgs/msg/Float64MultiArray",
    "status": "diagnostic_msgs/msg/DiagnosticStatus",
    "obstacles": "visualization_msgs/msg/MarkerArray",
}
INPUTS = ("features", "scan", "joints", "odom")
MARKER_PERIOD_S = 1.0  # the scene's markers are re-sent this often (a viewer seeking mid-bag shows them)
MAX_GAP_S = 600.0  # a longer silence between two messages of an input topic is a damaged stamp, not a recording


class BagError(ValueError):
    """A bag that cannot be replayed; the message is one line naming the bag and what is wrong."""


@functools.lru_cache(maxsize=1)
def typestore():
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_HUMBLE)


def stamp_ns(t_s: float) -> int:
    """Seconds to integer nanoseconds (the bag's time unit)."""
    return int(round(float(t_s) * 1e9))


def parse_topics(pairs) -> dict:
    """``["scan=/front/scan", ...]`` -> the topic map with those roles renamed (unknown roles refused)."""
    out = dict(TOPICS)
    for p in pairs or ():
        role, sep, name = str(p).partition("=")
        if not sep or role not in TOPICS or not name.startswith("/"):
            raise BagError(f"--topic {p!r}: expected ROLE=/topic with ROLE one of {', '.join(TOPICS)}")
        out[role] = name
    return out


# ---------------------------------------------------------------- writing


def _msgs(ts):
    T = ts.types
    return {k: T[k] for k in (
        "builtin_interfaces/msg/Time", "builtin_interfaces/msg/Duration", "std_msgs/msg/Header", "std_msgs/msg/Float64MultiArray",
        "std_msgs/msg/MultiArrayLayout", "std_msgs/msg/MultiArrayDimension", "sensor_msgs/msg/LaserScan", "sensor_msgs/msg/JointState",
        "nav_msgs/msg/Odometry", "geometry_msgs/msg/PoseWithCovariance", "geometry_msgs/msg/TwistWithCovariance",
        "geometry_msgs/msg/Pose", "geometry_msgs/msg/Point", "geometry_msgs/msg/Quaternion", "geometry_msgs/msg/Twist",
        "geometry_msgs/msg/Vector3", "diagnostic_msgs/msg/DiagnosticStatus", "diagnostic_msgs/msg/KeyValue",
        "visualization_msgs/msg/Marker", "visualization_msgs/msg/MarkerArray", "std_msgs/msg/ColorRGBA",
        "sensor_msgs/msg/CompressedImage", "visualization_msgs/msg/MeshFile")}


class Messages:
    """Message constructors over the ROS 2 Humble typestore (plain rosbags dataclasses)."""

    def __init__(self):
        self.short = {k.split("/")[-1]: v for k, v in _msgs(typestore()).items()}

    def time(self, ns):
        return self.short["Time"](sec=int(ns // 1_000_000_000), nanosec=int(ns % 1_000_000_000))

    def header(self, ns, frame):
        return self.short["Header"](stamp=self.time(ns), frame_id=frame)

    def array(self, values):
        S = self.short
        v = np.asarray(values, np.float64)
        return S["Float64MultiArray"](layout=S["MultiArrayLayout"](dim=[S["MultiArrayDimension"](label="", size=len(v), stride=len(v))],
                                                                    data_offset=0), data=v)

    def vec(self, x=0.0, y=0.0, z=0.0):
        return self.short["Vector3"](x=float(x), y=float(y), z=float(z))

    def pose(self, x, y, yaw, z=0.0):
        S = self.short
        return S["Pose"](position=S["Point"](x=float(x), y=float(y), z=float(z)),
                         orientation=S["Quaternion"](x=0.0, y=0.0, z=math.sin(yaw / 2), w=math.cos(yaw / 2)))

    def twist(self, v, w):
        return self.short["Twist"](linear=self.vec(v), angular=self.vec(0.0, 0.0, w))

    def color(self, r, g, b, a=1.0):
        return self.short["ColorRGBA"](r=float(r), g=float(g), b=float(b), a=float(a))

    def marker(self, ns_time, ns, mid, mtype, pose, scale, color, points=()):
        S = self.short
        return S["Marker"](
            header=self.header(ns_time, "odom"), ns=ns, id=int(mid), type=int(mtype), action=0, pose=pose, scale=scale, color=color,
            lifetime=S["Duration"](sec=0, nanosec=0), frame_locked=False, points=list(points), colors=[], texture_resource="",
            texture=S["CompressedImage"](header=self.header(0, ""), format="", data=np.zeros(0, np.uint8)), uv_coordinates=[], text="",
            mesh_resource="", mesh_file=S["MeshFile"](filename="", data=np.zeros(0, np.uint8)), mesh_use_embedded_materials=False)

    def point(self, x, y, z=0.0):
        return self.short["Point"](x=float(x), y=float(y), z=float(z))


def scene_markers(b: Messages, scene, target_points, ns_time: int):
    """The ground truth as a MarkerArray: circles as cylinders, polygons as closed line strips,
    the target's four points as spheres (world frame ``odom``)."""
    circles = np.asarray(scene.circles)[np.asarray(scene.circle_mask, bool)]
    polys = np.asarray(scene.polygons)[np.asarray(scene.polygon_mask, bool)]
    M = b.short["Marker"]
    grey = b.color(0.45, 0.45, 0.5, 0.9)
    out = []
    for i, (cx, cy, r) in enumerate(circles):
        out.append(b.marker(ns_time, "obstacles", i, M.CYLINDER, b.pose(cx, cy, 0.0, 0.25), b.vec(2 * r, 2 * r, 0.5), grey))
    for i, P in enumerate(polys):
        pts = [b.point(x, y) for x, y in P] + [b.point(*P[0])]
        out.append(b.marker(ns_time, "obstacles", len(circles) + i, M.LINE_STRIP, b.pose(0, 0, 0), b.vec(0.04), grey, pts))
    T = np.asarray(target_points)
    pts = [b.point(*T[:, j]) for j in range(T.shape[1])]
    out.append(b.marker(ns_time, "target", 0, M.SPHERE_LIST, b.pose(0, 0, 0), b.vec(0.05, 0.05, 0.05), b.color(0.85, 0.1, 0.1), pts))
    return b.short["MarkerArray"](markers=out)


def status_message(b: Messages, level: int, reasons, values: dict):
    S = b.short
    return S["DiagnosticStatus"](level=int(level), name="covg", message=",".join(reasons) or "ok",
                                 hardware_id="covg-jax",
                                 values=[S["KeyValue"](key=str(k), value=str(v)) for k, v in values.items()])


def _flag_reasons(flags: int) -> list[str]:
    from covg_jax.control import controller as ctl

    names = [(ctl.FLAG_QP_FAILED, "qp_fallback"), (ctl.FLAG_FALLBACK, "fallback"), (ctl.FLAG_BAD_PIXELS, "pixels_nonfinite"),
             (ctl.FLAG_BAD_LIDAR, "lidar_nonfinite"), (ctl.FLAG_BAD_STATE, "state_nonfinite"), (ctl.FLAG_NO_FEATURES, "target_lost")]
    return [n for bit, n in names if flags & bit]


class BagWriter:
    """A rosbag2 (MCAP storage) being written; ``add(role, t_ns, msg)`` in any order of roles."""

    def __init__(self, path: str | Path, topics: dict | None = None, custom: dict | None = None):
        from rosbags.rosbag2 import StoragePlugin, Writer

        self.topics = topics or TOPICS
        self.path = Path(path)
        self.w = Writer(self.path, version=9, storage_plugin=StoragePlugin.MCAP)
        self.w.open()
        for k, v in (custom or {}).items():
            self.w.set_custom_data(f"covg.{k}", v if isinstance(v, str) else json.dumps(v))
        self.conn = {}
        self.ts = typestore()

    def add(self, role: str, t_ns: int, msg) -> None:
        if role not in self.conn:
            self.conn[role] = self.w.add_connection(self.topics[role], TYPES[role], typestore=self.ts)
        self.w.write(self.conn[role], int(t_ns), self.ts.serialize_cdr(msg, TYPES[role]))

    def close(self) -> None:
        self.w.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


@contextlib.contextmanager
def staged_path(path: str | Path):
    """A fresh path (rosbags writes only new folders) in a hidden folder beside ``path``; when the
    block ends without error it replaces ``path`` in one rename (``fsutil.swap_into_place``), the
    bag's ``.mcap`` keeping the name of ``path``. Nothing is left behind on an error."""
    from covg_jax.fsutil import swap_into_place

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    stage = path.parent / f".{path.name}.bag-partial-{os.getpid()}"
    shutil.rmtree(stage, ignore_errors=True)
    stage.mkdir()
    try:
        yield stage / path.name
        swap_into_place(stage / path.name, path)
    finally:
        shutil.rmtree(stage, ignore_errors=True)


def write_episode_bag(path: str | Path, cfg, scene, traj, obs, extra_custom: dict | None = None) -> dict:
    """One simulated episode (``sim.rollout``'s trajectory ``traj`` and the observations its
    controller received, ``sim.episode_observations``) as a rosbag2 at ``path``, written beside it
    and swapped into place in one rename (an existing bag there is replaced; an error leaves it).

    Per active step k at t = k dt: the four inputs (the features with NaN where not seen, the scan,
    the gimbal encoders, the odometry), the commands the controller sent at that step and its
    status (ok, or degraded with the reasons of ``StepInfo.flags``); the scene's markers at t = 0
    and every ``MARKER_PERIOD_S``. ``s*``, ``Z*``, ``dt`` and the config are in the bag's custom
    metadata (the replay takes ``s*`` from there). Returns ``{topic: message count}``."""
    import yaml

    from covg_jax.config import config_to_dict
    from covg_jax.model.lidar import beam_angles

    b = Messages()
    dt = float(cfg.sim.dt)
    n = int(np.sum(np.asarray(traj.active, bool))) or int(np.asarray(traj.u).shape[0])
    n = min(n, int(np.asarray(obs.s).shape[0]))
    S = np.asarray(obs.s, np.float64)
    vis = np.asarray(obs.visible, bool)
    ranges = np.asarray(obs.lidar.ranges, np.float32)
    X = np.asarray(obs.state, np.float64)
    U = np.asarray(traj.u, np.float64)
    flags = np.asarray(traj.info.flags)
    kappa = np.asarray(traj.info.kappa, np.float64)
    qps = np.asarray(traj.info.qp_status)
    targets = np.asarray(traj.target)
    ang = np.asarray(beam_angles(cfg.lidar, np.float64))
    inc = float(ang[1] - ang[0]) if len(ang) > 1 else 0.0
    custom = {"s_star": np.asarray(scene.s_star, float).tolist(), "Z_star": np.asarray(scene.Z_star, float).tolist(), "dt": dt,
              "controller": cfg.controller.name, "config": yaml.safe_dump(config_to_dict(cfg), sort_keys=False)}
    custom.update(extra_custom or {})
    counts: dict = {}
    with staged_path(path) as tmp, BagWriter(tmp, custom=custom) as w:
        def add(role, t, msg):
            w.add(role, t, msg)
            counts[TOPICS[role]] = counts.get(TOPICS[role], 0) + 1

        every = max(int(round(MARKER_PERIOD_S / dt)), 1)
        for k in range(n):
            t = stamp_ns(k * dt)
            if k % every == 0:
                add("obstacles", t, scene_markers(b, scene, targets[k], t))
            add("features", t, b.array(np.where(np.repeat(vis[k], 2), S[k], np.nan)))
            add("scan", t, b.short["LaserScan"](
                header=b.header(t, "base_link"), angle_min=float(ang[0]), angle_max=float(ang[-1]), angle_increment=inc,
                time_increment=0.0, scan_time=dt, range_min=0.0, range_max=float(cfg.lidar.max_range), ranges=ranges[k],
                intensities=np.zeros(0, np.float32)))
            add("joints", t, b.short["JointState"](header=b.header(t, "base_link"), name=["pan", "tilt"],
                                                   position=np.asarray(X[k, 3:5], np.float64), velocity=np.zeros(0), effort=np.zeros(0)))
            add("odom", t, b.short["Odometry"](
                header=b.header(t, "odom"), child_frame_id="base_link",
                pose=b.short["PoseWithCovariance"](pose=b.pose(X[k, 0], X[k, 1], X[k, 2]), covariance=np.zeros(36)),
                twist=b.short["TwistWithCovariance"](twist=b.twist(U[k - 1, 0] if k else 0.0, U[k - 1, 1] if k else 0.0),
                                                     covariance=np.zeros(36))))
            add("cmd_vel", t, b.twist(U[k, 0], U[k, 1]))
            add("gimbal_cmd", t, b.array(U[k, 2:4]))
            reasons = _flag_reasons(int(flags[k]))
            add("status", t, status_message(b, 1 if reasons else 0, reasons,
                                            {"flags": int(flags[k]), "kappa": f"{kappa[k]:.6g}", "qp_status": int(qps[k])}))
    return counts


# ---------------------------------------------------------------- reading


@dataclasses.dataclass
class Series:
    """One topic's messages: log times (ns, increasing) and the decoded values (list)."""

    topic: str
    msgtype: str
    t_ns: np.ndarray
    values: list


@dataclasses.dataclass
class BagData:
    path: Path
    series: dict  # role -> Series (roles present)
    custom: dict  # the bag's covg.* custom metadata (decoded JSON where it is JSON)
    truncated: str | None  # why the read stopped early (None: read to the end)
    topics_found: dict  # topic -> (type, count) of every channel seen


def _mcap_files(path: Path) -> tuple[list[Path], dict]:
    """The .mcap files of a rosbag2 folder (or the one given file) and the custom metadata."""
    if path.is_file():
        return [path], {}
    if not path.is_dir():
        raise BagError(f"bag {path}: no such file or folder")
    custom: dict = {}
    files: list[Path] = []
    meta = path / "metadata.yaml"
    if meta.exists():
        import yaml

        try:
            info = (yaml.safe_load(meta.read_text()) or {}).get("rosbag2_bagfile_information", {})
            if info.get("storage_identifier", "mcap") != "mcap":
                raise BagError(f"bag {path}: storage {info.get('storage_identifier')!r}; covg replay reads MCAP storage")
            files = [path / f for f in info.get("relative_file_paths", [])]
            for k, v in (info.get("custom_data") or {}).items():
                if str(k).startswith("covg."):
                    try:
                        custom[k[5:]] = json.loads(v)
                    except (TypeError, ValueError):
                        custom[k[5:]] = v
        except BagError:
            raise
        except Exception:  # noqa: BLE001 - a damaged metadata.yaml: fall back to the .mcap files beside it
            files, custom = [], {}
    if not files or not all(f.exists() for f in files):
        files = sorted(path.glob("*.mcap"))
    if not files:
        raise BagError(f"bag {path}: no .mcap file in the folder")
    return files, custom


def _decode_scan(m):
    return {"ranges": np.asarray(m.ranges, np.float64), "angle_min": float(m.angle_min), "angle_increment": float(m.angle_increment)}


def _decode_joints(m):
    j = dict(zip(list(m.name), np.asarray(m.position, np.float64).tolist()))
    return (j.get("pan", math.nan), j.get("tilt", math.nan))


def _decode_odom(m):
    p, q = m.pose.pose.position, m.pose.pose.orientation
    return (float(p.x), float(p.y), math.atan2(2.0 * (q.w * q.z + q.x * q.y), 1.0 - 2.0 * (q.y * q.y + q.z * q.z)))


DECODE = {
    "features": lambda m: np.asarray(m.data, np.float64),
    "scan": _decode_scan,
    "joints": _decode_joints,
    "odom": _decode_odom,
    "cmd_vel": lambda m: (float(m.linear.x), float(m.angular.z)),
    "gimbal_cmd": lambda m: np.asarray(m.data, np.float64),
    "status": lambda m: (int(m.level), str(m.message)),
    "obstacles": lambda m: len(m.markers),
}


def _records(f: Path, stop: list):
    """The MCAP records of ``f`` in file order (the ``mcap`` library's stream reader, chunks
    opened, CRCs checked). Where the stream breaks, the reason is appended to ``stop``; if the
    break is a cut inside an uncompressed chunk (the last chunk of an interrupted recording; rosbags
    writes 1 MiB chunks), the whole records before the cut in that chunk are yielded too."""
    import io
    import struct

    from mcap.stream_reader import StreamReader

    blob = f.read_bytes()
    try:
        yield from StreamReader(io.BytesIO(blob), skip_magic=False, emit_chunks=False, validate_crcs=True).records
        return
    except Exception as e:  # noqa: BLE001 - every way a cut or damaged file fails
        what = str(e).splitlines()[0][:120] if str(e) else ""
        stop.append(f"{type(e).__name__}{': ' + what if what else ''}")
    # locate the first incomplete top-level record (opcode u8, length u64): a cut file ends inside it
    off = 8
    while off + 9 <= len(blob):
        op, ln = struct.unpack_from("<BQ", blob, off)
        if off + 9 + ln <= len(blob):
            off += 9 + ln
            continue
        if op != 0x06 or off + 9 + 32 > len(blob):  # not a chunk, or cut inside its header
            return
        p = off + 9 + 28  # chunk: start u64, end u64, uncompressed size u64, crc u32, compression string
        (clen,) = struct.unpack_from("<I", blob, p)
        if clen != 0 or p + 4 + 8 > len(blob):  # a compressed chunk cannot be opened part-way
            return
        part = blob[p + 4 + 8:]
        try:
            yield from StreamReader(io.BytesIO(part), skip_magic=True, validate_crcs=False).records
        except Exception:  # noqa: BLE001 - the cut itself
            pass
        return


def read_bag(path: str | Path, topics: dict | None = None, required=INPUTS) -> BagData:
    """Decode a rosbag2 (MCAP storage) or a bare ``.mcap`` file: the messages of the roles in
    ``topics`` (default :data:`TOPICS`), in the file's order, checked: every ``required`` role has
    messages of its type and strictly increasing log times. A file cut short (or damaged past some
    point) is read up to the last whole message before it (``truncated`` says where); anything
    else wrong is a :class:`BagError` with a one-line message."""
    from mcap.records import Channel, Message, Schema

    path = Path(path)
    topics = topics or TOPICS
    files, custom = _mcap_files(path)
    by_topic = {v: k for k, v in topics.items()}
    ts = typestore()
    schemas: dict = {}
    channels: dict = {}
    raw: dict = {r: ([], []) for r in topics}
    found: dict = {}
    truncated = None
    for f in files:
        count = 0
        stop = []
        for rec in _records(f, stop):
            if isinstance(rec, Schema):
                schemas[rec.id] = rec.name
            elif isinstance(rec, Channel):
                channels[rec.id] = (rec.topic, schemas.get(rec.schema_id, ""))
                found.setdefault(rec.topic, [schemas.get(rec.schema_id, ""), 0])
            elif isinstance(rec, Message):
                topic, mtype = channels.get(rec.channel_id, (None, None))
                if topic is None:
                    stop.append(f"a message on an undeclared channel {rec.channel_id}")
                    break
                if not 0 <= rec.log_time < 2**63:  # a damaged stamp: ROS time is int64 nanoseconds
                    stop.append(f"a message stamped {rec.log_time} ns, beyond int64")
                    break
                found[topic][1] += 1
                count += 1
                role = by_topic.get(topic)
                if role is not None and mtype == TYPES[role]:
                    raw[role][0].append(int(rec.log_time))
                    raw[role][1].append(bytes(rec.data))
        if stop:
            if count == 0 and not channels:
                raise BagError(f"bag {path}: {f.name} is not a readable MCAP file ({stop[0]})")
            truncated = f"{f.name}: read stopped after {count} messages ({stop[0]})"
            break
    series = {}
    for role, (t, data) in raw.items():
        topic = topics[role]
        if role in required:
            if topic not in found:
                have = ", ".join(f"{k} ({v[0]})" for k, v in sorted(found.items())) or "none"
                raise BagError(f"bag {path}: no topic {topic} for the {role} input (topics in the bag: {have}; "
                               f"--topic {role}=NAME picks another)")
            if found[topic][0] != TYPES[role]:
                raise BagError(f"bag {path}: topic {topic} has type {found[topic][0] or '(no schema)'}, expected {TYPES[role]}")
            if not t:
                raise BagError(f"bag {path}: no messages on {topic} before the end of the readable data")
        if not t:
            continue
        tt = np.asarray(t, np.int64)
        d = np.diff(tt)
        if np.any(d <= 0):
            i = int(np.argmax(d <= 0)) + 1
            kind = "duplicate" if d[i - 1] == 0 else "unsorted"
            raise BagError(f"bag {path}: {topic}: {kind} stamps at message {i} ({tt[i] * 1e-9:.9f} s after {tt[i - 1] * 1e-9:.9f} s)")
        if role in INPUTS and np.any(d > MAX_GAP_S * 1e9):  # replay ticks through the inputs' span: refuse one of years
            i = int(np.argmax(d > MAX_GAP_S * 1e9)) + 1
            raise BagError(f"bag {path}: {topic}: a gap of {d[i - 1] * 1e-9:.3g} s before message {i} "
                           f"(more than {MAX_GAP_S:g} s: a damaged stamp)")
        vals = []
        for i, blob in enumerate(data):
            try:
                vals.append(DECODE[role](ts.deserialize_cdr(blob, TYPES[role])))
            except Exception as e:  # noqa: BLE001 - a damaged payload: stop there, as for a cut file
                truncated = truncated or f"{topic}: message {i} does not decode ({type(e).__name__})"
                tt = tt[:i]
                break
        if role in required and not vals:
            raise BagError(f"bag {path}: no decodable message on {topic}")
        series[role] = Series(topic, TYPES[role], tt[: len(vals)], vals)
    return BagData(path, series, custom, truncated, {k: tuple(v) for k, v in found.items()})


def bag_info(path: str | Path) -> dict:
    """Topics, types, message counts and time span of a bag (read with rosbags' own reader)."""
    from rosbags.rosbag2 import Reader

    p = Path(path)
    if not (p / "metadata.yaml").exists():
        raise BagError(f"bag {p}: no metadata.yaml (not a rosbag2 folder)")
    try:
        with Reader(p) as r:
            return {"path": str(p), "duration_s": r.duration * 1e-9, "messages": r.message_count,
                    "topics": {c.topic: {"type": c.msgtype, "messages": c.msgcount} for c in r.connections}}
    except Exception as e:  # noqa: BLE001
        raise BagError(f"bag {p}: {type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''}") from None
