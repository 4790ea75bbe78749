"""Low-level control and polyline geometry, in jax (per world; vmap over worlds).

The planner speaks in body-frame pose changes (dx, dy, dpsi) over dt. Pure pursuit turns one into a
linear and angular velocity: the arc from the robot to (dx, dy) has curvature 2 dy / (dx^2 + dy^2), and is
driven in dt. Skid-steer kinematics then give wheel speeds. Limits are applied to (v, omega), curvature
kept where the speed limit binds.
"""

from __future__ import annotations

from dataclasses import dataclass

import jax.numpy as jnp


@dataclass(frozen=True)
class ControlConfig:
    v_max: float = 1.0  # m/s (Husky top speed)
    omega_max: float = 1.0  # rad/s
    wheel_radius: float = 0.165
    track: float = 0.555  # wheel centre to centre, m
    # Skid-steer scrubbing makes the robot turn several times slower than ideal differential drive, and
    # how much slower depends on the rate and the ground. So the yaw rate is closed around the gyro at
    # 100 Hz: a feedforward effective-track factor plus PI feedback on the yaw-rate error.
    track_scale: float = 3.0
    yaw_kp: float = 2.0
    yaw_ki: float = 6.0
    yaw_integral_max: float = 1.0  # rad: anti-windup bound on the integral of the yaw-rate error
    wheel_speed_max: float = 8.0  # rad/s, the actuators' ctrlrange
    action_max_xy: float = 5.0  # m: |dx|, |dy| beyond this count as out of range and are clipped
    action_dt_range: tuple[float, float] = (0.05, 5.0)


def sanitize_action(action, cfg: ControlConfig):
    """Replace non-finite actions by a stop and clip out-of-range ones. Returns (action, n_bad): n_bad is 1
    when anything had to be changed, so the env can count it without propagating NaN into the physics."""
    finite = jnp.all(jnp.isfinite(action))
    safe = jnp.where(finite, action, jnp.array([0.0, 0.0, 0.0, 0.1], action.dtype))
    lo = jnp.array([-cfg.action_max_xy, -cfg.action_max_xy, -jnp.pi, cfg.action_dt_range[0]], action.dtype)
    hi = jnp.array([cfg.action_max_xy, cfg.action_max_xy, jnp.pi, cfg.action_dt_range[1]], action.dtype)
    clipped = jnp.clip(safe, lo, hi)
    bad = jnp.logical_or(~finite, jnp.any(clipped != safe))
    return clipped, bad.astype(jnp.int32)


def pose_change_to_twist(action, cfg: ControlConfig):
    """The twist (v, omega) of the arc that turns by the action's dpsi and advances by its dx in dt: the
    exact inverse of ``twist_to_pose_change``. The lateral dy is not commanded (a skid steer cannot
    slide; on an arc it follows from dx and dpsi), so a planner's candidate turns by the heading change
    the world model was asked about, whatever its dy. Returns (v, omega) with limits applied."""
    dx, dpsi, dt = action[0], action[2], action[3]
    half = 0.5 * dpsi
    # dx = v dt sinc(dpsi / 2) cos(dpsi / 2); |dpsi| <= pi after sanitize_action, so the factor is >= 0.
    along = jnp.maximum(jnp.sinc(half / jnp.pi) * jnp.cos(half), 0.05)
    v = dx / (dt * along)
    omega = dpsi / dt
    # Speed limit: scale both so the arc (curvature) is kept.
    scale = jnp.minimum(1.0, cfg.v_max / jnp.maximum(jnp.abs(v), 1e-9))
    v, omega = v * scale, omega * scale
    omega = jnp.clip(omega, -cfg.omega_max, cfg.omega_max)
    return v, omega


def twist_to_wheels(v, omega, yaw_rate, yaw_integral, dt, cfg: ControlConfig):
    """Skid-steer wheel angular speeds (fl, fr, rl, rr) in rad/s (left wheels at +y) that track (v, omega),
    with the yaw rate closed around the measured ``yaw_rate``. Returns (wheel speeds, new integral)."""
    err = omega - yaw_rate
    integral = jnp.clip(yaw_integral + err * dt, -cfg.yaw_integral_max, cfg.yaw_integral_max)
    turn = cfg.track_scale * omega + cfg.yaw_kp * err + cfg.yaw_ki * integral
    half = 0.5 * cfg.track
    left = (v - turn * half) / cfg.wheel_radius
    right = (v + turn * half) / cfg.wheel_radius
    wheels = jnp.clip(jnp.stack([left, right, left, right]), -cfg.wheel_speed_max, cfg.wheel_speed_max)
    return wheels, integral


def twist_to_pose_change(v, omega, dt):
    """The body-frame pose change of driving (v, omega) for dt along an arc: the inverse of pure pursuit."""
    dpsi = omega * dt
    # chord of the arc: length 2 R sin(dpsi/2) = v dt sinc(dpsi/2), at angle dpsi/2.
    half = 0.5 * dpsi
    chord = v * dt * jnp.sinc(half / jnp.pi)
    return jnp.stack([chord * jnp.cos(half), chord * jnp.sin(half), dpsi, jnp.broadcast_to(dt, dpsi.shape)])


def compose_pose_changes(pose, changes):
    """The end pose (x, y, yaw) [..., 3] after body-frame pose changes [..., H, >=3] (dx, dy, dpsi, ...)
    from ``pose`` [..., 3]: each change is taken in the frame reached by the ones before it (the inverse
    of ``data.sampler.pose_change`` along a sequence)."""
    dx, dy, dpsi = changes[..., 0], changes[..., 1], changes[..., 2]
    yaw = pose[..., 2:3] + jnp.cumsum(dpsi, axis=-1) - dpsi  # heading at the start of each change
    c, s = jnp.cos(yaw), jnp.sin(yaw)
    x = pose[..., 0] + jnp.sum(c * dx - s * dy, axis=-1)
    y = pose[..., 1] + jnp.sum(s * dx + c * dy, axis=-1)
    return jnp.stack([x, y, pose[..., 2] + jnp.sum(dpsi, axis=-1)], -1)


def world_to_body(dxy_world, yaw):
    c, s = jnp.cos(yaw), jnp.sin(yaw)
    return jnp.stack([c * dxy_world[0] + s * dxy_world[1], -s * dxy_world[0] + c * dxy_world[1]])


def wrap_angle(a):
    return (a + jnp.pi) % (2 * jnp.pi) - jnp.pi


# --------------------------------------------------------------------------------- polylines (padded)


def project_on_polyline(points, n, p):
    """Closest point of the first ``n`` points' polyline to p. points: [K, 2] padded.
    Returns (arc length s, segment index, distance)."""
    a, b = points[:-1], points[1:]
    d = b - a
    seg_len = jnp.sqrt(jnp.sum(d * d, -1))
    t = jnp.clip(jnp.sum((p - a) * d, -1) / jnp.maximum(seg_len**2, 1e-12), 0.0, 1.0)
    proj = a + t[:, None] * d
    dist = jnp.sqrt(jnp.sum((proj - p) ** 2, -1))
    valid = jnp.arange(points.shape[0] - 1) < (n - 1)
    dist = jnp.where(valid, dist, jnp.inf)
    i = jnp.argmin(dist)
    cum = jnp.concatenate([jnp.zeros(1), jnp.cumsum(jnp.where(valid, seg_len, 0.0))])
    return cum[i] + t[i] * seg_len[i], i, dist[i]


def point_at_arclength(points, n, s):
    """The point at arc length s along the polyline (clamped to its ends), and the segment heading there."""
    a, b = points[:-1], points[1:]
    d = b - a
    valid = jnp.arange(points.shape[0] - 1) < (n - 1)
    seg_len = jnp.where(valid, jnp.sqrt(jnp.sum(d * d, -1)), 0.0)
    cum = jnp.concatenate([jnp.zeros(1), jnp.cumsum(seg_len)])
    total = cum[-1]
    s = jnp.clip(s, 0.0, total)
    i = jnp.clip(jnp.searchsorted(cum, s, side="right") - 1, 0, jnp.maximum(n - 2, 0))
    t = (s - cum[i]) / jnp.maximum(seg_len[i], 1e-9)
    return a[i] + t * d[i], jnp.arctan2(d[i, 1], d[i, 0])


def polyline_length(points, n):
    d = points[1:] - points[:-1]
    valid = jnp.arange(points.shape[0] - 1) < (n - 1)
    return jnp.sum(jnp.where(valid, jnp.sqrt(jnp.sum(d * d, -1)), 0.0))


def pursue_point(pose_xy, yaw, target_xy, speed, cfg: ControlConfig, gain: float = 1.5):
    """(v, omega) that steers toward a world point at the given speed: heading error times a gain,
    slowing down for large errors so sharp turns are taken nearly in place."""
    rel = world_to_body(target_xy - pose_xy, yaw)
    err = jnp.arctan2(rel[1], rel[0])
    omega = jnp.clip(gain * err, -cfg.omega_max, cfg.omega_max)
    v = speed * jnp.clip(jnp.cos(err), 0.0, 1.0)
    return v, omega


def quat_from_rpy(roll, pitch, yaw):
    cr, sr = jnp.cos(roll / 2), jnp.sin(roll / 2)
    cp, sp = jnp.cos(pitch / 2), jnp.sin(pitch / 2)
    cy, sy = jnp.cos(yaw / 2), jnp.sin(yaw / 2)
    return jnp.stack([cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy, cr * sp * cy + sr * cp * sy,
                      cr * cp * sy - sr * sp * cy])


def rpy_from_quat(q):
    """(roll, pitch, yaw) of a (w, x, y, z) quaternion, ZYX convention."""
    w, x, y, z = q[0], q[1], q[2], q[3]
    roll = jnp.arctan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = jnp.arcsin(jnp.clip(2 * (w * y - z * x), -1.0, 1.0))
    yaw = jnp.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return jnp.stack([roll, pitch, yaw])


def rotate_body_to_world(q, v):
    """Rotate a body-frame vector into the world frame by the (w, x, y, z) quaternion q."""
    w, u = q[0], q[1:]
    return v + 2.0 * jnp.cross(u, jnp.cross(u, v) + w * v)


def up_z_from_quat(q):
    """z component of the body's up axis in the world frame (1 upright, 0 on its side)."""
    x, y = q[1], q[2]
    return 1 - 2 * (x * x + y * y)
