"""``feelwm import ros`` throughput, printed as JSON: seconds of log imported per second of wall time.

    python benchmarks/import_logs.py --seconds 60 --json
    python benchmarks/import_logs.py --episodes runs/rec/episodes --count 4 --json   # also our own episodes

Writes a ROS 2 MCAP log (``rosbags``) of a drive with one camera at 10 Hz (``--width`` x ``--height`` JPEG, a
real camera's size), an IMU at 200 Hz and odometry and wheel joint states at 50 Hz, then imports it (read,
decode, resample, write the episode MCAPs) timed. With ``--episodes`` it also imports simulator episodes
(one 64 x 64 PNG camera at 10 Hz, 100 Hz IMU / odometry / joints: ROS 2 logs with standard types).
Target (issue 15): >= 10x real time for a log with one camera at 10 Hz on the 2-core CPU.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def write_drive_log(path: Path, seconds: float, width: int, height: int, seed: int = 0) -> Path:
    """A 0.6 m/s, 0.2 rad/s arc with a textured camera image that drifts with the heading."""
    import cv2
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_HUMBLE)
    T = ts.types
    rng = np.random.default_rng(seed)
    texture = cv2.resize(rng.integers(0, 255, (height // 8, width // 4, 3), dtype=np.uint8), (width * 2, height),
                         interpolation=cv2.INTER_LINEAR)
    V = lambda x, y, z: T["geometry_msgs/msg/Vector3"](x=float(x), y=float(y), z=float(z))

    def header(t):
        sec = int(t)
        return T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](
            sec=sec, nanosec=int(round((t - sec) * 1e9)) % 1_000_000_000), frame_id="base_link")

    def quat(yaw):
        return T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=float(np.sin(yaw / 2)), w=float(np.cos(yaw / 2)))

    msgs = []
    for t in np.arange(0, seconds, 0.005):
        msgs.append((t, "/imu/data", "sensor_msgs/msg/Imu", T["sensor_msgs/msg/Imu"](
            header=header(t), orientation=quat(0.2 * t), orientation_covariance=np.zeros(9),
            angular_velocity=V(0.01 * rng.normal(), 0.01 * rng.normal(), 0.2), angular_velocity_covariance=np.zeros(9),
            linear_acceleration=V(0, 0.12, 9.81 + 0.3 * rng.normal()), linear_acceleration_covariance=np.zeros(9))))
    for t in np.arange(0, seconds, 0.02):
        yaw = 0.2 * t
        pos = T["geometry_msgs/msg/Point"](x=3.0 * np.sin(yaw), y=3.0 * (1 - np.cos(yaw)), z=0.0)
        msgs.append((t, "/odom", "nav_msgs/msg/Odometry", T["nav_msgs/msg/Odometry"](
            header=header(t), child_frame_id="base_link",
            pose=T["geometry_msgs/msg/PoseWithCovariance"](pose=T["geometry_msgs/msg/Pose"](
                position=pos, orientation=quat(yaw)), covariance=np.zeros(36)),
            twist=T["geometry_msgs/msg/TwistWithCovariance"](twist=T["geometry_msgs/msg/Twist"](
                linear=V(0.6, 0, 0), angular=V(0, 0, 0.2)), covariance=np.zeros(36)))))
        msgs.append((t, "/joint_states", "sensor_msgs/msg/JointState", T["sensor_msgs/msg/JointState"](
            header=header(t), name=["wheel_fl", "wheel_fr", "wheel_rl", "wheel_rr"], position=np.zeros(4),
            velocity=np.full(4, 3.6), effort=np.full(4, 1.5))))
    for t in np.arange(0, seconds, 0.1):
        shift = int(t * 40) % width
        ok, buf = cv2.imencode(".jpg", np.ascontiguousarray(texture[:, shift:shift + width]))
        msgs.append((t, "/camera/image/compressed", "sensor_msgs/msg/CompressedImage",
                     T["sensor_msgs/msg/CompressedImage"](header=header(t), format="jpeg",
                                                         data=np.frombuffer(buf.tobytes(), np.uint8))))
    msgs.sort(key=lambda m: m[0])
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        conns = {}
        for t, topic, mtype, msg in msgs:
            if topic not in conns:
                conns[topic] = w.add_connection(topic, mtype, typestore=ts)
            w.write(conns[topic], int(t * 1e9), ts.serialize_cdr(msg, mtype))
    return path


def main(argv=None) -> int:
    from feelwm_jax.bench.timing import machine, progress
    from feelwm_jax.data.import_ros import ImportConfig, TopicMap, import_logs
    from feelwm_jax.schema import WHEEL_JOINTS

    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--seconds", type=float, default=60.0, help="length of the generated log")
    p.add_argument("--width", type=int, default=640)
    p.add_argument("--height", type=int, default=480)
    p.add_argument("--episodes", default=None, help="also import these simulator episodes (a folder of *.mcap)")
    p.add_argument("--count", type=int, default=4, help="how many of --episodes")
    p.add_argument("--json", action="store_true")
    args = p.parse_args(argv)
    result = {"benchmark": "import_logs", "machine": machine(), "target_x_real_time": 10.0}
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        progress(f"[bench import] writing a {args.seconds:g} s ROS 2 MCAP log, camera {args.width}x{args.height} "
                 "JPEG at 10 Hz")
        log = write_drive_log(tmp / "drive", args.seconds, args.width, args.height)
        topics = TopicMap("/imu/data", "/odom", "/camera/image/compressed", "/joint_states", WHEEL_JOINTS)
        t0 = time.perf_counter()
        summary = import_logs([log], tmp / "out", topics, ImportConfig(), log=progress)
        wall = time.perf_counter() - t0
        if summary["failed"]:
            raise SystemExit(f"import failed: {summary['failed']}")
        result["generated_log"] = {"log_seconds": args.seconds, "camera": f"{args.width}x{args.height} jpeg 10 Hz",
                                   "imu_hz": 200, "odom_hz": 50, "wall_s": round(wall, 3),
                                   "x_real_time": round(args.seconds / wall, 1),
                                   "episodes": len(summary["logs"][0]["episodes"])}
        if args.episodes:
            files = sorted(Path(args.episodes).glob("*.mcap"))[:args.count]
            sim_topics = TopicMap("/imu", "/odom", "/camera/image/compressed", "/joint_states", WHEEL_JOINTS)
            t0 = time.perf_counter()
            sim = import_logs(files, tmp / "sim", sim_topics, ImportConfig(min_episode_s=1.0), log=progress)
            wall = time.perf_counter() - t0
            secs = sum(g["log_seconds"] for g in sim["logs"])
            result["sim_episodes"] = {"logs": len(files), "failed": len(sim["failed"]), "log_seconds": round(secs, 2),
                                      "camera": "64x64 png 10 Hz", "wall_s": round(wall, 3),
                                      "x_real_time": round(secs / wall, 1)}
    print(json.dumps(result) if args.json else json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
