"""The batched rough-terrain environment: reset/step in the brax / mujoco_playground shape.

One env step is one control period (10 Hz by default): the action (a body-frame pose change) is turned
into a twist (v, omega), then ``substeps`` physics steps run at 100 Hz, each one turning the twist into
actuator targets (the robot's ``sim.bodies`` body: wheel speeds, or the legged trot's joint targets),
appending a proprio sample to the State's 0.5 s window and updating the failure monitors. Worlds whose
episode ended (failure or time limit) are reset at the start of their next step, so a State with ``done``
set is the true terminal state.

Every function here is written for one world; ``BatchedEnv`` vmaps them and jits at the boundary.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from feelwm_jax import geometry as geo
from feelwm_jax.sim import control as ctl
from feelwm_jax.sim.bodies import make_body
from feelwm_jax.sim.locomotion import TrotConfig
from feelwm_jax.sim.terrain import bilinear
from feelwm_jax.sim.world import TIMESTEP, World, build_world


@dataclass(frozen=True)
class EnvConfig:
    world: str = "offroad"
    terrain_seed: int = 0
    robot: str = "husky"  # "husky" (wheeled) or "anymal" (legged)
    start: str = "all"  # a route name, or "all": each episode starts on a random route of the world
    start_mode: str = "along"  # "along": anywhere on the first 80 % of the reference line; "route_start"
    start_noise_xy: float = 0.5  # m, lateral noise of the start position ("along" only)
    start_noise_yaw: float = 0.35  # rad
    control_hz: float = 10.0
    episode_seconds: float = 30.0
    proprio_window: int = 50  # samples (0.5 s at 100 Hz)
    rollover_deg: float = 55.0  # |roll| or |pitch| beyond this is a rollover
    rollover_up_z: float = 0.35  # ... as is the body's up axis dipping below this (tilt > ~70 deg)
    stall_cmd_speed: float = 0.2  # m/s commanded
    stall_ground_speed: float = 0.05  # m/s measured
    stall_seconds: float = 2.0
    goal_radius: float = 1.0  # m: reaching the route's final goal ends the episode (a success, not a failure)
    diverge_qvel: float = 200.0  # |qvel| beyond this counts as physics divergence
    impl: str = "warp"  # "warp" (default: ~10x faster on CPU, and renders) or "jax"
    naconmax_per_world: int = 24
    njmax: int = 96
    control: ctl.ControlConfig = field(default_factory=ctl.ControlConfig)
    trot: TrotConfig = field(default_factory=TrotConfig)  # the legged robot's gait
    legged_v_max: float = 0.8  # m/s: the legged robot's twist limits (what its trot tracks)
    legged_omega_max: float = 0.8  # rad/s
    fall_height: float = 0.3  # m: a legged trunk this close to the ground below it has fallen
    camera_size: tuple[int, int] = (64, 64)  # (height, width)
    camera_zfar: float = 30.0  # m: depth beyond this reads as this
    # "gimbal": the front camera's roll and pitch are stabilised (a 2-axis gimbal; yaw and position follow
    # the body), "fixed": rigid on the chassis. On the forest's and hill's micro-relief a rigid camera's
    # horizon jumps by several pixels from one metre to the next, which swamps the goal signal of the
    # cheap patch encoders (benchmarks/README.md, goal signal).
    camera_mount: str = "gimbal"

    @property
    def substeps(self) -> int:
        n = round(1.0 / (self.control_hz * TIMESTEP))
        if abs(n * TIMESTEP * self.control_hz - 1.0) > 1e-6:
            raise ValueError(f"control_hz={self.control_hz} is not a whole number of {TIMESTEP}s physics steps")
        return n

    @property
    def control_dt(self) -> float:
        return self.substeps * TIMESTEP

    def __post_init__(self):
        if self.impl not in ("warp", "jax"):
            raise ValueError(f"impl must be 'warp' or 'jax', got {self.impl!r}")
        if self.start_mode not in ("along", "route_start"):
            raise ValueError(f"start_mode must be 'along' or 'route_start', got {self.start_mode!r}")
        if self.camera_mount not in ("gimbal", "fixed"):
            raise ValueError(f"camera_mount must be 'gimbal' or 'fixed', got {self.camera_mount!r}")


class _Substep(NamedTuple):
    """What one physics substep of ``advance`` carries to the next."""

    data: Any  # mjx Data
    window: jax.Array  # [W, C] proprio window, oldest first
    samples: jax.Array  # valid samples in the window
    failed: jax.Array  # [len(failures)] bool (the robot schema's failure kinds), sticky within the episode
    failure_time: jax.Array  # [len(failures)] s, -1 until it happens
    stall_timer: jax.Array  # s the robot has been commanded but not moving
    time: jax.Array  # s into the episode
    distance: jax.Array  # m driven over the ground this episode
    control_state: jax.Array  # the body's controller state (wheeled: the yaw-rate integral; legged: the slewed command)
    ground_speed_avg: jax.Array  # 0.25 s moving average of the ground speed (the stall test)


@jax.tree_util.register_dataclass
@dataclass
class State:
    """Per-world (or, batched, [B, ...]) environment state."""

    data: Any  # mjx.Data
    obs: dict  # proprio [W, C] oldest first; pose [6] (x, y, z, roll, pitch, yaw); samples (valid count)
    reward: jax.Array  # progress along the route's reference line this step (m)
    done: jax.Array  # episode ended at this step (failure or time limit)
    metrics: dict  # current-episode and cumulative counters
    info: dict  # episode bookkeeping: key, time, route, failure flags and times, stall timer, command


class RoughTerrainEnv:
    """A world map with one robot, as pure per-world reset/step functions over an MJX model."""

    def __init__(self, cfg: EnvConfig = EnvConfig(), num_worlds: int = 1, world: World | None = None):
        from mujoco import mjx

        if num_worlds < 1:
            raise ValueError(f"num_worlds must be >= 1, got {num_worlds}")
        self.cfg = cfg
        self.num_worlds = num_worlds
        self.world = world or build_world(cfg.world, cfg.terrain_seed, cfg.robot)
        m = self.world.model
        self.mj_model = m
        self.mjx_model = mjx.put_model(m, impl=cfg.impl)
        # Warp's contact buffer is shared by all worlds of a batch, so it is sized for the batch.
        kw = dict(naconmax=cfg.naconmax_per_world * num_worlds, njmax=cfg.njmax) if cfg.impl == "warp" else {}
        self._template = mjx.make_data(m, impl=cfg.impl, **kw)
        names = list(self.world.routes)
        if cfg.start != "all" and cfg.start not in names:
            raise ValueError(f"unknown route {cfg.start!r} to start on; valid: all, {', '.join(names)}")
        self.route_names = tuple(names)
        self._start_routes = jnp.arange(len(names)) if cfg.start == "all" else jnp.array([names.index(cfg.start)])
        kmax = max(len(r.reference) for r in self.world.routes.values())
        gmax = max(len(r.goals) for r in self.world.routes.values())
        pad = lambda pts, k: np.array(list(pts) + [pts[-1]] * (k - len(pts)), np.float32)
        self.ref_points = jnp.asarray(np.stack([pad(self.world.routes[n].reference, kmax) for n in names]))
        self.ref_counts = jnp.asarray([len(self.world.routes[n].reference) for n in names])
        self.goal_points = jnp.asarray(np.stack([pad(self.world.routes[n].goals, gmax) for n in names]))
        self.goal_counts = jnp.asarray([len(self.world.routes[n].goals) for n in names])
        t = self.world.terrain
        self._heights = jnp.asarray(t.heights)
        self._origin, self._res = t.origin, t.resolution
        self._extent = t.extent
        self._ids = self.world.ids
        if self.world.robot != cfg.robot:
            raise ValueError(f"the world was built for robot {self.world.robot!r}, the config names {cfg.robot!r}")
        self.body = make_body(self)
        self.schema = self.body.schema
        self._roll, self._yaw = self.schema.index("roll"), self.schema.index("yaw")
        self._ground_speed = self.schema.index("ground_speed")
        self._render_ctx: dict[int, Any] = {}
        d = mujoco.MjData(m)
        mujoco.mj_forward(m, d)
        self._light_xpos = jnp.asarray(d.light_xpos, jnp.float32)
        self._light_xdir = jnp.asarray(d.light_xdir, jnp.float32)
        # Cameras are fixed to their bodies: body pose x the camera's local pose (cam_pos, cam_mat0).
        self._cam_body = jnp.asarray(m.cam_bodyid)
        self._cam_pos = jnp.asarray(m.cam_pos, jnp.float32)
        self._cam_mat = jnp.asarray(m.cam_mat0.reshape(-1, 3, 3), jnp.float32)

    # ------------------------------------------------------------------------------------------- helpers

    def template_data(self):
        """The per-world mjx Data every reset starts from (Warp buffers sized for this batch)."""
        return self._template

    def ground_height(self, x, y):
        return bilinear(self._heights, self._origin, self._res, x, y, xp=jnp)

    def resting_qpos(self, x, y, yaw):
        """qpos placing the robot on the terrain at (x, y, yaw): tilted to its wheels' (feet's) ground
        heights and dropped from 1 cm so that it settles within a few physics steps."""
        return self.body.resting_qpos(x, y, yaw)

    def _start_pose(self, key, route):
        k1, k2, k3 = jax.random.split(key, 3)
        pts, n = self.ref_points[route], self.ref_counts[route]
        if self.cfg.start_mode == "route_start":
            xy, heading = pts[0], jnp.arctan2(pts[1, 1] - pts[0, 1], pts[1, 0] - pts[0, 0])
            return xy, heading
        s = jax.random.uniform(k1, (), minval=0.0, maxval=0.8) * geo.polyline_length(pts, n, jnp)
        xy, heading = geo.point_at_arclength(pts, s, n, jnp)
        lateral = jax.random.uniform(k2, (), minval=-1.0, maxval=1.0) * self.cfg.start_noise_xy
        xy = xy + lateral * jnp.stack([-jnp.sin(heading), jnp.cos(heading)])
        heading = heading + jax.random.uniform(k3, (), minval=-1.0, maxval=1.0) * self.cfg.start_noise_yaw
        return xy, heading

    def read_sample(self, data):
        """One 100 Hz proprio sample [C] (``self.schema.proprio_channels``) from the sensors (body frame; the
        IMU's specific force includes gravity)."""
        return self.body.read_sample(data)

    def pose(self, data):
        """(x, y, z, roll, pitch, yaw) of the base."""
        return jnp.concatenate([data.qpos[:3], geo.rpy_from_quat(data.qpos[3:7], jnp)])

    # -------------------------------------------------------------------------------------- reset / step

    def reset(self, key, placed: bool = True) -> State:
        """A fresh episode for one world (vmap over keys for a batch). ``placed=False`` skips the kinematics
        (``place``), for a caller that places the data itself."""
        key, k_route, k_pose = jax.random.split(key, 3)
        route = jax.random.choice(k_route, self._start_routes)
        xy, heading = self._start_pose(k_pose, route)
        return self.reset_at(key, jnp.stack([xy[0], xy[1], heading]), route, placed)

    def reset_at(self, key, pose, route=0, placed: bool = True) -> State:
        """A fresh episode starting at a given (x, y, yaw) on the ground; ``route`` indexes route_names."""
        xy, heading = pose[:2], pose[2]
        route = jnp.asarray(route, jnp.int32)
        qpos = self.resting_qpos(xy[0], xy[1], heading)
        data = self._template.replace(qpos=qpos, qvel=jnp.zeros(self.mj_model.nv), ctrl=jnp.zeros(self.mj_model.nu))
        if placed:
            data = self.place(data)
        zero = jnp.zeros((), jnp.float32)
        s0, _, _ = geo.project_on_polyline(self.ref_points[route], xy, self.ref_counts[route], jnp)
        obs = {
            "proprio": jnp.zeros((self.cfg.proprio_window, len(self.schema.proprio_channels)), jnp.float32),
            "pose": jnp.concatenate([qpos[:3], jnp.stack([zero, zero, heading])]).astype(jnp.float32),
            "samples": jnp.zeros((), jnp.int32),
        }
        info = {
            "key": key,
            "time": zero,
            "route": route.astype(jnp.int32),
            "route_s": s0.astype(jnp.float32),
            "failed": jnp.zeros(len(self.schema.failures), bool),
            "failure_time": jnp.full(len(self.schema.failures), -1.0, jnp.float32),
            "stall_timer": zero,
            "command": jnp.zeros(2, jnp.float32),  # (v, omega) of the last action
            "control_state": self.body.init_control_state(),  # the body's controller state
            "ground_speed_avg": zero,  # moving average used by the stall monitor
            "arrived": jnp.zeros((), bool),  # within goal_radius of the final goal (ends the episode)
            "substep_xyz": jnp.tile(qpos[:3], (self.cfg.substeps, 1)),  # base position at each physics step
            "episode": jnp.zeros((), jnp.int32),
        }
        metrics = {
            "distance": zero,  # m driven this episode
            "bad_actions": jnp.zeros((), jnp.int32),  # non-finite or out-of-range actions (cumulative)
            "episodes_done": jnp.zeros((), jnp.int32),
            **{f"{f}_count": jnp.zeros((), jnp.int32) for f in self.schema.failures},
            "timeout_count": jnp.zeros((), jnp.int32),
            "arrived_count": jnp.zeros((), jnp.int32),
            "left_map_count": jnp.zeros((), jnp.int32),
        }
        return State(data, obs, zero, jnp.zeros((), bool), metrics, info)

    def place(self, data):
        """Body and geom poses from qpos (kinematics only) and the scene's lights: a reset state is then
        rendered where it stands, not at the model's origin (or at the previous episode's last pose)."""
        from mujoco import mjx

        data = mjx.kinematics(self.mjx_model, data)
        # Lights are in the worldbody: fixed poses, which only a full forward pass would fill in.
        return data.tree_replace({"_impl.light_xpos": self._light_xpos, "_impl.light_xdir": self._light_xdir})

    def reset_done(self, state: State) -> State:
        """Lazy auto-reset: worlds whose last step ended an episode start a new one; counters carry over.
        The one place episodes restart: ``step`` calls it before ``advance``; a policy that must see the new
        episode's first state calls it, acts, then calls ``advance`` (it is a no-op for worlds not done, but
        advances every world's key)."""
        key, sub = jax.random.split(state.info["key"])
        fresh = self.reset(sub, placed=False)  # placed once below, after the selection
        fresh.info["key"] = key
        fresh.info["episode"] = state.info["episode"] + 1
        keep = {k: state.metrics[k] for k in state.metrics if k != "distance"}
        fresh.metrics.update(keep)
        # Only the state fields are selected (MJX recomputes everything else from them in the next step), then
        # the kinematics, so that a restarted world's first frame is rendered at its new start.
        d, fd = state.data, fresh.data
        data = d.replace(
            qpos=jnp.where(state.done, fd.qpos, d.qpos), qvel=jnp.where(state.done, fd.qvel, d.qvel),
            ctrl=jnp.where(state.done, fd.ctrl, d.ctrl), time=jnp.where(state.done, fd.time, d.time),
            qacc_warmstart=jnp.where(state.done, fd.qacc_warmstart, d.qacc_warmstart),
            act=jnp.where(state.done, fd.act, d.act))
        data = self.place(data)
        pick = lambda a, b: jax.tree.map(lambda x, y: jnp.where(state.done, x, y), a, b)
        info = pick(fresh.info, state.info)
        info["key"] = key  # every world advances its key, so later resets draw new starts
        return State(data, pick(fresh.obs, state.obs), jnp.zeros_like(state.reward), jnp.zeros((), bool),
                     pick(fresh.metrics, state.metrics), info)

    def step(self, state: State, action) -> State:
        """One control period for one world: ``reset_done``, then ``advance``. ``action``: (dx, dy, dpsi, dt),
        body frame."""
        return self.advance(self.reset_done(state), action)

    def advance(self, state: State, action) -> State:
        """One control period of a world whose episode is running (``reset_done`` already applied: a caller
        that must see a restarted world's first state, as the closed loop does, resets it, acts, then
        advances)."""
        from mujoco import mjx

        cfg = self.cfg
        action, bad = ctl.sanitize_action(jnp.asarray(action, jnp.float32), cfg.control)
        v_cmd, omega_cmd = ctl.pose_change_to_twist(action, self.body.control_cfg)
        info = dict(state.info)

        def substep(c: _Substep, _):
            data, window, samples, failed, ftime, stall_timer, t, dist, ctrl_state, ground_avg = c
            ctrl, ctrl_state = self.body.control(data, window, t, v_cmd, omega_cmd, ctrl_state, TIMESTEP)
            data = data.replace(ctrl=ctrl.astype(data.ctrl.dtype))
            prev_qpos, prev_qvel = data.qpos, data.qvel
            data = mjx.step(self.mjx_model, data)
            t = t + TIMESTEP
            finite = jnp.all(jnp.isfinite(data.qpos)) & jnp.all(jnp.isfinite(data.qvel))
            diverged = ~finite | (jnp.max(jnp.abs(jnp.where(finite, data.qvel, 0.0))) > cfg.diverge_qvel)
            # A diverged world keeps its last finite state until the reset: NaN never reaches the physics.
            data = data.replace(qpos=jnp.where(diverged, prev_qpos, data.qpos),
                                qvel=jnp.where(diverged, jnp.zeros_like(prev_qvel), data.qvel),
                                qacc_warmstart=jnp.where(diverged, 0.0, data.qacc_warmstart))
            sample = jnp.where(diverged, 0.0, self.read_sample(data))
            window = jnp.concatenate([window[1:], sample[None].astype(window.dtype)])
            rpy = sample[self._roll:self._yaw + 1]
            q = data.qpos[3:7]
            rollover = (jnp.max(jnp.abs(rpy[:2])) > jnp.deg2rad(cfg.rollover_deg)) | (
                geo.up_z_from_quat(q) < cfg.rollover_up_z)
            collision = data.sensordata[self._ids["chassis_contact"]] > 0
            ground = sample[self._ground_speed]
            # Wheels spinning against an obstacle shake the body, so the stall test uses a 0.25 s moving
            # average of the ground speed rather than the instantaneous one.
            ground_avg = ground_avg + (ground - ground_avg) * (TIMESTEP / 0.25)
            stuck = (jnp.abs(v_cmd) > cfg.stall_cmd_speed) & (ground_avg < cfg.stall_ground_speed)
            stall_timer = jnp.where(stuck, stall_timer + TIMESTEP, 0.0)
            stall = stall_timer >= cfg.stall_seconds
            flags = {"rollover": rollover, "collision": collision, "stall": stall, "diverged": diverged,
                     **self.body.extra_failures(data)}
            now = jnp.stack([flags[f] for f in self.schema.failures])
            ftime = jnp.where(now & ~failed, t, ftime)
            failed = failed | now
            dist = dist + ground * TIMESTEP
            samples = jnp.minimum(samples + 1, window.shape[0])
            out = _Substep(data, window, samples, failed, ftime, stall_timer, t, dist, ctrl_state, ground_avg)
            return out, data.qpos[:3]

        carry = _Substep(state.data, state.obs["proprio"], state.obs["samples"], info["failed"],
                         info["failure_time"], info["stall_timer"], info["time"], state.metrics["distance"],
                         info["control_state"], info["ground_speed_avg"])
        carry, positions = jax.lax.scan(substep, carry, None, length=cfg.substeps)
        data, window, samples, failed, ftime, stall_timer, t, dist, ctrl_state, ground_avg = carry

        route = info["route"]
        pose = self.pose(data)
        s_new, _, _ = geo.project_on_polyline(self.ref_points[route], pose[:2], self.ref_counts[route], jnp)
        reward = s_new - info["route_s"]
        timeout = t >= cfg.episode_seconds - 0.5 * TIMESTEP  # half a step: the float32 clock drifts
        final_goal = self.goal_points[route, self.goal_counts[route] - 1]
        arrived = (jnp.sqrt(jnp.sum((pose[:2] - final_goal) ** 2)) < cfg.goal_radius) & ~jnp.any(failed)
        x0, x1, y0, y1 = self._extent
        margin = 1.0  # m: the map ends in a cliff, so leaving it ends the episode (not counted as a failure)
        left_map = (pose[0] < x0 + margin) | (pose[0] > x1 - margin) | (pose[1] < y0 + margin) | (pose[1] > y1 - margin)
        left_map = left_map & ~jnp.any(failed)
        done = jnp.any(failed) | timeout | arrived | left_map
        info.update(substep_xyz=positions, time=t, failed=failed, failure_time=ftime, stall_timer=stall_timer,
                    route_s=s_new, command=jnp.stack([v_cmd, omega_cmd]), control_state=ctrl_state,
                    ground_speed_avg=ground_avg)
        m = dict(state.metrics)
        m["distance"] = dist
        m["bad_actions"] = m["bad_actions"] + bad
        m["episodes_done"] = m["episodes_done"] + done.astype(jnp.int32)
        for i, f in enumerate(self.schema.failures):
            m[f"{f}_count"] = m[f"{f}_count"] + failed[i].astype(jnp.int32)
        m["timeout_count"] = m["timeout_count"] + (timeout & ~jnp.any(failed) & ~arrived & ~left_map).astype(
            jnp.int32)
        m["arrived_count"] = m["arrived_count"] + arrived.astype(jnp.int32)
        m["left_map_count"] = m["left_map_count"] + left_map.astype(jnp.int32)
        info["arrived"] = arrived
        obs = {"proprio": window, "pose": pose.astype(jnp.float32), "samples": samples}
        return State(data, obs, reward.astype(jnp.float32), done, m, info)

    # ------------------------------------------------------------------------------------------- camera

    def render_context(self, num_worlds: int):
        """The Warp render context for a batch size (Warp fixes nworld at creation); cached."""
        from mujoco import mjx

        if self.cfg.impl != "warp":
            raise ValueError("rendering needs impl='warp' (mjx.render has no impl='jax' path on CPU)")
        if num_worlds not in self._render_ctx:
            h, w = self.cfg.camera_size
            self._render_ctx[num_worlds] = mjx.create_render_context(
                mjm=self.mj_model, nworld=num_worlds, cam_res=(w, h), use_textures=True, use_shadows=False,
                render_rgb=[True], render_depth=[True], enabled_geom_groups=[0, 1, 2],
                render_skybox=self.world.terrain.sky is not None, enable_specular=False, enable_emission=False)
        return self._render_ctx[num_worlds]

    def camera_frames(self, data):
        """One world's data with every camera's world pose set from its body's pose and the mount: rigid,
        or (``camera_mount="gimbal"``) with the body's roll and pitch taken out. Needs only the body poses
        (``xpos``, ``xmat``), so it also serves data placed by kinematics alone (``sim.views``)."""
        rot = data.xmat[self._cam_body]  # [ncam, 3, 3] body axes in the world
        cam_xpos = data.xpos[self._cam_body] + jnp.einsum("cij,cj->ci", rot, self._cam_pos)
        if self.cfg.camera_mount == "gimbal":
            yaw = jnp.arctan2(rot[:, 1, 0], rot[:, 0, 0])
            c, s, z, o = jnp.cos(yaw), jnp.sin(yaw), jnp.zeros_like(yaw), jnp.ones_like(yaw)
            rot = jnp.stack([jnp.stack([c, -s, z], -1), jnp.stack([s, c, z], -1), jnp.stack([z, z, o], -1)], -2)
        cam_xmat = jnp.einsum("cij,cjk->cik", rot, self._cam_mat).reshape(data.cam_xmat.shape)
        return data.replace(cam_xpos=cam_xpos.astype(data.cam_xpos.dtype),
                            cam_xmat=cam_xmat.astype(data.cam_xmat.dtype))

    def render_batch(self, data, rc):
        """Batched camera frames: RGB uint8 [B, H, W, 3] and depth float32 metres [B, H, W]."""
        from mujoco import mjx

        rcp = rc.pytree()
        data = jax.vmap(self.camera_frames)(data)
        data = jax.vmap(mjx.refit_bvh, in_axes=(None, 0, None))(self.mjx_model, data, rcp)
        rgb, depth, _ = jax.vmap(mjx.render, in_axes=(None, 0, None))(self.mjx_model, data, rcp)
        rgb = jax.vmap(lambda x: mjx.get_rgb(rcp, 0, x))(rgb)
        depth = jax.vmap(lambda x: mjx.get_depth(rcp, 0, x, self.cfg.camera_zfar))(depth)
        rgb_u8 = jnp.clip(jnp.round(rgb * 255.0), 0, 255).astype(jnp.uint8)
        depth = depth[..., 0] * self.cfg.camera_zfar
        # The renderer gives 0 where a ray hits nothing (the sky): that is "beyond zfar", not "at the lens".
        return rgb_u8, jnp.where(depth <= 0.0, self.cfg.camera_zfar, depth)


class BatchedEnv:
    """vmapped, jitted reset/step/render over B worlds, sharing one compiled program per batch size."""

    def __init__(self, env: RoughTerrainEnv):
        self.env = env
        self.num_worlds = env.num_worlds
        self.reset = jax.jit(jax.vmap(env.reset))
        self.step = jax.jit(jax.vmap(env.step))
        self._render = None

        self.reset_at = jax.jit(jax.vmap(env.reset_at))

        def rollout(state, actions):
            def body(st, a):
                st = jax.vmap(env.step)(st, a)
                return st, {"pose": st.obs["pose"], "done": st.done, "failed": st.info["failed"],
                            "failure_time": st.info["failure_time"], "sample": st.obs["proprio"][:, -env.cfg.substeps:],
                            "time": st.info["time"], "command": st.info["command"], "episode": st.info["episode"]}
            return jax.lax.scan(body, state, actions)

        self.rollout = jax.jit(rollout)

    def reset_keys(self, key):
        return self.reset(jax.random.split(key, self.num_worlds))

    def render(self, state: State):
        if self._render is None:
            rc = self.env.render_context(self.num_worlds)
            self._render = jax.jit(lambda d: self.env.render_batch(d, rc))
        return self._render(state.data)
