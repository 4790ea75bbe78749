"""Episode MCAP files: written here, read back through the official ``mcap`` reader with the ROS 2 decoder.

No simulator: a synthetic EpisodeRecord in numpy with known values. Malformed files are made by writing a
bad record with ``validate=False`` or by copying a good file record by record with the plain mcap writer.
"""

import dataclasses
import json

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.writer import Writer as McapWriter
from mcap_ros2.decoder import DecoderFactory

from feelwm_jax.data import mcap_io
from feelwm_jax.data.mcap_io import EpisodeError, EpisodeRecord, read_episode, read_metadata, write_episode
from feelwm_jax.schema import WHEEL_JOINTS

S, F = 300, 30  # 3 s at 100 Hz; 10 Hz camera and control


def rotation_zyx(roll, pitch, yaw):
    """R = Rz(yaw) Ry(pitch) Rx(roll) [S, 3, 3], built from elementary rotations (independent of the module)."""
    c, s = np.cos, np.sin
    one, zero = np.ones_like(roll), np.zeros_like(roll)
    rx = np.stack([one, zero, zero, zero, c(roll), -s(roll), zero, s(roll), c(roll)], -1).reshape(-1, 3, 3)
    ry = np.stack([c(pitch), zero, s(pitch), zero, one, zero, -s(pitch), zero, c(pitch)], -1).reshape(-1, 3, 3)
    rz = np.stack([c(yaw), -s(yaw), zero, s(yaw), c(yaw), zero, zero, zero, one], -1).reshape(-1, 3, 3)
    return rz @ ry @ rx


def synthetic_record(seed: int = 0, failures=(("collision", 2.955),), end_reason="collision") -> EpisodeRecord:
    rng = np.random.default_rng(seed)
    samples = rng.normal(size=(S, 21)).astype(np.float32)
    samples[:, 9] = rng.uniform(-1.2, 1.2, S)  # roll
    samples[:, 10] = rng.uniform(-1.4, 1.4, S)  # pitch
    samples[:, 11] = rng.uniform(-3.1, 3.1, S)  # yaw
    rpy = samples[:, 9:12].astype(np.float64)
    world_vel = np.einsum("sij,sj->si", rotation_zyx(*rpy.T), samples[:, 6:9].astype(np.float64))
    samples[:, 20] = np.hypot(world_vel[:, 0], world_vel[:, 1])
    return EpisodeRecord(
        meta={"robot": "husky", "world": "offroad", "route": "park", "seed": "7"},
        sample_times=(np.arange(S) + 1) * 0.01, samples=samples, positions=rng.normal(size=(S, 3)),
        frame_times=(np.arange(F) + 1) * 0.1, rgb=rng.integers(0, 256, (F, 24, 32, 3), dtype=np.uint8),
        depth=rng.uniform(0.05, 30.0, (F, 24, 32)).astype(np.float32), action_times=np.arange(F) * 0.1,
        actions=rng.normal(size=(F, 4)).astype(np.float32), commands=rng.normal(size=(F, 2)).astype(np.float32),
        failures=list(failures), end_reason=end_reason)


@pytest.fixture(scope="module")
def good(tmp_path_factory):
    rec = synthetic_record()
    path = write_episode(tmp_path_factory.mktemp("mcap") / "episode_00000.mcap", rec)
    return rec, path


def test_official_reader_sees_standard_topics_counts_and_rates(good):
    rec, path = good
    with open(path, "rb") as f:
        reader = make_reader(f, validate_crcs=True, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        assert reader.get_header().profile == "ros2"
        counts = {summary.channels[c].topic: n for c, n in summary.statistics.channel_message_counts.items()}
        types = {c.topic: summary.schemas[c.schema_id].name for c in summary.channels.values()}
        encodings = {c.message_encoding for c in summary.channels.values()}
        times: dict[str, list[int]] = {}
        decoded = {}
        for _, channel, message, msg in reader.iter_decoded_messages():
            times.setdefault(channel.topic, []).append(message.log_time)
            decoded.setdefault(channel.topic, msg)
            assert not hasattr(msg, "header") or msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec == \
                message.log_time
    assert types == mcap_io.TOPICS and encodings == {"cdr"}
    assert counts == {"/imu": S, "/joint_states": S, "/odom": S, "/camera/image/compressed": F,
                      "/camera/depth/compressed": F, "/cmd/pose_change": F, "/cmd_vel": F, "/events": 2}
    for topic, hz in (("/imu", 100), ("/joint_states", 100), ("/odom", 100), ("/camera/image/compressed", 10),
                      ("/camera/depth/compressed", 10), ("/cmd_vel", 10)):
        assert np.all(np.diff(times[topic]) == 10**9 // hz), topic
    imu, odom, joints = decoded["/imu"], decoded["/odom"], decoded["/joint_states"]
    assert odom.header.frame_id == "odom" and odom.child_frame_id == "base_link"
    assert list(joints.name) == list(WHEEL_JOINTS)
    np.testing.assert_allclose([imu.linear_acceleration.x, imu.angular_velocity.z], rec.samples[0, [0, 5]])
    np.testing.assert_allclose(joints.effort, rec.samples[0, 16:20])
    act = decoded["/cmd/pose_change"]
    assert act.layout.dim[0].label == "dx,dy,dpsi,dt" and act.layout.dim[0].size == 4
    assert decoded["/camera/depth/compressed"].format == mcap_io.DEPTH_FORMAT
    events = [json.loads(e) for e in [decoded["/events"].data]]
    assert events[0] == {"kind": "collision", "time": 2.955}
    meta = {m.name: m.metadata for m in make_reader(open(path, "rb")).iter_metadata()}
    assert meta["episode"]["robot"] == "husky" and meta["episode"]["end_reason"] == "collision"


def test_round_trip_is_exact(good):
    rec, path = good
    back = read_episode(path)
    ns = lambda t: np.round(np.asarray(t) * 1e9).astype(np.int64)
    np.testing.assert_array_equal(ns(back.sample_times), ns(rec.sample_times))
    # Directly stored channels (acc, gyro, body velocity, wheel speeds and torques) come back bit-exact.
    direct = [i for i in range(21) if i not in (9, 10, 11, 20)]
    np.testing.assert_array_equal(back.samples[:, direct], rec.samples[:, direct])
    # Roll/pitch/yaw from the quaternion, ground speed recomputed from orientation and body velocity.
    np.testing.assert_allclose(back.samples[:, 9:12], rec.samples[:, 9:12], atol=1e-5, rtol=0)
    np.testing.assert_allclose(back.samples[:, 20], rec.samples[:, 20], atol=1e-5, rtol=1e-5)
    np.testing.assert_array_equal(back.positions, rec.positions)
    np.testing.assert_array_equal(back.rgb, rec.rgb)
    assert back.depth.dtype == np.float32 and np.abs(back.depth - rec.depth).max() <= 0.5e-3 + 1e-6  # 1 mm steps
    np.testing.assert_array_equal(ns(back.frame_times), ns(rec.frame_times))
    np.testing.assert_array_equal(ns(back.action_times), ns(rec.action_times))
    np.testing.assert_array_equal(back.actions, rec.actions)
    np.testing.assert_array_equal(back.commands, rec.commands)
    assert back.failures == [("collision", 2.955)] and back.end_reason == "collision"
    assert back.meta["seed"] == "7" and back.meta["route"] == "park" and back.meta["num_samples"] == str(S)
    assert read_metadata(path) == back.meta


def legged_record(seed: int = 1) -> EpisodeRecord:
    """A synthetic legged (anymal) episode: 65 channels, the joints' positions, velocities, efforts, 0/1
    foot contacts and foot velocities."""
    from feelwm_jax.schema import ANYMAL

    base = synthetic_record(seed, failures=(("fall", 2.5),), end_reason="fall")
    rng = np.random.default_rng(seed)
    c = len(ANYMAL.proprio_channels)
    samples = rng.normal(size=(S, c)).astype(np.float32)
    samples[:, :12] = base.samples[:, :12]  # the IMU, velocity and attitude as the wheeled record's
    c0 = ANYMAL.index("contact_LF")
    samples[:, c0:c0 + 4] = rng.integers(0, 2, (S, 4))
    rpy = samples[:, 9:12].astype(np.float64)
    world_vel = np.einsum("sij,sj->si", rotation_zyx(*rpy.T), samples[:, 6:9].astype(np.float64))
    samples[:, -1] = np.hypot(world_vel[:, 0], world_vel[:, 1])
    return EpisodeRecord(**{**base.__dict__, "samples": samples, "meta": {**base.meta, "robot": "anymal"}})


def test_legged_round_trip_is_exact(tmp_path):
    from feelwm_jax.schema import ANYMAL

    rec = legged_record()
    path = write_episode(tmp_path / "episode_00000.mcap", rec)
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        types = {c.topic: reader.get_summary().schemas[c.schema_id].name
                 for c in reader.get_summary().channels.values()}
        joints = next(m for _, ch, _, m in reader.iter_decoded_messages() if ch.topic == "/joint_states")
    assert types == mcap_io.episode_topics("anymal") and "/foot_velocities" in types
    assert list(joints.name) == list(ANYMAL.joints) and len(joints.position) == 12
    back = read_episode(path)
    direct = [i for i in range(len(ANYMAL.proprio_channels)) if i not in (9, 10, 11, 64)]
    np.testing.assert_array_equal(back.samples[:, direct], rec.samples[:, direct])
    np.testing.assert_allclose(back.samples[:, 64], rec.samples[:, 64], atol=1e-5, rtol=1e-5)
    assert back.failures == [("fall", 2.5)] and back.meta["robot"] == "anymal"
    # A legged file whose metadata says husky is refused at its joints.
    wrong = EpisodeRecord(**{**rec.__dict__, "meta": {**rec.meta, "robot": "husky"}})
    with pytest.raises(EpisodeError, match="channels|samples"):
        write_episode(tmp_path / "episode_00001.mcap", wrong)


def test_msgdefs_are_the_standard_layouts():
    text = mcap_io.msgdef_text("nav_msgs/msg/Odometry")
    assert text.startswith("std_msgs/Header header\nstring child_frame_id\n")
    for dep in ("std_msgs/Header", "builtin_interfaces/Time", "geometry_msgs/PoseWithCovariance",
                "geometry_msgs/Pose", "geometry_msgs/Point", "geometry_msgs/Quaternion",
                "geometry_msgs/TwistWithCovariance", "geometry_msgs/Twist", "geometry_msgs/Vector3"):
        assert f"\nMSG: {dep}\n" in text, dep
    assert "float64[9] orientation_covariance" in mcap_io.msgdef_text("sensor_msgs/msg/Imu")


def test_episode_without_failure_keeps_an_events_topic(tmp_path):
    path = write_episode(tmp_path / "e.mcap", synthetic_record(1, failures=(), end_reason="timeout"))
    back = read_episode(path)
    assert back.failures == [] and back.end_reason == "timeout"


def test_failure_at_the_last_sample_with_float32_noise(tmp_path):
    """The sim's float32 clock can put a failure a few ns past the last sample: still a valid file."""
    t = float(np.float32(3.0000002))
    assert t > 3.0
    back = read_episode(write_episode(tmp_path / "e.mcap", synthetic_record(2, failures=(("rollover", t),),
                                                                            end_reason="rollover")))
    assert back.failures == [("rollover", t)] and back.end_reason == "rollover"
    with pytest.raises(EpisodeError, match="rollover failure outside the episode"):
        write_episode(tmp_path / "late.mcap", synthetic_record(2, failures=(("rollover", 4.0),)))


# -------------------------------------------------------------------------------- temp-then-rename


def test_crash_mid_write_leaves_no_episode_file(tmp_path, monkeypatch):
    real_png, calls, seen = mcap_io._png, [0], {}

    def crashing_png(img):
        calls[0] += 1
        if calls[0] == 20:  # half-way through the frames: look at the folder, then die
            seen["names"] = sorted(p.name for p in tmp_path.iterdir())
            raise KeyboardInterrupt("simulated crash")
        return real_png(img)

    monkeypatch.setattr(mcap_io, "_png", crashing_png)
    with pytest.raises(KeyboardInterrupt):
        write_episode(tmp_path / "episode_00003.mcap", synthetic_record())
    # While writing, only the temporary name existed: a hard crash at that moment leaves nothing that counts.
    assert len(seen["names"]) == 1 and seen["names"][0].startswith(".episode_00003.mcap.")
    assert seen["names"][0].endswith(mcap_io.TMP_SUFFIX)
    assert list(tmp_path.glob("*.mcap")) == [] and list(tmp_path.iterdir()) == []  # and the temp is gone
    monkeypatch.setattr(mcap_io, "_png", real_png)
    write_episode(tmp_path / "episode_00003.mcap", synthetic_record())
    assert [p.name for p in tmp_path.iterdir()] == ["episode_00003.mcap"]


def test_stale_temp_files_do_not_count(tmp_path):
    from feelwm_jax.data.collect import CollectError, existing_episodes, scan_folder

    stale = tmp_path / ".episode_00001.mcap.123.tmp"
    stale.write_bytes(b"\x89MCAP0\r\n partial")
    assert existing_episodes(tmp_path) == {}
    assert scan_folder(tmp_path, "husky", "park", 3.0) == ({}, 1) and not stale.exists()  # removed on resume
    write_episode(tmp_path / "episode_00000.mcap", synthetic_record())
    assert list(existing_episodes(tmp_path)) == [0]
    with pytest.raises(CollectError, match="episode_00000.mcap was collected with"):  # foreign settings
        scan_folder(tmp_path, "husky", "park", 3.0)
    rec = synthetic_record()
    write_episode(tmp_path / "episode_00000.mcap",
                  dataclasses.replace(rec, meta={**rec.meta, "start": "park", "episode_seconds": "3"}))
    assert list(scan_folder(tmp_path, "husky", "park", 3.0)[0]) == [0]  # no policy_config: line offset 0
    with pytest.raises(CollectError, match="'line_offset': '2.5'"):  # a resume must not mix the two
        scan_folder(tmp_path, "husky", "park", 3.0, line_offset=2.5)
    with pytest.raises(CollectError, match="'start_yaw': '3.1'"):  # nor two start-heading spreads
        scan_folder(tmp_path, "husky", "park", 3.0, start_yaw=3.1)
    meta = {**rec.meta, "start": "park", "episode_seconds": "3", "env_config": json.dumps({"start_noise_yaw": 3.1})}
    write_episode(tmp_path / "episode_00000.mcap", dataclasses.replace(rec, meta=meta))
    assert list(scan_folder(tmp_path, "husky", "park", 3.0, start_yaw=3.1)[0]) == [0]


# ------------------------------------------------------------------------------------------ bad input


def _copy(src, dst, keep=lambda topic, index: True, drop_topics=()):
    """Copy an MCAP record by record with the plain mcap writer, leaving out messages or whole topics."""
    with open(src, "rb") as f, open(dst, "wb") as g:
        reader = make_reader(f)
        summary = reader.get_summary()
        w = McapWriter(g)
        w.start(profile="ros2", library="test")
        sid = {s.id: w.register_schema(s.name, s.encoding, s.data) for s in summary.schemas.values()}
        cid = {c.id: w.register_channel(c.topic, c.message_encoding, sid[c.schema_id])
               for c in summary.channels.values() if c.topic not in drop_topics}
        index: dict[str, int] = {}
        for _, channel, message in reader.iter_messages(log_time_order=False):
            i = index[channel.topic] = index.get(channel.topic, -1) + 1
            if channel.topic in drop_topics or not keep(channel.topic, i):
                continue
            w.add_message(cid[channel.id], message.log_time, message.data, message.publish_time)
        for m in make_reader(open(src, "rb")).iter_metadata():
            w.add_metadata(m.name, m.metadata)
        w.finish()
    return dst


def _raises(path, topic, time_s=None, match=None) -> EpisodeError:
    with pytest.raises(EpisodeError) as info:
        read_episode(path)
    e = info.value
    assert str(path) in str(e) and e.topic == topic and f"topic {topic}" in str(e), str(e)
    if time_s is not None:
        assert e.time_s == pytest.approx(time_s, abs=1e-9) and f"t={time_s:.3f} s" in str(e), str(e)
    if match is not None:
        assert match in str(e), str(e)
    return e


def test_truncated_file(good, tmp_path):
    _, path = good
    data = path.read_bytes()
    for frac in (0.5, 0.9, 0.999):
        cut = tmp_path / f"cut_{frac}.mcap"
        cut.write_bytes(data[: int(len(data) * frac)])
        with pytest.raises(EpisodeError) as info:
            read_episode(cut)
        e = info.value
        assert str(cut) in str(e) and "truncated or corrupt" in str(e)
        assert e.topic in mcap_io.TOPICS and 0 < e.time_s <= 3.0, str(e)  # the last intact message
        with pytest.raises(EpisodeError):
            read_metadata(cut)


def test_corrupt_bytes(good, tmp_path):
    _, path = good
    data = bytearray(path.read_bytes())
    i = int(len(data) * 0.7)
    data[i:i + 64] = bytes(64)
    bad = tmp_path / "corrupt.mcap"
    bad.write_bytes(bytes(data))
    with pytest.raises(EpisodeError) as info:
        read_episode(bad)
    e = info.value
    assert str(bad) in str(e) and "corrupt" in str(e) and e.topic in mcap_io.TOPICS and e.time_s > 0, str(e)


def test_not_an_mcap(tmp_path):
    p = tmp_path / "junk.mcap"
    p.write_bytes(b"not an mcap file at all")
    with pytest.raises(EpisodeError, match="junk.mcap.*truncated or corrupt"):
        read_episode(p)


@pytest.mark.parametrize("topic", ["/odom", "/joint_states", "/camera/depth/compressed", "/events"])
def test_missing_topic(good, tmp_path, topic):
    _, path = good
    bad = _copy(path, tmp_path / "missing.mcap", drop_topics=(topic,))
    e = _raises(bad, topic, match="missing topic")
    assert "spans t=0.000..3.000 s" in str(e)


def test_non_monotonic_and_duplicated_timestamps(tmp_path):
    rec = synthetic_record()
    rec.sample_times[[100, 101]] = rec.sample_times[[101, 100]]
    write_episode(tmp_path / "swap.mcap", rec, validate=False)
    _raises(tmp_path / "swap.mcap", "/imu", 1.01, match="non-monotonic timestamp (previous message at t=1.020 s)")
    rec = synthetic_record()
    rec.frame_times[7] = rec.frame_times[6]
    write_episode(tmp_path / "dup.mcap", rec, validate=False)
    _raises(tmp_path / "dup.mcap", "/camera/image/compressed", 0.7, match="duplicated timestamp")
    with pytest.raises(EpisodeError, match="duplicated"):
        write_episode(tmp_path / "refused.mcap", rec)  # the writer refuses it by default
    assert not (tmp_path / "refused.mcap").exists()


@pytest.mark.parametrize("value", [np.nan, np.inf, -np.inf])
def test_non_finite_imu(tmp_path, value):
    rec = synthetic_record()
    rec.samples[50, 2] = value  # acc_z of the sample at t = 0.51 s
    write_episode(tmp_path / "nan.mcap", rec, validate=False)
    _raises(tmp_path / "nan.mcap", "/imu", 0.51, match="non-finite")
    with pytest.raises(EpisodeError, match="non-finite"):
        write_episode(tmp_path / "refused.mcap", rec)


def test_mismatched_counts_between_100hz_topics(good, tmp_path):
    _, path = good
    bad = _copy(path, tmp_path / "drop.mcap", keep=lambda topic, i: not (topic == "/joint_states" and i == 149))
    _raises(bad, "/joint_states", 1.5, match="299 messages against 300 on /imu")


def test_gap_in_the_100hz_stream(good, tmp_path):
    _, path = good
    gone = ("/imu", "/joint_states", "/odom")
    bad = _copy(path, tmp_path / "gap.mcap", keep=lambda topic, i: not (topic in gone and i == 200))
    _raises(bad, "/imu", 2.02, match="gap of 20.0 ms")


def test_collect_refuses_a_start_heading_spread_past_pi(tmp_path):
    from feelwm_jax.data.collect import CollectError, collect

    with pytest.raises(CollectError, match=r"start_yaw must lie in \[0, pi\]"):
        collect(tmp_path, 1, 3.0, route="park", start_yaw=4.0)
    assert not list(tmp_path.glob("*.mcap"))  # refused before anything is compiled or written
