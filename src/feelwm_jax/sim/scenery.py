"""Visual scenery: what the camera sees besides the ground's shape. None of it touches the physics.

A goal image can only be followed through a world whose views change with position and heading. The
first world showed a black sky, uniform grass and trunks 1-2 px wide, so the true view barely changed
with heading (benchmarks/README.md, goal signal). This module adds what a real off-road scene has, from
the world spec's ``scenery`` block and the terrain seed:

* a painted **sky** cube map (zenith-to-horizon gradient, clouds, two distant ridge lines with tree-line
  bumps, a snow-capped peak): it is at infinity, so it tells heading and nothing else, and costs the
  renderer one texture lookup per sky pixel;
* **visual-only geoms** (``contype = conaffinity = 0``, geom group 2): canopies on every collision trunk,
  background trees away from the routes, bushes and grey boulders near them, tree lines, hills and
  buildings around the map. They give near parallax (position) and far landmarks (heading): a goal image
  seen from a few metres to the side differs in its near objects, not only in its heading (the off-line
  basin, ``bench.goal_basin``);
* the **ground colour** under the hazard painting: metre-scale shade patches of lush and dry grass, bare
  dirt patches, a worn trail along each route's reference line and grass tufts (painted, not geoms: at
  64 px a tuft is a pixel or two, and every geom costs render time), so that position shows in the view.
  Hazard colours (gravel, slope dirt, mud) are painted over it by ``terrain``, so hazards stay visible.

Everything is numpy and deterministic in (spec, seed). Coordinates are world metres; angles degrees.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

# Geom group of the scenery: rendered (the render context enables groups 0-2), never collides.
GROUP = 2
BUILDINGS = ("barn", "house", "silo", "tower")

# The fields of each ``scenery`` element, checked by ``terrain.validate_world_spec``: None = a number,
# k = a list of k numbers. Elements are optional; tree_lines and buildings are lists of such objects.
SCHEMA: dict[str, dict[str, int | None]] = {
    "sky": {"face": None, "zenith": 3, "horizon": 3, "clouds": None, "far_ridge_deg": None, "far_ridge_color": 3,
            "near_ridge_deg": None, "near_ridge_color": 3, "field_color": 3, "peak_azimuth_deg": None,
            "peak_deg": None},
    "ground": {"patch_wavelength": None, "patch_contrast": None, "dirt_wavelength": None, "dirt_fraction": None,
               "trail_width": None, "trail_strength": None, "tuft_density": None},
    "canopies": {"radius": 2, "height": 2},
    "background_trees": {"count": None, "keep_clear": None, "height": 2, "canopy_radius": 2},
    "bushes": {"count": None, "radius": 2, "keep_clear": None, "max_distance": None},
    "rocks": {"count": None, "radius": 2, "keep_clear": None, "max_distance": None},
    "tree_lines": {"start": 2, "end": 2, "spacing": None, "height": 2, "canopy_radius": 2, "gaps": None},
    "buildings": {"pos": 2},
}
LIST_ELEMENTS = ("tree_lines", "buildings")

# Shared textures: near-white speckle multiplied by each geom's rgba (the renderer multiplies a geom's
# explicit rgba with its material's texture), so a few materials give many shades.
MATERIALS = {
    "leaf": dict(rgb1=(1.0, 1.0, 1.0), markrgb=(0.55, 0.62, 0.5), random=0.45),
    "bark": dict(rgb1=(1.0, 1.0, 1.0), markrgb=(0.6, 0.55, 0.5), random=0.3),
    "stone": dict(rgb1=(1.0, 1.0, 1.0), markrgb=(0.62, 0.62, 0.64), random=0.35),
    "wall": dict(rgb1=(1.0, 1.0, 1.0), markrgb=(0.8, 0.78, 0.75), random=0.15),
}


@dataclass(frozen=True)
class VisualGeom:
    """A render-only geom. size: sphere (r,), ellipsoid / box (a, b, c), capsule / cylinder (r, half)."""

    kind: str
    pos: tuple[float, float, float]
    size: tuple[float, ...]
    rgba: tuple[float, float, float, float]
    euler: tuple[float, float, float] = (0.0, 0.0, 0.0)
    material: str | None = None


def _jitter(rng, rgb, amount):
    return tuple(float(np.clip(c * (1 + rng.uniform(-amount, amount)), 0, 1)) for c in rgb) + (1.0,)


def _far_from(points: np.ndarray, lines: list[np.ndarray], clear: float) -> np.ndarray:
    """Mask of points [P, 2] farther than ``clear`` from every polyline."""
    ok = np.ones(len(points), bool)
    for line in lines:
        a, b = line[:-1], line[1:]
        d = b - a
        rel = points[:, None, :] - a[None]
        t = np.clip((rel * d[None]).sum(-1) / np.maximum((d * d).sum(-1), 1e-12)[None], 0, 1)
        dist = np.linalg.norm(rel - t[..., None] * d[None], axis=-1).min(1)
        ok &= dist > clear
    return ok


def _scatter(rng, count, box, lines, clear, spacing=0.0, near=None):
    """Up to ``count`` seeded points in box (x0, x1, y0, y1), farther than ``clear`` from the lines, at
    least ``spacing`` apart; with ``near`` = (lines, max_dist) also within max_dist of one of them."""
    x0, x1, y0, y1 = box
    cand = np.stack([rng.uniform(x0, x1, count * 8), rng.uniform(y0, y1, count * 8)], -1)
    keep = _far_from(cand, lines, clear)
    if near is not None:
        near_lines, far = near
        keep &= ~_far_from(cand, near_lines, far)
    out: list[np.ndarray] = []
    for p in cand[keep]:
        if len(out) >= count:
            break
        if spacing and out and np.min(np.linalg.norm(np.asarray(out) - p, axis=1)) < spacing:
            continue
        out.append(p)
    return np.asarray(out).reshape(-1, 2)


# ------------------------------------------------------------------------------------------ geoms


def _canopy(rng, x, y, top, radius, shade, blobs: int = 2) -> list[VisualGeom]:
    """``blobs`` overlapping leafy ellipsoids of one shade family around a trunk's top (each geom costs
    render time: two give an irregular crown)."""
    out = []
    for k in range(blobs):
        r = radius * (1.0 if k == 0 else rng.uniform(0.6, 0.85))
        off = rng.normal(0, 0.35 * radius, 2) if k else np.zeros(2)
        out.append(VisualGeom("ellipsoid", (x + off[0], y + off[1], top + rng.uniform(-0.1, 0.4) * r),
                              (r, r * rng.uniform(0.85, 1.1), r * rng.uniform(0.7, 0.95)), _jitter(rng, shade, 0.12),
                              material="leaf"))
    return out


def _tree(rng, x, y, z_ground, trunk_r, height, canopy_r, blobs: int = 2) -> list[VisualGeom]:
    """A visual-only tree: trunk + canopy."""
    trunk = VisualGeom("capsule", (x, y, z_ground + height / 2), (trunk_r, height / 2),
                       _jitter(rng, (0.30, 0.21, 0.12), 0.15), material="bark")
    return [trunk, *_canopy(rng, x, y, z_ground + height, canopy_r, _shade(rng), blobs)]


CANOPY_SHADES = ((0.16, 0.34, 0.10), (0.22, 0.40, 0.12), (0.12, 0.27, 0.11), (0.30, 0.42, 0.14),
                 (0.36, 0.34, 0.12))


def _shade(rng):
    return CANOPY_SHADES[int(rng.integers(len(CANOPY_SHADES)))]


def canopies(rng, trunks, spec) -> list[VisualGeom]:
    """Crowns on the collision trunks (vertical capsules): a visual trunk extension up to a tree height
    drawn from ``spec["height"]`` (the collision trunk keeps its size) and a canopy of ``spec["radius"]``.
    Tall trees keep their crowns above a low camera's view nearby, as in a real forest, so near views
    are not filled with crowns that change with every metre driven."""
    out = []
    for t in trunks:
        x, y, zc = t.pos
        r, half = t.size
        ground = zc - half
        top = ground + rng.uniform(*spec["height"])
        if top > zc + half:
            ext = 0.5 * (top - (zc + half))
            out.append(VisualGeom("capsule", (x, y, zc + half + ext), (0.8 * r, ext),
                                  _jitter(rng, (0.30, 0.21, 0.12), 0.1), material="bark"))
        out += _canopy(rng, x, y, top, rng.uniform(*spec["radius"]), _shade(rng))
    return out


def generate_geoms(spec: dict, rng, ground, extent, lines: list[np.ndarray], trunks) -> list[VisualGeom]:
    """Every visual-only geom of a validated ``scenery`` block (see ``SCHEMA``). ``ground(x, y)`` gives terrain heights
    (inside the map); ``extent`` = (x0, x1, y0, y1); ``lines``: the routes' goal and reference lines
    (kept clear); ``trunks``: the collision trees (they get canopies)."""
    x0, x1, y0, y1 = extent
    geoms: list[VisualGeom] = []
    # One child stream per element: adding, removing or resizing one leaves the others where they were.
    streams = dict(zip(("canopies", "background_trees", "bushes", "tree_lines", "rocks"), rng.spawn(5), strict=True))
    if "canopies" in spec:
        geoms += canopies(streams["canopies"], trunks, spec["canopies"])
    if "background_trees" in spec:
        s, rng = spec["background_trees"], streams["background_trees"]
        pts = _scatter(rng, int(s["count"]), (x0 + 0.5, x1 - 0.5, y0 + 0.5, y1 - 0.5), lines, s["keep_clear"],
                       spacing=2.5)
        for x, y in pts:
            geoms += _tree(rng, x, y, ground(x, y) - 0.1, rng.uniform(0.12, 0.25), rng.uniform(*s["height"]),
                           rng.uniform(*s["canopy_radius"]), blobs=1)
    if "bushes" in spec:
        s, rng = spec["bushes"], streams["bushes"]
        pts = _scatter(rng, int(s["count"]), (x0 + 0.5, x1 - 0.5, y0 + 0.5, y1 - 0.5), lines, s["keep_clear"],
                       spacing=0.8, near=(lines, s["max_distance"]))
        for x, y in pts:
            r = rng.uniform(*s["radius"])
            shade = ((0.20, 0.36, 0.12), (0.28, 0.40, 0.15), (0.35, 0.38, 0.16))[int(rng.integers(3))]
            for k in range(int(rng.integers(1, 3))):
                rr = r * (1.0 if k == 0 else 0.7)
                off = rng.normal(0, 0.4 * r, 2) if k else np.zeros(2)
                geoms.append(VisualGeom("ellipsoid", (x + off[0], y + off[1], ground(x, y) + 0.25 * rr),
                                        (rr, rr * rng.uniform(0.8, 1.2), rr * 0.75), _jitter(rng, shade, 0.12),
                                        material="leaf"))
    if "rocks" in spec:
        geoms += rocks(streams["rocks"], spec["rocks"], ground, extent, lines)
    rng = streams["tree_lines"]
    for tl in spec.get("tree_lines", ()):
        a, b = np.asarray(tl["start"], float), np.asarray(tl["end"], float)
        length = float(np.linalg.norm(b - a))
        n = max(int(length / tl["spacing"]), 1)
        for k in range(n + 1):
            if rng.uniform() < tl.get("gaps", 0.0):
                continue
            p = a + (b - a) * (k / n) + rng.normal(0, 0.3 * tl["spacing"], 2)
            geoms += _tree(rng, p[0], p[1], -0.2, 0.35, rng.uniform(*tl["height"]), rng.uniform(*tl["canopy_radius"]),
                           blobs=1)
    for b in spec.get("buildings", ()):
        geoms += building(b)
    return geoms


ROCK_SHADES = ((0.62, 0.61, 0.58), (0.48, 0.47, 0.46), (0.70, 0.66, 0.58), (0.38, 0.37, 0.38))


def rocks(rng, spec, ground, extent, lines) -> list[VisualGeom]:
    """Grey boulders (one to three flattened, tilted ellipsoids each, partly sunk) between ``keep_clear`` and
    ``max_distance`` m from the route lines: high-contrast near objects against the grass, so the view
    tells where along and beside the line the camera stands."""
    x0, x1, y0, y1 = extent
    pts = _scatter(rng, int(spec["count"]), (x0 + 0.5, x1 - 0.5, y0 + 0.5, y1 - 0.5), lines, spec["keep_clear"],
                   spacing=1.0, near=(lines, spec["max_distance"]))
    out = []
    for x, y in pts:
        r = rng.uniform(*spec["radius"])
        shade = ROCK_SHADES[int(rng.integers(len(ROCK_SHADES)))]
        for k in range(int(rng.integers(1, 4))):
            rr = r * (1.0 if k == 0 else rng.uniform(0.45, 0.7))
            off = rng.normal(0, 0.5 * r, 2) if k else np.zeros(2)
            out.append(VisualGeom("ellipsoid", (x + off[0], y + off[1], ground(x, y) + 0.15 * rr),
                                  (rr, rr * rng.uniform(0.7, 1.0), rr * rng.uniform(0.55, 0.8)),
                                  _jitter(rng, shade, 0.1), (float(rng.uniform(-12, 12)), float(rng.uniform(-12, 12)),
                                                             float(rng.uniform(0, 180))), material="stone"))
    return out


def building(b: dict) -> list[VisualGeom]:
    """A landmark made of boxes and cylinders: barn, house, silo or tower (placed around the map)."""
    x, y = b["pos"]
    yaw = float(b.get("yaw", 0.0))
    c, s = math.cos(math.radians(yaw)), math.sin(math.radians(yaw))
    at = lambda dx, dy, z: (x + c * dx - s * dy, y + s * dx + c * dy, z)
    kind = b["kind"]
    if kind == "barn":
        return [VisualGeom("box", at(0, 0, 2.0), (5.0, 3.5, 2.0), (0.62, 0.14, 0.10, 1), (0, 0, yaw), "wall"),
                VisualGeom("box", at(0, 0, 4.0), (5.2, 2.6, 2.6), (0.25, 0.22, 0.22, 1), (45, 0, yaw), "wall"),
                VisualGeom("box", at(5.05, 0, 1.3), (0.05, 1.2, 1.3), (0.9, 0.9, 0.88, 1), (0, 0, yaw))]
    if kind == "house":
        return [VisualGeom("box", at(0, 0, 1.6), (3.5, 3.0, 1.6), (0.92, 0.90, 0.84, 1), (0, 0, yaw), "wall"),
                VisualGeom("box", at(0, 0, 3.2), (3.7, 2.2, 2.2), (0.45, 0.18, 0.12, 1), (45, 0, yaw), "wall"),
                VisualGeom("box", at(3.55, 0.8, 1.0), (0.05, 0.5, 1.0), (0.2, 0.25, 0.35, 1), (0, 0, yaw))]
    if kind == "silo":
        return [VisualGeom("cylinder", at(0, 0, 5.0), (2.0, 5.0), (0.72, 0.74, 0.76, 1), (0, 0, 0), "wall"),
                VisualGeom("sphere", at(0, 0, 10.0), (2.0,), (0.55, 0.58, 0.62, 1))]
    if kind == "tower":
        return [VisualGeom("cylinder", at(0, 0, 6.0), (0.35, 6.0), (0.85, 0.85, 0.82, 1)),
                VisualGeom("cylinder", at(0, 0, 12.5), (2.2, 1.2), (0.78, 0.20, 0.16, 1)),
                VisualGeom("cylinder", at(0, 0, 1.5), (1.2, 1.5), (0.40, 0.40, 0.42, 1))]
    raise ValueError(f"unknown building kind {kind!r}; valid: {', '.join(BUILDINGS)}")


# ------------------------------------------------------------------------------------------ ground


def _blob_noise(rng, shape, wavelength_px):
    sigma = max(wavelength_px / 4.0, 0.5)
    n = cv2.GaussianBlur(rng.standard_normal(shape).astype(np.float32), (0, 0), sigma, borderType=cv2.BORDER_REFLECT)
    return n / (n.std() + 1e-9)


def extend_line(line, metres: float) -> np.ndarray:
    """The polyline [P, 2] continued ``metres`` straight on past its last point (its last segment's direction).

    A trail painted only up to a route's goal ends under the goal image: that view shows untrodden grass
    where every view before it shows the trail, so off-trail poses beside the goal resemble it more than
    the trail behind it does (README, "The last goal image")."""
    line = np.asarray(line, np.float64)
    if metres <= 0 or len(line) < 2:
        return line
    d = line[-1] - line[-2]
    return np.vstack([line, line[-1] + metres * d / max(float(np.hypot(*d)), 1e-9)])


def ground_base(spec: dict | None, shape, tex_res: float, lines: list[np.ndarray], rng,
                grass=(0.30, 0.46, 0.18)) -> np.ndarray:
    """Base ground colour [ty, tx, 3] in [0, 1] before hazards are painted: grass, with (when ``spec`` is
    given) lush/dry shade patches, dirt patches and worn trails along ``lines`` (the reference lines,
    continued ``trail_beyond`` metres past their ends when the spec gives it)."""
    ty, tx = shape
    col = np.broadcast_to(np.asarray(grass, np.float32), (ty, tx, 3)).copy()
    if not spec:
        return col
    px = 1.0 / tex_res
    lush = np.asarray((0.22, 0.40, 0.13), np.float32)
    dry = np.asarray((0.50, 0.50, 0.24), np.float32)
    patches = _blob_noise(rng, (ty, tx), spec["patch_wavelength"] * px)
    w = np.clip(0.5 + spec["patch_contrast"] * patches, 0, 1)[..., None]
    fine = _blob_noise(rng, (ty, tx), 0.25 * spec["patch_wavelength"] * px)[..., None]
    col = lush * (1 - w) + dry * w
    col = col * (1 + 0.07 * fine)
    dirt = np.asarray((0.47, 0.34, 0.21), np.float32)
    blobs = _blob_noise(rng, (ty, tx), spec["dirt_wavelength"] * px)
    thr = np.quantile(blobs, 1.0 - spec["dirt_fraction"])
    d = np.clip((blobs - thr) / 0.4, 0, 1)[..., None]
    col = col * (1 - d) + dirt * d
    if lines and spec.get("trail_width", 0) > 0:
        trail = np.zeros((ty, tx), np.float32)
        lines = [extend_line(line, spec.get("trail_beyond", 0.0)) for line in lines]
        pts = [np.round(np.asarray(line) * px).astype(np.int32) for line in lines]
        half = max(int(round(0.5 * spec["trail_width"] * px)), 1)
        for p in pts:
            cv2.polylines(trail, [p.reshape(-1, 1, 2)], False, 1.0, thickness=2 * half + 1, lineType=cv2.LINE_AA)
        trail = cv2.GaussianBlur(trail, (0, 0), 0.25 * half + 0.5)
        edge = 1 + 0.25 * _blob_noise(rng, (ty, tx), 0.6 * px)
        t = np.clip(trail * edge, 0, 1)[..., None] * spec.get("trail_strength", 0.7)
        col = col * (1 - t) + np.asarray((0.56, 0.46, 0.30), np.float32) * t
    if spec.get("tuft_density", 0) > 0:
        # Tufts: 1-2 texel dots of darker or straw-coloured grass.
        dots = rng.uniform(size=(ty, tx)) < spec["tuft_density"]
        tone = np.where(rng.uniform(size=(ty, tx)) < 0.6, 0.65, 1.25)[..., None]
        col = np.where(dots[..., None], np.clip(col * tone, 0, 1), col)
    return col


# ------------------------------------------------------------------------------------------- sky


def _face_directions(face: int, width: int) -> np.ndarray:
    """World directions [W, W, 3] of the texels of one skybox face (rows top to bottom as stored).

    Inverse of the renderer's lookup (mujoco_warp ``sample_skybox``): the world direction (x, y, z) maps to
    cube space (x, z, -y); faces +X, -X, +Y, -Y, +Z, -Z of that space are stacked vertically."""
    c = (np.arange(width) + 0.5) / width * 2 - 1
    sc, tc = np.meshgrid(c, c)  # [row = t, col = s]
    one = np.ones_like(sc)
    cube = {0: (one, -tc, -sc), 1: (-one, -tc, sc), 2: (sc, one, tc), 3: (sc, -one, -tc),
            4: (sc, -tc, one), 5: (-sc, -tc, -one)}[face]
    rx, ry, rz = cube
    d = np.stack([rx, -rz, ry], -1)
    return d / np.linalg.norm(d, axis=-1, keepdims=True)


def _ridge(az, rng, base_deg, amp_deg, waves):
    """A skyline elevation (degrees) as a function of azimuth (radians): a few seeded harmonics."""
    out = np.full_like(az, base_deg)
    for k in range(1, waves + 1):
        out += amp_deg / k**0.7 * np.sin(k * az + rng.uniform(0, 2 * np.pi)) * rng.uniform(0.5, 1.0)
    return out


def sky_cubemap(spec: dict, rng, width: int) -> np.ndarray:
    """The skybox texture [6 W, W, 3] uint8: gradient, clouds, two ridges, a peak, distant fields."""
    zen, hor = np.asarray(spec["zenith"]), np.asarray(spec["horizon"])
    far_c, near_c = np.asarray(spec["far_ridge_color"]), np.asarray(spec["near_ridge_color"])
    field = np.asarray(spec["field_color"])
    # Seeded shapes first (same draws for every face).
    far = dict(base_deg=spec["far_ridge_deg"], amp_deg=0.5 * spec["far_ridge_deg"], waves=5, seed=rng.integers(1 << 31))
    near = dict(base_deg=spec["near_ridge_deg"], amp_deg=0.6 * spec["near_ridge_deg"], waves=9,
                seed=rng.integers(1 << 31))
    clouds = [(rng.uniform(-np.pi, np.pi), rng.uniform(12, 45), rng.uniform(6, 16), rng.uniform(2, 5))
              for _ in range(int(spec["clouds"]))]
    peak_az, peak_w, peak_h = math.radians(spec["peak_azimuth_deg"]), math.radians(9.0), spec["peak_deg"]
    faces = []
    for f in range(6):
        d = _face_directions(f, width)
        az = np.arctan2(d[..., 1], d[..., 0])
        el = np.degrees(np.arcsin(np.clip(d[..., 2], -1, 1)))
        t = np.clip(el / 60.0, 0, 1)[..., None] ** 0.6
        col = hor * (1 - t) + zen * t
        for caz, cel, cw, ch in clouds:
            daz = np.degrees(np.angle(np.exp(1j * (az - caz))))
            blob = np.exp(-(daz / cw) ** 2 - ((el - cel) / ch) ** 2)[..., None]
            col = col * (1 - 0.8 * blob) + 0.97 * blob
        r_far = _ridge(az, np.random.default_rng(far["seed"]), far["base_deg"], far["amp_deg"], far["waves"])
        daz_peak = np.angle(np.exp(1j * (az - peak_az)))
        r_far = np.maximum(r_far, peak_h * np.maximum(0, 1 - np.abs(daz_peak) / peak_w))
        r_near = _ridge(az, np.random.default_rng(near["seed"]), near["base_deg"], near["amp_deg"], near["waves"])
        r_near = r_near + 0.35 * np.abs(np.sin(az * 37.0)) * (r_near > 0)  # tree-line bumps
        snow = (el > 0.75 * peak_h) & (np.abs(daz_peak) < peak_w)
        col = np.where(((el < r_far) & (el >= 0))[..., None], far_c, col)
        col = np.where(snow[..., None] & (el < r_far)[..., None], np.asarray((0.93, 0.94, 0.96)), col)
        col = np.where(((el < r_near) & (el >= 0))[..., None], near_c, col)
        below = el < 0
        fade = np.clip(-el / 20.0, 0, 1)[..., None]
        col = np.where(below[..., None], field * (1 - 0.35 * fade) + near_c * 0.35 * fade, col)
        faces.append(col)
    return (np.clip(np.concatenate(faces, 0), 0, 1) * 255).astype(np.uint8)
