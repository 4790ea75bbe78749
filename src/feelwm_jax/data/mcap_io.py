"""One simulated episode = one MCAP file of ROS 2 messages (CDR, ``ros2msg`` schemas embedded as text).

Foxglove and ROS 2 tooling (``ros2 bag``, ``mcap`` CLI) open the files without a ROS install. Log time and
header stamp are both the episode time in ns (0 = the episode's reset), monotonic on every topic.

Topics (``TOPICS``):

- ``/imu`` sensor_msgs/msg/Imu, 100 Hz: orientation (from roll, pitch, yaw, ZYX), angular_velocity = gyro,
  linear_acceleration = IMU specific force (body frame, gravity included). Covariances 0 (unknown).
- ``/joint_states`` sensor_msgs/msg/JointState, 100 Hz: the four wheels ``WHEEL_JOINTS``; position = the
  wheel velocity integrated from 0 at the episode start (rad), velocity (rad/s), effort (Nm). The legged
  robot (metadata ``robot`` = ``anymal``): its 12 joints ``ANYMAL_JOINTS``, position, velocity and effort
  as measured.
- legged only: ``/foot_contacts`` std_msgs/msg/Float32MultiArray, 100 Hz: 1 / 0 per foot (LF, RF, LH, RH),
  and ``/foot_velocities`` (the same type): the world-frame velocity of each foot's contact point, 12
  values (LF x y z, RF ..., RH ...).
- ``/odom`` nav_msgs/msg/Odometry, 100 Hz, frame ``odom``, child ``base_link``: pose = base position and
  orientation; twist.linear = body-frame velocity (at the IMU), twist.angular = gyro.
- ``/camera/image/compressed`` sensor_msgs/msg/CompressedImage, camera rate (10 Hz): ``RGB_FORMAT`` (PNG).
- ``/camera/depth/compressed`` sensor_msgs/msg/CompressedImage, camera rate: ``DEPTH_FORMAT``, a 16-bit
  single-channel PNG of depth in millimetres (1 mm quantisation, rounded to nearest; 0 = no return; the sim
  clips at its far plane, 30 m, well inside the 65.535 m a uint16 holds).
- ``/cmd/pose_change`` std_msgs/msg/Float32MultiArray, control rate (10 Hz): the planner action
  ``ACTION_LABELS`` = (dx, dy, dpsi, dt), a body-frame pose change (m, m, rad, s). One dimension, label
  ``"dx,dy,dpsi,dt"``, size 4, stride 4. Stamped at the start of the control step it is applied in.
- ``/cmd_vel`` geometry_msgs/msg/TwistStamped, control rate: the (v, omega) the controller tracked during
  that step (twist.linear.x, twist.angular.z), same stamps as ``/cmd/pose_change``.
- ``/events`` std_msgs/msg/String, JSON: one ``{"kind": FAILURE, "time": s}`` per failure at its time, and
  a last ``{"kind": "episode_end", "reason": END_REASON, "time": s}``, so the topic is never empty.

Metadata record ``"episode"`` (``META_NAME``): string values (``EpisodeRecord.meta``), including
``end_reason`` and ``schema_version``; the collector adds robot, world, route, seed, ids, the env config
as JSON and package versions.

``read_episode`` rebuilds the proprio channels of each 100 Hz sample (the robot schema's: 21 for the
Husky, 65 for the legged robot): acc and gyro from ``/imu``, roll/pitch/yaw from its quaternion, velocity
from ``/odom``, wheel speeds and torques (legged: joint positions, velocities, torques) from
``/joint_states``, the legged foot topics, and ground speed recomputed as the horizontal norm of R(q) @ body
velocity (the sim's definition). Anything malformed raises ``EpisodeError`` naming the file, the topic and the time.
"""

from __future__ import annotations

import heapq
import json
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from feelwm_jax.geometry import ground_speed, quat_from_rpy, rpy_from_quat
from feelwm_jax.schema import ACTION_LABELS, LEGS, RobotSchema, robot_schema

SCHEMA_VERSION = "1"
META_NAME = "episode"
RGB_FORMAT = "png"
DEPTH_FORMAT = "16UC1; png compressed"  # compressed_image_transport's name for a 16-bit PNG; here: mm
DEPTH_SCALE = 1000.0  # uint16 units per metre
END_EVENT = "episode_end"
CHUNK_BYTES = 256 * 1024  # MCAP chunk size (~2.5 s of a 64x64 episode): errors are located to a chunk
TMP_PREFIX, TMP_SUFFIX = ".", ".tmp"  # episode_00001.mcap is written as .episode_00001.mcap.<pid>.tmp

IMU, JOINTS, ODOM = "/imu", "/joint_states", "/odom"
RGB, DEPTH = "/camera/image/compressed", "/camera/depth/compressed"
ACTION, CMD_VEL, EVENTS = "/cmd/pose_change", "/cmd_vel", "/events"
TOPICS = {
    IMU: "sensor_msgs/msg/Imu", JOINTS: "sensor_msgs/msg/JointState", ODOM: "nav_msgs/msg/Odometry",
    RGB: "sensor_msgs/msg/CompressedImage", DEPTH: "sensor_msgs/msg/CompressedImage",
    ACTION: "std_msgs/msg/Float32MultiArray", CMD_VEL: "geometry_msgs/msg/TwistStamped", EVENTS: "std_msgs/msg/String",
}
SAMPLE_TOPICS = (IMU, JOINTS, ODOM)  # 100 Hz, one message each per proprio sample
FOOT_CONTACTS, FOOT_VEL = "/foot_contacts", "/foot_velocities"
LEGGED_TOPICS = {FOOT_CONTACTS: "std_msgs/msg/Float32MultiArray", FOOT_VEL: "std_msgs/msg/Float32MultiArray"}


def episode_topics(robot: str) -> dict[str, str]:
    """The topics (name -> type) an episode of ``robot`` holds."""
    return {**TOPICS, **LEGGED_TOPICS} if robot_schema(robot).name == "anymal" else dict(TOPICS)


def _sample_topics(robot: str) -> tuple[str, ...]:
    return SAMPLE_TOPICS + (tuple(LEGGED_TOPICS) if robot == "anymal" else ())


def record_schema(meta: dict) -> RobotSchema:
    """The channel layout of an episode: the legged robot's when its metadata names ``robot`` anymal, else the
    wheeled one, which every other platform's log is imported onto (``import_ros``, ``import_tartandrive``:
    their ``robot`` is the platform's name, e.g. tartandrive_atv)."""
    return robot_schema("anymal" if meta.get("robot") == "anymal" else "husky")

# ------------------------------------------------------------------------------ ROS 2 message definitions
# The standard definitions (comments dropped), concatenated as rosbag2 stores them in ros2msg schemas.

_DEFS = {
    "builtin_interfaces/Time": "int32 sec\nuint32 nanosec\n",
    "std_msgs/Header": "builtin_interfaces/Time stamp\nstring frame_id\n",
    "std_msgs/String": "string data\n",
    "std_msgs/MultiArrayDimension": "string label\nuint32 size\nuint32 stride\n",
    "std_msgs/MultiArrayLayout": "std_msgs/MultiArrayDimension[] dim\nuint32 data_offset\n",
    "std_msgs/Float32MultiArray": "std_msgs/MultiArrayLayout layout\nfloat32[] data\n",
    "geometry_msgs/Vector3": "float64 x\nfloat64 y\nfloat64 z\n",
    "geometry_msgs/Point": "float64 x\nfloat64 y\nfloat64 z\n",
    "geometry_msgs/Quaternion": "float64 x 0\nfloat64 y 0\nfloat64 z 0\nfloat64 w 1\n",
    "geometry_msgs/Pose": "geometry_msgs/Point position\ngeometry_msgs/Quaternion orientation\n",
    "geometry_msgs/PoseWithCovariance": "geometry_msgs/Pose pose\nfloat64[36] covariance\n",
    "geometry_msgs/Twist": "geometry_msgs/Vector3 linear\ngeometry_msgs/Vector3 angular\n",
    "geometry_msgs/TwistWithCovariance": "geometry_msgs/Twist twist\nfloat64[36] covariance\n",
    "geometry_msgs/TwistStamped": "std_msgs/Header header\ngeometry_msgs/Twist twist\n",
    "sensor_msgs/Imu": (
        "std_msgs/Header header\ngeometry_msgs/Quaternion orientation\nfloat64[9] orientation_covariance\n"
        "geometry_msgs/Vector3 angular_velocity\nfloat64[9] angular_velocity_covariance\n"
        "geometry_msgs/Vector3 linear_acceleration\nfloat64[9] linear_acceleration_covariance\n"),
    "sensor_msgs/JointState": (
        "std_msgs/Header header\nstring[] name\nfloat64[] position\nfloat64[] velocity\nfloat64[] effort\n"),
    "sensor_msgs/CompressedImage": "std_msgs/Header header\nstring format\nuint8[] data\n",
    "nav_msgs/Odometry": (
        "std_msgs/Header header\nstring child_frame_id\ngeometry_msgs/PoseWithCovariance pose\n"
        "geometry_msgs/TwistWithCovariance twist\n"),
}


def _deps(name: str, seen: list[str]) -> list[str]:
    for line in _DEFS[name].splitlines():
        t = line.split()[0].split("[")[0]
        if "/" in t and t not in seen:
            seen.append(t)
            _deps(t, seen)
    return seen


def msgdef_text(datatype: str) -> str:
    """The concatenated ros2msg text of ``pkg/msg/Name``: its definition, then each dependency."""
    pkg, _, name = datatype.split("/")
    short = f"{pkg}/{name}"
    sep = "=" * 80
    return _DEFS[short] + "".join(f"{sep}\nMSG: {d}\n{_DEFS[d]}" for d in _deps(short, []))


# ----------------------------------------------------------------------------------------------- record


class EpisodeError(ValueError):
    """A malformed episode file; the message names the file, the topic and the time."""

    def __init__(self, path, topic: str | None, time_s: float | None, problem: str):
        self.path, self.topic, self.time_s, self.problem = str(path), topic, time_s, problem
        where = [f"topic {topic}" if topic else None, f"t={time_s:.3f} s" if time_s is not None else None]
        super().__init__(f"{path}: " + ", ".join(w for w in where if w) + (": " if any(where) else "") + problem)


@dataclass
class EpisodeRecord:
    """One episode in numpy. S 100 Hz samples, F camera frames, A control steps; times in s from the reset.

    meta: str -> str, the MCAP ``episode`` metadata (robot, world, route, seed, ...).
    sample_times [S] float64; samples [S, C] float32 in the robot schema's ``proprio_channels`` order;
    positions [S, 3] base position (m, world frame) at each sample. frame_times [F]; rgb [F, H, W, 3] uint8;
    depth [F, H, W] float32 m. action_times [A] (the start of each control step); actions [A, 4] (dx, dy, dpsi, dt);
    commands [A, 2] (v, omega). failures: (kind, time s) per failure. end_reason: a failure kind,
    "arrived", "timeout" or "left_map".
    """

    meta: dict
    sample_times: np.ndarray
    samples: np.ndarray
    positions: np.ndarray
    frame_times: np.ndarray
    rgb: np.ndarray
    depth: np.ndarray
    action_times: np.ndarray
    actions: np.ndarray
    commands: np.ndarray
    failures: list = field(default_factory=list)
    end_reason: str = ""

    @property
    def num_samples(self) -> int:
        return int(self.samples.shape[0])

    def validate(self, path="<record>") -> None:
        """Shapes, dtypes, finite values and strictly increasing times; raises EpisodeError."""
        s, f, a = len(self.sample_times), len(self.frame_times), len(self.action_times)
        try:
            c = len(record_schema(self.meta).proprio_channels)
        except ValueError as e:
            raise EpisodeError(path, None, None, str(e)) from None
        checks = [
            (IMU, self.samples.shape == (s, c), f"samples {self.samples.shape}, want ({s}, {c})"),
            (ODOM, self.positions.shape == (s, 3), f"positions {self.positions.shape}, want ({s}, 3)"),
            (RGB, self.rgb.ndim == 4 and self.rgb.shape[0] == f and self.rgb.shape[3] == 3
             and self.rgb.dtype == np.uint8, f"rgb {self.rgb.shape} {self.rgb.dtype}, want ({f}, H, W, 3) uint8"),
            (DEPTH, self.depth.shape == self.rgb.shape[:3], f"depth {self.depth.shape}, want {self.rgb.shape[:3]}"),
            (ACTION, self.actions.shape == (a, 4), f"actions {self.actions.shape}, want ({a}, 4)"),
            (CMD_VEL, self.commands.shape == (a, 2), f"commands {self.commands.shape}, want ({a}, 2)"),
        ]
        for topic, ok, msg in checks:
            if not ok:
                raise EpisodeError(path, topic, None, msg)
        for topic, times in ((IMU, self.sample_times), (RGB, self.frame_times), (ACTION, self.action_times)):
            _check_times(path, topic, _to_ns(times))
        for topic, arr, times in ((IMU, self.samples, self.sample_times), (ODOM, self.positions, self.sample_times),
                                  (ACTION, self.actions, self.action_times),
                                  (CMD_VEL, self.commands, self.action_times)):
            _check_finite(path, topic, np.asarray(arr, np.float64).reshape(len(times), -1), times)
        if s == 0:
            raise EpisodeError(path, IMU, None, "episode has no samples")
        for kind, t in self.failures:
            if not (np.isfinite(t) and 0.0 <= t <= float(self.sample_times[-1]) + 1e-3):
                raise EpisodeError(path, EVENTS, float(t), f"{kind} failure outside the episode "
                                                           f"(0..{float(self.sample_times[-1]):.3f} s)")


def _to_ns(t) -> np.ndarray:
    return np.round(np.asarray(t, np.float64) * 1e9).astype(np.int64)


def _check_times(path, topic, ns: np.ndarray, strict: bool = True) -> None:
    d = np.diff(ns)
    bad = np.nonzero(d <= 0 if strict else d < 0)[0]
    if len(bad):
        i = bad[0] + 1
        kind = "duplicated" if d[i - 1] == 0 else "non-monotonic"
        raise EpisodeError(path, topic, ns[i] / 1e9,
                           f"{kind} timestamp (previous message at t={ns[i - 1] / 1e9:.3f} s)")


def _check_finite(path, topic, values: np.ndarray, times) -> None:
    bad = ~np.all(np.isfinite(values), axis=1)
    if bad.any():
        i = int(np.argmax(bad))
        raise EpisodeError(path, topic, float(times[i]), f"non-finite value (NaN or inf) in {values[i].tolist()}")


# ----------------------------------------------------------------------------------------------- writing


def _stamp(ns: int, frame: str) -> dict:
    return {"stamp": {"sec": int(ns // 1_000_000_000), "nanosec": int(ns % 1_000_000_000)}, "frame_id": frame}


def _xyz(v) -> dict:
    return {"x": v[0], "y": v[1], "z": v[2]}


def _quat(q) -> dict:  # (w, x, y, z) -> ROS (x, y, z, w)
    return {"x": q[1], "y": q[2], "z": q[3], "w": q[0]}


def _png(img: np.ndarray) -> bytes:
    import cv2

    ok, buf = cv2.imencode(".png", img)
    if not ok:
        raise RuntimeError("opencv could not encode a PNG")
    return buf.tobytes()


def _message_stream(rec: EpisodeRecord):
    """(log_time_ns, topic, message dict) in log-time order (ties: the ``episode_topics`` order)."""
    s_ns, f_ns, a_ns = _to_ns(rec.sample_times), _to_ns(rec.frame_times), _to_ns(rec.action_times)
    schema = record_schema(rec.meta)
    legged = schema.name == "anymal"
    smp = np.asarray(rec.samples, np.float64)
    ch = schema.index
    quat = quat_from_rpy(smp[:, 9:12]).tolist()
    acc, gyro, vel = smp[:, 0:3].tolist(), smp[:, 3:6].tolist(), smp[:, 6:9].tolist()
    if legged:
        j0 = ch(f"q_{schema.joints[0]}")
        jpos, jvel, jtrq = (smp[:, j0 + 12 * k:j0 + 12 * (k + 1)].tolist() for k in range(3))
        c0, v0 = ch(f"contact_{LEGS[0]}"), ch(f"foot_vx_{LEGS[0]}")
        contacts, foot_v = smp[:, c0:c0 + 4].tolist(), smp[:, v0:v0 + 12].tolist()
        contact_layout = {"dim": [{"label": ",".join(LEGS), "size": 4, "stride": 4}], "data_offset": 0}
        foot_layout = {"dim": [{"label": ",".join(LEGS), "size": 4, "stride": 12},
                               {"label": "x,y,z", "size": 3, "stride": 3}], "data_offset": 0}
    else:
        w0 = ch("wheel_vel_fl")
        jvel, jtrq = smp[:, w0:w0 + 4].tolist(), smp[:, w0 + 4:w0 + 8].tolist()
        dt = np.diff(s_ns, prepend=0) / 1e9
        jpos = np.cumsum(smp[:, w0:w0 + 4] * dt[:, None], axis=0).tolist()
    names = list(schema.joints)
    pos = np.asarray(rec.positions, np.float64).tolist()
    zeros9, zeros36 = [0.0] * 9, [0.0] * 36
    order = {t: i for i, t in enumerate(episode_topics(schema.name))}

    def samples():
        for i, ns in enumerate(s_ns.tolist()):
            yield ns, order[IMU], IMU, {
                "header": _stamp(ns, "base_link"), "orientation": _quat(quat[i]), "orientation_covariance": zeros9,
                "angular_velocity": _xyz(gyro[i]), "angular_velocity_covariance": zeros9,
                "linear_acceleration": _xyz(acc[i]), "linear_acceleration_covariance": zeros9}
            yield ns, order[JOINTS], JOINTS, {
                "header": _stamp(ns, "base_link"), "name": names, "position": jpos[i],
                "velocity": jvel[i], "effort": jtrq[i]}
            yield ns, order[ODOM], ODOM, {
                "header": _stamp(ns, "odom"), "child_frame_id": "base_link",
                "pose": {"pose": {"position": _xyz(pos[i]), "orientation": _quat(quat[i])}, "covariance": zeros36},
                "twist": {"twist": {"linear": _xyz(vel[i]), "angular": _xyz(gyro[i])}, "covariance": zeros36}}
            if legged:
                yield ns, order[FOOT_CONTACTS], FOOT_CONTACTS, {"layout": contact_layout, "data": contacts[i]}
                yield ns, order[FOOT_VEL], FOOT_VEL, {"layout": foot_layout, "data": foot_v[i]}

    def frames():
        depth = np.nan_to_num(np.asarray(rec.depth, np.float64), nan=0.0, posinf=0.0, neginf=0.0)
        depth_mm = np.clip(np.round(depth * DEPTH_SCALE), 0, 65535).astype(np.uint16)
        for i, ns in enumerate(f_ns.tolist()):
            yield ns, order[RGB], RGB, {"header": _stamp(ns, "camera"), "format": RGB_FORMAT,
                                        "data": _png(np.ascontiguousarray(rec.rgb[i][..., ::-1]))}
            yield ns, order[DEPTH], DEPTH, {"header": _stamp(ns, "camera"), "format": DEPTH_FORMAT,
                                            "data": _png(depth_mm[i])}

    def actions():
        layout = {"dim": [{"label": ",".join(ACTION_LABELS), "size": 4, "stride": 4}], "data_offset": 0}
        act, cmd = np.asarray(rec.actions, np.float32).tolist(), np.asarray(rec.commands, np.float64).tolist()
        for i, ns in enumerate(a_ns.tolist()):
            yield ns, order[ACTION], ACTION, {"layout": layout, "data": act[i]}
            yield ns, order[CMD_VEL], CMD_VEL, {
                "header": _stamp(ns, "base_link"),
                "twist": {"linear": _xyz([cmd[i][0], 0.0, 0.0]), "angular": _xyz([0.0, 0.0, cmd[i][1]])}}

    def events():
        end_ns = int(max(s_ns[-1], f_ns[-1] if len(f_ns) else 0, a_ns[-1] if len(a_ns) else 0))
        for kind, t in sorted(rec.failures, key=lambda kt: kt[1]):
            # Never after the end event (a float32 failure time may exceed the last sample's by a few ns).
            yield min(int(_to_ns(t)), end_ns), order[EVENTS], EVENTS, {
                "data": json.dumps({"kind": kind, "time": float(t)})}
        yield end_ns, order[EVENTS], EVENTS, {
            "data": json.dumps({"kind": END_EVENT, "reason": rec.end_reason, "time": end_ns / 1e9})}

    for ns, _, topic, msg in heapq.merge(samples(), frames(), actions(), events(), key=lambda m: (m[0], m[1])):
        yield ns, topic, msg


def write_episode(path, record: EpisodeRecord, validate: bool = True) -> Path:
    """Write ``record`` to ``path`` (``.mcap``) atomically: into a temporary name in the same folder
    (``.NAME.<pid>.tmp``), fsync, then rename. A crash leaves no file named ``*.mcap``.

    ``validate=False`` writes the record as given (tests use it to build malformed files)."""
    from mcap_ros2.writer import Writer

    path = Path(path)
    if validate:
        record.validate(path)
    tmp = path.with_name(f"{TMP_PREFIX}{path.name}.{os.getpid()}{TMP_SUFFIX}")
    meta = {str(k): str(v) for k, v in record.meta.items()}
    if len(record.sample_times) > 1:
        meta.setdefault("sample_hz", f"{1.0 / float(np.median(np.diff(record.sample_times))):.6g}")
    meta.update(end_reason=record.end_reason, schema_version=SCHEMA_VERSION,
                failures=json.dumps([[k, float(t)] for k, t in record.failures]),
                num_samples=str(record.num_samples), rgb_format=RGB_FORMAT, depth_format=DEPTH_FORMAT,
                depth_units="mm (uint16, 1 mm quantisation, 0 = no return)",
                action_layout=",".join(ACTION_LABELS) + " (body-frame pose change: m, m, rad, s)")
    try:
        with open(tmp, "wb") as f:
            writer = Writer(f, chunk_size=CHUNK_BYTES)
            topics = episode_topics(record_schema(record.meta).name)
            schemas = {t: writer.register_msgdef(t, msgdef_text(t)) for t in sorted(set(topics.values()))}
            seq = dict.fromkeys(topics, 0)
            for ns, topic, msg in _message_stream(record):
                writer.write_message(topic, schemas[topics[topic]], msg, log_time=ns, publish_time=ns,
                                     sequence=seq[topic])
                seq[topic] += 1
            writer.add_metadata(META_NAME, meta)
            writer.finish()
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    try:  # make the rename itself durable
        fd = os.open(path.parent, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
    except OSError:
        pass
    return path


# ----------------------------------------------------------------------------------------------- reading


def _last_good_message(path) -> tuple[str | None, float | None, str]:
    """Scan the file linearly (CRCs checked) and return the last message that reads, and why it stopped."""
    from mcap.reader import NonSeekingReader

    topic, t = None, None
    try:
        with open(path, "rb") as f:
            for _, channel, message in NonSeekingReader(f, validate_crcs=True).iter_messages(log_time_order=False):
                topic, t = channel.topic, message.log_time / 1e9
    except Exception as e:
        return topic, t, f"{type(e).__name__}: {e}"
    return topic, t, ""


def _corrupt(path, err: Exception) -> EpisodeError:
    topic, t, why = _last_good_message(path)
    where = (f"; the last intact message is {topic} at t={t:.3f} s" if topic else "; no message is readable")
    return EpisodeError(path, topic, t, f"truncated or corrupt MCAP ({type(err).__name__}: {err}{where}"
                        + (f"; linear scan: {why}" if why else "") + ")")


def read_metadata(path) -> dict:
    """The ``episode`` metadata record of an episode file (str -> str), without reading the messages."""
    from mcap.reader import make_reader

    try:
        with open(path, "rb") as f:
            reader = make_reader(f, validate_crcs=True)
            for m in reader.iter_metadata():
                if m.name == META_NAME:
                    return dict(m.metadata)
    except EpisodeError:
        raise
    except Exception as e:
        raise _corrupt(path, e) from e
    raise EpisodeError(path, None, None, f"no {META_NAME!r} metadata record")


def read_episode(path) -> EpisodeRecord:
    """Read an episode file through the official ``mcap`` reader with the ROS 2 decoder (CRCs checked).

    Raises EpisodeError (file, topic, time) for a truncated or corrupt file, a missing topic or metadata,
    non-monotonic or duplicated timestamps, NaN or inf in the 100 Hz samples, counts or stamps that differ
    between the 100 Hz topics, a gap in the 100 Hz stream, or undecodable frames."""
    import cv2
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    path = Path(path)
    imu, joints, odom, rgb, depth, act, cmd, events = [], [], [], [], [], [], [], []
    contacts, foot_v = [], []
    meta = None
    try:
        with open(path, "rb") as f:
            reader = make_reader(f, validate_crcs=True, decoder_factories=[DecoderFactory()])
            summary = reader.get_summary()
            if summary is None:
                raise EpisodeError(path, None, None, "MCAP has no summary section (not written by write_episode)")
            for m in reader.iter_metadata():
                if m.name == META_NAME:
                    meta = dict(m.metadata)
            if meta is None:
                raise EpisodeError(path, None, None, f"no {META_NAME!r} metadata record")
            try:
                robot = record_schema(meta)
            except ValueError as e:
                raise EpisodeError(path, None, None, f"metadata: {e}") from None
            legged = robot.name == "anymal"
            topics = episode_topics(robot.name)
            times: dict[str, list[int]] = {t: [] for t in topics}
            present = {c.topic: c for c in summary.channels.values()}
            st = summary.statistics
            span = (f"; the file spans t={st.message_start_time / 1e9:.3f}..{st.message_end_time / 1e9:.3f} s"
                    if st else "")
            for topic, datatype in topics.items():
                if topic not in present:
                    raise EpisodeError(path, topic, None,
                                       f"missing topic (the file has {', '.join(sorted(present)) or 'none'}{span})")
                schema = summary.schemas.get(present[topic].schema_id)
                if schema is None or schema.name != datatype:
                    raise EpisodeError(path, topic, None, f"type {schema.name if schema else None}, want {datatype}")
            for _, channel, message, msg in reader.iter_decoded_messages(log_time_order=False):
                topic, ns = channel.topic, message.log_time
                if topic not in times:
                    continue
                times[topic].append(ns)
                if topic == IMU:
                    o, w, a = msg.orientation, msg.angular_velocity, msg.linear_acceleration
                    imu.append((o.w, o.x, o.y, o.z, w.x, w.y, w.z, a.x, a.y, a.z))
                elif topic == JOINTS:
                    if tuple(msg.name) != robot.joints:
                        raise EpisodeError(path, topic, ns / 1e9, f"joints {list(msg.name)}, want "
                                                                  f"{list(robot.joints)}")
                    joints.append((*msg.position, *msg.velocity, *msg.effort) if legged
                                  else (*msg.velocity, *msg.effort))
                elif topic == FOOT_CONTACTS:
                    contacts.append(tuple(msg.data))
                elif topic == FOOT_VEL:
                    foot_v.append(tuple(msg.data))
                elif topic == ODOM:
                    p, v = msg.pose.pose.position, msg.twist.twist.linear
                    odom.append((p.x, p.y, p.z, v.x, v.y, v.z))
                elif topic in (RGB, DEPTH):
                    want = RGB_FORMAT if topic == RGB else DEPTH_FORMAT
                    if msg.format != want:
                        raise EpisodeError(path, topic, ns / 1e9, f"format {msg.format!r}, want {want!r}")
                    img = cv2.imdecode(np.frombuffer(bytes(msg.data), np.uint8), cv2.IMREAD_UNCHANGED)
                    if img is None:
                        raise EpisodeError(path, topic, ns / 1e9, "undecodable PNG")
                    (rgb if topic == RGB else depth).append(img)
                elif topic == ACTION:
                    act.append(tuple(msg.data))
                elif topic == CMD_VEL:
                    cmd.append((msg.twist.linear.x, msg.twist.angular.z))
                else:
                    events.append((ns, msg.data))
    except EpisodeError:
        raise
    except Exception as e:
        # The seeking reader reads chunks ahead, so the place is found by a linear scan.
        raise _corrupt(path, e) from e
    ns = {t: np.asarray(v, np.int64) for t, v in times.items()}
    for topic in topics:
        _check_times(path, topic, ns[topic], strict=topic != EVENTS)
    for topic in _sample_topics(robot.name)[1:]:
        a, b = ns[IMU], ns[topic]
        if len(a) != len(b) or np.any(a != b):
            k = min(len(a), len(b))
            i = int(np.argmax(a[:k] != b[:k])) if np.any(a[:k] != b[:k]) else k
            t = min(a[i] if i < len(a) else np.inf, b[i] if i < len(b) else np.inf) / 1e9
            has = "has" if i < len(b) and b[i] / 1e9 == t else "lacks"
            raise EpisodeError(path, topic, t, f"{len(b)} messages against {len(a)} on {IMU}; "
                                               f"the first mismatch: {topic} {has} a message at t={t:.3f} s")
    for topic in (DEPTH,):
        if len(ns[topic]) != len(ns[RGB]) or np.any(ns[topic] != ns[RGB]):
            raise EpisodeError(path, topic, None, f"{len(ns[topic])} frames against {len(ns[RGB])} on {RGB}")
    if len(ns[CMD_VEL]) != len(ns[ACTION]) or np.any(ns[CMD_VEL] != ns[ACTION]):
        raise EpisodeError(path, CMD_VEL, None, f"{len(ns[CMD_VEL])} messages against {len(ns[ACTION])} on {ACTION}")
    if len(ns[IMU]) == 0:
        raise EpisodeError(path, IMU, None, "no messages")
    hz = float(meta.get("sample_hz", 100.0))
    step = round(1e9 / hz)
    gaps = np.nonzero(np.abs(np.diff(ns[IMU]) - step) > step // 10)[0]
    if len(gaps):
        i = gaps[0]
        raise EpisodeError(path, IMU, ns[IMU][i + 1] / 1e9,
                           f"gap of {(ns[IMU][i + 1] - ns[IMU][i]) / 1e6:.1f} ms after t={ns[IMU][i] / 1e9:.3f} s "
                           f"(samples at {hz:g} Hz are {step / 1e6:.1f} ms apart)")

    sample_times = ns[IMU] / 1e9
    imu_a, jnt, odo = np.asarray(imu, np.float64), np.asarray(joints, np.float64), np.asarray(odom, np.float64)
    _check_finite(path, IMU, imu_a, sample_times)
    nj = len(robot.joints)
    want = (3 * nj,) if legged else (2 * nj,)
    if jnt.shape[1:] != want:
        raise EpisodeError(path, JOINTS, None, f"joint arrays of shape {jnt.shape[1:]}, want {nj} "
                                               + ("positions, velocities and efforts" if legged else
                                                  "velocities + efforts"))
    _check_finite(path, JOINTS, jnt, sample_times)
    _check_finite(path, ODOM, odo, sample_times)
    extra = []
    if legged:
        for topic, rows, width in ((FOOT_CONTACTS, contacts, 4), (FOOT_VEL, foot_v, 12)):
            arr = np.asarray(rows, np.float64)
            if arr.shape[1:] != (width,):
                raise EpisodeError(path, topic, None, f"arrays of shape {arr.shape[1:]}, want ({width},)")
            _check_finite(path, topic, arr, sample_times)
            extra.append(arr)
    q = imu_a[:, 0:4]
    norm = np.linalg.norm(q, axis=1)
    bad = np.nonzero(np.abs(norm - 1.0) > 1e-3)[0]
    if len(bad):
        raise EpisodeError(path, IMU, sample_times[bad[0]], f"orientation quaternion of norm {norm[bad[0]]:.4f}")
    q = q / norm[:, None]
    vel = odo[:, 3:6]
    samples = np.concatenate([imu_a[:, 7:10], imu_a[:, 4:7], vel, rpy_from_quat(q), jnt, *extra,
                              ground_speed(q, vel)[:, None]], axis=1).astype(np.float32)

    failures, end_reason = [], meta.get("end_reason", "")
    for t_ns, text in events:
        try:
            ev = json.loads(text)
            kind, t = str(ev["kind"]), float(ev["time"])
        except (ValueError, KeyError, TypeError) as e:
            raise EpisodeError(path, EVENTS, t_ns / 1e9, f"not a JSON event {{'kind', 'time'}}: {text!r}") from e
        if kind == END_EVENT:
            end_reason = str(ev.get("reason", end_reason))
        else:
            failures.append((kind, t))
    frame_times = ns[RGB] / 1e9
    rgb_a = np.stack(rgb)[..., ::-1] if rgb else np.zeros((0, 0, 0, 3), np.uint8)
    depth_a = (np.stack(depth).astype(np.float32) / DEPTH_SCALE) if depth else np.zeros((0, 0, 0), np.float32)
    if rgb and (rgb_a.ndim != 4 or depth_a.shape != rgb_a.shape[:3]):
        raise EpisodeError(path, DEPTH, None, f"depth frames {depth_a.shape} do not match RGB frames {rgb_a.shape}")
    return EpisodeRecord(
        meta=meta, sample_times=sample_times, samples=samples, positions=odo[:, 0:3],
        frame_times=frame_times, rgb=np.ascontiguousarray(rgb_a), depth=depth_a,
        action_times=ns[ACTION] / 1e9, actions=np.asarray(act, np.float32).reshape(-1, 4),
        commands=np.asarray(cmd, np.float32).reshape(-1, 2), failures=failures, end_reason=end_reason)
