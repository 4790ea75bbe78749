"""Procedural RGB-D frames along a route: a stand-in for simulator renders in encoder tests.

A numpy pinhole ray caster over a flat textured ground (smooth patches of grass, dry grass, dirt and
gravel, with fine brightness noise), rocks (spheres, partly sunk) and trees (cylinder trunks under
sphere crowns), a sky gradient, Lambertian sun shading and distance haze. A camera on a ground robot
(0.6 m up, pitched down 12 degrees, 70 degree field of view) drives a smooth curving route; each frame
gets its own pose jitter (roll, pitch, yaw, lateral offset, as rough terrain would shake it), exposure
change and sensor noise, so the frame nearest the goal never equals it. Same seeds, same frames.

Output matches ``mjx.render`` on the CPU camera: RGB uint8 [T, S, S, 3] and depth float32 [T, S, S]
(metres along the optical axis; ``far`` where a ray hits nothing), with poses [T, 3] = (x, y, yaw).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

_PALETTE = np.array([[0.25, 0.42, 0.17],   # grass
                     [0.56, 0.52, 0.30],   # dry grass
                     [0.42, 0.31, 0.21],   # dirt
                     [0.52, 0.51, 0.49]])  # gravel
_SKY_HORIZON = np.array([0.80, 0.85, 0.90])
_SKY_ZENITH = np.array([0.35, 0.55, 0.85])
_SUN = np.array([0.4, 0.3, 0.87]) / np.linalg.norm([0.4, 0.3, 0.87])


@dataclass(frozen=True)
class SceneConfig:
    size: int = 64  # S: square frames
    fov_deg: float = 70.0
    cam_height: float = 0.6  # m
    pitch_deg: float = 12.0  # down
    far: float = 50.0  # m, depth of sky pixels
    route_length: float = 40.0  # m
    spacing: float = 0.25  # m between frames
    margin: float = 12.0  # m of scenery around the route
    density: float = 0.05  # objects per m^2
    clearance: float = 1.2  # m kept free along the route
    jitter_deg: float = 2.0  # roll / pitch / yaw noise (std)
    jitter_lateral: float = 0.05  # m (std)
    exposure: float = 0.12  # +- relative brightness
    noise: float = 0.02  # RGB noise std (in [0, 1])
    depth_noise: float = 0.01  # relative


def _value_noise(x: np.ndarray, y: np.ndarray, table: np.ndarray, cell: float) -> np.ndarray:
    """Smooth lattice noise in [0, 1]: bilinear with smoothstep over a periodic random table."""
    n = table.shape[0]
    u, v = x / cell, y / cell
    i, j = np.floor(u).astype(np.int64), np.floor(v).astype(np.int64)
    fu, fv = u - i, v - j
    fu, fv = fu * fu * (3 - 2 * fu), fv * fv * (3 - 2 * fv)
    a, b = table[i % n, j % n], table[(i + 1) % n, j % n]
    c, d = table[i % n, (j + 1) % n], table[(i + 1) % n, (j + 1) % n]
    return (a * (1 - fu) + b * fu) * (1 - fv) + (c * (1 - fu) + d * fu) * fv


@dataclass(frozen=True)
class Scene:
    tables: tuple[np.ndarray, ...]  # noise tables: terrain class (two), fine brightness
    spheres: np.ndarray  # [K, 7]: centre xyz, radius, rgb
    trunks: np.ndarray  # [J, 7]: base xy, radius, height, rgb


def route_poses(seed: int, cfg: SceneConfig = SceneConfig()) -> np.ndarray:
    """A smooth curving route: poses [T, 3] (x, y, yaw), ``spacing`` metres apart."""
    rng = np.random.default_rng(seed)
    t = int(cfg.route_length / cfg.spacing) + 1
    s = np.arange(t) * cfg.spacing
    amp, per, ph = rng.uniform(0.05, 0.12, 2), rng.uniform(12.0, 30.0, 2), rng.uniform(0, 2 * np.pi, 2)
    curvature = sum(a * np.sin(2 * np.pi * s / p + f) for a, p, f in zip(amp, per, ph, strict=True))
    yaw = rng.uniform(-np.pi, np.pi) + np.concatenate([[0.0], np.cumsum(curvature[:-1]) * cfg.spacing])
    x = np.concatenate([[0.0], np.cumsum(np.cos(yaw[:-1]) * cfg.spacing)])
    y = np.concatenate([[0.0], np.cumsum(np.sin(yaw[:-1]) * cfg.spacing)])
    return np.stack([x, y, yaw], axis=1)


def make_scene(seed: int, poses: np.ndarray, cfg: SceneConfig = SceneConfig()) -> Scene:
    """Rocks and trees scattered around (not on) the route; ground texture tables."""
    rng = np.random.default_rng(seed + 10_000)
    tables = tuple(rng.random((64, 64)) for _ in range(3))
    lo, hi = poses[:, :2].min(0) - cfg.margin, poses[:, :2].max(0) + cfg.margin
    count = int(cfg.density * np.prod(hi - lo))
    xy = rng.uniform(lo, hi, (count, 2))
    gap = np.min(np.linalg.norm(xy[:, None] - poses[None, :, :2], axis=-1), axis=1)
    xy = xy[gap > cfg.clearance]
    is_tree = rng.random(len(xy)) < 0.4
    rocks, trees = xy[~is_tree], xy[is_tree]
    r = rng.uniform(0.2, 0.7, len(rocks))
    grey = rng.uniform(0.35, 0.65, (len(rocks), 1)) * np.array([1.0, 0.97, 0.92]) + rng.normal(0, 0.03, (len(rocks), 3))
    spheres = [np.column_stack([rocks, r * rng.uniform(0.2, 0.6, len(rocks)), r, grey])]
    h = rng.uniform(1.5, 3.0, len(trees))
    crown_r = rng.uniform(0.8, 1.5, len(trees))
    green = np.array([0.16, 0.36, 0.12]) * rng.uniform(0.7, 1.3, (len(trees), 1))
    spheres.append(np.column_stack([trees, h + 0.6 * crown_r, crown_r, green]))
    bark = np.array([0.33, 0.24, 0.16]) * rng.uniform(0.8, 1.2, (len(trees), 1))
    trunks = np.column_stack([trees, rng.uniform(0.1, 0.2, len(trees)), h + 0.2, bark])
    return Scene(tables, np.concatenate(spheres).astype(np.float64), trunks.astype(np.float64))


def _ground_color(x: np.ndarray, y: np.ndarray, scene: Scene) -> np.ndarray:
    a = _value_noise(x, y, scene.tables[0], 6.0)
    b = _value_noise(x + 17.0, y - 5.0, scene.tables[1], 3.5)
    weights = np.stack([(1 - a) * (1 - b), (1 - a) * b, a * (1 - b), a * b], axis=-1) ** 2
    color = weights @ _PALETTE / weights.sum(-1, keepdims=True)
    fine = _value_noise(x, y, scene.tables[2], 0.35)
    return color * (0.8 + 0.4 * fine)[..., None]


def _rotation(yaw: float, pitch: float, roll: float) -> np.ndarray:
    """Body (x forward, y left, z up) to world: Rz(yaw) Ry(pitch, nose down) Rx(roll)."""
    cy, sy, cp, sp, cr, sr = np.cos(yaw), np.sin(yaw), np.cos(pitch), np.sin(pitch), np.cos(roll), np.sin(roll)
    rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    return rz @ ry @ rx


def _in_front(objects: np.ndarray, radius: np.ndarray, origin: np.ndarray, yaw: float) -> np.ndarray:
    """Objects not wholly behind the camera (a speed-up only: the culled ones cover no pixel)."""
    ahead = (objects[:, :2] - origin[:2]) @ np.array([np.cos(yaw), np.sin(yaw)])
    return objects[ahead > -1.0 - radius]


def render(scene: Scene, pose: np.ndarray, cfg: SceneConfig, rng: np.random.Generator) -> tuple[np.ndarray, ...]:
    """One jittered frame at pose (x, y, yaw): (rgb uint8 [S, S, 3], depth float32 [S, S])."""
    s = cfg.size
    jit = np.deg2rad(cfg.jitter_deg) * rng.standard_normal(3)
    rot = _rotation(pose[2] + jit[0], np.deg2rad(cfg.pitch_deg) + jit[1], jit[2])
    lateral = cfg.jitter_lateral * rng.standard_normal()
    origin = np.array([pose[0] - np.sin(pose[2]) * lateral, pose[1] + np.cos(pose[2]) * lateral, cfg.cam_height])
    f = 0.5 * s / np.tan(np.deg2rad(cfg.fov_deg) / 2)
    v, u = np.mgrid[0:s, 0:s] + 0.5
    # Body-frame rays with unit forward component: the hit distance t is the depth along the axis.
    rays = np.stack([np.ones_like(u), -(u - s / 2) / f, -(v - s / 2) / f], axis=-1).reshape(-1, 3) @ rot.T
    n = len(rays)
    depth = np.full(n, np.inf)
    color = np.zeros((n, 3))
    normal = np.zeros((n, 3))
    # Ground plane z = 0.
    down = rays[:, 2] < -1e-6
    t_g = np.where(down, -origin[2] / np.where(down, rays[:, 2], -1.0), np.inf)
    hit_g = np.isfinite(t_g)
    depth[hit_g] = t_g[hit_g]
    p = origin + t_g[hit_g, None] * rays[hit_g]
    color[hit_g] = _ground_color(p[:, 0], p[:, 1], scene)
    normal[hit_g] = (0.0, 0.0, 1.0)
    # Spheres (rocks, crowns): nearest positive root of |o + t d - c|^2 = r^2.
    dd = np.einsum("nk,nk->n", rays, rays)
    for cx, cy, cz, r, *rgb in _in_front(scene.spheres, scene.spheres[:, 3], origin, pose[2]):
        oc = origin - (cx, cy, cz)
        b = rays @ oc
        disc = b * b - dd * (oc @ oc - r * r)
        ok = disc > 0
        t = np.where(ok, (-b - np.sqrt(np.where(ok, disc, 0.0))) / dd, np.inf)
        closer = (t > 0) & (t < depth)
        if closer.any():
            depth[closer] = t[closer]
            hit = origin + t[closer, None] * rays[closer]
            normal[closer] = (hit - (cx, cy, cz)) / r
            color[closer] = rgb
    # Vertical trunks: circle intersection in xy, then the height range.
    for bx, by, r, h, *rgb in _in_front(scene.trunks, scene.trunks[:, 2], origin, pose[2]):
        ox, oy = origin[0] - bx, origin[1] - by
        a = rays[:, 0] ** 2 + rays[:, 1] ** 2
        b = rays[:, 0] * ox + rays[:, 1] * oy
        disc = b * b - a * (ox * ox + oy * oy - r * r)
        ok = (disc > 0) & (a > 1e-12)
        t = np.where(ok, (-b - np.sqrt(np.where(ok, disc, 0.0))) / np.where(ok, a, 1.0), 0.0)
        z = origin[2] + t * rays[:, 2]
        closer = ok & (t > 0) & (t < depth) & (z >= 0) & (z <= h)
        if closer.any():
            depth[closer] = t[closer]
            hit = origin + t[closer, None] * rays[closer]
            nrm = np.column_stack([hit[:, 0] - bx, hit[:, 1] - by, np.zeros(closer.sum())]) / r
            normal[closer] = nrm
            color[closer] = rgb
    hit_any = np.isfinite(depth)
    shade = 0.45 + 0.55 * np.clip(normal @ _SUN, 0.0, 1.0)
    color = color * shade[:, None]
    haze = 1.0 - np.exp(-np.where(hit_any, depth, 0.0) / 60.0)
    elev = np.clip(rays[:, 2] / np.linalg.norm(rays, axis=1), 0.0, 1.0)[:, None]
    sky = _SKY_HORIZON * (1 - elev) + _SKY_ZENITH * elev
    color = np.where(hit_any[:, None], color * (1 - haze[:, None]) + _SKY_HORIZON * haze[:, None], sky)
    color = color * (1.0 + rng.uniform(-cfg.exposure, cfg.exposure)) + cfg.noise * rng.standard_normal(color.shape)
    depth = np.where(hit_any, depth * (1.0 + cfg.depth_noise * rng.standard_normal(n)), cfg.far)
    rgb = np.clip(np.round(color * 255.0), 0, 255).astype(np.uint8).reshape(s, s, 3)
    return rgb, np.minimum(depth, cfg.far).astype(np.float32).reshape(s, s)


def synthetic_route(seed: int, cfg: SceneConfig = SceneConfig()) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(rgb uint8 [T, S, S, 3], depth float32 [T, S, S], poses [T, 3]) for one route and scene."""
    poses = route_poses(seed, cfg)
    scene = make_scene(seed, poses, cfg)
    rng = np.random.default_rng(seed + 20_000)
    frames = [render(scene, pose, cfg, rng) for pose in poses]
    return np.stack([f[0] for f in frames]), np.stack([f[1] for f in frames]), poses
