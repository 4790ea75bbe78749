"""``feelwm import ros``: driving logs recorded by others (ROS 1 bags, ROS 2 bags: MCAP or SQLite) into the
episode MCAPs ``feelwm build-dataset`` reads. The ``rosbags`` package reads every format.

Channel mapping (README, "Real logs"), standard message types only:

================================  ==========================================================================
episode channel                   log source
================================  ==========================================================================
acc_x..z, gyro_x..z               ``imu`` sensor_msgs/Imu linear_acceleration, angular_velocity (body frame)
roll, pitch, yaw                  the Imu orientation (ZYX), or the Odometry's when the Imu has none
                                  (orientation_covariance[0] = -1, REP 145, or an all-zero quaternion)
vel_x..z                          ``odom`` nav_msgs/Odometry twist.linear (child frame = body, REP 105)
positions (x, y, z)               the Odometry pose
wheel_vel_*, wheel_trq_*          ``joints`` sensor_msgs/JointState velocity / effort of ``wheel_joints``
                                  (FL, FR, RL, RR); missing without a joints topic (effort: when empty)
ground_speed                      recomputed from orientation and body velocity, as the simulator defines it
camera frames                     ``image`` sensor_msgs/Image (rgb8, bgr8, rgba8, bgra8, mono8) or
                                  CompressedImage; centre-cropped to a square and resized to ``image_size``
actions, commands                 the Odometry pose change between consecutive frames; (vel_x, gyro_z)
depth                             missing (zeros, declared)
================================  ==========================================================================

Channels a log does not have are written as zeros and declared in the episode metadata
(``missing_channels``); ``build-dataset`` drops them from the dataset and records which channels are real.
Streams go onto the 100 Hz / 10 Hz grids from their own stamps (``data.resample``); a gap longer than
``max_gap_s`` in any required stream splits the log into episodes. Header stamps are used (the log time where
a header stamp is zero). A bad log raises ``ImportLogError`` naming the file, the topic and the time.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from feelwm_jax.data import resample as rs
from feelwm_jax.data.mcap_io import EpisodeRecord, write_episode
from feelwm_jax.geometry import ground_speed, pose_change, quat_from_rpy, rpy_from_quat
from feelwm_jax.schema import PROPRIO_CHANNELS, WHEEL_JOINTS

IMAGE_TYPES = ("sensor_msgs/msg/Image", "sensor_msgs/msg/CompressedImage")
TYPES = {"imu": ("sensor_msgs/msg/Imu",), "odom": ("nav_msgs/msg/Odometry",), "image": IMAGE_TYPES,
         "joints": ("sensor_msgs/msg/JointState",)}
WHEEL_CHANNELS = tuple(f"wheel_vel_{w}" for w in ("fl", "fr", "rl", "rr"))
TORQUE_CHANNELS = tuple(f"wheel_trq_{w}" for w in ("fl", "fr", "rl", "rr"))


class ImportLogError(ValueError):
    """A log that cannot be imported; the message names the file, the topic and the time where known."""


@dataclass(frozen=True)
class TopicMap:
    imu: str
    odom: str
    image: str
    joints: str | None = None
    wheel_joints: tuple[str, ...] = WHEEL_JOINTS  # joint names in FL, FR, RL, RR order

    def __post_init__(self) -> None:
        if len(self.wheel_joints) != 4:
            raise ValueError(f"wheel_joints needs 4 names (FL, FR, RL, RR), got {list(self.wheel_joints)}")

    @classmethod
    def from_file(cls, path) -> TopicMap:
        """A JSON or YAML mapping with the field names as keys (``imu``, ``odom``, ``image``, ``joints``,
        ``wheel_joints``)."""
        text = Path(path).read_text()
        if Path(path).suffix.lower() in (".yaml", ".yml"):
            from ruamel.yaml import YAML

            data = YAML(typ="safe").load(text)
        else:
            data = json.loads(text)
        unknown = set(data) - set(cls.__dataclass_fields__)
        if unknown:
            raise ValueError(f"{path}: unknown mapping keys {sorted(unknown)}; known: "
                             f"{sorted(cls.__dataclass_fields__)}")
        if "wheel_joints" in data:
            data["wheel_joints"] = tuple(data["wheel_joints"])
        return cls(**data)


@dataclass(frozen=True)
class ImportConfig:
    sample_hz: float = 100.0  # the proprio grid (the simulator's rate)
    frame_hz: float = 10.0  # the camera / control grid
    max_gap_s: float = 0.25  # a longer gap in any required stream splits the log
    min_episode_s: float = 5.0  # shorter pieces are dropped (listed in the summary)
    image_size: int = 64  # frames are stored square, this many pixels a side
    robot: str = "husky"


@dataclass
class Streams:
    """One log's messages as arrays, times in s (absolute, as stamped)."""

    imu_t: np.ndarray
    imu: np.ndarray  # [S, 6] acc xyz, gyro xyz
    imu_rpy: np.ndarray | None  # [S, 3] or None when the Imu carries no orientation
    odom_t: np.ndarray
    odom: np.ndarray  # [S, 9] position xyz, rpy, body velocity xyz
    image_t: np.ndarray
    images: np.ndarray  # [F, s, s, 3] uint8 RGB
    joints_t: np.ndarray | None = None
    joints: np.ndarray | None = None  # [S, 8] wheel velocity x4, effort x4 (NaN effort: not logged)
    topics: dict = field(default_factory=dict)
    origin_s: float = 0.0  # every time above is relative to this stamp (whole seconds: float64 keeps 1 ns)


def _stamp(msg, log_ns: int) -> float:
    st = getattr(getattr(msg, "header", None), "stamp", None)
    if st is not None and (st.sec or st.nanosec):
        return st.sec + st.nanosec * 1e-9
    return log_ns * 1e-9


def decode_image(msg, msgtype: str, size: int, reduce: int = 1) -> tuple[np.ndarray, int]:
    """RGB uint8 [size, size, 3] of an Image or CompressedImage message, centre-cropped square and resized, and
    the short side of the full-size image. ``reduce`` (1, 2, 4, 8): decode at that fraction of the size (JPEG)
    when that still gives ``size`` pixels."""
    import cv2

    if msgtype.endswith("CompressedImage"):
        buf = np.frombuffer(bytes(msg.data), np.uint8)
        img = None
        if reduce > 1:  # JPEG decoding at 1/2, 1/4 or 1/8 scale: most of the decode cost, none of the output
            img = cv2.imdecode(buf, {2: cv2.IMREAD_REDUCED_COLOR_2, 4: cv2.IMREAD_REDUCED_COLOR_4,
                                     8: cv2.IMREAD_REDUCED_COLOR_8}[reduce])
        if img is None or min(img.shape[:2]) < size:
            img, reduce = cv2.imdecode(buf, cv2.IMREAD_COLOR), 1
        if img is None:
            raise ValueError(f"cannot decode a {msg.format!r} compressed image")
        bgr = True
    else:
        enc = msg.encoding.lower()
        chans = {"rgb8": 3, "bgr8": 3, "rgba8": 4, "bgra8": 4, "mono8": 1}.get(enc)
        if chans is None:
            raise ValueError(f"image encoding {msg.encoding!r} is not one of rgb8, bgr8, rgba8, bgra8, mono8")
        raw = np.frombuffer(bytes(msg.data), np.uint8).reshape(msg.height, msg.step)[:, :msg.width * chans]
        img = raw.reshape(msg.height, msg.width, chans)
        img = {"rgb8": img, "rgba8": img[..., :3], "bgr8": img, "bgra8": img[..., :3],
               "mono8": np.repeat(img, 3, axis=-1)}[enc]
        bgr = enc.startswith("bgr")
    h, w = img.shape[:2]
    s = min(h, w)
    img = cv2.resize(img[(h - s) // 2:(h - s) // 2 + s, (w - s) // 2:(w - s) // 2 + s], (size, size),
                     interpolation=cv2.INTER_AREA)
    out = np.ascontiguousarray(img[..., ::-1]) if bgr else img
    return out, s * (reduce if msgtype.endswith("CompressedImage") else 1)


def read_streams(path, topics: TopicMap, cfg: ImportConfig = ImportConfig()) -> Streams:
    """Every mapped topic of the log at ``path`` as arrays (see ``Streams``)."""
    from rosbags.highlevel import AnyReader

    path = Path(path)
    wanted = {k: v for k, v in asdict(topics).items() if k in TYPES and v}
    rows: dict[str, list] = {k: [] for k in wanted}
    reduce = 1  # JPEG decode scale, set from the first frame's size
    try:
        with AnyReader([path]) as reader:
            by_topic = {c.topic: c for c in reader.connections}
            for kind, topic in wanted.items():
                if topic not in by_topic:
                    raise ImportLogError(f"{path}: topic {topic} ({kind}) is not in the log; it has "
                                         f"{', '.join(sorted(by_topic)) or 'no topics'}")
                if by_topic[topic].msgtype not in TYPES[kind]:
                    raise ImportLogError(f"{path}: topic {topic} has message type {by_topic[topic].msgtype}; "
                                         f"the {kind} stream must be {' or '.join(TYPES[kind])}")
            kind_of = {topic: kind for kind, topic in wanted.items()}
            conns = [by_topic[t] for t in kind_of]
            for conn, log_ns, raw in reader.messages(connections=conns):
                kind = kind_of[conn.topic]
                msg = reader.deserialize(raw, conn.msgtype)
                t = _stamp(msg, log_ns)
                try:
                    if kind == "image":
                        img, side = decode_image(msg, conn.msgtype, cfg.image_size, reduce)
                        reduce = max((f for f in (2, 4, 8) if side // f >= cfg.image_size), default=1)
                        rows[kind].append((t, img))
                        continue
                    rows[kind].append((t, _row(kind, msg, topics)))
                except ValueError as e:
                    raise ImportLogError(f"{path}: topic {conn.topic}, t={t:.3f} s: {e}") from e
    except ImportLogError:
        raise
    except Exception as e:  # a corrupt chunk, a truncated file, an unknown format
        raise ImportLogError(f"{path}: cannot read the log: {type(e).__name__}: {e}") from e
    for kind, topic in wanted.items():
        if len(rows[kind]) < 2:
            raise ImportLogError(f"{path}: topic {topic} ({kind}) has {len(rows[kind])} messages")
    arrays = {}
    for kind, topic in wanted.items():
        times = np.array([t for t, _ in rows[kind]], np.float64)
        try:
            rs.check_stamps(times, f"{path}: topic {topic}")
        except ValueError as e:
            raise ImportLogError(str(e)) from e
        arrays[kind] = (times, [r for _, r in rows[kind]])
        if kind != "image":
            vals = np.asarray(arrays[kind][1], np.float64)
            finite = np.isfinite(vals) if kind != "joints" else np.isfinite(vals[:, :4])
            if kind == "imu":
                finite = finite[:, :6]  # orientation NaN = "none logged", checked below
            bad = ~np.all(finite, axis=1)
            if bad.any():
                i = int(np.argmax(bad))
                raise ImportLogError(f"{path}: topic {topic}, t={times[i]:.3f} s: non-finite value (NaN or inf)")
    origin = float(np.floor(min(times[0] for times, _ in arrays.values())))
    rel = {k: times - origin for k, (times, _) in arrays.items()}  # epoch stamps lose 0.2 us in float64
    imu = np.asarray(arrays["imu"][1], np.float64)
    # No orientation: covariance[0] = -1 (REP 145, NaN here) or, as many drivers leave it, an all-zero quaternion.
    has_orientation = bool(np.all(np.isfinite(imu[:, 6:10])) and np.all(np.linalg.norm(imu[:, 6:10], axis=1) > 0.5))
    odom = np.asarray(arrays["odom"][1], np.float64)
    odom = np.concatenate([odom[:, :3], rpy_from_quat(odom[:, 3:7]), odom[:, 7:]], 1)  # (w, x, y, z) -> rpy
    joints = arrays.get("joints")
    return Streams(rel["imu"], imu[:, :6], rpy_from_quat(imu[:, 6:10]) if has_orientation else None,
                   rel["odom"], odom,
                   rel["image"], np.stack(arrays["image"][1]),
                   None if joints is None else rel["joints"], None if joints is None else np.asarray(joints[1]),
                   wanted, origin)


def _row(kind: str, msg, topics: TopicMap) -> list:
    if kind == "imu":
        o = msg.orientation
        quat = [o.w, o.x, o.y, o.z] if msg.orientation_covariance[0] != -1 else [np.nan] * 4
        a, g = msg.linear_acceleration, msg.angular_velocity
        return [a.x, a.y, a.z, g.x, g.y, g.z, *quat]
    if kind == "odom":
        p, v, o = msg.pose.pose.position, msg.twist.twist.linear, msg.pose.pose.orientation
        return [p.x, p.y, p.z, o.w, o.x, o.y, o.z, v.x, v.y, v.z]
    if kind == "joints":
        names = list(msg.name)
        missing = [j for j in topics.wheel_joints if j not in names]
        if missing:
            raise ValueError(f"wheel joints {missing} are not in the JointState (it names {names})")
        idx = [names.index(j) for j in topics.wheel_joints]
        vel = np.asarray(msg.velocity, np.float64)
        eff = np.asarray(msg.effort, np.float64)
        if len(vel) != len(names):
            raise ValueError(f"JointState has {len(vel)} velocities for {len(names)} joints")
        return [*vel[idx], *(eff[idx] if len(eff) == len(names) else np.full(4, np.nan))]
    raise ValueError(f"no row for a {kind} stream")


def episodes_from_streams(st: Streams, cfg: ImportConfig, source: str) -> tuple[list[EpisodeRecord], list[dict]]:
    """Split at gaps, resample each piece onto the grids, and build its EpisodeRecord. Returns the records and
    the dropped pieces (start, end, reason)."""
    required = {"imu": st.imu_t, "odom": st.odom_t, "image": st.image_t}
    if st.joints_t is not None:
        required["joints"] = st.joints_t
    pieces = rs.covered_segments(required, cfg.max_gap_s)
    dropped = [{"start_s": a, "end_s": b, "reason": f"shorter than {cfg.min_episode_s:g} s"}
               for a, b in pieces if b - a < cfg.min_episode_s]
    missing = []
    if st.joints is None:
        missing += [*WHEEL_CHANNELS, *TORQUE_CHANNELS]
    elif not np.all(np.isfinite(st.joints[:, 4:])):
        missing += list(TORQUE_CHANNELS)
    records = []
    kept = [p for p in pieces if p[1] - p[0] >= cfg.min_episode_s]
    for k, (a, b) in enumerate(kept):
        sgrid = rs.grid_times(a, b, cfg.sample_hz)
        fgrid = rs.grid_times(a, b, cfg.frame_hz)
        imu = rs.resample(st.imu_t, st.imu, sgrid)
        odom = rs.resample(st.odom_t, st.odom, sgrid, angles=(3, 4, 5))
        rpy = rs.resample(st.imu_t, st.imu_rpy, sgrid, angles=(0, 1, 2)) if st.imu_rpy is not None else odom[:, 3:6]
        samples = np.zeros((len(sgrid), len(PROPRIO_CHANNELS)), np.float64)
        samples[:, 0:6], samples[:, 6:9], samples[:, 9:12] = imu, odom[:, 6:9], rpy
        if st.joints is not None:
            j = rs.resample(st.joints_t, np.nan_to_num(st.joints), sgrid)
            samples[:, 12:16] = j[:, :4]
            if "wheel_trq_fl" not in missing:
                samples[:, 16:20] = j[:, 4:]
        samples[:, PROPRIO_CHANNELS.index("ground_speed")] = ground_speed(quat_from_rpy(rpy), odom[:, 6:9])
        pick = rs.nearest(st.image_t, fgrid, cfg.max_gap_s / 2)
        if (pick < 0).any():  # cannot happen inside a covered piece; kept as a guard
            raise ImportLogError(f"{source}: no image within {cfg.max_gap_s / 2:g} s of t={fgrid[pick < 0][0]:.3f} s")
        fpose = rs.resample(st.odom_t, st.odom[:, [0, 1, 5]], fgrid, angles=(2,))
        dt = 1.0 / cfg.frame_hz
        changes = pose_change(fpose[:-1], fpose[1:])
        fvel = rs.resample(st.odom_t, st.odom[:, 6:7], fgrid)[:-1, 0]
        fgyro = rs.resample(st.imu_t, st.imu[:, 5:6], fgrid)[:-1, 0]
        t0 = sgrid[0]
        # Positions relative to the piece's first one: map coordinates (UTM: ~1e6 m) in float32 would keep only
        # ~6 cm, the distance driven in one frame. The offset is kept in the metadata.
        offset = odom[0, 0:3].copy()
        meta = {"robot": cfg.robot, "world": "imported", "route": Path(source).stem, "seed": str(k),
                "source": str(source), "piece": str(k), "log_start_s": f"{st.origin_s + sgrid[0]:.6f}",
                "missing_channels": ",".join(missing), "missing_streams": "depth",
                "channel_mapping": json.dumps(st.topics), "importer": "ros",
                "max_frame_offset_s": f"{float(np.abs(st.image_t[pick] - fgrid).max()):.4f}",
                "position_offset_m": ",".join(f"{v:.6f}" for v in offset)}
        records.append(EpisodeRecord(
            meta=meta, sample_times=sgrid - t0, samples=samples.astype(np.float32),
            positions=(odom[:, 0:3] - offset).astype(np.float32), frame_times=fgrid - t0, rgb=st.images[pick],
            depth=np.zeros(st.images[pick].shape[:3], np.float32), action_times=fgrid[:-1] - t0,
            actions=np.concatenate([changes, np.full((len(changes), 1), dt)], 1).astype(np.float32),
            commands=np.stack([fvel, fgyro], 1).astype(np.float32), failures=[],
            end_reason="log_end" if k == len(kept) - 1 else "gap"))
    return records, dropped


def import_logs(paths, out, topics: TopicMap, cfg: ImportConfig = ImportConfig(), log=print) -> dict:
    """Import every log in ``paths`` into ``out`` (one ``<log>_<piece>.mcap`` episode per piece). A log that
    fails is listed with its error and the rest go on. Writes and returns ``out/import_summary.json``."""

    def convert(path):
        st = read_streams(path, topics, cfg)
        return st, *episodes_from_streams(st, cfg, str(path))

    return run_imports(paths, out, convert, {"format": "ros", "config": asdict(cfg), "topics": asdict(topics)}, log)


def run_imports(sources, out, convert, header: dict, log=print) -> dict:
    """The batch loop of every importer: ``convert(source) -> (Streams, records, dropped pieces)``; each record is
    written to ``out/<source stem>_<piece>.mcap``. A source that fails is listed with its error and the rest go
    on. Writes and returns ``out/import_summary.json`` (``header`` plus per source: episodes, dropped pieces,
    missing channels, wall time and speed; and the failures)."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    summary = {**header, "logs": [], "failed": []}
    t_all = time.perf_counter()
    for i, src in enumerate(sources):
        t0 = time.perf_counter()
        try:
            st, records, dropped = convert(src)
            written = []
            for k, rec in enumerate(records):
                name = f"{Path(src).stem}_{k:03d}.mcap"
                write_episode(out / name, rec)
                written.append({"file": name, "seconds": float(rec.sample_times[-1]), "frames": len(rec.frame_times),
                                "events": len(rec.failures)})
            seconds = float(st.imu_t[-1] - st.imu_t[0])
            wall = time.perf_counter() - t0
            missing = records[0].meta["missing_channels"] if records else ""
            summary["logs"].append({"log": str(src), "log_seconds": seconds, "episodes": written, "dropped": dropped,
                                    "missing_channels": [c for c in missing.split(",") if c],
                                    "wall_s": round(wall, 3), "x_real_time": round(seconds / max(wall, 1e-9), 1)})
            log(f"[import] {i + 1}/{len(sources)} {src}: {len(written)} episodes, {seconds:.1f} s of log in "
                f"{wall:.1f} s ({seconds / max(wall, 1e-9):.0f}x real time)")
        except (ImportLogError, ValueError) as e:
            summary["failed"].append({"log": str(src), "error": str(e)})
            log(f"[import] {i + 1}/{len(sources)} FAILED: {e}")
    summary["wall_s"] = round(time.perf_counter() - t_all, 2)
    (out / "import_summary.json").write_text(json.dumps(summary, indent=2))
    return summary
