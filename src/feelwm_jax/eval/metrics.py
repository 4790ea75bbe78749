"""Closed-loop navigation metrics (the paper's Table 2) and the goal-advance rule.

Per episode (:func:`episode_metrics`):

* ``success`` -- the robot came within ``success_radius`` (strictly less, as the env's ``arrived``) of the
  route's final goal at some logged pose, no failure happened at or before that time, and that time is
  within the route's ``time_limit_s``.
* ``progress`` -- % of the route's reference length: every logged (x, y) within ``corridor_m`` (3 m) of the
  reference polyline is projected on it (closest point), the furthest arc length reached is divided by the
  line's length; capped at 100. The corridor keeps a robot that wanders off the map's route from scoring
  the arc length of a far-away closest point (e.g. the line's end).
* ``closest_to_goal`` -- the smallest distance (m) from the robot to the route's final goal over the poses
  that count for ``success`` (before the first failure, within the time limit): success is exactly
  ``closest_to_goal < success_radius``, so a miss says by how much.
* ``cross_track`` -- mean distance (m) of the logged (x, y) from the reference polyline (closest point):
  how far off the line the robot drove, whatever its progress.
* ``roughness`` -- realized roughness: population std (ddof 0) of vertical acceleration ``acc_z`` (m/s^2)
  over the episode's 100 Hz samples.
* ``yaw_vibration`` -- mean absolute heading rate (rad/s) from the logged poses: yaw is unwrapped, then
  ``mean(|diff(yaw)|) / dt``, so a wrap through +-pi is no spike.
* one boolean per failure kind of the robot (``failure_kinds``: the Husky's ``FAILURES`` rollover,
  collision, stall, diverged by default; the legged robot adds fall), plus ``failure``
  (any), ``time_to_goal`` (s, or None when not successful) and ``duration`` (s, time of the last pose).

Time convention: pose ``i`` is at time ``t0 + i * dt`` (``t0 = 0``: pose 0 is the start pose; pass
``t0 = dt`` when only post-step poses are logged). Failure times are in the same clock (the env's
``failure_time``).

Aggregation (:func:`aggregate`): rates (success and each failure kind) get a 95 % Wilson score interval;
continuous means (progress, roughness, yaw vibration, duration, and time to goal over the successful
episodes) get a 95 % Student-t interval ``mean +- t_{0.975, n-1} * s / sqrt(n)`` (s with ddof 1).

Goal advance (:func:`advance_goal`): at most ONE goal per call, and the last goal is never passed. The
index moves from goal k to k + 1 when the privileged (x, y) is strictly within ``radius`` of goal k, or
(with ``pass_corridor`` > 0) when the robot has passed goal k: it is beyond the line through goal k
perpendicular to the route there (the direction from goal k - 1 to goal k + 1) and within
``pass_corridor`` metres of goal k. The second condition is what keeps a robot that passes a goal to one
side (outside the radius) from chasing a view that is now behind it. Called once per control step, a
robot that is already inside the next goal's radius advances again on the following step (0.1 s later).
Works on numpy and on jax arrays (inside ``jit``/``vmap``/``lax.scan``).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence

import numpy as np
from scipy import stats

from feelwm_jax.geometry import project_on_polyline
from feelwm_jax.schema import ALL_FAILURES, FAILURES

Z95 = 1.959963984540054  # standard normal 0.975 quantile

RATE_METRICS = ("success", "failure", *FAILURES)  # the wheeled robot's; ``aggregate`` adds any other kind
CONTINUOUS_METRICS = ("progress", "closest_to_goal", "cross_track", "roughness", "yaw_vibration", "duration")


# ------------------------------------------------------------------------------------------- per episode


def _failure_times(failures, kinds=FAILURES) -> dict[str, float | None]:
    """Earliest time per failure kind, from a dict kind -> time/None or an iterable of (kind, time)."""
    out: dict[str, float | None] = {f: None for f in kinds}
    if failures is None:
        return out
    items = failures.items() if isinstance(failures, Mapping) else failures
    for kind, t in items:
        if kind not in out:
            raise ValueError(f"unknown failure kind {kind!r}; valid: {', '.join(kinds)}")
        if t is None:
            continue
        t = float(t)
        if t < 0:  # the env's failure_time uses -1 for "did not happen"
            continue
        out[kind] = t if out[kind] is None else min(out[kind], t)
    return out


def _get(route, key):
    return route[key] if isinstance(route, Mapping) else getattr(route, key)


def episode_metrics(poses, acc_z, route, failures=None, dt: float = 0.1, success_radius: float = 1.0,
                    t0: float = 0.0, corridor_m: float = 3.0, failure_kinds=FAILURES) -> dict:
    """Metrics of one episode.

    poses: [T, 6+] (x, y, z, roll, pitch, yaw, ...) or [T, 3] (x, y, yaw) at the control rate ``dt``.
    acc_z: [S] vertical acceleration at 100 Hz. route: a :class:`~feelwm_jax.sim.routes.Route` or any
    object/mapping with ``reference`` [K, 2], ``goals`` [G, 2] and ``time_limit_s``. failures: dict kind ->
    time (s) or None, or a list of (kind, time) pairs; kinds from ``failure_kinds`` (the robot schema's).
    """
    poses = np.asarray(poses, np.float64)
    if poses.ndim != 2 or poses.shape[0] < 1 or poses.shape[1] in (4, 5) or poses.shape[1] < 3:
        raise ValueError(f"poses must be [T, 3] (x, y, yaw) or [T, >=6] (x, y, z, roll, pitch, yaw), "
                         f"got shape {poses.shape}")
    yaw = poses[:, 2] if poses.shape[1] == 3 else poses[:, 5]
    xy = poses[:, :2]
    acc_z = np.asarray(acc_z, np.float64).reshape(-1)
    ref = np.asarray(_get(route, "reference"), np.float64)
    goals = np.asarray(_get(route, "goals"), np.float64)
    time_limit = float(_get(route, "time_limit_s"))
    times = t0 + dt * np.arange(len(poses))

    # progress
    length = float(np.hypot(*np.diff(ref, axis=0).T).sum())
    s, _, off = project_on_polyline(ref, xy)
    cross_track = float(off.mean())
    s = s[off <= corridor_m]
    progress = min(100.0, 100.0 * float(s.max()) / length) if length > 0 and s.size else 0.0

    # failures and success
    ftimes = _failure_times(failures, failure_kinds)
    first_failure = min((t for t in ftimes.values() if t is not None), default=math.inf)
    dist = np.linalg.norm(xy - goals[-1], axis=1)
    counts = (times < first_failure) & (times <= time_limit + 1e-9)
    ok = (dist < success_radius) & counts
    success = bool(ok.any())
    closest = float(dist[counts].min()) if counts.any() else float(dist[0])
    time_to_goal = float(times[np.argmax(ok)]) if success else None

    # ride quality
    roughness = float(np.std(acc_z)) if acc_z.size else float("nan")
    yaw_u = np.unwrap(yaw)
    yaw_vibration = float(np.mean(np.abs(np.diff(yaw_u))) / dt) if len(yaw_u) > 1 else 0.0

    out = {"success": success, "progress": progress, "closest_to_goal": closest, "cross_track": cross_track,
           "roughness": roughness, "yaw_vibration": yaw_vibration}
    out.update({f: ftimes[f] is not None for f in failure_kinds})
    out["failure"] = any(out[f] for f in failure_kinds)
    out["time_to_goal"] = time_to_goal
    out["duration"] = float(times[-1])
    return out


# ------------------------------------------------------------------------------------------- aggregation


def wilson_interval(k: int, n: int, z: float = Z95) -> tuple[float, float]:
    """Wilson score interval for k successes out of n (95 % by default)."""
    if n <= 0:
        return (float("nan"), float("nan"))
    p = k / n
    denom = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return (max(0.0, centre - half), min(1.0, centre + half))


def t_interval(values: Sequence[float], conf: float = 0.95) -> tuple[float, float, float]:
    """(mean, low, high): Student-t interval of the mean; degenerate (mean, mean) with one value."""
    x = np.asarray(values, np.float64)
    if x.size == 0:
        return (float("nan"), float("nan"), float("nan"))
    m = float(x.mean())
    if x.size == 1:
        return (m, m, m)
    half = float(stats.t.ppf(0.5 + conf / 2, x.size - 1) * x.std(ddof=1) / math.sqrt(x.size))
    return (m, m - half, m + half)


def aggregate(episodes: Iterable[Mapping]) -> dict:
    """Mean and 95 % interval of every metric over episodes.

    Returns ``{"n": N, METRIC: {"mean", "low", "high", "n", "method"}}``; rates (``RATE_METRICS``) are
    fractions in [0, 1] with Wilson intervals, continuous metrics use t-intervals; ``time_to_goal`` is over
    the successful episodes only (its ``n`` says how many).
    """
    eps = list(episodes)
    n = len(eps)
    out: dict = {"n": n}
    extra = [f for f in ALL_FAILURES if f not in RATE_METRICS and eps and all(f in e for e in eps)]
    for key in (*RATE_METRICS, *extra):
        k = sum(bool(e[key]) for e in eps)
        lo, hi = wilson_interval(k, n)
        out[key] = {"mean": k / n if n else float("nan"), "low": lo, "high": hi, "n": n, "method": "wilson"}
    for key in (*CONTINUOUS_METRICS, "time_to_goal"):
        vals = [float(e[key]) for e in eps if e.get(key) is not None]
        m, lo, hi = t_interval(vals)
        out[key] = {"mean": m, "low": lo, "high": hi, "n": len(vals), "method": "t"}
    return out


# ------------------------------------------------------------------------------------------- goal advance


def _is_jax(*xs) -> bool:
    import jax

    return any(isinstance(x, jax.Array) for x in xs)


def advance_goal(goal_index, position_xy, goals, n_goals, radius, pass_corridor=0.0):
    """The next goal index: ``goal_index + 1`` when ``position_xy`` is strictly within ``radius`` of
    ``goals[goal_index]``, or has passed it within ``pass_corridor`` (see the module docstring), and that
    goal is not goal ``n_goals - 1``; else unchanged. One goal per call.

    goals: [G, 2], possibly padded past ``n_goals``. numpy inputs give numpy results; any jax input
    (including tracers under jit/vmap) gives a jax result.
    """
    if _is_jax(goal_index, position_xy, goals, n_goals, radius, pass_corridor):
        import jax.numpy as xp
    else:
        xp = np
    goals = xp.asarray(goals)
    last = xp.asarray(n_goals) - 1
    idx = xp.clip(xp.asarray(goal_index), 0, last)
    g = goals[idx]
    rel = xp.asarray(position_xy) - g
    d2 = xp.sum(rel**2, axis=-1)
    inside = d2 < xp.asarray(radius) ** 2
    # The route's direction at goal k: from the previous goal (or goal k itself) to the next one.
    tangent = goals[xp.minimum(idx + 1, last)] - goals[xp.maximum(idx - 1, 0)]
    tangent = tangent / xp.maximum(xp.sqrt(xp.sum(tangent**2, axis=-1, keepdims=True)), 1e-9)
    along = xp.sum(rel * tangent, axis=-1)
    passed = (along > 0) & (d2 < xp.asarray(pass_corridor) ** 2)
    return xp.where((inside | passed) & (idx < last), idx + 1, idx)
