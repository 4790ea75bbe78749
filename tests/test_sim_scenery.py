"""Scenery: render-only geoms that never touch the physics, a sky that is not black, seeded generation,
spec errors, rounded reference lines, and the gimbal camera's level horizon."""

import copy
import dataclasses
import json

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from feelwm_jax.sim import routes as R
from feelwm_jax.sim import scenery as S
from feelwm_jax.sim import terrain as T
from feelwm_jax.sim.env import BatchedEnv, EnvConfig, RoughTerrainEnv
from feelwm_jax.sim.views import ViewRenderer
from feelwm_jax.sim.world import build_world, compile_world


@pytest.fixture(scope="module")
def spec():
    return T.load_world_spec("offroad")[0]


def test_scenery_leaves_heights_and_obstacles_bit_identical(spec):
    bare = copy.deepcopy(spec)
    bare.pop("scenery")
    a, b = T.generate(spec, 0), T.generate(bare, 0)
    np.testing.assert_array_equal(a.heights, b.heights)
    assert a.obstacles == b.obstacles
    assert len(a.scenery) > 100 and a.sky is not None and not b.scenery and b.sky is None


def test_scenery_is_seeded(spec):
    a, b, c = T.generate(spec, 0), T.generate(spec, 0), T.generate(spec, 1)
    assert a.scenery == b.scenery and np.array_equal(a.sky, b.sky) and np.array_equal(a.texture, b.texture)
    assert a.scenery != c.scenery


def test_scenery_geoms_have_no_collision_bits():
    m = build_world().model
    names = [mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, i) or "" for i in range(m.ngeom)]
    scenery = [i for i, name in enumerate(names) if name.startswith("scenery_")]
    assert len(scenery) == len(build_world().terrain.scenery) > 100
    assert np.all(m.geom_contype[scenery] == 0) and np.all(m.geom_conaffinity[scenery] == 0)
    assert np.all(m.geom_group[scenery] == S.GROUP)


@pytest.fixture(scope="module")
def drive_through_scenery():
    """The same drive in the world and in the world compiled without its scenery: straight through the
    footprint of a park bush (the one farthest from any obstacle), and under a park tree's canopy (0.8 m
    beside its trunk)."""
    world = build_world()
    bare = compile_world(dataclasses.replace(world.terrain, scenery=(), sky=None), world.routes)
    obstacles = np.array([g.pos[:2] for g in world.terrain.obstacles])
    park = [g for g in world.terrain.scenery if g.kind == "ellipsoid" and 4 < g.pos[0] < 28 and 4 < g.pos[1] < 28]
    bushes = [g for g in park if g.pos[2] < 1.0]
    bush = max(bushes, key=lambda g: np.min(np.linalg.norm(obstacles - g.pos[:2], axis=1)))
    trunks = [g for g in world.terrain.obstacles if g.kind == "capsule" and g.euler == (0, 0, 0) and g.pos[0] < 28]
    targets = [np.asarray(bush.pos[:2]), np.asarray(trunks[0].pos[:2]) + [0.0, 0.8]]
    starts = np.array([[*(t - [2.0, 0.0]), 0.0] for t in targets], np.float32)  # 2 m before, facing +x
    out = []
    for w in (world, bare):
        env = RoughTerrainEnv(EnvConfig(start="park"), num_worlds=2, world=w)
        benv = BatchedEnv(env)
        state = benv.reset_at(jax.random.split(jax.random.key(0), 2), jnp.asarray(starts), jnp.zeros(2, jnp.int32))
        actions = jnp.tile(jnp.array([0.06, 0.0, 0.0, 0.1], jnp.float32), (60, 2, 1))  # 0.6 m/s for 6 s
        _, log = benv.rollout(state, actions)
        out.append(jax.device_get(log))
    return targets, out


def test_a_robot_drives_through_scenery_unaffected(drive_through_scenery):
    targets, (scene, bare) = drive_through_scenery
    # It passed over the bush's footprint and under the canopy ...
    for w, t in enumerate(targets):
        assert np.min(np.linalg.norm(scene["pose"][:, w, :2] - t, axis=1)) < 0.3
    # ... with the same physics as in the world without scenery, and no failure.
    np.testing.assert_allclose(scene["pose"], bare["pose"], atol=1e-5)
    np.testing.assert_allclose(scene["sample"], bare["sample"], atol=1e-4)
    assert not scene["failed"].any() and not bare["failed"].any()


def test_the_sky_is_not_black_and_the_views_change_with_heading():
    env = RoughTerrainEnv(EnvConfig(), num_worlds=8)
    poses = np.array([[34.0, 16.0, a] for a in np.linspace(-np.pi, np.pi, 8, endpoint=False)], np.float32)
    rgb, depth = ViewRenderer(env, 8).render_many(poses)
    sky = depth >= env.cfg.camera_zfar - 1e-3  # rays that hit nothing
    assert sky.mean() > 0.05
    assert rgb[sky].mean() > 100 and rgb[sky][:, 2].mean() > rgb[sky][:, 0].mean()  # bright, bluish
    diffs = [np.abs(rgb[i].astype(int) - rgb[(i + 1) % 8]).mean() for i in range(8)]
    assert min(diffs) > 10


def test_gimbal_camera_keeps_the_horizon_level_on_a_slope():
    """On the hill's side slope the body rolls; the gimbal camera's right axis stays horizontal and its
    view axis keeps the mount's pitch, the fixed camera rolls with the body."""
    poses = jnp.asarray([[74.0, 10.0, 0.0]], jnp.float32)
    out = {}
    for mount in ("gimbal", "fixed"):
        env = RoughTerrainEnv(EnvConfig(camera_mount=mount), num_worlds=1)
        vr = ViewRenderer(env, 1)
        d = jax.vmap(env.camera_frames)(jax.vmap(vr.place)(poses))
        out[mount] = (np.asarray(d.cam_xmat[0, env.world.ids["camera"]]).reshape(3, 3),
                      np.asarray(d.xmat[0, env.world.ids["base_body"]]))
    cam, body = out["gimbal"]
    roll = np.degrees(np.arctan2(body[2, 1], body[2, 2]))
    assert abs(roll) > 20  # the body really is tilted there
    assert abs(cam[2, 0]) < 1e-5  # camera x (image right) is horizontal
    assert np.degrees(np.arcsin(-cam[2, 2])) == pytest.approx(-15.0, abs=0.5)  # looks 15 deg down
    fixed, _ = out["fixed"]
    assert abs(fixed[2, 0]) > 0.3


def test_scenery_spec_errors_name_the_field(tmp_path, spec):
    def bad(mutate, match):
        s = copy.deepcopy(spec)
        mutate(s["scenery"])
        p = tmp_path / "w.json"
        p.write_text(json.dumps(s))
        with pytest.raises(T.SpecError, match=match):
            T.load_world_spec(str(p))

    bad(lambda sc: sc.update(clouds_of_doom={}), "unknown elements")
    bad(lambda sc: sc["bushes"].pop("radius"), r"scenery.bushes is missing field 'radius'")
    bad(lambda sc: sc["buildings"][0].update(kind="castle"), r"scenery.buildings\[0\].kind must be one of")
    bad(lambda sc: sc["sky"].update(zenith=[1, 2]), r"scenery.sky.zenith must be a list of 3 numbers")


def test_reference_corners_are_rounded_and_still_avoid_the_hazards(spec):
    ter = T.generate(spec, 0)
    for name in ("forest", "hill"):
        route = R.load_route(name)
        ref = np.asarray(route.reference)
        heading = np.unwrap(np.arctan2(*np.diff(ref, axis=0).T[::-1]))
        # No step between consecutive pieces turns by more than a 0.5 m chord of a 0.8 m radius allows.
        assert np.max(np.abs(np.diff(heading))) < 0.8
        assert R.hazard_fraction(ter, route.reference) == 0.0
    sharp = R.fillet_polyline([(0, 0), (4, 0), (4, 4)], 0.0)
    assert sharp == ((0.0, 0.0), (4.0, 0.0), (4.0, 4.0))
    round_ = np.asarray(R.fillet_polyline([(0, 0), (4, 0), (4, 4)], 1.0))
    # The arc of radius 1 about (3, 1): every rounded point is 1 m from it.
    corner = round_[(round_[:, 0] > 3.0) & (round_[:, 1] < 1.0)]
    np.testing.assert_allclose(np.linalg.norm(corner - [3.0, 1.0], axis=1), 1.0, atol=1e-3)


def test_rocks_lie_beside_the_routes_and_leave_the_other_elements_where_they_were(spec):
    """The optional ``rocks`` element: stone boulders between keep_clear and max_distance of the route lines
    (measured: they did not widen the off-line basin, README); adding it moves no other scenery geom."""
    with_rocks = copy.deepcopy(spec)
    with_rocks["scenery"]["rocks"] = {"count": 40, "radius": [0.25, 0.5], "keep_clear": 1.5, "max_distance": 4.0}
    a, b = T.generate(spec, 0), T.generate(with_rocks, 0)
    stones = [g for g in b.scenery if g.material == "stone" and g not in a.scenery]
    assert set(a.scenery) <= set(b.scenery) and len(b.scenery) - len(a.scenery) == len(stones) >= 40
    lines = [np.asarray(line) for line in R.all_route_lines("offroad")]
    dist = [min(R.project_on_polyline(line, np.asarray(g.pos[:2]))[2] for line in lines) for g in stones]
    assert 1.5 - 1.0 < min(dist) and max(dist) < 4.0 + 1.0  # a boulder's smaller blobs scatter ~0.5 r around it


def test_the_trail_goes_on_past_each_route_end(spec):
    """``ground.trail_beyond``: the worn trail continues that far past every reference line's end along its
    last segment, so the last goal image shows the trail ahead as every goal image before it does (without
    it, off-trail poses beside the goal resembled the goal image more than the trail behind it: README)."""
    np.testing.assert_allclose(S.extend_line([[0, 0], [3, 4]], 5.0), [[0, 0], [3, 4], [6, 8]])
    np.testing.assert_allclose(S.extend_line([[0, 0], [3, 4]], 0.0), [[0, 0], [3, 4]])
    assert spec["scenery"]["ground"]["trail_beyond"] > 0
    short = copy.deepcopy(spec)
    short["scenery"]["ground"]["trail_beyond"] = 0.0
    a, b = T.generate(spec, 0), T.generate(short, 0)
    res = float(spec["texture_resolution"])
    changed = (np.abs(a.texture.astype(int) - b.texture.astype(int)).sum(-1) > 0).ravel()
    yy, xx = np.mgrid[0:a.texture.shape[0], 0:a.texture.shape[1]] * res
    texels = np.stack([xx.ravel(), yy.ravel()], -1)
    routes = R.routes_in_world("offroad")
    exts = [S.extend_line(r.reference, spec["scenery"]["ground"]["trail_beyond"])[-2:] for r in routes]
    for route, ext in zip(routes, exts, strict=True):
        u = (ext[1] - ext[0]) / np.linalg.norm(ext[1] - ext[0])
        centre = ~S._far_from(texels, [np.stack([ext[0] + 0.6 * u, ext[1]])], 0.2)  # past the old line's end cap
        assert changed[centre].mean() > 0.9, route.name  # the extension's centre strip is repainted
    reach = 0.5 * spec["scenery"]["ground"]["trail_width"] + 0.7  # half the trail + blur and edge noise
    assert not changed[S._far_from(texels, exts, reach)].any()  # nothing else moved
