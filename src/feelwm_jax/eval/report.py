"""The closed-loop navigation report (host side, numpy + matplotlib): the paper's Table 2 per route, plus
trajectory maps (Fig. 1 / 5), roughness profiles, a paired video and the goal images.

:func:`write_report` writes into ``out_dir``: ``metrics.json``, ``report.md`` and per route
``trajectories_{route}.png``, ``roughness_{route}.png``, ``goals_{route}.png``, ``traces_{route}.npz`` (every
episode's poses, goal indices and actions, for analysis without a rerun; :func:`write_traces`) and, when a
trace kept camera frames, ``paired_{route}.mp4``. :func:`format_table` gives one route's Markdown table (for
a terminal).
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
from pathlib import Path
from types import SimpleNamespace

import numpy as np

from feelwm_jax.eval.closed_loop import PLAN_INFO
from feelwm_jax.schema import ALL_FAILURES
from feelwm_jax.sim.drive import write_video
from feelwm_jax.sim.routes import load_route
from feelwm_jax.sim.spec import SpecError
from feelwm_jax.sim.terrain import Terrain, bilinear, save_map_png

ACC_HZ = 100.0  # acc_z sample rate
# Readable on the dark roughness map and on white plots alike.
PALETTE = ("#00c853", "#ff1fa8", "#ff9100", "#b388ff", "#c6ff00", "#a1887f", "#ffd600", "#ff5252")
MAP_MARGIN_M = 4.0
MAX_VIDEO_BYTES = 1 << 30  # the upscaled video array; the scale drops for very long videos


def _color(i: int) -> str:
    return PALETTE[i % len(PALETTE)]


def _names(r) -> list[str]:
    return [m["name"] for m in r.methods]


def _finite(v) -> bool:
    return v is not None and isinstance(v, (int, float, np.number)) and math.isfinite(float(v))


def _jsonable(o):
    """Plain JSON types: numpy scalars/arrays converted, NaN and infinities as null."""
    if isinstance(o, dict):
        return {str(k): _jsonable(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_jsonable(v) for v in o]
    if isinstance(o, np.ndarray):
        return _jsonable(o.tolist())
    if dataclasses.is_dataclass(o) and not isinstance(o, type):
        return _jsonable(dataclasses.asdict(o))
    if isinstance(o, np.generic):
        o = o.item()
    if isinstance(o, float) and not math.isfinite(o):
        return None
    return o


# ------------------------------------------------------------------------------------------------- table


def _pct_ci(a) -> str:
    if not a or not _finite(a.get("mean")):
        return "-"
    return f"{100 * a['mean']:.1f} [{100 * a['low']:.1f}, {100 * a['high']:.1f}]"


def _pm(a, digits: int = 2) -> str:
    """mean ± half-width of the 95 % interval."""
    if not a or not _finite(a.get("mean")):
        return "-"
    half = (a["high"] - a["low"]) / 2 if _finite(a.get("high")) and _finite(a.get("low")) else float("nan")
    return f"{a['mean']:.{digits}f} ± {half:.{digits}f}"


def _pct(a) -> str:
    return f"{100 * a['mean']:.1f}" if a and _finite(a.get("mean")) else "-"


def format_table(result) -> str:
    """One route's Markdown table in the style of the paper's Table 2; the best SR is bold. A Fall column is
    added when the episodes' robot has that failure kind (the legged robot)."""
    aggs = {n: result.aggregate.get(n, {}) for n in _names(result)}
    fall = any("fall" in a for a in aggs.values())
    kinds = ["rollover", *(["fall"] if fall else []), "collision", "stall"]
    cols = ["Method", "SR % [95 % CI]", "Progress %", "Closest to goal (m)", "Roughness (m/s²)",
            "Yaw vib. (rad/s)", *(f"{k.capitalize()} %" for k in kinds), "Time to goal (s)", "n"]
    srs = [a["success"]["mean"] for a in aggs.values() if "success" in a and _finite(a["success"]["mean"])]
    best = max(srs) if srs else None
    lines = ["| " + " | ".join(cols) + " |", "|" + "|".join(["---"] + ["---:"] * (len(cols) - 1)) + "|"]
    for name, a in aggs.items():
        sr = _pct_ci(a.get("success"))
        if best is not None and sr != "-" and math.isclose(a["success"]["mean"], best, abs_tol=1e-12):
            head, _, rest = sr.partition(" ")
            sr = f"**{head}** {rest}"
        ttg = a.get("time_to_goal")
        ttg = f"{_pm(ttg, 1)} (n={ttg['n']})" if ttg and ttg.get("n") and _finite(ttg.get("mean")) else "-"
        row = [name, sr, _pm(a.get("progress"), 1), _pm(a.get("closest_to_goal")), _pm(a.get("roughness")),
               _pm(a.get("yaw_vibration")), *(_pct(a.get(k)) for k in kinds), ttg, str(a.get("n", 0))]
        lines.append("| " + " | ".join(row) + " |")
    return "\n".join(lines)


# ------------------------------------------------------------------------------------------- comparison


def _compare_metric(r, key: str, label: str, higher: bool, fmt) -> str:
    vals = [(n, r.aggregate[n][key]) for n in _names(r)
            if key in r.aggregate.get(n, {}) and _finite(r.aggregate[n][key]["mean"])]
    if len(vals) < 2:
        return ""
    target = (max if higher else min)(a["mean"] for _, a in vals)
    best = [(n, a) for n, a in vals if math.isclose(a["mean"], target, rel_tol=1e-9, abs_tol=1e-12)]
    rest = [(n, a) for n, a in vals if all(n != b for b, _ in best)]
    if not rest:
        return f"All methods have the same {label} ({fmt(best[0][1])})."
    who = best[0][0] + " had" if len(best) == 1 else " and ".join(n for n, _ in best) + " share"
    s = f"{who} the {'highest' if higher else 'lowest'} {label} ({fmt(best[0][1])})"
    b = best[0][1]
    if b.get("method") == "t" and any(a["n"] < 2 for _, a in [*best, *rest]):
        return s + "; with fewer than two episodes there is no interval, so no difference is resolved."
    overlap = [n for n, a in rest if a["low"] <= b["high"] and b["low"] <= a["high"]]
    apart = [n for n, a in rest if n not in overlap]
    if overlap:
        s += f"; the difference to {', '.join(overlap)} is within the 95 % intervals (they overlap)"
    if apart:
        s += f"; the intervals of {', '.join(apart)} do not overlap it"
    return s + "."


def _paired(r, a: str, b: str) -> str:
    """Discordant pairs: episodes (same start pose) where a succeeded and b did not, and the reverse."""
    ok = {(t.method, t.episode): bool(t.metrics.get("success")) for t in r.traces}
    eps = sorted({e for (m, e) in ok if m == a} & {e for (m, e) in ok if m == b})
    if not eps:
        return ""
    ab = sum(ok[(a, e)] and not ok[(b, e)] for e in eps)
    ba = sum(ok[(b, e)] and not ok[(a, e)] for e in eps)
    return f"{a} succeeded where {b} did not in {ab} of {len(eps)} paired episodes, the reverse in {ba}"


def _failures(r) -> str:
    parts = []
    for n in _names(r):
        ts = [t for t in r.traces if t.method == n]
        kinds = {k: sum(bool(t.metrics.get(k)) for t in ts) for k in ALL_FAILURES}
        n_fail = sum(bool(t.metrics.get("failure")) for t in ts)
        detail = ", ".join(f"{k} {v}" for k, v in kinds.items() if v)
        parts.append(f"{n} {n_fail}/{len(ts)}" + (f" ({detail})" if detail else ""))
    return "Failed episodes: " + "; ".join(parts) + "."


def compare_text(results) -> str:
    """The "How the models compare" paragraph, generated from the numbers only."""
    out, best_sr = [], []
    for r in results:
        head = f"**{r.route}** ({r.episodes} paired episode{'s' if r.episodes != 1 else ''} per method): "
        if len(r.methods) < 2:
            out.append(head + "one method only, nothing to compare. " + _failures(r))
            continue
        sents = [_compare_metric(r, "success", "SR", True, _pct_ci),
                 _compare_metric(r, "progress", "progress", True, lambda a: f"{_pm(a, 1)} %"),
                 _compare_metric(r, "roughness", "realized roughness", False, lambda a: f"{_pm(a)} m/s²")]
        srs = {n: r.aggregate[n]["success"]["mean"] for n in _names(r) if "success" in r.aggregate.get(n, {})}
        top = [n for n, v in srs.items() if v == max(srs.values())] if srs else []
        best_sr.append(top[0] if len(top) == 1 else None)
        if len(top) == 1:
            pairs = [p for p in (_paired(r, top[0], n) for n in srs if n != top[0]) if p]
            if pairs:
                sents.append("Paired by start pose, " + "; ".join(pairs) + ".")
        sents.append(_failures(r))
        out.append(head + " ".join(s for s in sents if s))
    # best_sr has a name per route that compared methods (none where each route ran one method only)
    if len(results) > 1 and len(best_sr) == len(results) and best_sr[0] is not None and len(set(best_sr)) == 1:
        out.append(f"{best_sr[0]} had the highest SR on every route.")
    out.append("Realized roughness is each episode's std of vertical acceleration over its own duration, so an "
               "episode that ends early is measured over a shorter drive.")
    return "\n\n".join(out)


# ------------------------------------------------------------------------------------------------- plots


def _dt(trace) -> float:
    """Control period from the trace: acc_z holds ``substeps`` 100 Hz samples per pose."""
    n, s = len(trace.poses), len(trace.acc_z)
    return s / n / ACC_HZ if n and s else 0.1


def _xy(trace) -> np.ndarray:
    return np.concatenate([np.asarray(trace.start_pose[:2], np.float64)[None],
                           np.asarray(trace.poses, np.float64)[:, :2]])


def rolling_std(x, window: int) -> np.ndarray:
    """Trailing-window population std: element i covers samples [i, i + window)."""
    x = np.asarray(x, np.float64).reshape(-1)
    if x.size == 0:
        return x
    w = min(int(window), x.size)
    x = x - x.mean()
    c1, c2 = (np.concatenate([[0.0], np.cumsum(v)]) for v in (x, x * x))
    m1, m2 = (c1[w:] - c1[:-w]) / w, (c2[w:] - c2[:-w]) / w
    return np.sqrt(np.maximum(m2 - m1 * m1, 0.0))


def _route_of(r):
    if getattr(r, "route_spec", None) is not None:
        return r.route_spec
    try:
        return load_route(r.route)
    except SpecError:  # not a known route: draw the recorded traversal instead
        return SimpleNamespace(reference=r.goals.traversal_xy, goals=r.goals.xy)


def crop_terrain(terrain: Terrain, x0: float, x1: float, y0: float, y1: float) -> Terrain:
    """The part of the map inside [x0, x1] x [y0, y1] (clipped to the map): every layer, obstacles, regions."""
    ny, nx = terrain.shape
    res, (ox, oy) = terrain.resolution, terrain.origin
    j0, i0 = (max(0, int(math.floor((v - o) / res))) for v, o in ((x0, ox), (y0, oy)))
    j1 = min(nx, int(math.ceil((x1 - ox) / res)) + 1)
    i1 = min(ny, int(math.ceil((y1 - oy) / res)) + 1)
    ty, tx = terrain.texture.shape[:2]
    sy, sx = (ty - 1) / max(ny - 1, 1), (tx - 1) / max(nx - 1, 1)
    tex = terrain.texture[round(i0 * sy): round((i1 - 1) * sy) + 1, round(j0 * sx): round((j1 - 1) * sx) + 1]
    cx0, cx1, cy0, cy1 = ox + j0 * res, ox + (j1 - 1) * res, oy + i0 * res, oy + (i1 - 1) * res
    obstacles = tuple(g for g in terrain.obstacles if cx0 - 2 <= g.pos[0] <= cx1 + 2 and cy0 - 2 <= g.pos[1] <= cy1 + 2)
    regions = {k: (max(a, cx0), min(b, cx1)) for k, (a, b) in terrain.regions.items()
               if min(b, cx1) - max(a, cx0) >= 3.0}  # a sliver at the edge would put its name on the border
    sl = np.s_[i0:i1, j0:j1]
    return dataclasses.replace(terrain, origin=(cx0, cy0), heights=terrain.heights[sl],
                               roughness=terrain.roughness[sl], slope_deg=terrain.slope_deg[sl],
                               hazard=terrain.hazard[sl], texture=tex, obstacles=obstacles, regions=regions)


def plot_trajectories(r, terrain: Terrain, path) -> Path:
    route = _route_of(r)
    pts = [np.asarray(route.reference, np.float64), np.asarray(r.goals.xy, np.float64).reshape(-1, 2)]
    pts += [_xy(t) for t in r.traces]
    allp = np.concatenate(pts)
    (lx, ly), (hx, hy) = allp.min(0) - MAP_MARGIN_M, allp.max(0) + MAP_MARGIN_M
    crop = crop_terrain(terrain, lx, hx, ly, hy)
    names = _names(r)
    trajs, colors, seen = [], [], set()
    for t in r.traces:
        trajs.append(("" if t.method in seen else t.method, _xy(t)))
        colors.append(_color(names.index(t.method)) if t.method in names else None)
        seen.add(t.method)
    failures = [(t.failure["kind"], t.failure["x"], t.failure["y"]) for t in r.traces if t.failure]
    shown = SimpleNamespace(reference=route.reference, goals=r.goals.xy)
    return save_map_png(crop, path, routes=[shown], trajectories=trajs, failures=failures, colors=colors,
                        title=f"{r.route}: every episode's trajectory on the roughness map (stars: goal images, "
                              "dashed: reference line)")


def plot_roughness(r, terrain: Terrain, path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a0, a1) = plt.subplots(2, 1, figsize=(10, 7), dpi=110)
    names = _names(r)
    seen = set()
    for t in r.traces:
        c = _color(names.index(t.method)) if t.method in names else "grey"
        label = None if t.method in seen else t.method
        seen.add(t.method)
        xy = _xy(t)
        dist = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(xy, axis=0).T))])
        rough = bilinear(terrain.roughness, terrain.origin, terrain.resolution, xy[:, 0], xy[:, 1]) * 100
        a0.plot(dist, rough, color=c, lw=1, alpha=0.8, label=label)
        if t.failure:
            a0.scatter([dist[-1]], [rough[-1]], marker="x", color=c, s=50, zorder=5)
        acc = np.asarray(t.acc_z, np.float64).reshape(-1)
        if acc.size:
            w = min(int(ACC_HZ), acc.size)
            rs = rolling_std(acc, w)
            times = (np.arange(w - 1, acc.size) + 1) / ACC_HZ
            a1.plot(times, rs, color=c, lw=1, alpha=0.8, label=label)
            if t.failure:
                a1.scatter([times[-1]], [rs[-1]], marker="x", color=c, s=50, zorder=5)
                a1.annotate(t.failure["kind"], (times[-1], rs[-1]), fontsize=7, xytext=(3, 3),
                            textcoords="offset points")
    a0.set(xlabel="driven distance (m)", ylabel="terrain roughness under the robot (cm RMS)",
           title=f"{r.route}: terrain roughness along each episode (x: failure)")
    a1.set(xlabel="time (s)", ylabel="rolling 1 s std of acc_z (m/s²)",
           title="realized roughness (x: failure)")
    for a in (a0, a1):
        a.grid(alpha=0.3)
        a.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return Path(path)


def plot_goals(goals, path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    g = len(goals.rgb)
    cols = max(1, min(g, 10))
    rows = max(1, math.ceil(g / cols))
    fig, axes = plt.subplots(rows, cols, figsize=(1.7 * cols, 1.9 * rows + 0.4), dpi=110, squeeze=False)
    for i, ax in enumerate(axes.ravel()):
        ax.axis("off")
        if i < g:
            ax.imshow(goals.rgb[i])
            arc = f" ({goals.arc_m[i]:.0f} m)" if i < len(goals.arc_m) else ""
            ax.set_title(f"{i}{arc}", fontsize=8)
    fig.suptitle(f"{goals.route}: {g} goal images, every {goals.spacing_m:g} m of the reference traversal",
                 fontsize=9)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return Path(path)


def paired_frames(traces, scale: int) -> np.ndarray:
    """[T, K, H*scale, W*scale, 3]: one video trace per method; one that ended holds its last frame, dimmed,
    with its end reason written on it."""
    import cv2

    t_max = max(len(t.frames) for t in traces)
    h, w = traces[0].frames.shape[1:3]
    out = np.zeros((t_max, len(traces), h * scale, w * scale, 3), np.uint8)
    for k, t in enumerate(traces):
        f = np.asarray(t.frames, np.uint8)
        big = np.repeat(np.repeat(f, scale, axis=1), scale, axis=2)
        out[: len(f), k] = big
        if len(f) < t_max:
            last = (big[-1].astype(np.float32) * 0.6).astype(np.uint8)
            reason = t.failure["kind"] if t.failure else t.end
            org = (6, h * scale - 10)
            for color, thick in (((0, 0, 0), 3), ((255, 255, 255), 1)):
                cv2.putText(last, reason, org, cv2.FONT_HERSHEY_SIMPLEX, 0.5, color, thick, cv2.LINE_AA)
            out[len(f):, k] = last
    return out


def write_paired_video(r, path, scale: int = 4) -> Path | None:
    """The video episode of every method side by side; None when no trace kept frames."""
    vids = []
    for n in _names(r):
        ts = [t for t in r.traces if t.method == n and t.frames is not None and len(t.frames)]
        if ts:
            vids.append(min(ts, key=lambda t: t.episode))
    if not vids:
        return None
    t_max = max(len(t.frames) for t in vids)
    h, w = vids[0].frames.shape[1:3]
    while scale > 1 and t_max * len(vids) * h * w * 3 * scale * scale > MAX_VIDEO_BYTES:
        scale -= 1
    frames = paired_frames(vids, scale)
    return write_video(frames, path, fps=1.0 / _dt(vids[0]), scale=1, labels=[t.method for t in vids])


def write_traces(r, path) -> Path:
    """Every episode of route result ``r`` step by step, in one compressed ``.npz``: ``method`` and
    ``episode`` [E], ``length`` [E] (steps), ``poses`` [E, T, 6] (post-step x, y, z, roll, pitch, yaw at
    t = dt, 2 dt, ...), ``actions`` [E, T, 4], ``goal_index`` [E, T] and ``plan_info`` [E, T, 3] (what the
    executed plan predicted, ``closed_loop.PLAN_INFO``: zeros for a controller), padded past ``length`` with
    NaN (poses, actions, plan_info) and -1 (goal_index); ``start_pose`` [E, 3]; ``dt`` (s)."""
    ts = list(r.traces)
    t_max = max((len(t.poses) for t in ts), default=0)
    poses = np.full((len(ts), t_max, 6), np.nan, np.float32)
    actions = np.full((len(ts), t_max, 4), np.nan, np.float32)
    goal_index = np.full((len(ts), t_max), -1, np.int32)
    info = np.full((len(ts), t_max, len(PLAN_INFO)), np.nan, np.float32)
    for i, t in enumerate(ts):
        n = len(t.poses)
        poses[i, :n], actions[i, :n], goal_index[i, :n] = t.poses[:, :6], t.actions, t.goal_index
        if t.plan_info is not None:
            info[i, :n] = t.plan_info
    path = Path(path)
    tmp = path.with_name(path.stem + ".partial.npz")
    np.savez_compressed(tmp, method=np.array([t.method for t in ts], dtype=str),
                        episode=np.array([t.episode for t in ts], np.int32),
                        length=np.array([len(t.poses) for t in ts], np.int32),
                        start_pose=np.array([t.start_pose for t in ts], np.float32).reshape(len(ts), 3),
                        poses=poses, actions=actions, goal_index=goal_index, plan_info=info,
                        plan_info_names=np.array(PLAN_INFO, dtype=str), dt=np.float32(_dt(ts[0]) if ts else 0))
    os.replace(tmp, path)
    return path


# ------------------------------------------------------------------------------------------------ report


def _write_json(path: Path, obj) -> None:
    tmp = path.with_name(path.name + ".partial")
    tmp.write_text(json.dumps(_jsonable(obj), indent=1, allow_nan=False))
    os.replace(tmp, path)


def _route_notes(r) -> list[str]:
    info, lines = r.info or {}, []
    g = info.get("goals")
    if g:
        lines.append(f"Goals: {g.get('count')} goal images at equal gaps of at most {g.get('spacing_m')} m; "
                     f"{g.get('rule', '')}.")
    p, loop = info.get("planner"), info.get("loop") or {}
    if p:
        lines.append(f"Planner: CEM, {p.get('num_candidates')} candidates x {p.get('iterations')} iterations, "
                     f"replanning every {loop.get('replan_every', '?')} control steps.")
    if "wall_s" in info:
        extra = ", ".join(f"{k[:-2]} {info[k]} s" for k in ("compile_s", "setup_s") if k in info)
        rate = f", {info['env_steps_per_s']} env steps/s" if "env_steps_per_s" in info else ""
        lines.append(f"Wall time: {info['wall_s']} s" + (f" ({extra})" if extra else "")
                     + f"{rate}, {info.get('worlds', '?')} worlds.")
    desc = []
    for m in r.methods:
        bits = [m.get("kind", "?")] + [f"{k} {m[k]}" for k in ("variant", "lambda_fail") if m.get(k) is not None]
        desc.append(f"{m['name']} = {', '.join(bits)}")
    lines.append("Methods: " + "; ".join(desc) + ".")
    return lines


def write_report(out_dir, results: list, terrain: Terrain, title: str = "Closed-loop navigation",
                 notes: list[str] | None = None, video_scale: int = 4) -> Path:
    """Write metrics.json, report.md and the per-route figures/video into ``out_dir``; returns report.md."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    notes = list(notes or [])
    _write_json(out / "metrics.json", {"title": title, "notes": notes, "routes": [r.to_json() for r in results]})
    md = [f"# {title}", ""] + [f"- {n}" for n in notes] + ([""] if notes else [])
    for r in results:
        files = [plot_trajectories(r, terrain, out / f"trajectories_{r.route}.png"),
                 plot_roughness(r, terrain, out / f"roughness_{r.route}.png"),
                 plot_goals(r.goals, out / f"goals_{r.route}.png")]
        write_traces(r, out / f"traces_{r.route}.npz")
        video = write_paired_video(r, out / f"paired_{r.route}.mp4", video_scale)
        md += [f"## {r.route}", "", format_table(r), ""]
        md += [f"- {line}" for line in _route_notes(r)] + [""]
        md += [f"![{f.stem}]({f.name})" for f in files]
        if video is not None:
            md.append(f"[paired video: the video episode of every method side by side]({video.name})")
        md.append("")
    md += ["## How the models compare", "", compare_text(results), ""]
    path = out / "report.md"
    tmp = path.with_name("report.md.partial")
    tmp.write_text("\n".join(md))
    os.replace(tmp, path)
    return path
