"""Routes: goal points to follow in order, and the safe reference line a careful driver takes.

On the rough routes the straight line between consecutive goals crosses a hazard that the reference line
goes around: a model that only matches images drives the straight line, one that feels the terrain can
learn the detour. Specs live in ``envs/routes/NAME.json``.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np

from feelwm_jax.geometry import project_on_polyline
from feelwm_jax.sim.spec import SpecError, list_specs, read_spec


@dataclass(frozen=True)
class Route:
    name: str
    world: str  # the world map (envs/worlds/WORLD.json) the route lies in
    region: str
    goals: tuple[tuple[float, float], ...]
    reference: tuple[tuple[float, float], ...]  # the safe line, its corners rounded (spec: corner_radius)
    time_limit_s: float
    path: str = ""

    @property
    def start_pose(self) -> tuple[float, float, float]:
        """(x, y, yaw): the first reference point, facing along the first reference segment."""
        (x0, y0), (x1, y1) = self.reference[0], self.reference[1]
        return x0, y0, float(np.arctan2(y1 - y0, x1 - x0))

    @property
    def length(self) -> float:
        """Length of the reference line (m): the denominator of the progress metric."""
        ref = np.asarray(self.reference)
        return float(np.hypot(*np.diff(ref, axis=0).T).sum())


def section(route: Route, goal_index: int) -> Route:
    """The route's first part, ending at goal ``goal_index`` (> 0): its goals up to that one, the reference
    line up to the closest point to it (then to the goal itself), and the time limit scaled by length."""
    if not 0 < goal_index < len(route.goals):
        raise ValueError(f"route {route.name} has goals 0..{len(route.goals) - 1}; a section ends at goal 1 or later, "
                         f"got {goal_index}")
    end = np.asarray(route.goals[goal_index])
    ref = np.asarray(route.reference)
    # The last reference vertex before the reference passes closest to the goal.
    k = int(project_on_polyline(ref, end)[1])
    pts = [tuple(p) for p in ref[: k + 1].tolist()]
    if np.linalg.norm(np.asarray(pts[-1]) - end) > 1e-6:
        pts.append(tuple(end.tolist()))
    cut = Route(f"{route.name}-to-goal{goal_index}", route.world, route.region, route.goals[: goal_index + 1],
                tuple(pts), route.time_limit_s, route.path)
    limit = float(np.ceil(route.time_limit_s * cut.length / route.length))
    return dataclasses.replace(cut, time_limit_s=limit)


def from_goal(route: Route, goal_index: int) -> Route:
    """The route's last part, starting at goal ``goal_index`` (> 0, before the last): its goals from that one
    on, the reference line from that goal (joined to the line past its closest point; vertices within 0.5 m
    of it dropped, so the start heading follows the line), and the time limit scaled by length. What a
    robot that reached that goal has left to drive: e.g. the last segment from poses beside its start."""
    if not 0 < goal_index < len(route.goals) - 1:
        raise ValueError(f"route {route.name} has goals 0..{len(route.goals) - 1}; a route part starts at goal 1 .. "
                         f"{len(route.goals) - 2}, got {goal_index}")
    start = np.asarray(route.goals[goal_index])
    ref = np.asarray(route.reference)
    k = int(project_on_polyline(ref, start)[1])
    rest = [p for p in ref[k + 1:] if np.linalg.norm(p - start) > 0.5] or [ref[-1]]
    cut = Route(f"{route.name}-from-goal{goal_index}", route.world, route.region, route.goals[goal_index:],
                (tuple(start.tolist()), *(tuple(p.tolist()) for p in rest)), route.time_limit_s, route.path)
    limit = float(np.ceil(route.time_limit_s * cut.length / route.length))
    return dataclasses.replace(cut, time_limit_s=limit)


def as_route(route) -> Route:
    """A Route as given, or loaded by name or path."""
    return route if isinstance(route, Route) else load_route(route)


def list_routes() -> list[str]:
    return list_specs("routes")


def _points(spec: dict, key: str, path: Path, min_len: int) -> tuple[tuple[float, float], ...]:
    if key not in spec:
        raise SpecError(f"{path}: route is missing field {key!r}")
    v = spec[key]
    ok = isinstance(v, list) and len(v) >= min_len and all(
        isinstance(p, list) and len(p) == 2 and all(isinstance(a, (int, float)) and not isinstance(a, bool) for a in p)
        for p in v)
    if not ok:
        raise SpecError(f"{path}: route field {key!r} must be a list of at least {min_len} [x, y] points, got {v!r}")
    return tuple((float(a), float(b)) for a, b in v)


def fillet_polyline(points, radius: float, step: float = 0.5) -> tuple[tuple[float, float], ...]:
    """The polyline with each corner replaced by a circular arc of ``radius`` (shrunk where a segment is too
    short: each tangent point stays within 45 % of its segment), sampled every ~``step`` metres: the
    line a careful driver takes through the vertices of a reference line."""
    pts = np.asarray(points, np.float64)
    out = [pts[0]]
    for a, b, c in zip(pts[:-2], pts[1:-1], pts[2:], strict=True):
        u, v = (b - a) / np.linalg.norm(b - a), (c - b) / np.linalg.norm(c - b)
        turn = float(np.arccos(np.clip(u @ v, -1.0, 1.0)))
        if turn < 1e-3 or radius <= 0:
            out.append(b)
            continue
        t = min(radius * np.tan(turn / 2), 0.45 * np.linalg.norm(b - a), 0.45 * np.linalg.norm(c - b))
        r = t / np.tan(turn / 2)
        p0 = b - u * t
        normal = np.array([-u[1], u[0]]) * np.sign(u[0] * v[1] - u[1] * v[0])
        centre = p0 + normal * r
        a0 = np.arctan2(*(p0 - centre)[::-1])
        sweep = float(np.angle(np.exp(1j * (np.arctan2(*(b + v * t - centre)[::-1]) - a0))))
        for f in np.linspace(0.0, 1.0, max(int(abs(sweep) * r / step), 2) + 1):
            out.append(centre + r * np.array([np.cos(a0 + f * sweep), np.sin(a0 + f * sweep)]))
    out.append(pts[-1])
    return tuple((round(float(x), 4), round(float(y), 4)) for x, y in out)


def parse_route(spec: dict, path: Path) -> Route:
    if not isinstance(spec, dict):
        raise SpecError(f"{path}: the top level must be an object")
    for key in ("name", "world", "region"):
        if not isinstance(spec.get(key), str):
            raise SpecError(f"{path}: route field {key!r} must be a string, got {spec.get(key)!r}")
    t = spec.get("time_limit_s")
    if not isinstance(t, (int, float)) or isinstance(t, bool) or t <= 0:
        raise SpecError(f"{path}: route field 'time_limit_s' must be a positive number, got {t!r}")
    goals = _points(spec, "goals", path, 2)
    reference = _points(spec, "reference", path, 2)
    radius = spec.get("corner_radius", 0.0)
    if not isinstance(radius, (int, float)) or isinstance(radius, bool) or radius < 0:
        raise SpecError(f"{path}: route field 'corner_radius' must be a number >= 0, got {radius!r}")
    if radius > 0:
        reference = fillet_polyline(reference, float(radius))
    return Route(spec["name"], spec["world"], spec["region"], goals, reference, float(t), str(path))


def load_route(name_or_path: str) -> Route:
    """A route by name (``envs/routes/NAME.json``) or path; errors name the file and the field."""
    spec, path = read_spec("routes", name_or_path, "route")
    return parse_route(spec, path)


@lru_cache(maxsize=8)
def routes_in_world(world: str) -> tuple[Route, ...]:
    return tuple(r for r in (load_route(n) for n in list_routes()) if r.world == world)


def all_route_lines(world: str) -> list[np.ndarray]:
    """Every goal line and reference line of the world's routes (trees are kept clear of them)."""
    lines = []
    for r in routes_in_world(world):
        lines.append(np.asarray(r.goals))
        lines.append(np.asarray(r.reference))
    return lines


def sample_polyline(points, spacing: float) -> np.ndarray:
    """Points every ``spacing`` metres along a polyline (both ends included)."""
    pts = np.asarray(points, np.float64)
    seg = np.hypot(*np.diff(pts, axis=0).T)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    q = np.append(np.arange(0.0, s[-1], spacing), s[-1])
    return np.stack([np.interp(q, s, pts[:, 0]), np.interp(q, s, pts[:, 1])], -1)


def hazard_fraction(terrain, points, spacing: float = 0.1) -> float:
    """Fraction of a polyline that runs over hazard cells of the terrain."""
    pts = sample_polyline(points, spacing)
    return float(np.mean(terrain.hazard_at(pts[:, 0], pts[:, 1])))
