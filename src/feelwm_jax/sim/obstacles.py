"""Where a kinematic path meets the world's hazards, from the static world alone (ours, simulation only).

The risk head learns from recorded failures, and recorded driving fails rarely (1.5 % of rec5's training steps
are unsafe). The planner asks it about 64 candidates per state, most of them turns the data never drove. In
simulation a static answer is at hand: carried along the candidate's kinematic path and rested on the terrain,
does the chassis box overlap a rock, trunk or log (the env's ``collision``), or does the body tilt past
``max_tilt_deg`` (where rollovers start)? This is the counterpart of the endpoint views of
``data.counterfactual`` for the risk term (``eval.counterfactual_views`` writes both). It is not physics: the
wheels climb small rocks, and a rollover needs speed or a turn on the slope as well.

Obstacles are reduced to horizontal discs: each static ``obstacle_*`` geom of the compiled world (spheres,
capsules; MuJoCo places them, so the orientation convention is MuJoCo's own) is sampled along its axis every
``spacing`` metres, and each sample's cross-section with the chassis's height band above the ground becomes a
disc. A rock buried to 0.3 r with r below ~0.21 m stays under the Husky's chassis (its bottom 0.15 m above the
ground): wheels climb it, and the env does not count wheel contact as a collision either.
"""

from __future__ import annotations

import dataclasses

import mujoco
import numpy as np


@dataclasses.dataclass(frozen=True)
class Footprint:
    """The body-frame box whose contact with an obstacle is a collision: half extents in x / y (m, about the
    body origin), and its bottom and top above the ground (m)."""

    half_length: float
    half_width: float
    bottom: float
    top: float

    @property
    def radius(self) -> float:
        return float(np.hypot(self.half_length, self.half_width))


# envs/robots/husky.xml: the chassis box (half size 0.40 x 0.225 x 0.115) sits 0.1 m above the base origin,
# which rests at the wheel centres, 0.165 m over the ground: so 0.15-0.38 m above it.
HUSKY_FOOTPRINT = Footprint(0.40, 0.225, 0.15, 0.38)
FOOTPRINTS = {"husky": HUSKY_FOOTPRINT}


def footprint_for(robot: str) -> Footprint:
    if robot not in FOOTPRINTS:
        raise ValueError(f"no collision footprint for robot {robot!r} (known: {', '.join(FOOTPRINTS)})")
    return FOOTPRINTS[robot]


def obstacle_discs(world, footprint: Footprint, spacing: float = 0.1) -> np.ndarray:
    """[M, 3] (x, y, radius) discs: the cross-sections of the world's obstacles with the footprint's height
    band. ``world``: a ``sim.world.World`` (its compiled model places the geoms, its terrain gives the ground)."""
    model = world.model
    data = mujoco.MjData(model)
    mujoco.mj_kinematics(model, data)
    discs = []
    for g in range(model.ngeom):
        name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, g) or ""
        if not name.startswith("obstacle_"):
            continue
        kind, size = model.geom_type[g], model.geom_size[g]
        centre, axis = data.geom_xpos[g], data.geom_xmat[g].reshape(3, 3)[:, 2]
        if kind == mujoco.mjtGeom.mjGEOM_SPHERE:
            points, r = centre[None], float(size[0])
        elif kind == mujoco.mjtGeom.mjGEOM_CAPSULE:
            r, half = float(size[0]), float(size[1])
            n = max(2, int(np.ceil(2 * half / spacing)) + 1)
            points = centre[None] + np.linspace(-half, half, n)[:, None] * axis[None]
        else:
            raise ValueError(f"obstacle geom {name} has type {int(kind)}; only spheres and capsules are known")
        ground = world.terrain.height_at(points[:, 0], points[:, 1])
        lo, hi = ground + footprint.bottom, ground + footprint.top
        gap = np.maximum(np.maximum(lo - points[:, 2], points[:, 2] - hi), 0.0)  # vertical distance to the band
        chord = np.sqrt(np.maximum(r * r - gap * gap, 0.0))
        keep = chord > 0
        discs.append(np.stack([points[keep, 0], points[keep, 1], chord[keep]], -1))
    return np.concatenate(discs).astype(np.float32) if discs else np.zeros((0, 3), np.float32)


def kinematic_path(pose: np.ndarray, actions: np.ndarray, substeps: int = 8) -> tuple[np.ndarray, np.ndarray]:
    """Poses along body-frame pose changes: pose [..., 3] (x, y, yaw), actions [..., H, 4] (dx, dy, dpsi, dt)
    -> (poses [..., H * substeps, 3], times [..., H * substeps] s). Each change is cut into ``substeps`` equal
    parts in the frame where it starts; the last part of each ends where ``control.compose_pose_changes``
    puts it."""
    dx, dy, dpsi, dt = (actions[..., i] for i in range(4))
    yaw0 = pose[..., 2:3] + np.cumsum(dpsi, -1) - dpsi  # heading at the start of each change
    c, s = np.cos(yaw0), np.sin(yaw0)
    wx, wy = c * dx - s * dy, s * dx + c * dy
    x0 = pose[..., 0:1] + np.cumsum(wx, -1) - wx
    y0 = pose[..., 1:2] + np.cumsum(wy, -1) - wy
    t0 = np.cumsum(dt, -1) - dt
    f = np.arange(1, substeps + 1, dtype=np.float64) / substeps
    part = lambda start, delta: (start[..., None] + f * delta[..., None]).reshape(*start.shape[:-1], -1)
    poses = np.stack([part(x0, wx), part(y0, wy), part(yaw0, dpsi)], -1)
    return poses, part(t0, dt)


def contacts(discs: np.ndarray, poses: np.ndarray, footprint: Footprint) -> np.ndarray:
    """bool [...]: the footprint at each pose [..., 3] overlaps one of the discs [M, 3]."""
    flat = poses.reshape(-1, 3)
    if not len(discs) or not len(flat):
        return np.zeros(poses.shape[:-1], bool)
    lo, hi = flat[:, :2].min(0), flat[:, :2].max(0)
    reach = footprint.radius + float(discs[:, 2].max())
    near = discs[np.all((discs[:, :2] > lo - reach) & (discs[:, :2] < hi + reach), axis=1)]
    if not len(near):
        return np.zeros(poses.shape[:-1], bool)
    rel = near[None, :, :2] - flat[:, None, :2]  # [P, M, 2]
    c, s = np.cos(flat[:, 2:3]), np.sin(flat[:, 2:3])
    bx, by = c * rel[..., 0] + s * rel[..., 1], -s * rel[..., 0] + c * rel[..., 1]  # disc centres, body frame
    qx = np.maximum(np.abs(bx) - footprint.half_length, 0.0)
    qy = np.maximum(np.abs(by) - footprint.half_width, 0.0)
    hit = qx * qx + qy * qy < near[None, :, 2] ** 2
    return hit.any(-1).reshape(poses.shape[:-1])


class StaticHazards:
    """The robot resting on the terrain at (x, y, yaw) poses of the env's world, placed as ``env.resting_qpos``
    places it (settled by the 1 cm it is dropped from): ``contact`` where MuJoCo's own collision finds its
    chassis box on an obstacle (the env's ``collision`` failure is that contact), ``steep`` where its up axis
    tilts more than ``max_tilt_deg`` from vertical (0: never); ``hits`` is either.

    The discs above are a prefilter for the contact only (inflated by ``margin``): on 230 of rec5's recorded
    path poses that the discs alone flagged, MuJoCo found the contact at 88, and the discs missed 1 of 2,965
    others (2026-12-25), so the exact test runs where the discs say it may. The tilt of 30 deg: of rec5's 8,000
    recorded 3.4 s futures (views6's anchors), those whose resting tilt passes 15 / 25 / 30 / 35 deg somewhere
    end in a recorded failure in 12 / 13 / 38 / 45 % of cases (2026-12-25; the env's rollover is 55 deg)."""

    def __init__(self, env, margin: float = 0.05, max_tilt_deg: float = 30.0, batch: int = 4096):
        import jax

        from feelwm_jax import geometry as geo

        robot = env.cfg.robot
        self.footprint = footprint_for(robot)
        self.model = env.mj_model
        self.data = mujoco.MjData(self.model)
        geom = lambda g: mujoco.mj_id2name(self.model, mujoco.mjtObj.mjOBJ_GEOM, g) or ""
        self.chassis = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_GEOM, "chassis")
        if self.chassis < 0:
            raise ValueError(f"robot {robot!r} has no geom named 'chassis'")
        self.obstacles = np.array([geom(g).startswith("obstacle_") for g in range(self.model.ngeom)])
        self.terrain = env.world.terrain
        discs = obstacle_discs(env.world, self.footprint)
        self.discs = np.concatenate([discs[:, :2], discs[:, 2:] + margin], 1)
        self.batch = int(batch)
        if not 0 <= max_tilt_deg < 90:
            raise ValueError(f"max_tilt_deg must be in [0, 90) (0: no tilt hazard), got {max_tilt_deg}")
        self.min_up_z = float(np.cos(np.deg2rad(max_tilt_deg))) if max_tilt_deg > 0 else -np.inf
        self._rest = jax.jit(jax.vmap(env.resting_qpos))
        self._up_z = jax.jit(jax.vmap(lambda x, y, yaw: geo.up_z_from_quat(env.resting_qpos(x, y, yaw)[3:7])))

    def _batched(self, fn, pose_rows: np.ndarray) -> np.ndarray:
        """``fn`` over fixed-size batches of pose rows (one compiled shape), the last one padded."""
        import jax.numpy as jnp

        out = []
        for s in range(0, len(pose_rows), self.batch):
            chunk = pose_rows[s:s + self.batch].astype(np.float32)
            pad = np.concatenate([chunk, np.repeat(chunk[-1:], self.batch - len(chunk), 0)])
            out.append(np.asarray(fn(*(jnp.asarray(pad[:, i]) for i in range(3))))[: len(chunk)])
        return np.concatenate(out)

    def _exact_contact(self, pose_rows: np.ndarray) -> np.ndarray:
        out = np.zeros(len(pose_rows), bool)
        for s in range(0, len(pose_rows), self.batch):
            qpos = self._batched(self._rest, pose_rows[s:s + self.batch])
            for i, q in enumerate(qpos):
                self.data.qpos[:] = q
                self.data.qpos[2] -= 0.01  # resting_qpos drops the robot from 1 cm
                mujoco.mj_kinematics(self.model, self.data)
                mujoco.mj_collision(self.model, self.data)
                c = self.data.contact[: self.data.ncon]
                g1, g2 = c.geom1, c.geom2
                out[s + i] = bool(np.any(((g1 == self.chassis) & self.obstacles[g2])
                                         | ((g2 == self.chassis) & self.obstacles[g1])))
        return out

    def contact(self, poses: np.ndarray) -> np.ndarray:
        flat = np.asarray(poses, np.float64).reshape(-1, 3)
        near = np.concatenate([contacts(self.discs, flat[s:s + 8192], self.footprint)
                               for s in range(0, len(flat), 8192)]) if len(flat) else np.zeros(0, bool)
        out = np.zeros(len(flat), bool)
        if near.any():
            out[near] = self._exact_contact(flat[near])
        return out.reshape(np.shape(poses)[:-1])

    def steep(self, poses: np.ndarray) -> np.ndarray:
        flat = np.asarray(poses, np.float64).reshape(-1, 3)
        if not len(flat):
            return np.zeros(np.shape(poses)[:-1], bool)
        return (self._batched(self._up_z, flat) < self.min_up_z).reshape(np.shape(poses)[:-1])

    def hits(self, poses: np.ndarray) -> np.ndarray:
        return self.contact(poses) | self.steep(poses)


def path_hazard_labels(hits, pose: np.ndarray, actions: np.ndarray, interval: float = 1.0,
                       substeps: int = 4) -> tuple[np.ndarray, np.ndarray]:
    """Per step of each action sequence, whether its kinematic path has met a hazard by ``interval`` s after
    the step: ``hits`` (e.g. ``StaticHazards.hits``), pose [..., 3], actions [..., K, H, 4] -> (labels bool
    [..., K, H], first time [..., K] s, inf where none).

    ``data.features.failure_labels``'s rule (a failure within ``interval`` after the step), except that the
    steps after the contact stay unsafe: recorded episodes end at a failure, a kinematic path drives on, and the
    planner's mean risk over the steps should count an early hit as worse than a late one."""
    pose = np.broadcast_to(np.asarray(pose)[..., None, :], (*actions.shape[:-2], 3))
    poses, times = kinematic_path(pose, actions, substeps)
    return labels_from_path(hits(poses), times, actions, interval)


def labels_from_path(hit: np.ndarray, times: np.ndarray, actions: np.ndarray, interval: float = 1.0):
    """``path_hazard_labels`` from the hazards already found along ``kinematic_path``: hit / times [..., S]."""
    first = np.where(hit.any(-1), np.where(hit, times, np.inf).min(-1), np.inf)
    step_end = np.cumsum(actions[..., 3], -1)
    return first[..., None] <= step_end + interval + 1e-6, first
