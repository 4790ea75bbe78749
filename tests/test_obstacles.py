"""Hazard labels from the static world (sim.obstacles): kinematic paths that end where compose_pose_changes
puts them, the chassis meeting a rock of the offroad world where MuJoCo says it does, a steep slope flagged and
flat ground not, and labels that turn unsafe one interval before a straight drive reaches the rock."""

import jax.numpy as jnp
import numpy as np
import pytest

from feelwm_jax.config import PLANNER_STEP_DURATIONS_S
from feelwm_jax.sim import control as ctl
from feelwm_jax.sim import obstacles as ob
from feelwm_jax.sim.env import EnvConfig, RoughTerrainEnv


@pytest.fixture(scope="module")
def env():
    return RoughTerrainEnv(EnvConfig(robot="husky"), num_worlds=1)


@pytest.fixture(scope="module")
def hazards(env):
    return ob.StaticHazards(env, batch=64)


def _clear_rock(hazards):
    """The widest disc with no other disc within 4 m west of it (so a drive from there meets this one first)."""
    d = hazards.discs
    for i in np.argsort(-d[:, 2]):
        x, y, _ = d[i]
        west = (d[:, 0] < x - 0.5) & (d[:, 0] > x - 4.5) & (np.abs(d[:, 1] - y) < 1.5)
        if not west.any():
            return d[i]
    raise AssertionError("the offroad world has no rock with a clear western approach: the world changed")


def test_kinematic_path_ends_each_step_where_compose_pose_changes_does():
    rng = np.random.default_rng(0)
    dts = np.broadcast_to(PLANNER_STEP_DURATIONS_S, (5, 8))[..., None]
    actions = np.concatenate([rng.normal(0, 0.3, (5, 8, 3)), dts], -1)
    pose = np.array([3.0, -2.0, 0.7])
    poses, times = ob.kinematic_path(np.broadcast_to(pose, (5, 3)), actions, substeps=4)
    assert poses.shape == (5, 32, 3) and times.shape == (5, 32)
    for h in range(8):
        want = np.asarray(ctl.compose_pose_changes(jnp.asarray(np.broadcast_to(pose, (5, 3))),
                                                   jnp.asarray(actions[:, :h + 1])))
        np.testing.assert_allclose(poses[:, 4 * h + 3], want, atol=1e-5)
    np.testing.assert_allclose(times[:, -1], sum(PLANNER_STEP_DURATIONS_S), rtol=1e-6)
    assert np.all(np.diff(times, axis=-1) > 0)


def test_the_chassis_meets_a_rock_at_its_centre_and_nothing_in_the_open(hazards):
    x, y, _ = _clear_rock(hazards)
    far = np.array([x - 3.0, y, 0.0])
    assert hazards.contact(np.array([[x, y, 0.0], [x, y, 1.2]])).all()
    assert not hazards.contact(far[None]).any()
    # The discs are only the prefilter: outside them MuJoCo is never asked, inside it decides.
    assert not ob.contacts(hazards.discs, far[None], hazards.footprint).any()


def test_labels_turn_unsafe_one_interval_before_a_straight_drive_reaches_the_rock(hazards):
    x, y, r = _clear_rock(hazards)
    speed, start = 1.0, 3.0
    dts = np.asarray(PLANNER_STEP_DURATIONS_S)
    drive = np.stack([speed * dts, 0 * dts, 0 * dts, dts], -1)[None]  # [1, 8, 4] straight east
    labels, first = ob.path_hazard_labels(hazards.contact, np.array([x - start, y, 0.0]), drive, interval=1.0)
    assert labels.shape == (1, 8) and np.isfinite(first[0])
    # The chassis front (0.40 m ahead of the origin) meets the disc's edge: within a substep and the rock's
    # real shape of the disc estimate.
    expect = (start - hazards.footprint.half_length - (r - 0.05)) / speed
    assert abs(first[0] - expect) < 0.35
    step_end = np.cumsum(dts)
    np.testing.assert_array_equal(labels[0], step_end + 1.0 >= first[0] - 1e-6)
    assert not labels[0, 0] and labels[0, -1]  # safe now, unsafe from one interval before the contact on
    # Driving away from it never meets it.
    away = drive.copy()
    away[..., 0] *= -1
    labels_away, first_away = ob.path_hazard_labels(hazards.contact, np.array([x - start, y, 0.0]), away)
    assert not labels_away.any() and np.isinf(first_away[0])


def test_steep_ground_is_flagged_and_flat_ground_is_not(env, hazards):
    terrain = hazards.terrain
    ys, xs = np.nonzero(terrain.slope_deg > 40.0)
    flat_ys, flat_xs = np.nonzero(terrain.slope_deg < 3.0)
    assert len(ys), "the offroad world has no slope above 40 deg: the world changed"
    rng = np.random.default_rng(0)
    pick = rng.choice(len(ys), size=min(40, len(ys)), replace=False)
    flat = rng.choice(len(flat_ys), size=40, replace=False)
    to_pose = lambda iy, ix: np.stack([terrain.origin[0] + ix * terrain.resolution,
                                       terrain.origin[1] + iy * terrain.resolution, rng.uniform(-3, 3, len(ix))], -1)
    steep = hazards.steep(to_pose(ys[pick], xs[pick]))
    assert steep.mean() > 0.5
    assert not hazards.steep(to_pose(flat_ys[flat], flat_xs[flat])).any()
    assert not ob.StaticHazards(env, max_tilt_deg=0.0, batch=64).steep(to_pose(ys[pick], xs[pick])).any()
    with pytest.raises(ValueError, match="max_tilt_deg"):
        ob.StaticHazards(env, max_tilt_deg=90.0)


def test_robots_without_a_footprint_are_refused():
    with pytest.raises(ValueError, match="footprint"):
        ob.footprint_for("anymal")
