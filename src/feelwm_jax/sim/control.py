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


def pursue_point(pose_xy, yaw, target_xy, speed, cfg: ControlConfig, gain: float = 1.5):
    """(v, omega) that steers toward a world point at the given speed: heading error times a gain,
    slowing down for large errors so sharp turns are taken nearly in place."""
    rel = world_to_body(target_xy - pose_xy, yaw)
    err = jnp.arctan2(rel[1], rel[0])
    omega = jnp.clip(gain * err, -cfg.omega_max, cfg.omega_max)
    v = speed * jnp.clip(jnp.cos(err), 0.0, 1.0)
    return v, omega
