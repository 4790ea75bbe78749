"""The off-line basin measurement (bench.goal_basin) on hand-made tokens whose answer is known: a view that
localizes the goal turns back toward it from every offset and picks the arc nearest it; a view that only
orients picks the line's own heading (the failure measured on park); random tokens score at chance. Plus the
offset geometry (no rendering)."""

import numpy as np
import pytest

from feelwm_jax.bench import goal_basin as gb
from feelwm_jax.bench.goal_signal import GoalSignalConfig

REF = np.array([[0.0, 0.0], [20.0, 0.0]])  # straight along +x
BCFG = gb.BasinConfig(offsets_m=(-3.0, 1.5), spacing_m=5.0, goal_m=5.0, headings=13)
GCFG = GoalSignalConfig()


def _views():
    g = gb.basin_geometry(REF, BCFG, GCFG)
    o, s, k = g["swept"].shape[:3]
    a = g["ends"].shape[2]
    z = lambda *lead: np.zeros((*lead, 2, 2, 3), np.uint8)
    return g, gb.BasinViews("line", g["offsets_m"], g["points"], g["goals"], g["starts"], g["to_goal"],
                            g["sweep_deg"], g["ends"], z(o, s, k), z(o, s, k)[..., 0], z(o, s, a), z(o, s, a)[..., 0],
                            z(s), z(s)[..., 0])


def _unit(angle):
    """Tokens [..., 1, 2]: one patch whose cosine with the goal token (1, 0) is cos(angle)."""
    return np.stack([np.cos(angle), np.sin(angle)], -1)[..., None, :].astype(np.float32)


def test_offset_geometry():
    g, _ = _views()
    np.testing.assert_allclose(g["points"][:, 0], [0.0, 5.0, 10.0, 15.0])  # up to goal_m before the end
    np.testing.assert_allclose(g["starts"][0, :, 1], -3.0)  # right of the line
    np.testing.assert_allclose(g["starts"][1, :, 1], 1.5)
    np.testing.assert_allclose(g["starts"][..., 2], 0.0, atol=1e-12)  # facing along the line
    np.testing.assert_allclose(g["to_goal"][0], np.arctan2(3.0, 5.0))  # back toward the line, ahead
    np.testing.assert_allclose(g["swept"][0, 0, :, 2], np.arctan2(3.0, 5.0) + np.radians(g["sweep_deg"]))
    with pytest.raises(ValueError, match="shorter than goal_m"):
        gb.basin_geometry(np.array([[0.0, 0.0], [3.0, 0.0]]), BCFG, GCFG)


def _metrics(sweep_angle, end_angle):
    g, views = _views()
    goal = _unit(np.zeros(len(g["points"])))
    return gb.basin_metrics(views, _unit(sweep_angle), _unit(end_angle), goal, "cosine")


def test_a_localizing_view_turns_back_and_picks_the_nearest_arc():
    g, _ = _views()
    dist = np.linalg.norm(g["ends"][..., :2] - g["goals"][None, :, None, :2], axis=-1)
    r = _metrics(np.radians(g["sweep_deg"])[None, None].repeat(4, 1).repeat(2, 0), dist / 10)
    for key in ("-3m", "+1.5m", "all"):
        assert r[key]["heading"]["within_15deg"] == 1.0 and r[key]["heading"]["abs_error_deg"] == 0.0
        assert r[key]["arc_choice"]["within_one"] == 1.0 and r[key]["arc_choice"]["regret_m"] == 0.0
    assert r["-3m"]["heading"]["parallel_deg"] == pytest.approx(np.degrees(np.arctan2(3, 5)), abs=0.1)
    assert gb.meets_basin_targets({"line": r})


def test_an_orienting_view_drives_parallel():
    g, _ = _views()
    # Views score by their absolute heading (the line's is 0): the best sweep view and arc end face along it.
    r = _metrics(g["swept"][..., 2], g["ends"][..., 2])
    h = r["-3m"]["heading"]
    # the parallel heading is 31 deg from the goal's direction: 30 on the 15-deg sweep grid
    assert h["within_15deg"] == 0.0 and h["toward_parallel_deg"] == pytest.approx(30.0, abs=1e-6)
    assert r["-3m"]["arc_choice"]["within_one"] < 1.0  # the straight arc, not the one turning back
    assert not gb.meets_basin_targets({"line": r})


def test_random_tokens_score_near_chance():
    g, _ = _views()
    rng = np.random.default_rng(0)
    big = gb.BasinConfig(offsets_m=(-3.0, 1.5), spacing_m=0.5, goal_m=5.0, headings=13)
    g = gb.basin_geometry(REF, big, GCFG)
    o, s, k = g["swept"].shape[:3]
    a = g["ends"].shape[2]
    z = lambda *lead: np.zeros((*lead, 1, 1, 3), np.uint8)
    views = gb.BasinViews("line", g["offsets_m"], g["points"], g["goals"], g["starts"], g["to_goal"], g["sweep_deg"],
                          g["ends"], z(o, s, k), z(o, s, k)[..., 0], z(o, s, a), z(o, s, a)[..., 0], z(s), z(s)[..., 0])
    r = gb.basin_metrics(views, _unit(rng.uniform(-3, 3, (o, s, k))), _unit(rng.uniform(-3, 3, (o, s, a))),
                         _unit(np.zeros(s)), "cosine")["all"]
    assert abs(r["heading"]["within_15deg"] - r["heading"]["chance_within_15deg"]) < 0.12
    assert abs(r["arc_choice"]["within_one"] - r["arc_choice"]["chance_within_one"]) < 0.12


def test_ranking_groups_pair_every_offset_start_with_its_goal():
    g, views = _views()
    views.end_rgb[:] = np.arange(views.end_rgb.shape[0])[:, None, None, None, None, None]  # offset index
    views.goal_rgb[:] = 10 + np.arange(len(g["points"]))[:, None, None, None]  # line point index
    groups = gb.ranking_groups([views, views])
    o, s, a = g["ends"].shape[:3]
    assert len(groups) == 2 * o * s and groups.cand_rgb.shape[1] == a
    np.testing.assert_array_equal(groups.cand_rgb[:o * s, 0, 0, 0, 0], np.repeat(np.arange(o), s))
    np.testing.assert_array_equal(groups.goal_rgb[:o * s, 0, 0, 0], np.tile(10 + np.arange(s), o))
    np.testing.assert_allclose(groups.distances[s + 1],  # offset 1, line point 1
                               np.linalg.norm(g["ends"][1, 1, :, :2] - g["goals"][1, :2], axis=-1), rtol=1e-6)
    cand, goal, dist = groups.sampler(4)(0)
    assert cand.shape == (4, a, 2, 2, 4) and goal.shape == (4, 2, 2, 4) and dist.shape == (4, a)
