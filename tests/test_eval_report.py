"""The closed-loop report on hand-made route results (no simulation): files, JSON, table, video."""

import json
import re
from pathlib import Path

import cv2
import numpy as np
import pytest

from feelwm_jax.eval.closed_loop import PLAN_INFO
from feelwm_jax.eval.episodes import EpisodeTrace, RouteResult
from feelwm_jax.eval.goals import GoalSet
from feelwm_jax.eval.metrics import aggregate, episode_metrics
from feelwm_jax.eval.report import crop_terrain, format_table, paired_frames, rolling_std, write_report
from feelwm_jax.sim.routes import load_route, sample_polyline
from feelwm_jax.sim.terrain import bilinear

DT, SPEED, SUB = 0.1, 3.0, 10
METHODS = [{"name": "feel", "kind": "model", "lambda_fail": 1.0, "variant": "feel"},
           {"name": "visual", "kind": "model", "lambda_fail": 1.0, "variant": "visual"},
           {"name": "feel_nofail", "kind": "model", "lambda_fail": 0.0, "variant": "feel"}]
# method -> (acc_z std, per episode: (fraction of the route driven, end, failure kind or None))
PLAN = {"feel": (1.0, [(1.0, "arrived", None), (1.0, "arrived", None)]),
        "visual": (2.0, [(1.0, "arrived", None), (0.5, "failure", "rollover")]),
        "feel_nofail": (3.0, [(0.3, "failure", "rollover"), (0.6, "timeout", None)])}


def make_trace(route, method, episode, frac, end, kind, sigma, frames):
    path = sample_polyline(route.reference, SPEED * DT)
    path = path[: max(2, int(round(frac * len(path))))] + [0.0, 0.05 * episode]
    yaw = np.arctan2(*np.diff(path, axis=0).T[::-1])
    poses = np.zeros((len(path) - 1, 6))
    poses[:, :2], poses[:, 5] = path[1:], yaw
    t = len(poses)
    acc = 9.81 + sigma * np.where(np.arange(t * SUB) % 2 == 0, 1.0, -1.0)
    failure, ftimes = None, None
    if kind:
        failure = {"kind": kind, "time": t * DT, "x": float(path[-1, 0]), "y": float(path[-1, 1])}
        ftimes = {kind: t * DT}
    m = episode_metrics(poses, acc, route, ftimes, dt=DT, success_radius=1.0, t0=DT)
    rgb = None
    if frames:
        rgb = np.zeros((t, 64, 64, 3), np.uint8)
        channel = [x["name"] for x in METHODS].index(method)
        rgb[..., channel] = (np.arange(t) * 2 % 256)[:, None, None]
    return EpisodeTrace(method, episode, 0, np.array([*path[0], yaw[0]], np.float32), poses, acc,
                        np.zeros(t, np.int64), np.zeros((t, 4)), end, failure, m, rgb,
                        np.linspace(0, 1, 3 * t, dtype=np.float32).reshape(t, 3))


def make_result(name, methods, episodes, video):
    route = load_route(name)
    traces = []
    for md in methods:
        sigma, eps = PLAN[md["name"]]
        for e, (frac, end, kind) in enumerate(eps[len(eps) - episodes:]):  # park: the last one
            traces.append(make_trace(route, md["name"], e, frac, end, kind, sigma, video and e == 0))
    agg = {md["name"]: aggregate([t.metrics for t in traces if t.method == md["name"]]) for md in methods}
    rng = np.random.default_rng(0)
    ref = sample_polyline(route.reference, 0.5)
    idx = np.linspace(0, len(ref) - 1, 3).astype(int)
    goals = GoalSet(name, ref[idx].astype(np.float32), np.zeros(3, np.float32),
                    rng.integers(0, 255, (3, 64, 64, 3), dtype=np.uint8), np.zeros((3, 64, 64), np.float32),
                    (idx * 0.5).astype(np.float32), 3.0, ref.astype(np.float32), 20.0)
    info = {"worlds": len(methods) * episodes, "wall_s": 12.3, "compile_s": 4.5, "setup_s": 1.0,
            "env_steps_per_s": 999.0, "planner": {"num_candidates": 64, "iterations": 2},
            "loop": {"replan_every": 4}, "goals": {"count": 3, "spacing_m": 3.0, "rule": "next goal within 1 m"}}
    return RouteResult(name, methods, episodes, traces, agg, goals, info)


@pytest.fixture(scope="module")
def terrain():
    from feelwm_jax.sim.world import build_world

    return build_world("offroad", 0, "husky").terrain


@pytest.fixture(scope="module")
def results():
    return [make_result("forest", METHODS, 2, video=True), make_result("park", METHODS[:2], 1, video=False)]


@pytest.fixture(scope="module")
def report(tmp_path_factory, results, terrain):
    out = tmp_path_factory.mktemp("report")
    path = write_report(out, results, terrain, title="Test run", notes=["hand-made data", "no simulation"])
    return out, path


def test_every_file_is_written(report):
    out, path = report
    assert path == out / "report.md"
    for route in ("forest", "park"):
        for f in (f"trajectories_{route}.png", f"roughness_{route}.png", f"goals_{route}.png"):
            assert (out / f).stat().st_size > 0, f
            assert cv2.imread(str(out / f)) is not None, f
    assert (out / "paired_forest.mp4").stat().st_size > 0
    assert not (out / "paired_park.mp4").exists()  # no trace kept frames
    assert (out / "metrics.json").stat().st_size > 0 and path.stat().st_size > 0
    assert (out / "traces_forest.npz").stat().st_size > 0 and (out / "traces_park.npz").stat().st_size > 0
    assert not list(out.glob("*.partial*"))


def test_traces_file_holds_every_episode_step_by_step(report, results):
    out, _ = report
    for r in results:
        with np.load(out / f"traces_{r.route}.npz") as z:
            assert len(z["method"]) == len(r.traces) and float(z["dt"]) == pytest.approx(DT)
            for i, t in enumerate(r.traces):
                n = len(t.poses)
                assert (z["method"][i], z["episode"][i], z["length"][i]) == (t.method, t.episode, n)
                np.testing.assert_allclose(z["poses"][i, :n], t.poses, atol=1e-5)
                np.testing.assert_allclose(z["start_pose"][i], t.start_pose, atol=1e-6)
                assert np.isnan(z["poses"][i, n:]).all() and (z["goal_index"][i, n:] == -1).all()
                np.testing.assert_array_equal(z["goal_index"][i, :n], t.goal_index)
                np.testing.assert_array_equal(z["plan_info"][i, :n], t.plan_info)
                assert np.isnan(z["plan_info"][i, n:]).all()
            assert tuple(z["plan_info_names"]) == PLAN_INFO


def test_trajectory_map_is_cropped_and_colored_per_method(results, terrain, monkeypatch, tmp_path):
    import feelwm_jax.eval.report as rep

    seen = {}
    monkeypatch.setattr(rep, "save_map_png", lambda ter, path, **kw: seen.update(kw, terrain=ter) or Path(path))
    rep.plot_trajectories(results[0], terrain, tmp_path / "t.png")
    ref = np.asarray(load_route("forest").reference)
    x0, x1, y0, y1 = seen["terrain"].extent  # the route's box + 4 m (the trajectories stay inside it)
    lo, hi = ref.min(0) - 4.0, ref.max(0) + 4.0
    assert abs(x0 - lo[0]) <= 0.2 and abs(x1 - hi[0]) <= 0.25 and abs(y0 - lo[1]) <= 0.2 and abs(y1 - hi[1]) <= 0.25
    assert [label for label, _ in seen["trajectories"]] == ["feel", "", "visual", "", "feel_nofail", ""]
    colors = seen["colors"]
    assert colors[0] == colors[1] and len({colors[0], colors[2], colors[4]}) == 3
    assert sorted(k for k, _, _ in seen["failures"]) == ["rollover", "rollover"]
    np.testing.assert_allclose(seen["routes"][0].goals, results[0].goals.xy)


def _strict(text):
    def bad(c):
        raise ValueError(f"non-JSON constant {c}")

    return json.loads(text, parse_constant=bad)


def test_metrics_json_round_trips(report, results):
    out, _ = report
    data = _strict((out / "metrics.json").read_text())
    assert data["title"] == "Test run" and data["notes"] == ["hand-made data", "no simulation"]
    assert [r["route"] for r in data["routes"]] == ["forest", "park"]
    for r, res in zip(data["routes"], results, strict=True):
        assert len(r["per_episode"]) == len(res.traces)
        for ep, t in zip(r["per_episode"], res.traces, strict=True):
            assert (ep["method"], ep["episode"], ep["end"]) == (t.method, t.episode, t.end)
            assert ep["first_failure"] == t.failure and ep["failure"] == (t.end == "failure")  # kind, time, x, y
            for k, v in t.metrics.items():
                assert ep[k] == (pytest.approx(v) if isinstance(v, float) else v), (k, t.method, t.episode)
    forest = data["routes"][0]["aggregate"]
    assert forest["feel_nofail"]["time_to_goal"]["mean"] is None  # NaN (no success) -> null
    assert forest["visual"]["success"]["mean"] == pytest.approx(0.5)


def _rows(table):
    return {line.split("|")[1].strip(): [c.strip() for c in line.split("|")[2:-1]]
            for line in table.splitlines()[2:]}


def test_report_table_rows_and_bold_best(report, results):
    out, _ = report
    md = (out / "report.md").read_text()
    assert md.startswith("# Test run") and "- hand-made data" in md
    table = format_table(results[0])
    assert table in md
    rows = _rows(table)
    assert list(rows) == ["feel", "visual", "feel_nofail"]
    assert rows["feel"][0].startswith("**100.0** [")
    assert re.fullmatch(r"50\.0 \[\d+\.\d, \d+\.\d\]", rows["visual"][0])
    assert rows["feel_nofail"][0].startswith("0.0 [")
    assert [n for n, r in rows.items() if any("**" in c for c in r)] == ["feel"]
    # every feel episode succeeded: it came within the 1 m success radius of the final goal
    assert float(rows["feel"][2].split()[0]) < 1.0 and float(rows["feel_nofail"][2].split()[0]) >= 0.0
    assert rows["feel"][3].startswith("1.00 ±") and rows["visual"][3].startswith("2.00 ±")
    assert rows["visual"][5] == "50.0" and rows["feel_nofail"][5] == "50.0" and rows["feel"][5] == "0.0"
    assert rows["feel_nofail"][8] == "-" and rows["feel"][8].endswith("(n=2)")
    assert rows["feel"][9] == "2"
    park = _rows(format_table(results[1]))
    assert list(park) == ["feel", "visual"] and park["feel"][0].startswith("**100.0**")
    assert park["visual"][0].startswith("0.0 [")
    assert "64 candidates x 2 iterations" in md and "replanning every 4" in md and "12.3 s" in md
    assert "next goal within 1 m" in md and "![trajectories_forest](trajectories_forest.png)" in md
    assert "(paired_forest.mp4)" in md and "paired_park" not in md


def test_legged_results_get_a_fall_column(results):
    import copy

    legged = copy.deepcopy(results[0])
    for a in legged.aggregate.values():
        a["fall"] = {"mean": 0.5, "low": 0.1, "high": 0.9, "n": 2, "method": "wilson"}
    header = format_table(legged).splitlines()[0]
    assert "| Rollover % | Fall % | Collision % |" in header and "Fall" not in format_table(results[0])
    assert all(r[6] == "50.0" for r in _rows(format_table(legged)).values())


def test_comparison_paragraph_follows_the_numbers(report):
    out, _ = report
    text = (out / "report.md").read_text().split("## How the models compare")[1]
    assert "feel had the highest SR (100.0 [" in text
    # 2 episodes: the Wilson intervals of 2/2, 1/2 and 0/2 all overlap
    assert "the difference to visual, feel_nofail is within the 95 % intervals" in text
    # every episode of a method has the same roughness: zero-width t-intervals, apart
    assert "feel had the lowest realized roughness (1.00 ± 0.00 m/s²); the intervals of visual, feel_nofail do not " \
           "overlap it." in text
    assert "feel succeeded where visual did not in 1 of 2 paired episodes, the reverse in 0" in text
    assert "feel had the highest SR on every route." in text
    assert "no difference is resolved" in text  # park has one episode per method


def test_comparison_of_routes_with_one_method_each():
    """Two routes with one method each (e.g. `eval closed-loop --controllers oracle --route forest hill`): nothing
    to compare, said per route, and no cross-route sentence."""
    from feelwm_jax.eval.report import compare_text

    text = compare_text([make_result("forest", METHODS[:1], 2, video=False),
                         make_result("park", METHODS[:1], 1, video=False)])
    assert text.count("one method only, nothing to compare") == 2 and "on every route" not in text


def test_paired_video_frames_and_width(report, results):
    out, _ = report
    cap = cv2.VideoCapture(str(out / "paired_forest.mp4"))
    assert cap.isOpened()
    n = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
    w, h = int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
    cap.release()
    longest = max(len(t.frames) for t in results[0].traces if t.frames is not None)
    assert n == longest
    assert (w, h) == (3 * 64 * 4, 64 * 4)


def test_paired_frames_hold_the_last_frame_with_the_end_reason(results):
    vids = [t for t in results[0].traces if t.frames is not None]
    short = next(i for i, t in enumerate(vids) if t.end == "failure")
    frames = paired_frames(vids, 2)
    n = len(vids[short].frames)
    assert frames.shape == (max(len(t.frames) for t in vids), 3, 128, 128, 3) and n < len(frames)
    up = np.repeat(np.repeat(vids[short].frames, 2, axis=1), 2, axis=2)
    np.testing.assert_array_equal(frames[:n, short], up)
    held = frames[n:, short]
    assert (held == held[0]).all()
    dimmed = (up[-1].astype(np.float32) * 0.6).astype(np.uint8)
    assert (held[0] != dimmed).any()  # the end reason is written on it
    assert (held[0][: 100] == dimmed[: 100]).all()  # ... at the bottom only


def test_rolling_std_and_crop(terrain):
    x = 9.81 + 2.0 * np.where(np.arange(500) % 2 == 0, 1.0, -1.0)
    np.testing.assert_allclose(rolling_std(x, 100), 2.0, atol=1e-9)
    assert rolling_std(x, 100).shape == (401,)
    step = np.concatenate([np.zeros(100), np.ones(100)])
    assert rolling_std(step, 100)[0] == 0 and rolling_std(step, 100)[50] == pytest.approx(0.5)
    c = crop_terrain(terrain, 30.0, 66.0, 7.7, 24.3)
    cx0, cx1, cy0, cy1 = c.extent
    assert 29.0 <= cx0 <= 30.0 and 66.0 <= cx1 <= 67.0 and 7.0 <= cy0 <= 7.7 and 24.3 <= cy1 <= 25.0
    px, py = np.array([40.3, 55.1]), np.array([12.2, 20.7])
    np.testing.assert_allclose(bilinear(c.roughness, c.origin, c.resolution, px, py),
                               bilinear(terrain.roughness, terrain.origin, terrain.resolution, px, py), rtol=1e-5)
    assert set(c.regions) == {"forest"}  # park (to x = 32) and hill (from x = 64) are slivers here
    assert all(cx0 - 2 <= g.pos[0] <= cx1 + 2 for g in c.obstacles)
