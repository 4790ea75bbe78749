"""Terrain generation, route specs and their errors (numpy only: fast)."""

import json

import numpy as np
import pytest

from feelwm_jax.geometry import project_on_polyline
from feelwm_jax.paths import envs_dir
from feelwm_jax.sim import routes as R
from feelwm_jax.sim import terrain as T
from feelwm_jax.sim.spec import SpecError


@pytest.fixture(scope="module")
def offroad():
    spec, _ = T.load_world_spec("offroad")
    return spec, T.generate(spec, seed=0)


def test_generation_is_deterministic_in_the_seed(offroad):
    spec, ter = offroad
    again = T.generate(spec, seed=0)
    other = T.generate(spec, seed=1)
    np.testing.assert_array_equal(ter.heights, again.heights)
    np.testing.assert_array_equal(ter.texture, again.texture)
    assert ter.obstacles == again.obstacles
    assert not np.array_equal(ter.heights, other.heights)


def test_regions_are_graded_in_difficulty(offroad):
    _, ter = offroad
    xs = np.arange(ter.shape[1]) * ter.resolution
    stats = {}
    for name, (a, b) in ter.regions.items():
        cols = (xs >= a + 2) & (xs <= b - 2)
        stats[name] = (np.percentile(ter.roughness[:, cols], 95), np.percentile(ter.slope_deg[:, cols], 99),
                       ter.hazard[:, cols].mean())
    assert stats["park"][0] < stats["forest"][0]
    assert stats["park"][1] < 15 and stats["hill"][1] > 40
    assert stats["park"][2] < stats["forest"][2] < stats["hill"][2]


def test_texture_darkens_or_browns_where_the_ground_is_rough(offroad):
    _, ter = offroad
    # Texture pixels at cell centres (texture is 2x the height grid here).
    step = int(round(ter.resolution / 0.1))
    tex = ter.texture[::step, ::step].astype(float)[: ter.shape[0], : ter.shape[1]]
    greenness = tex[..., 1] - 0.5 * (tex[..., 0] + tex[..., 2])
    rough = ter.roughness > 0.05
    smooth = (ter.roughness < 0.015) & (ter.slope_deg < 10)
    assert greenness[rough].mean() < greenness[smooth].mean() - 15


@pytest.mark.parametrize("name", ["forest", "hill"])
def test_goal_line_crosses_a_hazard_that_the_reference_line_avoids(offroad, name):
    _, ter = offroad
    route = R.load_route(name)
    assert R.hazard_fraction(ter, route.goals) > 0.1
    assert R.hazard_fraction(ter, route.reference) == 0.0


def test_park_route_is_safe_and_trees_keep_clear_of_routes(offroad):
    _, ter = offroad
    park = R.load_route("park")
    assert R.hazard_fraction(ter, park.goals) == 0.0
    lines = R.all_route_lines("offroad")
    for g in ter.obstacles:
        if g.kind == "capsule" and g.euler == (0, 0, 0):  # trees
            d = min(project_on_polyline(line, np.array(g.pos[:2]))[2] for line in lines)
            assert d >= 2.5


def test_height_lookup_matches_the_grid(offroad):
    _, ter = offroad
    i, j = 40, 123
    x, y = j * ter.resolution, i * ter.resolution
    assert float(ter.height_at(x, y)) == pytest.approx(float(ter.heights[i, j]), abs=1e-6)
    mid = float(ter.height_at(x + ter.resolution / 2, y))
    assert mid == pytest.approx(0.5 * float(ter.heights[i, j] + ter.heights[i, j + 1]), abs=1e-6)


def test_unknown_names_list_the_valid_ones():
    with pytest.raises(SpecError, match="valid: .*forest.*hill.*park"):
        R.load_route("moon")
    with pytest.raises(SpecError, match="valid: offroad"):
        T.load_world_spec("moon")


def test_malformed_route_names_file_and_field(tmp_path):
    good = json.loads((envs_dir() / "routes" / "forest.json").read_text())
    bad = dict(good, goals=[[1.0, 2.0], [3.0]])
    path = tmp_path / "bad_route.json"
    path.write_text(json.dumps(bad))
    with pytest.raises(SpecError, match=r"bad_route\.json.*'goals'"):
        R.load_route(str(path))
    path.write_text(json.dumps(dict(good, time_limit_s="soon")))
    with pytest.raises(SpecError, match=r"bad_route\.json.*time_limit_s"):
        R.load_route(str(path))
    path.write_text("{not json")
    with pytest.raises(SpecError, match="not valid JSON"):
        R.load_route(str(path))


def test_malformed_world_spec_names_file_and_field(tmp_path):
    spec, _ = T.load_world_spec("offroad")
    spec = json.loads(json.dumps(spec))
    spec["hazards"][5]["radius"] = "big"
    path = tmp_path / "bad_world.json"
    path.write_text(json.dumps(spec))
    with pytest.raises(SpecError, match=r"bad_world\.json.*hazards\[5\]\.radius"):
        T.load_world_spec(str(path))
    del spec["hazards"][5]["radius"]
    path.write_text(json.dumps(spec))
    with pytest.raises(SpecError, match=r"hazards\[5\].*missing field 'radius'"):
        T.load_world_spec(str(path))
    spec["hazards"][5] = {"type": "volcano"}
    path.write_text(json.dumps(spec))
    with pytest.raises(SpecError, match="volcano.*valid: noise"):
        T.load_world_spec(str(path))


def test_map_png_is_written(offroad, tmp_path):
    _, ter = offroad
    routes = [R.load_route(n) for n in R.list_routes()]
    xy = np.stack([np.linspace(34, 50, 50), np.full(50, 16.0)], -1)
    out = T.save_map_png(ter, tmp_path / "map.png", routes=routes, trajectories=[("test", xy)],
                         failures=[("collision", 44.0, 16.0)])
    import cv2

    img = cv2.imread(str(out))
    assert img is not None and img.shape[0] > 300 and img.shape[1] > 1000


def test_route_section_ends_at_a_goal_with_a_scaled_time_limit():
    forest = R.load_route("forest")
    cut = R.section(forest, 1)
    assert cut.name == "forest-to-goal1" and cut.goals == forest.goals[:2]
    # The reference line up to its last vertex before the goal, then the goal itself (with rounded corners
    # the goal lies between two vertices of the line).
    assert cut.reference[-1] == forest.goals[1]
    assert cut.reference[:-1] == forest.reference[: len(cut.reference) - 1]
    a, b = np.asarray(cut.reference[-2]), np.asarray(forest.reference[len(cut.reference) - 1])
    goal = np.asarray(forest.goals[1])
    (ux, uy), (vx, vy) = b - a, goal - a
    assert abs(ux * vy - uy * vx) < 1e-6 * np.hypot(ux, uy) and np.dot(goal - a, b - goal) >= 0  # on the segment
    assert 15 < cut.length < forest.length
    assert cut.time_limit_s == np.ceil(forest.time_limit_s * cut.length / forest.length)
    for bad in (0, len(forest.goals)):
        with pytest.raises(ValueError, match="section"):
            R.section(forest, bad)
    from feelwm_jax.sim.world import build_world, with_routes

    w = with_routes(build_world(), cut)
    assert cut.name in w.routes and set(build_world().routes) < set(w.routes) and w.xml == build_world().xml


def test_route_part_from_a_goal_starts_there_and_follows_the_rest_of_the_line():
    park = R.load_route("park")
    part = R.from_goal(park, 2)
    assert part.name == "park-from-goal2" and part.goals == park.goals[2:]
    assert part.reference[0] == park.goals[2] and part.reference[-1] == park.reference[-1]
    assert set(part.reference[1:]) <= set(park.reference)  # the rest of the line, joined from the goal
    assert all(np.hypot(x - 19.0, y - 14.0) > 0.5 for x, y in part.reference[1:])
    assert abs(part.start_pose[2] - np.arctan2(2.0, 10.0)) < 0.05  # facing along the last segment
    assert part.time_limit_s == np.ceil(park.time_limit_s * part.length / park.length) and part.length < 10.5
    for bad in (0, len(park.goals) - 1):
        with pytest.raises(ValueError, match="route part"):
            R.from_goal(park, bad)
