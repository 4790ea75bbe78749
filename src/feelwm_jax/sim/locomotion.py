"""A non-learned trot for the ANYmal-C-class quadruped (``envs/robots/anymal.xml``), in JAX: leg kinematics, a
trot clock, Raibert touchdown targets, swing arcs, analytic IK and gravity feed-forward for the position servos
(../shared/reference/LEGGED.md, "A non-learned velocity tracker"), the command slewed, its yaw rate closed
around the gyro with an integral (``filter_command``) and capped (``TrotConfig.max_lateral_accel``).

``track_in_mujoco`` runs the tracker on one C MuJoCo world (no MJX) for measurements and tests; the legged env
(``sim.bodies.LeggedBody``) runs it every physics step.

Frames: the trunk frame (x forward, y left, z up); the *horizontal* frame shares the trunk's origin and yaw but
not its roll and pitch. Leg joints per leg (HAA, HFE, KFE): HAA about +x, HFE and KFE about +y (the model's
frames). Everything is a pure function of arrays: ``jax.vmap`` it over worlds.
"""

from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

from feelwm_jax import geometry as geo
from feelwm_jax.paths import envs_dir

LEGS = ("LF", "RF", "LH", "RH")
# Per leg: +1 front / -1 hind, +1 left / -1 right.
_FRONT = np.array([1.0, 1.0, -1.0, -1.0])
_LEFT = np.array([1.0, -1.0, 1.0, -1.0])
HAA_POS = np.stack([0.2999 * _FRONT, 0.104 * _LEFT, np.zeros(4)], -1)  # [4, 3] trunk frame
HFE_OFFSET = np.stack([0.0599 * _FRONT, 0.0838 * _LEFT, np.zeros(4)], -1)  # from HAA
THIGH = np.stack([np.zeros(4), 0.1003 * _LEFT, np.full(4, -0.285)], -1)  # HFE -> KFE
SHANK = np.stack([0.08795 * _FRONT, 0.01305 * _LEFT, np.full(4, -0.31547)], -1)  # KFE -> foot centre
STAND_Q = np.array([0.0, 0.5236, -0.7854] * 2 + [0.0, -0.5236, 0.7854] * 2).reshape(4, 3)
KNEE_SIGN = -_FRONT  # the knee angle of the shank relative to the thigh: negative in front ("X" stance)
FOOT_RADIUS = 0.03
TRUNK_MASS_TOTAL = 44.96  # kg, the whole robot (the model's subtree mass)


def _rx(a):
    c, s = jnp.cos(a), jnp.sin(a)
    o, z = jnp.ones_like(a), jnp.zeros_like(a)
    return jnp.stack([jnp.stack([o, z, z], -1), jnp.stack([z, c, -s], -1), jnp.stack([z, s, c], -1)], -2)


def _ry(a):
    c, s = jnp.cos(a), jnp.sin(a)
    o, z = jnp.ones_like(a), jnp.zeros_like(a)
    return jnp.stack([jnp.stack([c, z, s], -1), jnp.stack([z, o, z], -1), jnp.stack([-s, z, c], -1)], -2)


def foot_positions(q: jax.Array) -> jax.Array:
    """Foot-sphere centres [4, 3] in the trunk frame for joint angles q [4, 3] (LF, RF, LH, RH; HAA, HFE, KFE)."""
    a, b, c = q[:, 0], q[:, 1], q[:, 2]
    shank = jnp.einsum("lij,lj->li", _ry(b + c), jnp.asarray(SHANK))
    thigh = jnp.einsum("lij,lj->li", _ry(b), jnp.asarray(THIGH))
    return jnp.asarray(HAA_POS) + jnp.einsum("lij,lj->li", _rx(a), jnp.asarray(HFE_OFFSET) + thigh + shank)


def leg_ik(p: jax.Array) -> jax.Array:
    """Joint angles [4, 3] putting each foot centre at p [4, 3] (trunk frame); the inverse of ``foot_positions``
    on the knee branch of the standing pose. Unreachable targets are clipped to the reachable annulus."""
    rel = p - jnp.asarray(HAA_POS)
    y_leg = jnp.asarray(HFE_OFFSET[:, 1] + THIGH[:, 1] + SHANK[:, 1])  # the leg plane's offset from HAA
    r = jnp.maximum(jnp.hypot(rel[:, 1], rel[:, 2]), jnp.abs(y_leg) + 1e-3)
    phi = jnp.arctan2(rel[:, 2], rel[:, 1])
    # In the HAA frame the foot's y is y_leg: r cos(a - phi) = y_leg, on the branch with the foot below the hip.
    a = phi + jnp.arccos(jnp.clip(y_leg / r, -1.0, 1.0))
    a = jnp.arctan2(jnp.sin(a), jnp.cos(a))
    local = jnp.einsum("lji,lj->li", _rx(a), rel)  # R_x(a)^T rel
    dx = local[:, 0] - jnp.asarray(HFE_OFFSET[:, 0])
    dz = local[:, 2]
    l1 = float(np.abs(THIGH[0, 2]))
    sx, sz = jnp.asarray(SHANK[:, 0]), jnp.asarray(SHANK[:, 2])
    l2 = jnp.hypot(sx, sz)
    delta = jnp.arctan2(-sx, -sz)  # the shank's built-in angle from "down" (positive: backward)
    d2 = jnp.clip(dx * dx + dz * dz, (l1 - l2) ** 2 + 1e-6, (l1 + l2) ** 2 - 1e-6)
    rel_knee = jnp.asarray(KNEE_SIGN) * jnp.arccos(jnp.clip((d2 - l1 * l1 - l2 * l2) / (2 * l1 * l2), -1.0, 1.0))
    alpha = jnp.arctan2(-dx, -dz)  # the foot's direction from "down" in the leg plane (positive: backward)
    b = alpha - jnp.arctan2(l2 * jnp.sin(rel_knee), l1 + l2 * jnp.cos(rel_knee))
    c = rel_knee - delta
    return jnp.stack([a, b, c], -1)


@dataclass(frozen=True)
class TrotConfig:
    period_s: float = 0.5  # one gait cycle (LEGGED.md: 0.5-0.6 s)
    duty: float = 0.6  # stance share of a cycle
    swing_height_m: float = 0.12  # foot clearance at mid-swing (0.08 tripped on the forest's roots: 2.1 falls/min)
    stand_height_m: float = 0.529  # foot centres below the trunk origin in the horizontal frame (the keyframe)
    # s: touchdown shift per m/s of velocity error. Measured (flat, 0.8 m/s asked; 10 deg up in MJX): 0.05 RMS 0.115,
    # 0.03 0.093, 0.02 0.085; 0 (no shift) 0.077 but rolled over walking up 10 deg, where 0.03 and 0.05 walk.
    raibert_gain: float = 0.03
    step_limit_m: float = 0.15  # clip of the Raibert shift
    # Stride boost per unit of velocity shortfall (cmd - measured), per axis, and the stride's feed-forward share
    # of the command. With the speed integral below these are 0.5 and 1.0 (without it 1.0 and 1.2): measured
    # (benchmarks/README.md, locomotion), the old pair with the integral fell at 0.8 m/s.
    velocity_gain: float = 0.5
    stride_scale: float = 1.0
    yaw_gain: float = 1.0  # the same for the yaw rate
    # Attitude feedback (m of stance-leg length per rad of roll / pitch, and per rad/s): off. Measured: on flat
    # ground (C MuJoCo) kp 0.6 / kd 0.05 slowed the walk 0.41 -> 0.32 m/s; on the MJX slopes kp 0.3-1.2 made the
    # robot fall on flat ground and at 10 deg, where it stood without.
    attitude_kp: float = 0.0
    attitude_kd: float = 0.0
    # Which of the trunk's measured tilts the foot targets take out. Levelled (True), the targets are placed in the
    # horizontal frame about that axis and the trunk is held level over its feet; not levelled, they follow the
    # trunk, which then stays parallel to the plane of its feet. Measured (benchmarks/README.md, locomotion):
    # levelling both let the trunk sway 22-36 deg at the trot's worst moment and tipped it over on 10 deg slopes
    # (fixed-depth targets cannot all reach a sloped ground); levelling neither keeps it within 10 deg.
    level_roll: bool = False
    level_pitch: bool = False
    # The turn rate is capped so that the centripetal acceleration |vx * yaw rate| stays below this (m/s^2): fast
    # turns at speed (0.75 m/s at 0.7 rad/s, 0.5 m/s^2) tip the trot over outward. inf: no cap.
    max_lateral_accel: float = 0.35
    # The command is slewed at most this fast (m/s^2 for vx and vy, rad/s^2 for the yaw rate; ``filter_command``):
    # the falls left on flat ground came 1-1.7 s after a jump from a slow command to 0.8 m/s turning right.
    max_accel: float = 1.0
    max_yaw_accel: float = 2.0
    # Integral of the yaw-rate error (the heading error, rad) fed back on the yaw rate: without it a straight
    # walk's heading drifted (0.40 m sideways after 5 m).
    yaw_ki: float = 1.0
    yaw_integral_max: float = 0.2  # rad (0.5 fell once in the 10 random minutes, 0.2 not)
    # The same for the forward speed (its error's integral, m, times speed_ki, added to the tracked vx): the stance
    # feet slip and the servos lag, so the trunk made 73-76 % of every commanded speed with the stride
    # feed-forward and the proportional boost alone (benchmarks/README.md, locomotion).
    speed_ki: float = 1.0
    speed_integral_max: float = 0.3  # m
    kp: float = 150.0  # the servos' gain (anymal.xml), for the feed-forward offset
    gravity: float = 9.81
    mass_kg: float = TRUNK_MASS_TOTAL


PHASE_OFFSET = np.array([0.0, 0.5, 0.5, 0.0])  # LF + RH, then RF + LH


FILTER_STATE = 5  # the slewed (vx, vy, yaw rate), the yaw-rate error's integral and the forward speed error's


def horizontal_velocity(quat, vel_body):
    """The trunk's linear velocity [3] in its horizontal (yaw-aligned) frame, from its world orientation ``quat``
    (w, x, y, z) and its velocity in the trunk frame."""
    roll, pitch = geo.rpy_from_quat(quat, jnp)[:2]
    return _ry(pitch) @ _rx(roll) @ vel_body


def filter_command(cfg: TrotConfig, state, cmd, measured, dt):
    """(the command the trot tracks, the new state [FILTER_STATE]) for the asked ``cmd`` (vx, vy, yaw rate): ``cmd``
    approached from the state's at no more than ``max_accel`` / ``max_yaw_accel`` over ``dt`` seconds, and the
    integrals of its yaw-rate and forward-speed errors against ``measured`` = (forward speed in the horizontal
    frame, yaw rate), each clipped, added back times ``yaw_ki`` / ``speed_ki``. The caller keeps the state (zeros
    at the start)."""
    previous, integrals = state[:3], state[3:5]
    step = jnp.asarray([cfg.max_accel, cfg.max_accel, cfg.max_yaw_accel]) * dt
    slewed = previous + jnp.clip(jnp.asarray(cmd) - previous, -step, step)
    bound = jnp.asarray([cfg.yaw_integral_max, cfg.speed_integral_max])
    error = jnp.stack([slewed[2] - measured[1], slewed[0] - measured[0]])
    integrals = jnp.clip(integrals + error * dt, -bound, bound)
    tracked = slewed.at[2].add(cfg.yaw_ki * integrals[0]).at[0].add(cfg.speed_ki * integrals[1])
    return tracked, jnp.concatenate([slewed, integrals])


def trot_control(cfg: TrotConfig, t, quat, vel_body, gyro, cmd):
    """Servo targets [12] (actuator order: LF, RF, LH, RH x HAA, HFE, KFE) tracking ``cmd`` = (vx, vy, yaw rate)
    in the horizontal frame, at time ``t`` (s) of the trot clock. quat: the trunk's (w, x, y, z) in the world;
    vel_body, gyro: its linear and angular velocity in the trunk frame. Returns (ctrl, stance [4] bool)."""
    roll, pitch = geo.rpy_from_quat(quat, jnp)[:2]
    tilt = _ry(pitch) @ _rx(roll)  # trunk frame -> horizontal frame
    v_h = tilt @ vel_body
    w_h = tilt @ gyro
    phase = jnp.mod(t / cfg.period_s + jnp.asarray(PHASE_OFFSET), 1.0)
    stance = phase < cfg.duty
    nominal = jnp.asarray(foot_positions(jnp.asarray(STAND_Q)))[:, :2]  # [4, 2] in the horizontal frame
    # The stride follows the command plus a proportional share of its shortfall (the feet slip and the servos lag).
    cap = cfg.max_lateral_accel / jnp.maximum(jnp.abs(cmd[0]), 1e-3)
    cmd = cmd.at[2].set(jnp.clip(cmd[2], -cap, cap))
    vx = cfg.stride_scale * cmd[0] + cfg.velocity_gain * (cmd[0] - v_h[0])
    vy = cfg.stride_scale * cmd[1] + cfg.velocity_gain * (cmd[1] - v_h[1])
    wz = cmd[2] + cfg.yaw_gain * (cmd[2] - w_h[2])
    u_cmd = jnp.stack([vx - wz * nominal[:, 1], vy + wz * nominal[:, 0]], -1)  # hip velocities
    u_meas = jnp.stack([v_h[0] - w_h[2] * nominal[:, 1], v_h[1] + w_h[2] * nominal[:, 0]], -1)
    t_st = cfg.duty * cfg.period_s
    s_st = phase / cfg.duty
    s_sw = (phase - cfg.duty) / (1.0 - cfg.duty)
    # The Raibert shift moves the touchdown point, and the stance target starts there and fades it out by
    # lift-off: a stance that began at the unshifted point jumped by the shift at touchdown and braked the trunk
    # (0.63 m/s at most, asked 0.8; benchmarks/README.md, locomotion).
    shift = jnp.clip(cfg.raibert_gain * (u_meas - u_cmd), -cfg.step_limit_m, cfg.step_limit_m)
    stance_xy = nominal + (0.5 - s_st)[:, None] * u_cmd * t_st + (1.0 - s_st)[:, None] * shift
    lift = nominal - 0.5 * u_cmd * t_st
    land = nominal + 0.5 * u_cmd * t_st + shift
    blend = (0.5 - 0.5 * jnp.cos(jnp.pi * jnp.clip(s_sw, 0.0, 1.0)))[:, None]
    swing_xy = lift + blend * (land - lift)
    xy = jnp.where(stance[:, None], stance_xy, swing_xy)
    # Attitude: a stance foot on the high side of a tilted trunk is pulled up, on the low side pushed down.
    tilt_fix = (cfg.attitude_kp * (roll * nominal[:, 1] - pitch * nominal[:, 0])
                + cfg.attitude_kd * (w_h[0] * nominal[:, 1] - w_h[1] * nominal[:, 0]))
    z = -cfg.stand_height_m + jnp.where(stance, tilt_fix,
                                        cfg.swing_height_m * jnp.sin(jnp.pi * jnp.clip(s_sw, 0, 1)))
    flat = jnp.zeros_like(roll)
    level = _ry(pitch if cfg.level_pitch else flat) @ _rx(roll if cfg.level_roll else flat)
    target_b = jnp.einsum("ji,lj->li", level, jnp.concatenate([xy, z[:, None]], -1))  # levelled: R_level^T p
    q = leg_ik(target_b)
    # Gravity feed-forward: the stance feet share the weight; tau = -J^T F per leg, as a servo target offset.
    n = jnp.maximum(jnp.sum(stance), 1)
    force_b = tilt.T @ jnp.array([0.0, 0.0, 1.0]) * (cfg.mass_kg * cfg.gravity / n)
    jac = jax.jacfwd(foot_positions)(q)  # [4, 3, 4, 3]
    per_leg = jnp.stack([jac[i, :, i, :] for i in range(4)])  # [4, 3 xyz, 3 joints]
    tau = -jnp.einsum("lxj,x->lj", per_leg, force_b) * stance[:, None]
    return (q + tau / cfg.kp).reshape(12), stance


# ----------------------------------------------------------------------------------------------
# One world in C MuJoCo: measurements and tests of the tracker without MJX


def flat_ground_model():
    """The ANYmal-C-class model on a 100 m flat plane (C MuJoCo)."""
    import mujoco

    spec = mujoco.MjSpec.from_file(str(envs_dir() / "robots" / "anymal.xml"))
    floor = spec.worldbody.add_geom()
    floor.type, floor.size, floor.contype, floor.conaffinity = mujoco.mjtGeom.mjGEOM_PLANE, [50, 50, 0.1], 1, 1
    return spec.compile()


def track_in_mujoco(model, commands, seconds: float, cfg: TrotConfig | None = None, control_dt: float = 0.02,
                    control=None) -> dict:
    """Trot ``seconds`` from the standing keyframe, commanded ``commands(t) -> (vx, vy, yaw rate)``, the
    controller at 1 / ``control_dt`` Hz. ``control``: a jitted ``trot_control`` to reuse (else compiled here).
    Returns per control step: t, pos [K, 3], yaw [K] (unwrapped), up [K] (the trunk's up-vector z), cmd [K, 3]."""
    import mujoco

    cfg = cfg or TrotConfig()
    control = control or jax.jit(lambda t, q, v, w, c: trot_control(cfg, t, q, v, w, c))
    state = jnp.zeros(FILTER_STATE, jnp.float32)
    d = mujoco.MjData(model)
    mujoco.mj_resetDataKeyframe(model, d, 0)
    mujoco.mj_forward(model, d)
    adr = {n: model.sensor_adr[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SENSOR, n)]
           for n in ("imu_vel", "imu_gyro")}
    substeps = int(round(control_dt / model.opt.timestep))
    out = {k: [] for k in ("t", "pos", "yaw", "up", "cmd")}
    for k in range(int(round(seconds / control_dt))):
        t = k * control_dt
        cmd = np.asarray(commands(t), np.float32)
        gyro = jnp.asarray(d.sensordata[adr["imu_gyro"]:adr["imu_gyro"] + 3])
        quat, vel = jnp.asarray(d.qpos[3:7]), jnp.asarray(d.sensordata[adr["imu_vel"]:adr["imu_vel"] + 3])
        tracked, state = filter_command(cfg, state, cmd, jnp.stack([horizontal_velocity(quat, vel)[0], gyro[2]]),
                                        control_dt)
        ctrl, _ = control(t, quat, vel, gyro, tracked)
        d.ctrl[:] = np.asarray(ctrl)
        for _ in range(substeps):
            mujoco.mj_step(model, d)
        w, x, y, z = d.qpos[3:7]
        out["t"].append(t + control_dt)
        out["pos"].append(d.qpos[:3].copy())
        out["yaw"].append(np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z)))
        out["up"].append(1 - 2 * (x * x + y * y))
        out["cmd"].append(cmd)
    res = {k: np.asarray(v) for k, v in out.items()}
    res["yaw"] = np.unwrap(res["yaw"])
    return res


def tracking_error(run: dict, settle_s: float = 2.0, window_s: float = 0.5) -> dict:
    """Forward speed and yaw rate from a ``track_in_mujoco`` run, averaged over ``window_s`` (one gait period:
    the stride's ripple is not tracking error), against the command after ``settle_s``: mean and RMS error."""
    t, pos, yaw, cmd = run["t"], run["pos"], run["yaw"], run["cmd"]
    dt = float(t[1] - t[0])
    v = np.diff(pos[:, :2], axis=0) / dt
    vx = v[:, 0] * np.cos(yaw[1:]) + v[:, 1] * np.sin(yaw[1:])
    wz = np.diff(yaw) / dt
    n = max(1, int(round(window_s / dt)))
    box = np.ones(n) / n
    vx_s, wz_s = np.convolve(vx, box, "valid"), np.convolve(wz, box, "valid")
    c = cmd[1:][n - 1:]  # the command at each window's end
    keep = t[1:][n - 1:] > settle_s
    return {"vx_mean": float(vx_s[keep].mean()), "wz_mean": float(wz_s[keep].mean()),
            "vx_rms": float(np.sqrt(np.mean((vx_s[keep] - c[keep, 0]) ** 2))),
            "wz_rms": float(np.sqrt(np.mean((wz_s[keep] - c[keep, 2]) ** 2))),
            "max_tilt_deg": float(np.degrees(np.arccos(np.clip(run["up"].min(), -1, 1))))}
