"""What differs between the robots of one env: how a body is placed on the ground, what one 100 Hz sample
reads, how a commanded twist becomes actuator targets, and the robot's own failure kinds.

``RoughTerrainEnv`` owns everything the robots share (episodes, the proprio window, routes, stall and
rollover monitors, rendering) and asks its body for the rest. Each method is written for one world and is
pure, like the env's: the env's ``vmap`` and ``jit`` cover them.

- ``WheeledBody`` (Husky-class skid steer): wheel-speed servos, the yaw rate closed around the gyro.
- ``LeggedBody`` (ANYmal-C-class quadruped, ``envs/robots/anymal.xml``): the non-learned trot of
  ``sim.locomotion`` at 100 Hz tracking (v, 0, omega), joint / contact / foot-velocity channels, and a
  ``fall`` failure when the trunk sinks towards the ground.
"""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import mujoco
import numpy as np

from feelwm_jax import geometry as geo
from feelwm_jax.schema import LEGS, WHEEL_JOINTS, robot_schema
from feelwm_jax.sim import control as ctl
from feelwm_jax.sim import locomotion as lo


def _rest_on_ground(env, x, y, yaw, offsets, height):
    """(z, roll, pitch) of a base resting with its contact points (``offsets`` [4, 2]: FL, FR, RL, RR in the
    body frame) on the terrain: the plane of their ground heights, the base ``height`` above the highest."""
    c, s = jnp.cos(yaw), jnp.sin(yaw)
    px = x + c * offsets[:, 0] - s * offsets[:, 1]
    py = y + s * offsets[:, 0] + c * offsets[:, 1]
    h = env.ground_height(px, py)
    front, rear = 0.5 * (h[0] + h[1]), 0.5 * (h[2] + h[3])
    left, right = 0.5 * (h[0] + h[2]), 0.5 * (h[1] + h[3])
    pitch = jnp.arctan2(rear - front, offsets[0, 0] - offsets[2, 0])
    roll = jnp.arctan2(left - right, offsets[0, 1] - offsets[1, 1])
    return jnp.max(h) + height, roll, pitch


def _ground_speed(quat, vel_body):
    """The horizontal part of the IMU's velocity in the world frame: recomputable exactly from a log's
    orientation and body velocity (nav_msgs/Odometry)."""
    return jnp.linalg.norm(geo.rotate_body_to_world(quat, vel_body, jnp)[:2])[None]


class WheeledBody:
    """The Husky-class skid steer: four wheel-speed servos (FL, FR, RL, RR)."""

    def __init__(self, env):
        self.env = env
        self.schema = robot_schema("husky")
        m, self.ids = env.mj_model, env.world.ids
        wheel_bodies = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, w) for w in WHEEL_JOINTS]
        self.contact_offsets = jnp.asarray(m.body_pos[wheel_bodies, :2], jnp.float32)  # wheel centres
        self.control_cfg = env.cfg.control
        self._gyro_z = self.schema.index("gyro_z")
        self.hold_ctrl = np.full(4, 3.0, np.float32)  # fixed actuator targets for raw-physics benchmarks: rad/s

    def resting_qpos(self, x, y, yaw):
        z, roll, pitch = _rest_on_ground(self.env, x, y, yaw, self.contact_offsets, self.control_cfg.wheel_radius)
        z = z + 0.01  # dropped from 1 cm
        quat = geo.quat_from_rpy(jnp.stack([roll, pitch, yaw]), jnp)
        return jnp.concatenate([jnp.stack([x, y, z]), quat, jnp.zeros(self.env.mj_model.nq - 7)])

    def read_sample(self, data):
        sd, ids = data.sensordata, self.ids
        quat = sd[ids["base_quat"]:ids["base_quat"] + 4]
        wheels = jnp.stack([sd[ids[f"wheel_{w}_vel"]] for w in ("fl", "fr", "rl", "rr")])
        torques = jnp.stack([sd[ids[f"wheel_{w}_trq"]] for w in ("fl", "fr", "rl", "rr")])
        vel = sd[ids["imu_vel"]:ids["imu_vel"] + 3]
        return jnp.concatenate([sd[ids["imu_acc"]:ids["imu_acc"] + 3], sd[ids["imu_gyro"]:ids["imu_gyro"] + 3], vel,
                                geo.rpy_from_quat(quat, jnp), wheels, torques, _ground_speed(quat, vel)])

    def init_control_state(self):
        return jnp.zeros((), jnp.float32)  # the yaw-rate integral

    def control(self, data, window, t, v, omega, ctrl_state, dt):
        """Wheel speeds for (v, omega), the yaw rate closed around the last gyro sample. ``ctrl_state``: the
        yaw-rate integral."""
        del data, t
        return ctl.twist_to_wheels(v, omega, window[-1, self._gyro_z], ctrl_state, dt, self.control_cfg)

    def extra_failures(self, data) -> dict:
        return {}


class LeggedBody:
    """The ANYmal-C-class quadruped under the trot of ``sim.locomotion``: 12 position servos."""

    def __init__(self, env):
        self.env = env
        self.schema = robot_schema("anymal")
        self.ids = env.world.ids
        cfg = env.cfg
        self.trot = cfg.trot
        # The planner's twist is clipped to what the trot tracks (issue 16: vx <= 0.8 m/s, |yaw rate| <= 0.8).
        self.control_cfg = dataclasses.replace(cfg.control, v_max=min(cfg.control.v_max, cfg.legged_v_max),
                                               omega_max=min(cfg.control.omega_max, cfg.legged_omega_max))
        self._stand = jnp.asarray(lo.STAND_Q.reshape(12), jnp.float32)
        self.hold_ctrl = lo.STAND_Q.reshape(12).astype(np.float32)  # the standing pose's servo targets
        feet = np.asarray(lo.foot_positions(jnp.asarray(lo.STAND_Q)))  # LF, RF, LH, RH = FL, FR, RL, RR
        self.contact_offsets = jnp.asarray(feet[:, :2], jnp.float32)
        self._foot_drop = float(-feet[:, 2].mean() + lo.FOOT_RADIUS)  # trunk origin to the sphere bottoms

    def resting_qpos(self, x, y, yaw):
        """Standing on the terrain at (x, y, yaw): the keyframe's joints, the trunk tilted to the feet's ground
        and dropped from 1 cm above the highest foot's ground."""
        z, roll, pitch = _rest_on_ground(self.env, x, y, yaw, self.contact_offsets, self._foot_drop)
        z = z + 0.01  # dropped from 1 cm
        quat = geo.quat_from_rpy(jnp.stack([roll, pitch, yaw]), jnp)
        return jnp.concatenate([jnp.stack([x, y, z]), quat, self._stand])

    def read_sample(self, data):
        sd, ids = data.sensordata, self.ids
        quat = sd[ids["base_quat"]:ids["base_quat"] + 4]
        vel = sd[ids["imu_vel"]:ids["imu_vel"] + 3]
        joints = [sd[ids[f"joint_{k}"]:ids[f"joint_{k}"] + 12] for k in ("pos", "vel", "trq")]
        contact = jnp.stack([sd[ids[f"{leg}_touch"]] > 0 for leg in LEGS]).astype(sd.dtype)
        # The velocity of each foot sphere's lowest point (its contact point on level ground): the centre's
        # velocity plus w x (-r z). A foot rolling on its sphere moves its centre by up to r |w| ~ 0.3 m/s
        # while its contact point stays put, which is not slip.
        vc = jnp.stack([sd[ids[f"{leg}_foot_vel"]:ids[f"{leg}_foot_vel"] + 3] for leg in LEGS])
        w = jnp.stack([sd[ids[f"{leg}_foot_angvel"]:ids[f"{leg}_foot_angvel"] + 3] for leg in LEGS])
        r = lo.FOOT_RADIUS
        feet = (vc + r * jnp.stack([-w[:, 1], w[:, 0], jnp.zeros_like(w[:, 2])], -1)).reshape(12)
        return jnp.concatenate([sd[ids["imu_acc"]:ids["imu_acc"] + 3], sd[ids["imu_gyro"]:ids["imu_gyro"] + 3], vel,
                                geo.rpy_from_quat(quat, jnp), *joints, contact, feet, _ground_speed(quat, vel)])

    def init_control_state(self):
        return jnp.zeros(lo.FILTER_STATE, jnp.float32)  # the command filter's (locomotion.filter_command)

    def control(self, data, window, t, v, omega, ctrl_state, dt):
        """Servo targets of the trot tracking (v, 0, omega) through its command filter
        (``locomotion.filter_command``: slewed, the yaw rate's and forward speed's errors integrated; its state is
        ``ctrl_state``), at episode time ``t`` (the trot clock), from the IMU's orientation, velocity and rates."""
        del window
        sd, ids = data.sensordata, self.ids
        gyro = sd[ids["imu_gyro"]:ids["imu_gyro"] + 3]
        quat, vel = sd[ids["base_quat"]:ids["base_quat"] + 4], sd[ids["imu_vel"]:ids["imu_vel"] + 3]
        measured = jnp.stack([lo.horizontal_velocity(quat, vel)[0], gyro[2]])
        cmd, ctrl_state = lo.filter_command(self.trot, ctrl_state, jnp.stack([v, jnp.zeros_like(v), omega]),
                                            measured, dt)
        ctrl, _ = lo.trot_control(self.trot, t, quat, vel, gyro, cmd)
        return ctrl, ctrl_state.astype(jnp.float32)

    def extra_failures(self, data) -> dict:
        """``fall``: the trunk origin less than ``fall_height`` above the ground below it (standing: 0.54 m)."""
        x, y, z = data.qpos[0], data.qpos[1], data.qpos[2]
        return {"fall": z - self.env.ground_height(x, y) < self.env.cfg.fall_height}


BODIES = {"husky": WheeledBody, "anymal": LeggedBody}


def make_body(env):
    if env.cfg.robot not in BODIES:
        raise ValueError(f"unknown robot {env.cfg.robot!r}; valid: {', '.join(BODIES)}")
    return BODIES[env.cfg.robot](env)
