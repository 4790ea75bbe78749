"""``feelwm import tartandrive``: TartanDrive 2.0 runs in their per-run folder layout (the "kitti" export of
castacks/tartan_drive_2.0, written by rosbag_to_dataset) into episode MCAPs.

One run folder holds one folder per modality with ``timestamps.txt`` (one epoch stamp in seconds per row, the
message's header stamp) and one array, and the camera as ``image_left_color.tar`` (or an extracted folder) of
``000000.png`` ... with its ``timestamps.txt``. What is read (``README``, "Real logs"):

=======================  ===================================================================================
folder / file            columns
=======================  ===================================================================================
``multisense_imu/imu``   [wx, wy, wz, ax, ay, az] (rad/s, m/s^2), no orientation (``--imu novatel_imu``)
``gps_odom/odometry``    [x, y, z, qx, qy, qz, qw, vx, vy, vz, wx, wy, wz]; the twist is taken as body-frame
                         (the ROS convention; the export does not say). ``--odom super_odom`` for the other
``wheel_rpm/encoder``    [front_left, front_right, rear_left, rear_right] in rpm -> rad/s
``image_left_color``     PNG frames written by OpenCV (BGR on disk), 1024 x 544
``traversability_cost``  ``float``: the hazard signal (``--hazard-threshold``), no failure events in the data
=======================  ===================================================================================

Wheel torques and depth are declared missing. The exporter fills a missing message by repeating the previous
row and its stamp; such repeated stamps are dropped here (so a fill becomes the gap it was, and splits the run
where it is longer than ``max_gap_s``). Hazards: every frame whose traversability cost (the maximum over the
frame period) exceeds the threshold becomes a ``hazard`` event, which ``build-dataset`` labels like a failure
(unsafe within the label interval before it).
"""

from __future__ import annotations

import io
import tarfile
from pathlib import Path

import numpy as np

from feelwm_jax.data import resample as rs
from feelwm_jax.data.import_ros import (
    ImportConfig,
    ImportLogError,
    Streams,
    decode_image,
    episodes_from_streams,
    run_imports,
)
from feelwm_jax.geometry import rpy_from_quat

IMU_FOLDERS = ("multisense_imu", "novatel_imu")
ODOM_FOLDERS = ("gps_odom", "super_odom", "tartanvo_odom")
IMAGE_NAME = "image_left_color"
RPM_TO_RAD_S = 2 * np.pi / 60


def _stream(run: Path, folder: str, array: str, columns: int | None) -> tuple[np.ndarray, np.ndarray]:
    """(times [N], values [N, C]) of ``run/folder``, rows with a repeated stamp (the exporter's fills) dropped."""
    d = run / folder
    for f in ("timestamps.txt", f"{array}.npy"):
        if not (d / f).exists():
            raise ImportLogError(f"{run}: {folder}/{f} is missing")
    times = np.loadtxt(d / "timestamps.txt", dtype=np.float64, ndmin=1)
    values = np.load(d / f"{array}.npy").astype(np.float64)
    values = values.reshape(len(values), -1)
    if len(times) != len(values):
        raise ImportLogError(f"{run}: {folder} has {len(times)} stamps for {len(values)} rows")
    if columns is not None and values.shape[1] != columns:
        raise ImportLogError(f"{run}: {folder}/{array}.npy has {values.shape[1]} columns, expected {columns}")
    keep = np.concatenate([[True], np.diff(times) != 0])  # a repeated stamp is a fill, not a message
    times, values = times[keep], values[keep]
    try:
        rs.check_stamps(times, f"{run}: {folder}")
    except ValueError as e:
        raise ImportLogError(str(e)) from e
    bad = ~np.all(np.isfinite(values), axis=1)
    if bad.any():
        i = int(np.argmax(bad))
        raise ImportLogError(f"{run}: {folder}, t={times[i]:.3f} s: non-finite value (NaN or inf)")
    return times, values


def _frames(run: Path, size: int):
    """(times [F], RGB frames [F, size, size, 3]) from ``image_left_color.tar`` or the extracted folder."""
    import cv2

    class _Png:  # decode_image's CompressedImage input
        format = "png"

        def __init__(self, data):
            self.data = data

    tar_path, folder = run / f"{IMAGE_NAME}.tar", run / IMAGE_NAME
    members: dict[str, bytes] = {}
    if folder.is_dir():
        members = {p.name: p.read_bytes() for p in folder.iterdir() if p.suffix in (".png", ".txt")}
    elif tar_path.exists():
        try:
            with tarfile.open(tar_path) as tar:
                for m in tar.getmembers():
                    name = m.name.rsplit("/", 1)[-1]  # members may carry a folder prefix
                    if m.isfile() and (name.endswith(".png") or name == "timestamps.txt"):
                        members[name] = tar.extractfile(m).read()
        except (tarfile.TarError, OSError, EOFError) as e:
            raise ImportLogError(f"{tar_path}: cannot read the image archive: {e}") from e
    else:
        raise ImportLogError(f"{run}: no {IMAGE_NAME}.tar or {IMAGE_NAME}/ folder")
    if "timestamps.txt" not in members:
        raise ImportLogError(f"{run}: {IMAGE_NAME} has no timestamps.txt: the frame times are unknown")
    times = np.loadtxt(io.BytesIO(members["timestamps.txt"]), dtype=np.float64, ndmin=1)
    names = sorted(n for n in members if n.endswith(".png"))  # 000000.png ... in row order
    if len(names) != len(times):
        raise ImportLogError(f"{run}: {IMAGE_NAME} has {len(names)} frames for {len(times)} stamps")
    keep = np.concatenate([[True], np.diff(times) != 0])
    images, reduce = [], 1
    for name, k in zip(names, keep, strict=True):
        if not k:
            continue
        try:
            img, side = decode_image(_Png(members[name]), "CompressedImage", size, reduce)
        except (ValueError, cv2.error) as e:
            raise ImportLogError(f"{run}: {IMAGE_NAME}/{name}: {e}") from e
        reduce = max((f for f in (2, 4, 8) if side // f >= size), default=1)
        images.append(img)
    times = times[keep]
    try:
        rs.check_stamps(times, f"{run}: {IMAGE_NAME}")
    except ValueError as e:
        raise ImportLogError(str(e)) from e
    return times, np.stack(images)


def read_run(run, cfg: ImportConfig | None = None, imu: str = "multisense_imu", odom: str = "gps_odom") -> Streams:
    """One run folder's streams (see the module doc for the columns)."""
    cfg = cfg or ImportConfig()
    run = Path(run)
    if not run.is_dir():
        raise ImportLogError(f"{run}: not a run folder")
    imu_t, imu_v = _stream(run, imu, "imu", None)
    if imu_v.shape[1] not in (6, 10):
        raise ImportLogError(f"{run}: {imu}/imu.npy has {imu_v.shape[1]} columns, expected 6 (w, a) or 10 (q, w, a)")
    rpy_imu = None
    if imu_v.shape[1] == 10:  # exported with orientation: [qx, qy, qz, qw, wx, wy, wz, ax, ay, az]
        rpy_imu = rpy_from_quat(imu_v[:, [3, 0, 1, 2]])
        imu_v = imu_v[:, 4:]
    odom_t, od = _stream(run, odom, "odometry", 13)
    odom_v = np.concatenate([od[:, 0:3], rpy_from_quat(od[:, [6, 3, 4, 5]]), od[:, 7:10]], 1)
    img_t, images = _frames(run, cfg.image_size)
    joints_t = joints = None
    if (run / "wheel_rpm").exists():
        joints_t, rpm = _stream(run, "wheel_rpm", "encoder", 4)
        joints = np.concatenate([rpm * RPM_TO_RAD_S, np.full_like(rpm, np.nan)], 1)  # no torques
    origin = float(np.floor(min(imu_t[0], odom_t[0], img_t[0])))
    topics = {"imu": f"{imu}/imu.npy [w, a]", "odom": f"{odom}/odometry.npy", "image": f"{IMAGE_NAME} png",
              "joints": "wheel_rpm/encoder.npy (rpm)" if joints is not None else None}
    return Streams(imu_t - origin, np.concatenate([imu_v[:, 3:6], imu_v[:, 0:3]], 1), rpy_imu, odom_t - origin,
                   odom_v, img_t - origin, images, None if joints_t is None else joints_t - origin, joints,
                   topics, origin)


def hazard_events(run: Path, st: Streams, rec, threshold: float) -> list[tuple[str, float]]:
    """("hazard", t) at each frame whose traversability cost, maximum over the frame period, exceeds
    ``threshold`` (episode time)."""
    t, cost = _stream(run, "traversability_cost", "float", None)
    t = t - st.origin_s
    start = float(rec.meta["log_start_s"]) - st.origin_s
    period = rec.frame_times[1] - rec.frame_times[0] if len(rec.frame_times) > 1 else 0.1
    out = []
    for ft in rec.frame_times:
        sel = (t > start + ft - period) & (t <= start + ft)
        if sel.any() and cost[sel, 0].max() > threshold:
            out.append(("hazard", float(ft)))
    return out


def import_runs(runs, out, cfg: ImportConfig | None = None, hazard_threshold: float | None = None,
                imu: str = "multisense_imu", odom: str = "gps_odom", log=print) -> dict:
    """Import every TartanDrive run folder (one ``<run>_<piece>.mcap`` per piece); a run that fails is listed and
    the rest go on. Writes and returns ``out/import_summary.json``."""
    from dataclasses import asdict

    cfg = cfg or ImportConfig()

    def convert(run):
        st = read_run(run, cfg, imu, odom)
        records, dropped = episodes_from_streams(st, cfg, str(run))
        for rec in records:
            rec.meta.update(importer="tartandrive2", world="tartandrive2")
            if hazard_threshold is not None:
                rec.failures = hazard_events(Path(run), st, rec, hazard_threshold)
                rec.meta["hazard_events"] = f"traversability_cost > {hazard_threshold:g}"
        return st, records, dropped

    header = {"format": "tartandrive2", "config": asdict(cfg), "imu": imu, "odom": odom,
              "hazard_threshold": hazard_threshold}
    return run_imports(runs, out, convert, header, log)
