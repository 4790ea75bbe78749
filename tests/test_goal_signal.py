"""The goal-signal benchmark on hand-made scenes whose answer is known: a single bright landmark straight
ahead of the goal picks the right arc; a featureless scene scores at chance. On the forest route the
default encoder beats its shuffled-patch control. Plus the arc geometry and the training groups."""

import json
import shutil

import numpy as np
import pytest

from feelwm_jax import encoders
from feelwm_jax.bench import goal_basin as gb
from feelwm_jax.bench import goal_signal as gs
from feelwm_jax.paths import envs_dir
from feelwm_jax.sim.env import EnvConfig, RoughTerrainEnv
from feelwm_jax.sim.routes import load_route
from feelwm_jax.sim.views import ViewRenderer

# Poses exactly on the line, facing along it: the straight arc is then both the one ending nearest the goal
# 3 m ahead and the one that sees the landmark where the goal image does (the known answer).
CFG = gs.GoalSignalConfig(point_spacing_m=1.0, perturbations=1, pose_noise_xy=0.0, pose_noise_yaw=0.0,
                          goal_distances_m=(3.0,), sweep_spacing_m=2.0)
BASIN = gb.BasinConfig(offsets_m=(-2.0, 2.0), spacing_m=2.0, headings=13)


def _lab(root, name, scenery):
    """A flat 120 x 120 m world (its edges near the horizon in every direction) with one straight route
    along y = 60 from x = 50 to 66 (and optionally scenery)."""
    (root / "worlds").mkdir(parents=True, exist_ok=True)
    (root / "routes").mkdir(exist_ok=True)
    (root / "robots").mkdir(exist_ok=True)
    shutil.copy(envs_dir() / "robots" / "husky.xml", root / "robots" / "husky.xml")
    world = {"name": name, "size": [120, 120], "resolution": 0.5, "texture_resolution": 0.1,
             "regions": [{"name": "lab", "x": [0, 120]}], "hazards": [], "scenery": scenery}
    (root / "worlds" / f"{name}.json").write_text(json.dumps(world))
    route = {"name": f"line_{name}", "world": name, "region": "lab", "time_limit_s": 60,
             "goals": [[50.0, 60.0], [66.0, 60.0]], "reference": [[50.0, 60.0], [66.0, 60.0]]}
    (root / "routes" / f"line_{name}.json").write_text(json.dumps(route))


@pytest.fixture(scope="module")
def lab_results(tmp_path_factory):
    root = tmp_path_factory.mktemp("envs")
    _lab(root, "lab_tower", {"buildings": [{"kind": "house", "pos": [74.0, 60.0]}]})  # one bright landmark ahead
    _lab(root, "lab_plain", {})
    mp = pytest.MonkeyPatch()
    mp.setenv("FEELWM_ENVS", str(root))
    enc = encoders.load("patch_dct", grid=4, dim=64)
    out = {}
    try:
        for name in ("lab_tower", "lab_plain"):
            env = RoughTerrainEnv(EnvConfig(world=name, start=f"line_{name}"), num_worlds=64)
            renderer, route = ViewRenderer(env, 64), load_route(f"line_{name}")
            views = gs.render_route_views(renderer, route, CFG)
            out[name] = gs.evaluate_encoder(enc, [views], CFG)[f"line_{name}"]
            bviews = gb.render_basin_views(renderer, route, BASIN, CFG)
            out[f"{name}_basin_views"] = bviews
            out[f"{name}_basin"] = gb.evaluate_basin(enc, [bviews], "neg_l1")[f"line_{name}"]
    finally:
        mp.undo()
    return out


def test_a_single_landmark_ahead_picks_the_right_arc(lab_results):
    r = lab_results["lab_tower"]
    arc = r["arc_choice"]["3m"]
    assert arc["within_one"] == 1.0 and arc["regret_m"] < 0.05
    assert r["heading_sweep"]["within_15deg"] >= 0.9


def test_a_single_landmark_ahead_says_how_far_to_drive(lab_results):
    """With the goal 5 m ahead, the fastest straight arc ends nearest it; the landmark's growing size and
    shrinking depth must make that arc score best (the featureless scene cannot)."""
    ap, plain = lab_results["lab_tower"]["approach_choice"], lab_results["lab_plain"]["approach_choice"]
    assert ap["n"] > 5 and ap["regret_m"] < 0.2 * ap["chance_regret_m"], ap
    assert ap["speed_error"] < 0.2, ap
    assert plain["regret_m"] > 0.5 * plain["chance_regret_m"], plain


def test_a_featureless_scene_is_at_chance(lab_results):
    arc = lab_results["lab_plain"]["arc_choice"]["3m"]
    assert arc["within_one"] < arc["chance_within_one"] + 0.3
    assert arc["regret_m"] > 0.5 * arc["chance_regret_m"]
    assert lab_results["lab_plain"]["heading_sweep"]["within_15deg"] < 0.6


def test_basin_views_are_rendered_where_the_geometry_puts_them(lab_results):
    v = lab_results["lab_plain_basin_views"]
    g = gb.basin_geometry(load_route_line(), BASIN, CFG)
    np.testing.assert_allclose(v.starts, g["starts"])
    assert v.sweep_rgb.shape[:3] == g["swept"].shape[:3] and v.end_rgb.shape[:3] == g["ends"].shape[:3]
    assert v.goal_rgb.shape[0] == len(g["points"]) == 6  # line points 0, 2, ..., 10 m: the goal 5 m on fits
    assert v.sweep_rgb.std() > 0  # real renders (sky, ground), not empty frames


def test_a_featureless_scene_has_no_basin(lab_results):
    """With nothing to see, off-line views cannot tell their headings or arcs apart: chance, not the targets."""
    r = lab_results["lab_plain_basin"]
    assert r["all"]["n"] == 12 and set(r) == {"-2m", "+2m", "all"}
    assert r["all"]["heading"]["within_15deg"] < r["all"]["heading"]["chance_within_15deg"] + 0.3
    assert r["all"]["arc_choice"]["within_one"] < r["all"]["arc_choice"]["chance_within_one"] + 0.4
    assert not gb.meets_basin_targets({"plain": r})


def load_route_line():
    return np.array([[50.0, 60.0], [66.0, 60.0]])


def test_the_default_encoder_on_the_forest_beats_its_shuffled_patch_control():
    """The patches' layout carries the signal: with the goal's patches in a seeded random order the same
    encoder chooses worse arcs (benchmark: within-one 0.92 vs 0.70, regret 0.12 vs 0.32 m)."""
    cfg = gs.GoalSignalConfig(point_spacing_m=2.0, perturbations=2, goal_distances_m=(3.0,), sweep_spacing_m=8.0)
    env = RoughTerrainEnv(EnvConfig(start="forest"), num_worlds=64)
    views = gs.render_route_views(ViewRenderer(env, 64), load_route("forest"), cfg)
    r = gs.evaluate_encoder(encoders.load(encoders.DEFAULT_CPU), [views], cfg)["forest"]
    arc, control = r["arc_choice"]["3m"], r["shuffled_patch_control"]["3m"]
    assert arc["within_one"] > 0.8 and arc["regret_m"] < 0.25, arc
    assert control["regret_m"] > arc["regret_m"] + 0.1 and control["within_one"] < arc["within_one"], (arc, control)


def test_arc_ends_and_line_poses():
    start = np.array([[1.0, 2.0, 0.5]])
    ends = gs.arc_ends(start, 0.5, [0.0, 1.0], 2.0)
    np.testing.assert_allclose(ends[0, 0], [1.0 + np.cos(0.5), 2.0 + np.sin(0.5), 0.5], atol=1e-9)
    # Turning at 1 rad/s for 2 s at 0.5 m/s: a circle of radius 0.5 about the point left of the start.
    centre = start[0, :2] + 0.5 * np.array([-np.sin(0.5), np.cos(0.5)])
    assert np.linalg.norm(ends[0, 1, :2] - centre) == pytest.approx(0.5)
    assert ends[0, 1, 2] == pytest.approx(2.5)
    line = [(0, 0), (4, 0), (4, 4)]
    p = gs.line_pose(line, np.array([2.0, 4.0, 8.0]), lookahead=1.0)
    np.testing.assert_allclose(p[0], [2.0, 0.0, 0.0], atol=1e-9)
    assert p[1, 2] == pytest.approx(np.pi / 2)  # at the corner it faces the point 1 m past it
    assert p[2, 2] == pytest.approx(np.pi / 2)  # at the end, along the last stretch


def test_ranking_groups_and_targets():
    p, a = 3, 5
    views = gs.RouteViews(
        "r", np.zeros((p, 3)), np.zeros(p), np.random.default_rng(0).normal(size=(p, a, 3)),
        np.concatenate([np.zeros((p - 1, 1, 3)), np.full((1, 1, 3), np.nan)]),
        np.zeros((p, a, 8, 8, 3), np.uint8), np.ones((p, a, 8, 8)), np.zeros((p, 1, 8, 8, 3), np.uint8),
        np.ones((p, 1, 8, 8)), np.zeros((1, 3)), np.zeros(1), np.zeros((1, 1, 8, 8, 3), np.uint8),
        np.ones((1, 1, 8, 8)), np.zeros((1, 8, 8, 3), np.uint8), np.ones((1, 8, 8)),
        np.random.default_rng(1).normal(size=(p, a + 1, 3)),
        np.concatenate([np.full((1, 3), np.nan), np.ones((p - 1, 3))]),
        np.zeros((p, a + 1, 8, 8, 3), np.uint8), np.ones((p, a + 1, 8, 8)), np.zeros((p, 8, 8, 3), np.uint8),
        np.ones((p, 8, 8)))
    groups = gs.RankingGroups.from_views([views])
    assert len(groups) == p - 1  # the pose without a goal on the line is left out
    np.testing.assert_allclose(groups.distances, np.linalg.norm(views.ends[:2, :, :2], axis=-1), rtol=1e-6)
    cand, goal, dist = groups.sampler(4)(0)
    assert cand.shape == (4, a, 8, 8, 4) and goal.shape == (4, 8, 8, 4) and dist.shape == (4, a)
    approach = gs.RankingGroups.from_views([views], "approach")
    assert len(approach) == p - 1 and approach.distances.shape == (p - 1, a + 1)
    np.testing.assert_allclose(approach.distances, np.linalg.norm(views.approach_ends[1:, :, :2] - 1.0, axis=-1),
                               rtol=1e-6)
    good = {"arc_choice": {"3m": {"within_one": 0.95, "regret_m": 0.05}}, "heading_sweep": {"within_15deg": 0.9}}
    bad = {"arc_choice": {"3m": {"within_one": 0.95, "regret_m": 0.2}}, "heading_sweep": {"within_15deg": 0.9}}
    assert gs.meets_targets({"a": good}) and not gs.meets_targets({"a": good, "b": bad})


def test_patch_rows_picks_whole_rows_of_the_grid():
    np.testing.assert_array_equal(gs.patch_rows(16, "all"), np.arange(16))
    np.testing.assert_array_equal(gs.patch_rows(16, "0"), [0, 1, 2, 3])
    np.testing.assert_array_equal(gs.patch_rows(16, "2,3"), np.arange(8, 16))
    with pytest.raises(ValueError, match="rows 0..3"):
        gs.patch_rows(16, "4")
    with pytest.raises(ValueError, match="square"):
        gs.patch_rows(12, "0")
