"""``feelwm import ros``: logs written here with the ``rosbags`` writers (ROS 2 MCAP and ROS 1 bag) from a known
drive, and the values that come out: poses, resampled rates, gap splits, declared missing channels, bad input."""

import argparse
import json

import cv2
import numpy as np
import pytest

from feelwm_jax.cli import main as feelwm
from feelwm_jax.cli.train import build_config
from feelwm_jax.data import resample as rs
from feelwm_jax.data.dataset import build_dataset
from feelwm_jax.data.import_ros import ImportConfig, TopicMap, import_logs
from feelwm_jax.data.mcap_io import read_episode
from feelwm_jax.geometry import integrate_pose_changes
from feelwm_jax.schema import PROPRIO_CHANNELS
from recorded import true_pose

TOPICS = TopicMap(imu="/imu/data", odom="/odom", image="/cam/compressed", joints="/joint_states",
                  wheel_joints=("front_left", "front_right", "rear_left", "rear_right"))
CH = {n: i for i, n in enumerate(PROPRIO_CHANNELS)}


def _quat_of_yaw(ts, yaw):
    return ts.types["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=float(np.sin(yaw / 2)), w=float(np.cos(yaw / 2)))


def write_log(path, fmt="ros2", seconds=14.0, gap=None, joints=True, effort=True, nan_at=None, dup_at=None,
              imu_type="sensor_msgs/msg/Imu", t0=1_700_000_000.0, imu_orientation=True):
    """A drive along ``recorded.true_pose`` (0.6 m/s, 0.2 rad/s): IMU 200 Hz (acc_z = 9.81 + 0.5 sin(2 pi 7 t)),
    odometry 50 Hz with jittered stamps, wheel joints 50 Hz, 15 Hz JPEG frames. ``gap=(a, b)``: no message of any
    topic in [a, b) s; ``nan_at``: a NaN in the IMU at that time; ``dup_at``: an IMU stamp repeated there."""
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_HUMBLE if fmt == "ros2" else Stores.ROS1_NOETIC)
    T = ts.types
    rng = np.random.default_rng(0)

    def header(t):
        kw = {"seq": 0} if fmt == "ros1" else {}
        sec = int(np.floor(t0 + t))
        return T["std_msgs/msg/Header"](**kw, stamp=T["builtin_interfaces/msg/Time"](
            sec=sec, nanosec=int(round((t0 + t - sec) * 1e9)) % 1_000_000_000), frame_id="base_link")

    V = lambda x, y, z: T["geometry_msgs/msg/Vector3"](x=float(x), y=float(y), z=float(z))
    msgs = []  # (t, topic, msgtype, msg)
    for t in np.arange(0.0, seconds, 0.005):
        a_z = 9.81 + 0.5 * np.sin(2 * np.pi * 7 * t)
        if nan_at is not None and abs(t - nan_at) < 1e-9:
            a_z = np.nan
        if imu_type == "std_msgs/msg/String":
            msgs.append((t, TOPICS.imu, imu_type, T["std_msgs/msg/String"](data="imu")))
            continue
        msgs.append((t, TOPICS.imu, imu_type, T["sensor_msgs/msg/Imu"](
            header=header(t if dup_at is None or abs(t - dup_at) > 1e-9 else t - 0.005),
            orientation=_quat_of_yaw(ts, true_pose(t)[2]) if imu_orientation else T["geometry_msgs/msg/Quaternion"](
                x=0.0, y=0.0, z=0.0, w=0.0), orientation_covariance=np.zeros(9),
            angular_velocity=V(0, 0, 0.2), angular_velocity_covariance=np.zeros(9),
            linear_acceleration=V(0, 0.12, a_z), linear_acceleration_covariance=np.zeros(9))))
    for t in np.arange(0.0, seconds, 0.02) + rng.uniform(0, 0.004, int(np.ceil(seconds / 0.02))):
        x, y, yaw = true_pose(t)
        pose = T["geometry_msgs/msg/Pose"](position=T["geometry_msgs/msg/Point"](x=float(x), y=float(y), z=0.0),
                                           orientation=_quat_of_yaw(ts, yaw))
        msgs.append((t, TOPICS.odom, "nav_msgs/msg/Odometry", T["nav_msgs/msg/Odometry"](
            header=header(t), child_frame_id="base_link",
            pose=T["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=np.zeros(36)),
            twist=T["geometry_msgs/msg/TwistWithCovariance"](
                twist=T["geometry_msgs/msg/Twist"](linear=V(0.6, 0, 0), angular=V(0, 0, 0.2)),
                covariance=np.zeros(36)))))
        if joints:
            msgs.append((t, TOPICS.joints, "sensor_msgs/msg/JointState", T["sensor_msgs/msg/JointState"](
                header=header(t), name=["arm", *TOPICS.wheel_joints], position=np.zeros(5),
                velocity=np.array([9.0, 3.0, 3.2, 3.4, 3.6]), effort=np.full(5, 1.5) if effort else np.zeros(0))))
    for i, t in enumerate(np.arange(0.0, seconds, 1 / 15)):
        img = np.zeros((48, 80, 3), np.uint8)
        img[:, :, 1] = (i * 9) % 255  # frames differ over time
        img[:, 30:50, 2] = 200
        ok, buf = cv2.imencode(".jpg", img)
        msgs.append((t, TOPICS.image, "sensor_msgs/msg/CompressedImage", T["sensor_msgs/msg/CompressedImage"](
            header=header(t), format="jpeg", data=np.frombuffer(buf.tobytes(), np.uint8))))
    if gap is not None:
        msgs = [m for m in msgs if not gap[0] <= m[0] < gap[1]]
    msgs.sort(key=lambda m: m[0])
    if fmt == "ros2":
        from rosbags.rosbag2 import StoragePlugin, Writer

        with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as w:
            conns = {}
            for t, topic, mtype, msg in msgs:
                if topic not in conns:
                    conns[topic] = w.add_connection(topic, mtype, typestore=ts)
                w.write(conns[topic], int((t0 + t) * 1e9), ts.serialize_cdr(msg, mtype))
    else:
        from rosbags.rosbag1 import Writer

        with Writer(path) as w:
            conns = {}
            for t, topic, mtype, msg in msgs:
                if topic not in conns:
                    conns[topic] = w.add_connection(topic, mtype, typestore=ts)
                w.write(conns[topic], int((t0 + t) * 1e9), ts.serialize_ros1(msg, mtype))
    return path


def test_resampling_keeps_the_mean_and_splits_at_gaps():
    t = np.sort(np.random.default_rng(0).uniform(0, 10, 2000))  # ~200 Hz, no constant rate
    x = 3.0 + np.sin(2 * np.pi * 7 * t)
    grid = rs.grid_times(t[0], t[-1], 100.0)
    y = rs.resample(t, x, grid)
    assert abs(y.mean() - x.mean()) < 0.01 and y.shape == (len(grid), 1)
    slow = rs.resample(np.arange(0, 10, 0.1), np.arange(0, 10, 0.1), grid)[:, 0]  # 10 Hz: interpolated
    np.testing.assert_allclose(slow, np.clip(grid, 0, 9.9), atol=1e-9)
    yaw = rs.resample(np.array([0.0, 1.0]), np.array([3.1, -3.1]), np.array([0.5]), angles=(0,))
    assert abs(abs(yaw[0, 0]) - np.pi) < 1e-6  # across the wrap, not through zero
    segs = rs.covered_segments({"a": np.arange(0, 10, 0.01), "b": np.r_[np.arange(0, 4, 0.1), np.arange(5, 10, 0.1)]},
                               max_gap_s=0.25)
    assert [(round(a, 2), round(b, 2)) for a, b in segs] == [(0.0, 3.9), (5.0, 9.9)]
    with pytest.raises(ValueError, match="duplicated timestamp at t=1.000000"):
        rs.check_stamps(np.array([0.0, 1.0, 1.0, 2.0]), "imu")
    assert list(rs.nearest(np.array([0.0, 0.1, 0.2]), np.array([0.04, 0.16, 0.5]), 0.05)) == [0, 2, -1]


@pytest.fixture(scope="module")
def imported(tmp_path_factory):
    root = tmp_path_factory.mktemp("logs")
    logs = [write_log(root / "drive_ros2", "ros2", gap=(8.0, 8.6)), write_log(root / "drive.bag", "ros1"),
            write_log(root / "no_joints", "ros2", joints=False)]
    out = tmp_path_factory.mktemp("episodes")
    summary = import_logs(logs[:2], out / "full", TOPICS, ImportConfig(min_episode_s=3.0), log=lambda m: None)
    bare = import_logs(logs[2:], out / "bare", TopicMap(TOPICS.imu, TOPICS.odom, TOPICS.image),
                       ImportConfig(min_episode_s=3.0), log=lambda m: None)
    return out, summary, bare, root


def test_both_formats_import_and_the_values_come_out(imported):
    out, summary, _, _ = imported
    assert not summary["failed"], summary["failed"]
    files = {lg["log"].split("/")[-1]: [e["file"] for e in lg["episodes"]] for lg in summary["logs"]}
    assert len(files["drive_ros2"]) == 2 and len(files["drive.bag"]) == 1  # the gap splits the first log
    rec = read_episode(out / "full" / files["drive.bag"][0])
    start = float(rec.meta["log_start_s"]) - 1_700_000_000.0
    # The 200 Hz IMU on the 100 Hz grid keeps its mean; orientation and velocity come through.
    assert abs(rec.samples[:, CH["acc_z"]].mean() - 9.81) < 0.01 and np.allclose(rec.samples[:, CH["acc_y"]], 0.12)
    np.testing.assert_allclose(np.diff(rec.sample_times), 0.01, atol=1e-9)
    np.testing.assert_allclose(np.diff(rec.frame_times), 0.1, atol=1e-9)
    np.testing.assert_allclose(rec.samples[:, CH["vel_x"]], 0.6, atol=1e-6)
    np.testing.assert_allclose(rec.samples[:, CH["ground_speed"]], 0.6, atol=1e-4)
    np.testing.assert_allclose(rec.samples[:, CH["wheel_vel_rl"]], 3.4)  # by name, not by position
    np.testing.assert_allclose(rec.samples[:, CH["wheel_trq_fr"]], 1.5)
    yaw = true_pose(start + rec.sample_times)[:, 2]
    np.testing.assert_allclose(np.angle(np.exp(1j * (rec.samples[:, CH["yaw"]] - yaw))), 0.0, atol=1e-3)
    # The Odometry-derived pose changes integrate back to the logged poses.
    p0 = true_pose(np.array([start + rec.frame_times[0]]))[0]
    integrated = integrate_pose_changes(p0, rec.actions)
    np.testing.assert_allclose(integrated[:, :2], true_pose(start + rec.frame_times)[:, :2], atol=2e-3)
    assert rec.meta["missing_channels"] == "" and rec.rgb.shape[1:] == (64, 64, 3)
    assert rec.rgb[:, 32, 32, 0].mean() > 150  # the red centre stripe (written BGR), after the centre crop
    first, second = (read_episode(out / "full" / f) for f in files["drive_ros2"])
    s1, s2 = (float(r.meta["log_start_s"]) - 1_700_000_000.0 for r in (first, second))
    assert s1 + first.sample_times[-1] < 8.0 + 1e-6 and s2 >= 8.6 - 1e-6  # nothing invented across the gap
    assert first.end_reason == "gap" and second.end_reason == "log_end"


def test_an_imu_without_orientation_takes_the_odometry_heading(tmp_path):
    log = write_log(tmp_path / "no_orientation", seconds=6.0, imu_orientation=False)
    summary = import_logs([log], tmp_path / "out", TOPICS, ImportConfig(min_episode_s=3.0), log=lambda m: None)
    rec = read_episode(tmp_path / "out" / summary["logs"][0]["episodes"][0]["file"])
    yaw = true_pose(float(rec.meta["log_start_s"]) - 1_700_000_000.0 + rec.sample_times)[:, 2]
    np.testing.assert_allclose(np.angle(np.exp(1j * (rec.samples[:, CH["yaw"]] - yaw))), 0.0, atol=2e-3)


def test_missing_channels_are_declared_and_the_dataset_and_model_follow(imported, tmp_path):
    out, _, bare, _ = imported
    lg = bare["logs"][0]
    assert set(lg["missing_channels"]) == {f"wheel_{k}_{w}" for k in ("vel", "trq") for w in ("fl", "fr", "rl", "rr")}
    manifest = build_dataset(out / "bare", tmp_path / "ds", "patch_dct", encoder_options={"grid": 2, "dim": 16},
                             val_fraction=0.0, log=lambda m: None)
    assert len(manifest["proprio_channels"]) == 13 and "wheel_vel_fl" in manifest["missing_channels"]
    assert manifest["target_names"] == ["roughness", "angular_instability", "slope"]  # slip reads the wheels
    cfg = build_config(argparse.Namespace(preset="tiny", variant="full", batch_size=None, seed=None,
                                          dataset=str(tmp_path / "ds")))
    assert cfg.model.proprio_channels == 13 and cfg.model.num_targets == 3
    from feelwm_jax.eval.models import LoadedModel
    from feelwm_jax.eval.pipeline import shared_encoder

    with pytest.raises(ValueError, match="13 proprio channels"):  # the simulator gives 21: refused, not cropped
        shared_encoder([LoadedModel({}, cfg.model, None, None, tmp_path / "ckpt", tmp_path / "ds", {})])
    with pytest.raises(ValueError, match="reads channels the episodes lack"):
        build_dataset(out / "bare", tmp_path / "ds2", "patch_dct", encoder_options={"grid": 2, "dim": 16},
                      hazard=("slip", 0.5), log=lambda m: None)


def test_bad_logs_are_named_and_the_batch_goes_on(imported, tmp_path):
    _, _, _, root = imported
    bad = {
        "nan": write_log(tmp_path / "nan", seconds=6.0, nan_at=2.5),
        "dup": write_log(tmp_path / "dup", seconds=6.0, dup_at=3.0),
        "type": write_log(tmp_path / "type", seconds=6.0, imu_type="std_msgs/msg/String"),
    }
    corrupt = tmp_path / "corrupt.bag"
    corrupt.write_bytes((root / "drive.bag").read_bytes()[:20_000])
    logs = [bad["nan"], root / "drive.bag", bad["dup"], bad["type"], corrupt]
    summary = import_logs(logs, tmp_path / "out", TOPICS, ImportConfig(min_episode_s=3.0), log=lambda m: None)
    errors = {f["log"].split("/")[-1]: f["error"] for f in summary["failed"]}
    assert [lg["log"].split("/")[-1] for lg in summary["logs"]] == ["drive.bag"]  # the good one still imports
    assert "/imu/data" in errors["nan"] and "t=1700000002.500 s" in errors["nan"] and "NaN" in errors["nan"]
    assert "/imu/data" in errors["dup"] and "duplicated timestamp" in errors["dup"]
    assert "std_msgs/msg/String" in errors["type"] and "sensor_msgs/msg/Imu" in errors["type"]
    assert "corrupt.bag" in errors["corrupt.bag"]
    missing = import_logs([root / "drive.bag"], tmp_path / "out2",
                          TopicMap(TOPICS.imu, TOPICS.odom, "/no/camera"), log=lambda m: None)
    assert "topic /no/camera (image) is not in the log" in missing["failed"][0]["error"]


def test_cli_imports_with_a_mapping_file(imported, tmp_path, capsys):
    _, _, _, root = imported
    mapping = tmp_path / "topics.yaml"
    mapping.write_text("imu: /imu/data\nodom: /odom\nimage: /cam/compressed\njoints: /joint_states\n"
                       "wheel_joints: [front_left, front_right, rear_left, rear_right]\n")
    assert feelwm(["import", "ros", str(root / "drive.bag"), "--mapping", str(mapping), "--out",
                   str(tmp_path / "eps"), "--min-seconds", "3"]) == 0
    got = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert got["episodes"] == 1 and not got["failed"]
    summary = json.loads((tmp_path / "eps" / "import_summary.json").read_text())
    assert summary["logs"][0]["x_real_time"] > 0
    assert feelwm(["import", "ros", str(root / "drive.bag"), "--out", str(tmp_path / "x")]) == 2  # no topics
    mapping.write_text("imu: /a\nodom: /b\nimage: /c\ncamera: /d\n")
    assert feelwm(["import", "ros", str(root / "drive.bag"), "--mapping", str(mapping), "--out",
                   str(tmp_path / "y")]) == 2
    assert "unknown mapping keys ['camera']" in capsys.readouterr().err


def test_an_episode_of_ours_round_trips_through_the_importer(tmp_path):
    """Our episode MCAPs are ROS 2 logs with standard types: importing one gives back its samples and poses."""
    from feelwm_jax.data.mcap_io import write_episode
    from feelwm_jax.schema import WHEEL_JOINTS
    from recorded import make_record

    rec = make_record(8.0, seed=0)
    write_episode(tmp_path / "ep.mcap", rec)
    topics = TopicMap("/imu", "/odom", "/camera/image/compressed", "/joint_states", WHEEL_JOINTS)
    summary = import_logs([tmp_path / "ep.mcap"], tmp_path / "out", topics, ImportConfig(min_episode_s=3.0),
                          log=lambda m: None)
    assert not summary["failed"], summary["failed"]
    back = read_episode(tmp_path / "out" / summary["logs"][0]["episodes"][0]["file"])
    offset = int(round(float(back.meta["log_start_s"]) * 100)) - int(round(rec.sample_times[0] * 100))
    n = len(back.sample_times)
    np.testing.assert_allclose(back.samples, rec.samples[offset:offset + n], atol=2e-4)
    origin = np.array([float(v) for v in back.meta["position_offset_m"].split(",")])
    np.testing.assert_allclose(back.positions[:, :2] + origin[:2], rec.positions[offset:offset + n, :2], atol=1e-5)
    assert back.rgb.shape[1:] == (64, 64, 3) and len(back.frame_times) >= len(rec.frame_times) - 1
