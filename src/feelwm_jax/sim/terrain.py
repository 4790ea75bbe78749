"""One large shared off-road terrain: heightfield, roughness, texture and obstacle geoms, from a spec + seed.

With MJX's Warp backend the heightfield cannot differ per world and the renderer reads it once, so every
region (park, forest, hill) lives side by side in one map and worlds start at different places in it.
The spec (``envs/worlds/*.json``) places the hazards; the seed draws the micro-relief, the rocks inside
rock fields and the scattered trees. Everything is numpy and deterministic: the same (spec, seed) gives
bit-identical arrays.

Heights are metres in world coordinates; arrays are indexed [row = y, col = x] with row 0 at the map's
minimum y, which is MuJoCo's hfield layout.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from feelwm_jax.geometry import project_on_polyline
from feelwm_jax.sim import scenery as scenery_mod
from feelwm_jax.sim.routes import all_route_lines, routes_in_world
from feelwm_jax.sim.spec import SpecError, read_spec

# What each hazard type needs, checked at load time so that a malformed spec names its field.
_HAZARD_FIELDS: dict[str, tuple[str, ...]] = {
    "noise": ("x", "amplitude", "wavelength"),
    "mound": ("center", "sigma", "height"),
    "side_slope": ("center", "length", "width", "angle_deg", "taper"),
    "ditch": ("start", "end", "depth", "width"),
    "rock_field": ("center", "radius", "amplitude", "rocks"),
    "root_ridges": ("start", "end", "count", "height", "spacing"),
    "trees": ("x", "count", "keep_clear"),
    "rock": ("pos", "radius"),
    "log": ("start", "end", "radius"),
}


@dataclass(frozen=True)
class Obstacle:
    """A static collision geom: 'sphere' (rocks), 'capsule' (logs, trees)."""

    kind: str
    pos: tuple[float, float, float]
    size: tuple[float, ...]  # sphere: (r,); capsule: (r, half_length)
    euler: tuple[float, float, float]  # degrees
    rgba: tuple[float, float, float, float]


@dataclass(frozen=True)
class Terrain:
    name: str
    origin: tuple[float, float]  # world (x, y) of cell [0, 0]
    resolution: float  # metres per cell
    heights: np.ndarray  # [ny, nx] float32 metres
    roughness: np.ndarray  # [ny, nx] local RMS height deviation (m) within ~1 m
    slope_deg: np.ndarray  # [ny, nx]
    hazard: np.ndarray  # [ny, nx] bool: rough, steep, ditch or obstacle footprint
    texture: np.ndarray  # [ty, tx, 3] uint8, row 0 at minimum y
    obstacles: tuple[Obstacle, ...]
    regions: dict[str, tuple[float, float]]  # region name -> (x_min, x_max)
    scenery: tuple[scenery_mod.VisualGeom, ...] = ()  # render-only geoms (no contact)
    sky: np.ndarray | None = None  # [6 W, W, 3] uint8 skybox cube map, or None (black sky)

    @property
    def shape(self) -> tuple[int, int]:
        return self.heights.shape

    @property
    def extent(self) -> tuple[float, float, float, float]:
        """(x_min, x_max, y_min, y_max) of the cell centres."""
        ny, nx = self.heights.shape
        x0, y0 = self.origin
        return x0, x0 + (nx - 1) * self.resolution, y0, y0 + (ny - 1) * self.resolution

    def height_at(self, x, y) -> np.ndarray:
        """Bilinear height under world points (numpy; see ``sim.env`` for the jax twin)."""
        return bilinear(self.heights, self.origin, self.resolution, np.asarray(x), np.asarray(y))

    def hazard_at(self, x, y) -> np.ndarray:
        ny, nx = self.hazard.shape
        i = np.clip(np.rint((np.asarray(y) - self.origin[1]) / self.resolution).astype(int), 0, ny - 1)
        j = np.clip(np.rint((np.asarray(x) - self.origin[0]) / self.resolution).astype(int), 0, nx - 1)
        return self.hazard[i, j]


def bilinear(grid, origin, resolution, x, y, xp=np):
    """Bilinear interpolation of a [ny, nx] grid at world points (numpy or jax.numpy via ``xp``)."""
    ny, nx = grid.shape
    fx = xp.clip((x - origin[0]) / resolution, 0.0, nx - 1.000001)
    fy = xp.clip((y - origin[1]) / resolution, 0.0, ny - 1.000001)
    j0 = xp.floor(fx).astype(xp.int32)
    i0 = xp.floor(fy).astype(xp.int32)
    tx, ty = fx - j0, fy - i0
    h00, h01 = grid[i0, j0], grid[i0, j0 + 1]
    h10, h11 = grid[i0 + 1, j0], grid[i0 + 1, j0 + 1]
    return (1 - ty) * ((1 - tx) * h00 + tx * h01) + ty * ((1 - tx) * h10 + tx * h11)


# ----------------------------------------------------------------------------------------------- spec


def load_world_spec(name_or_path: str) -> tuple[dict, Path]:
    """Read and validate a world spec by name (``envs/worlds/NAME.json``) or path."""
    spec, path = read_spec("worlds", name_or_path, "world map")
    validate_world_spec(spec, path)
    return spec, path


def _need(obj: dict, key: str, path: Path, where: str, kind=(int, float), length: int | None = None):
    if key not in obj:
        raise SpecError(f"{path}: {where} is missing field {key!r}")
    v = obj[key]
    if length is not None:
        ok = isinstance(v, list) and len(v) == length and all(isinstance(a, (int, float)) for a in v)
        if not ok:
            raise SpecError(f"{path}: {where}.{key} must be a list of {length} numbers, got {v!r}")
    elif not isinstance(v, kind) or isinstance(v, bool):
        raise SpecError(f"{path}: {where}.{key} must be {getattr(kind, '__name__', 'a number')}, got {v!r}")
    return v


def validate_world_spec(spec: dict, path: Path) -> None:
    if not isinstance(spec, dict):
        raise SpecError(f"{path}: the top level must be an object")
    _need(spec, "name", path, "world", str)
    _need(spec, "size", path, "world", length=2)
    _need(spec, "resolution", path, "world")
    _need(spec, "texture_resolution", path, "world")
    regions = _need(spec, "regions", path, "world", list)
    for i, r in enumerate(regions):
        _need(r, "name", path, f"regions[{i}]", str)
        _need(r, "x", path, f"regions[{i}]", length=2)
    hazards = _need(spec, "hazards", path, "world", list)
    for i, h in enumerate(hazards):
        where = f"hazards[{i}]"
        kind = _need(h, "type", path, where, str)
        if kind not in _HAZARD_FIELDS:
            raise SpecError(f"{path}: {where}.type {kind!r} is unknown; valid: {', '.join(_HAZARD_FIELDS)}")
        for key in _HAZARD_FIELDS[kind]:
            if key not in h:
                raise SpecError(f"{path}: {where} ({kind}) is missing field {key!r}")
            v = h[key]
            if isinstance(v, list):
                if not all(isinstance(a, (int, float)) for a in v) or len(v) != 2:
                    raise SpecError(f"{path}: {where}.{key} must be a list of 2 numbers, got {v!r}")
            elif not isinstance(v, (int, float)) or isinstance(v, bool):
                raise SpecError(f"{path}: {where}.{key} must be a number or [x, y], got {v!r}")
    if "scenery" in spec:
        _validate_scenery(spec["scenery"], path)


def _validate_scenery(scen, path: Path) -> None:
    if not isinstance(scen, dict):
        raise SpecError(f"{path}: scenery must be an object")
    unknown = sorted(set(scen) - set(scenery_mod.SCHEMA))
    if unknown:
        raise SpecError(f"{path}: scenery has unknown elements {unknown}; valid: {', '.join(scenery_mod.SCHEMA)}")
    for name, fields in scenery_mod.SCHEMA.items():
        if name not in scen:
            continue
        items = scen[name]
        if name in scenery_mod.LIST_ELEMENTS:
            if not isinstance(items, list):
                raise SpecError(f"{path}: scenery.{name} must be a list of objects")
        else:
            items = [items]
        for i, item in enumerate(items):
            where = f"scenery.{name}" + (f"[{i}]" if name in scenery_mod.LIST_ELEMENTS else "")
            if not isinstance(item, dict):
                raise SpecError(f"{path}: {where} must be an object")
            for key, length in fields.items():
                _need(item, key, path, where, length=length)
            if name == "buildings" and item.get("kind") not in scenery_mod.BUILDINGS:
                raise SpecError(f"{path}: {where}.kind must be one of {', '.join(scenery_mod.BUILDINGS)}, "
                                f"got {item.get('kind')!r}")


# ------------------------------------------------------------------------------------------ generation


def _smooth_noise(rng, shape, wavelength_cells: float) -> np.ndarray:
    """Unit-RMS band-limited noise: white noise blurred at the wavelength, renormalised."""
    sigma = max(wavelength_cells / 4.0, 0.5)
    n = cv2.GaussianBlur(rng.standard_normal(shape).astype(np.float32), (0, 0), sigma, borderType=cv2.BORDER_REFLECT)
    return n / (n.std() + 1e-9)


def _segment_frame(xx, yy, start, end):
    """Along-segment coordinate s in [0, L] (unclipped) and signed lateral distance of each point."""
    a, b = np.asarray(start, float), np.asarray(end, float)
    d = b - a
    length = float(np.hypot(*d))
    u = d / length
    px, py = xx - a[0], yy - a[1]
    s = px * u[0] + py * u[1]
    lat = -px * u[1] + py * u[0]
    return s, lat, length


def _smoothstep(x):
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3 - 2 * x)


def generate(spec: dict, seed: int = 0) -> Terrain:
    """Build the terrain of a validated world spec. Deterministic in (spec, seed)."""
    res = float(spec["resolution"])
    sx, sy = (float(v) for v in spec["size"])
    nx, ny = int(round(sx / res)) + 1, int(round(sy / res)) + 1
    xs = np.arange(nx) * res
    ys = np.arange(ny) * res
    xx, yy = np.meshgrid(xs, ys)
    rng = np.random.default_rng(seed)
    h = np.zeros((ny, nx), np.float64)
    ditch = np.zeros((ny, nx), bool)
    obstacles: list[Obstacle] = []
    pending_trees = []

    for hz in spec["hazards"]:
        kind = hz["type"]
        if kind == "noise":
            # Region-wide micro-relief, faded in over 2 m at the region's edges so regions join smoothly.
            x0, x1 = hz["x"]
            w = _smoothstep((xx - x0) / 2.0) * _smoothstep((x1 - xx) / 2.0)
            h += w * hz["amplitude"] * _smooth_noise(rng, h.shape, hz["wavelength"] / res)
        elif kind == "mound":
            cx, cy = hz["center"]
            h += hz["height"] * np.exp(-((xx - cx) ** 2 + (yy - cy) ** 2) / (2 * hz["sigma"] ** 2))
        elif kind == "side_slope":
            # A strip along x tilted sideways at angle_deg: driving along it rolls the robot. Its centre
            # line keeps the surrounding height; the tilt fades in over `taper` metres at both ends and the
            # raised/lowered sides blend back to the surroundings at a gentler grade.
            cx, cy = hz["center"]
            half_l, half_w = hz["length"] / 2, hz["width"] / 2
            tilt = math.tan(math.radians(hz["angle_deg"]))
            along = _smoothstep((half_l - np.abs(xx - cx)) / hz["taper"])
            lat = yy - cy
            inner = np.clip(lat, -half_w, half_w) * tilt
            outer_len = 3.5 * half_w
            beyond = np.clip(np.abs(lat) - half_w, 0, outer_len)
            fade = 1.0 - _smoothstep(beyond / outer_len)
            h += along * inner * fade
        elif kind == "ditch":
            # Flat-bottomed trench with steep walls, deeper than a wheel can climb out of.
            s, lat, length = _segment_frame(xx, yy, hz["start"], hz["end"])
            half = hz["width"] / 2
            wall = 0.3 * half
            across = _smoothstep((half - np.abs(lat)) / wall)
            ends = _smoothstep(np.minimum(s, length - s) / wall)
            profile = across * ends
            h -= hz["depth"] * profile
            ditch |= profile > 0.05
        elif kind == "rock_field":
            cx, cy = hz["center"]
            r = hz["radius"]
            dist = np.hypot(xx - cx, yy - cy)
            w = _smoothstep((r - dist) / 0.8)
            bumps = _smooth_noise(rng, h.shape, 0.6 / res)
            h += w * hz["amplitude"] * bumps
            for _ in range(int(hz["rocks"])):
                ang, rad = rng.uniform(0, 2 * np.pi), r * np.sqrt(rng.uniform(0.0, 0.8))
                rr = float(rng.uniform(0.18, 0.38))
                obstacles.append(("rock", (cx + rad * np.cos(ang), cy + rad * np.sin(ang)), rr))
        elif kind == "root_ridges":
            # Parallel ridges crossing the segment start->end, like exposed roots.
            s, lat, length = _segment_frame(xx, yy, hz["start"], hz["end"])
            along_window = _smoothstep(np.minimum(s, length - s) / 0.5)
            for k in range(int(hz["count"])):
                c = (k - (hz["count"] - 1) / 2) * hz["spacing"] + rng.uniform(-0.2, 0.2) * hz["spacing"]
                h += along_window * hz["height"] * np.exp(-(((lat - c) / 0.18) ** 2))
        elif kind == "trees":
            pending_trees.append(hz)
        elif kind == "rock":
            obstacles.append(("rock", tuple(hz["pos"]), float(hz["radius"])))
        elif kind == "log":
            obstacles.append(("log", (tuple(hz["start"]), tuple(hz["end"])), float(hz["radius"])))

    h = h.astype(np.float32)
    origin = (0.0, 0.0)
    ground = lambda x, y: float(bilinear(h, origin, res, np.float64(x), np.float64(y)))
    geoms = []
    for kind, where, r in obstacles:
        if kind == "rock":
            (x, y) = where
            # Half-buried sphere: grey, protruding about 0.7 r above the ground.
            geoms.append(Obstacle("sphere", (x, y, ground(x, y) - 0.3 * r), (r,), (0, 0, 0), (0.45, 0.44, 0.42, 1)))
        else:
            (a, b) = where
            mx, my = (a[0] + b[0]) / 2, (a[1] + b[1]) / 2
            half = float(np.hypot(b[0] - a[0], b[1] - a[1])) / 2
            yaw = math.degrees(math.atan2(b[1] - a[1], b[0] - a[0]))
            z = max(ground(mx, my), ground(*a), ground(*b)) + 0.6 * r
            geoms.append(Obstacle("capsule", (mx, my, z), (r, half), (0, 90, yaw), (0.36, 0.24, 0.13, 1)))
    for hz in pending_trees:
        geoms.extend(_place_trees(rng, hz, spec, ground))

    slope = _slope_deg(h, res)
    rough = _local_roughness(h, res)
    hazard = (rough > 0.045) | (slope > 25.0) | ditch
    for g in geoms:
        rad = g.size[0] + 0.3
        if g.kind == "sphere":
            hazard |= np.hypot(xx - g.pos[0], yy - g.pos[1]) < rad
    # Scenery draws from its own stream: adding or changing it leaves heights and obstacles bit-identical.
    scen = spec.get("scenery", {})
    ground_rng, geom_rng, sky_rng = np.random.default_rng([seed, 1]).spawn(3)
    tex_res = float(spec["texture_resolution"])
    ref_lines = _route_lines(spec["name"], reference_only=True)
    ty, tx = (int(round((n - 1) * res / tex_res)) + 1 for n in h.shape)
    base = scenery_mod.ground_base(scen.get("ground"), (ty, tx), tex_res, ref_lines, ground_rng)
    texture = _paint_texture(h, rough, slope, ditch, base, tex_res, rng)
    extent = (0.0, (nx - 1) * res, 0.0, (ny - 1) * res)
    trunks = [g for g in geoms if g.kind == "capsule" and g.euler == (0, 0, 0)]
    visual = scenery_mod.generate_geoms(scen, geom_rng, ground, extent, _route_lines(spec["name"]), trunks)
    sky = scenery_mod.sky_cubemap(scen["sky"], sky_rng, int(scen["sky"]["face"])) if "sky" in scen else None
    regions = {r["name"]: (float(r["x"][0]), float(r["x"][1])) for r in spec["regions"]}
    return Terrain(spec["name"], origin, res, h, rough.astype(np.float32), slope.astype(np.float32), hazard,
                   texture, tuple(geoms), regions, tuple(visual), sky)


def _route_lines(world: str, reference_only: bool = False) -> list[np.ndarray]:
    if reference_only:
        return [np.asarray(r.reference) for r in routes_in_world(world)]
    return all_route_lines(world)


def _place_trees(rng, hz, spec, ground) -> list[Obstacle]:
    """Trees (vertical capsules) scattered in an x range, kept clear of the routes' lines."""
    x0, x1 = hz["x"]
    sy = float(spec["size"][1])
    lines = _route_lines(spec["name"])
    trees, tries = [], 0
    while len(trees) < int(hz["count"]) and tries < 5000:
        tries += 1
        x, y = rng.uniform(x0 + 1, x1 - 1), rng.uniform(1, sy - 1)
        if any(project_on_polyline(line, np.array([x, y]))[2] < hz["keep_clear"] for line in lines):
            continue
        if any(np.hypot(x - t.pos[0], y - t.pos[1]) < 2.0 for t in trees):
            continue
        r, half = float(rng.uniform(0.12, 0.22)), 1.8
        trees.append(Obstacle("capsule", (x, y, ground(x, y) + half - 0.2), (r, half), (0, 0, 0),
                              (0.30, 0.21, 0.12, 1)))
    return trees


def _slope_deg(h, res) -> np.ndarray:
    gy, gx = np.gradient(h.astype(np.float64), res)
    return np.degrees(np.arctan(np.hypot(gx, gy)))


def _local_roughness(h, res) -> np.ndarray:
    """RMS deviation from the 1 m-smoothed surface, averaged over ~1 m: what the wheels feel as bumps."""
    h = h.astype(np.float32)
    base = cv2.GaussianBlur(h, (0, 0), 0.5 / res, borderType=cv2.BORDER_REFLECT)
    dev2 = cv2.GaussianBlur((h - base) ** 2, (0, 0), 0.5 / res, borderType=cv2.BORDER_REFLECT)
    return np.sqrt(np.maximum(dev2, 0))


def _paint_texture(h, rough, slope, ditch, base, tex_res, rng) -> np.ndarray:
    """Colour that correlates with what the wheels will feel, over the scenery's ground colour ``base``
    [ty, tx, 3] (grass shades, dirt patches, trails): brown-grey gravel where it is rough, bare dirt on
    steep slopes, dark mud in ditches, hill-shaded so relief reads."""
    ty, tx = base.shape[:2]
    up = lambda a: cv2.resize(a.astype(np.float32), (tx, ty), interpolation=cv2.INTER_LINEAR)
    hh, rr, ss = up(h), up(rough), up(slope)
    dd = up(ditch.astype(np.float32))
    gravel = np.array([0.55, 0.50, 0.42])
    dirt = np.array([0.52, 0.38, 0.22])
    mud = np.array([0.22, 0.16, 0.10])
    speck = rng.standard_normal((ty, tx, 1)).astype(np.float32) * 0.035
    w_rough = np.clip(rr / 0.05, 0, 1)[..., None]
    w_slope = np.clip((ss - 12.0) / 18.0, 0, 1)[..., None]
    col = base * (1 - w_rough) + gravel * w_rough
    col = col * (1 - w_slope) + dirt * w_slope
    col = col * (1 - dd[..., None]) + mud * dd[..., None]
    gy, gx = np.gradient(hh.astype(np.float64), tex_res)
    normal = np.stack([-gx, -gy, np.ones_like(gx)], -1)
    normal /= np.linalg.norm(normal, axis=-1, keepdims=True)
    sun = np.array([-0.4, -0.5, 0.77])
    shade = 0.55 + 0.45 * np.clip(normal @ (sun / np.linalg.norm(sun)), 0, 1)
    col = col * shade[..., None] * 1.35 + speck
    return (np.clip(col, 0, 1) * 255).astype(np.uint8)


# ----------------------------------------------------------------------------------------------- maps


def save_map_png(terrain: Terrain, path, routes=(), trajectories=(), failures=(), title: str | None = None,
                 layer: str = "roughness", colors=None) -> Path:
    """Top-down map: texture or roughness with obstacles, routes (goals + reference line), trajectories
    and failure markers. ``trajectories``: list of (label, [T, 2] xy); ``failures``: list of (kind, x, y);
    ``colors``: optional matplotlib colour per trajectory (None, or a None entry: the default cycle)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    x0, x1, y0, y1 = terrain.extent
    fig_w = 14
    fig, ax = plt.subplots(figsize=(fig_w, fig_w * (y1 - y0) / (x1 - x0) + 1.2), dpi=110)
    if layer == "texture":
        ax.imshow(terrain.texture, origin="lower", extent=(x0, x1, y0, y1))
    else:
        im = ax.imshow(terrain.roughness * 100, origin="lower", extent=(x0, x1, y0, y1), cmap="magma", vmin=0,
                       vmax=8)
        ax.contour(np.linspace(x0, x1, terrain.shape[1]), np.linspace(y0, y1, terrain.shape[0]), terrain.heights,
                   levels=12, colors="white", linewidths=0.4, alpha=0.5)
        ax.contourf(np.linspace(x0, x1, terrain.shape[1]), np.linspace(y0, y1, terrain.shape[0]),
                    terrain.slope_deg, levels=[25, 90], colors=["cyan"], alpha=0.25)
        fig.colorbar(im, ax=ax, fraction=0.02, pad=0.01, label="roughness (cm RMS); cyan: slope > 25 deg")
    for g in terrain.obstacles:
        if g.kind == "sphere":
            ax.add_patch(plt.Circle(g.pos[:2], g.size[0], color="lightgrey", ec="k", lw=0.4))
        elif g.euler[1] == 90:  # log lying down
            yaw = math.radians(g.euler[2])
            dx, dy = g.size[1] * math.cos(yaw), g.size[1] * math.sin(yaw)
            ax.plot([g.pos[0] - dx, g.pos[0] + dx], [g.pos[1] - dy, g.pos[1] + dy], color="saddlebrown", lw=3)
        else:
            ax.add_patch(plt.Circle(g.pos[:2], g.size[0] * 2, color="darkgreen", alpha=0.9))
    for name, (a, b) in terrain.regions.items():
        ax.axvline(a, color="w", lw=0.5, ls=":")
        ax.text((a + b) / 2, y1 - 1.0, name, color="w", ha="center", va="top", fontsize=10, weight="bold")
    for route in routes:
        ref = np.asarray(route.reference)
        goals = np.asarray(route.goals)
        ax.plot(ref[:, 0], ref[:, 1], color="deepskyblue", lw=1.5, ls="--")
        ax.plot(goals[:, 0], goals[:, 1], color="w", lw=0.8, ls=":")
        ax.scatter(goals[:, 0], goals[:, 1], marker="*", s=90, color="gold", ec="k", lw=0.5, zorder=5)
    for i, (label, xy) in enumerate(trajectories):
        xy = np.asarray(xy)
        color = {"color": colors[i]} if colors is not None and colors[i] is not None else {}
        ax.plot(xy[:, 0], xy[:, 1], lw=1.0, label=label or None, **color)
    markers = {"rollover": ("X", "red"), "collision": ("s", "orange"), "stall": ("o", "yellow"),
               "diverged": ("P", "magenta")}
    for kind, x, y in failures:
        m, c = markers.get(kind, ("x", "red"))
        ax.scatter([x], [y], marker=m, s=60, color=c, ec="k", lw=0.5, zorder=6)
    handles = [plt.Line2D([], [], marker=m, color=c, ls="", label=k) for k, (m, c) in markers.items()]
    labelled = [h for h in ax.get_legend_handles_labels()[0] if not h.get_label().startswith("_")]
    if len(labelled) <= 12:
        handles += labelled
    ax.legend(handles=handles, loc="lower right", fontsize=7, ncol=2)
    ax.set_xlim(x0, x1)
    ax.set_ylim(y0, y1)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title(title or f"{terrain.name}: {layer}")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path
