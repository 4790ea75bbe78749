"""Planar and 3-D geometry every stage shares: body-frame pose changes, quaternions and ZYX Euler angles,
and polylines (closest point, arc length). Each function takes numpy or jax.numpy arrays through ``xp``
(default numpy), so the jitted simulator, the dataset sampler, the log importers and the metrics use one
definition. Quaternions are (w, x, y, z); numpy inputs to the quaternion functions are computed in float64.
"""

from __future__ import annotations

import numpy as np


def wrap_angle(a, xp=np):
    """Angles wrapped to [-pi, pi)."""
    return (a + np.pi) % (2 * np.pi) - np.pi


# ----------------------------------------------------------------------------------------------- poses


def pose_change(p0, p1, xp=np):
    """Body-frame (dx, dy, dpsi) taking pose p0 = (x, y, yaw) to p1, for arrays [..., 3] (the action's
    definition: the sampler, the importers and the closed loop's context actions all build it here)."""
    d = p1[..., :2] - p0[..., :2]
    c, s = xp.cos(p0[..., 2]), xp.sin(p0[..., 2])
    dpsi = wrap_angle(p1[..., 2] - p0[..., 2], xp)
    return xp.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1], dpsi], -1)


def integrate_pose_changes(p0: np.ndarray, changes: np.ndarray) -> np.ndarray:
    """Inverse of ``pose_change`` along a sequence: poses [K + 1, 3] from a start pose and K changes."""
    poses = [np.asarray(p0, np.float64)]
    for dx, dy, dpsi in changes[:, :3]:
        x, y, yaw = poses[-1]
        c, s = np.cos(yaw), np.sin(yaw)
        poses.append(np.array([x + c * dx - s * dy, y + s * dx + c * dy, yaw + dpsi]))
    return np.stack(poses)


# ----------------------------------------------------------------------------------------- rotations


def _as_float(x, xp):
    return np.asarray(x, np.float64) if xp is np else x


def quat_from_rpy(rpy, xp=np):
    """(w, x, y, z) [..., 4] from ZYX roll, pitch, yaw [..., 3]."""
    rpy = _as_float(rpy, xp)
    cr, sr = xp.cos(rpy[..., 0] / 2), xp.sin(rpy[..., 0] / 2)
    cp, sp = xp.cos(rpy[..., 1] / 2), xp.sin(rpy[..., 1] / 2)
    cy, sy = xp.cos(rpy[..., 2] / 2), xp.sin(rpy[..., 2] / 2)
    return xp.stack([cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy, cr * sp * cy + sr * cp * sy,
                     cr * cp * sy - sr * sp * cy], axis=-1)


def rpy_from_quat(q, xp=np):
    """ZYX (roll, pitch, yaw) [..., 3] of quaternions [..., 4]."""
    q = _as_float(q, xp)
    w, x, y, z = (q[..., i] for i in range(4))
    roll = xp.arctan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = xp.arcsin(xp.clip(2 * (w * y - z * x), -1.0, 1.0))
    yaw = xp.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return xp.stack([roll, pitch, yaw], axis=-1)


def rotate_body_to_world(q, v, xp=np):
    """Body-frame vectors v [..., 3] rotated into the world frame by quaternions q [..., 4]."""
    w, u = q[..., :1], q[..., 1:]
    return v + 2.0 * xp.cross(u, xp.cross(u, v) + w * v)


def up_z_from_quat(q):
    """z component of the body's up axis in the world frame (1 upright, 0 on its side)."""
    x, y = q[..., 1], q[..., 2]
    return 1 - 2 * (x * x + y * y)


def ground_speed(q, vel_body, xp=np):
    """Horizontal speed of a body-frame velocity [..., 3] at orientation q [..., 4] (the proprio channel)."""
    world = rotate_body_to_world(q, vel_body, xp)
    return xp.hypot(world[..., 0], world[..., 1])


# ----------------------------------------------------------------------------------------- polylines


def _segments(points, n, xp):
    """Segment starts and directions [K-1, 2], lengths [K-1] and which are real [K-1] (the first n - 1 of a
    polyline padded to K points; all when n is None)."""
    a, d = points[:-1], points[1:] - points[:-1]
    seg_len = xp.sqrt(xp.sum(d * d, -1))
    k = points.shape[0] - 1
    valid = xp.arange(k) < (k if n is None else n - 1)
    return a, d, seg_len, valid


def project_on_polyline(points, p, n=None, xp=np):
    """Closest points of a polyline to p [..., 2]. points [K, 2], of which the first ``n`` are real (None:
    all). Returns (arc length [...], segment index [...], distance [...])."""
    a, d, seg_len, valid = _segments(points, n, xp)
    rel = p[..., None, :] - a  # [..., K-1, 2]
    t = xp.clip(xp.sum(rel * d, -1) / xp.maximum(seg_len**2, 1e-12), 0.0, 1.0)
    proj = a + t[..., None] * d
    dist = xp.where(valid, xp.sqrt(xp.sum((proj - p[..., None, :]) ** 2, -1)), xp.inf)
    i = xp.argmin(dist, axis=-1)
    cum = xp.concatenate([xp.zeros(1), xp.cumsum(xp.where(valid, seg_len, 0.0))])

    def take(x):
        return xp.take_along_axis(x, i[..., None], axis=-1)[..., 0]

    return cum[i] + take(t) * seg_len[i], i, take(dist)


def point_at_arclength(points, s, n=None, xp=np):
    """The point at arc length s along the polyline (clamped to its ends), and the segment heading there."""
    a, d, seg_len, valid = _segments(points, n, xp)
    seg_len = xp.where(valid, seg_len, 0.0)
    cum = xp.concatenate([xp.zeros(1), xp.cumsum(seg_len)])
    s = xp.clip(s, 0.0, cum[-1])
    last = points.shape[0] - 2 if n is None else xp.maximum(n - 2, 0)
    i = xp.clip(xp.searchsorted(cum, s, side="right") - 1, 0, last)
    t = (s - cum[i]) / xp.maximum(seg_len[i], 1e-9)
    return a[i] + t * d[i], xp.arctan2(d[i, 1], d[i, 0])


def polyline_length(points, n=None, xp=np):
    _, _, seg_len, valid = _segments(points, n, xp)
    return xp.sum(xp.where(valid, seg_len, 0.0))
