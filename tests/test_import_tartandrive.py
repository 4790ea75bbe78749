"""``feelwm import tartandrive``: a TartanDrive 2.0 run folder written here in the exporter's layout (per-modality
``timestamps.txt`` + ``.npy``, the camera as a tar of PNGs), and the values that come out."""

import io
import json
import tarfile

import cv2
import numpy as np
import pytest

from feelwm_jax.cli import main as feelwm
from feelwm_jax.data.dataset import build_dataset
from feelwm_jax.data.import_tartandrive import RPM_TO_RAD_S, import_runs
from feelwm_jax.data.mcap_io import read_episode
from feelwm_jax.geometry import integrate_pose_changes
from feelwm_jax.schema import PROPRIO_CHANNELS
from recorded import true_pose

CH = {n: i for i, n in enumerate(PROPRIO_CHANNELS)}
T0 = 1_698_000_000.0  # epoch stamps, as the exporter writes them
EAST, NORTH = 589_000.0, 4_477_000.0  # UTM-like positions


def _save(run, folder, array, times, values):
    (run / folder).mkdir(parents=True, exist_ok=True)
    np.savetxt(run / folder / "timestamps.txt", T0 + np.asarray(times))
    np.save(run / folder / f"{array}.npy", np.asarray(values, np.float32 if array != "odometry" else np.float64))


def write_run(run, seconds=16.0, fill=(9.0, 9.5), tar_stamps=True, image_folder=False):
    """A drive along ``recorded.true_pose``; in ``fill`` every stream repeats its last row and stamp (the
    exporter's fill of missing messages); traversability cost 0.9 in [5, 6) s, else 0.1."""
    rng = np.random.default_rng(0)

    def stamps(hz):
        t = np.arange(0.0, seconds, 1 / hz) + rng.uniform(0, 0.1 / hz, int(np.ceil(seconds * hz)))
        if fill is not None:  # repeat the last stamp before the fill
            inside = (t >= fill[0]) & (t < fill[1])
            t[inside] = t[np.argmax(inside) - 1]
        return t

    t = stamps(400)
    imu = np.zeros((len(t), 6))
    imu[:, 2], imu[:, 5] = 0.2, 9.81 + 0.4 * np.sin(2 * np.pi * 11 * t)
    _save(run, "multisense_imu", "imu", t, imu)
    t = stamps(50)
    pose = true_pose(t)
    odom = np.zeros((len(t), 13))
    odom[:, 0], odom[:, 1] = EAST + pose[:, 0], NORTH + pose[:, 1]
    odom[:, 5], odom[:, 6] = np.sin(pose[:, 2] / 2), np.cos(pose[:, 2] / 2)
    odom[:, 7], odom[:, 12] = 0.6, 0.2
    _save(run, "gps_odom", "odometry", t, odom)
    t = stamps(50)
    _save(run, "wheel_rpm", "encoder", t, np.tile([34.0, 35.0, 36.0, 37.0], (len(t), 1)))
    t = stamps(100)
    _save(run, "traversability_cost", "float", t, np.where((t >= 5.0) & (t < 6.0), 0.9, 0.1))
    t = stamps(10)
    pngs = []
    for i in range(len(t)):
        img = np.full((544, 1024, 3), 40, np.uint8)
        img[:, 400:624, 2] = 220  # red in OpenCV's BGR: the centre of the frame
        img[:, :, 1] = (i * 7) % 255
        pngs.append(cv2.imencode(".png", img)[1].tobytes())
    stamps_txt = io.BytesIO()
    np.savetxt(stamps_txt, T0 + t)
    if image_folder:
        (run / "image_left_color").mkdir()
        for i, b in enumerate(pngs):
            (run / "image_left_color" / f"{i:06d}.png").write_bytes(b)
        (run / "image_left_color" / "timestamps.txt").write_bytes(stamps_txt.getvalue())
    else:
        with tarfile.open(run / "image_left_color.tar", "w") as tar:
            members = [(f"image_left_color/{i:06d}.png", b) for i, b in enumerate(pngs)]
            if tar_stamps:
                members.append(("image_left_color/timestamps.txt", stamps_txt.getvalue()))
            for name, data in members[::-1]:  # members out of order, with a folder prefix
                info = tarfile.TarInfo(name)
                info.size = len(data)
                tar.addfile(info, io.BytesIO(data))
    return run


@pytest.fixture(scope="module")
def imported(tmp_path_factory):
    root = tmp_path_factory.mktemp("runs")
    run = write_run(root / "gupta_2023-09-14-11-12-19")
    out = tmp_path_factory.mktemp("eps")
    return run, out, import_runs([run], out, hazard_threshold=0.5, log=lambda m: None)


def test_a_run_imports_with_its_values(imported):
    run, out, summary = imported
    assert not summary["failed"], summary["failed"]
    eps = summary["logs"][0]["episodes"]
    assert len(eps) == 2  # the exporter's 0.5 s fill is a gap: the run splits there
    assert set(summary["logs"][0]["missing_channels"]) == {f"wheel_trq_{w}" for w in ("fl", "fr", "rl", "rr")}
    rec = read_episode(out / eps[0]["file"])
    start = float(rec.meta["log_start_s"]) - T0
    assert rec.sample_times[-1] + start < 9.0 and rec.meta["importer"] == "tartandrive2"
    assert abs(rec.samples[:, CH["acc_z"]].mean() - 9.81) < 0.01  # 400 Hz onto 100 Hz keeps the mean
    np.testing.assert_allclose(rec.samples[:, CH["gyro_z"]], 0.2, atol=1e-6)
    np.testing.assert_allclose(rec.samples[:, CH["wheel_vel_rl"]], 36.0 * RPM_TO_RAD_S, rtol=1e-6)
    np.testing.assert_allclose(rec.samples[:, CH["ground_speed"]], 0.6, atol=1e-4)
    offset = np.array([float(v) for v in rec.meta["position_offset_m"].split(",")])
    assert abs(offset[0] - EAST) < 10 and abs(rec.positions[0]).max() < 1e-6  # map coordinates kept apart
    np.testing.assert_allclose(rec.positions[:, 0] + offset[0] - EAST, true_pose(start + rec.sample_times)[:, 0],
                               atol=1e-3)
    p0 = true_pose(np.array([start + rec.frame_times[0]]))[0]
    np.testing.assert_allclose(integrate_pose_changes(p0, rec.actions)[:, :2],
                               true_pose(start + rec.frame_times)[:, :2], atol=3e-3)
    assert rec.rgb[:, 32, 32, 0].mean() > 200 and rec.rgb[:, 32, 32, 2].mean() < 60  # BGR on disk -> RGB
    hazards = [t + start for k, t in rec.failures]
    assert hazards and all(k == "hazard" for k, _ in rec.failures)
    assert min(hazards) >= 5.0 - 1e-6 and max(hazards) <= 6.1 + 1e-6 and len(hazards) >= 9


def test_hazard_events_become_dataset_labels(imported, tmp_path):
    _, out, _ = imported
    manifest = build_dataset(out, tmp_path / "ds", "patch_dct", encoder_options={"grid": 2, "dim": 16},
                             val_fraction=0.0, log=lambda m: None)
    assert manifest["positive_fraction_train"] > 0.05  # unsafe within 1 s before each hazard frame
    assert "wheel_trq_fl" in manifest["missing_channels"] and "slip" in manifest["target_names"]
    assert len(manifest["proprio_channels"]) == 17


def test_bad_runs_are_named_and_the_batch_goes_on(imported, tmp_path):
    run, _, _ = imported
    no_stamps = write_run(tmp_path / "no_stamps", seconds=8.0, fill=None, tar_stamps=False)
    folder = write_run(tmp_path / "folder", seconds=8.0, fill=None, image_folder=True)
    broken = write_run(tmp_path / "broken", seconds=8.0, fill=None)
    np.save(broken / "gps_odom" / "odometry.npy", np.zeros((5, 7)))
    nan = write_run(tmp_path / "nan", seconds=8.0, fill=None)
    imu = np.load(nan / "multisense_imu" / "imu.npy")
    imu[1000, 3] = np.nan
    np.save(nan / "multisense_imu" / "imu.npy", imu)
    summary = import_runs([no_stamps, folder, broken, nan, tmp_path / "nowhere"], tmp_path / "out",
                          log=lambda m: None)
    errors = {f["log"].split("/")[-1]: f["error"] for f in summary["failed"]}
    assert [g["log"].split("/")[-1] for g in summary["logs"]] == ["folder"]  # an extracted image folder works
    assert "image_left_color has no timestamps.txt" in errors["no_stamps"]
    assert "gps_odom" in errors["broken"]
    assert "multisense_imu" in errors["nan"] and "NaN" in errors["nan"]
    assert "not a run folder" in errors["nowhere"]


def test_cli(imported, tmp_path, capsys):
    run, _, _ = imported
    assert feelwm(["import", "tartandrive", str(run), "--out", str(tmp_path / "eps"), "--hazard-threshold",
                   "0.5"]) == 0
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1])["episodes"] == 2
    assert feelwm(["import", "tartandrive", str(tmp_path / "nowhere"), "--out", str(tmp_path / "x")]) == 2
