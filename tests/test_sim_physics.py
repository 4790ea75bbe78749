"""The MJX world's physics, sensors, failures and batching.

MJX on this CPU has a large fixed cost per batched physics step, so the scenarios run as worlds of ONE
batched rollout (module fixture): each world starts at its own pose with its own constant action.
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from feelwm_jax.schema import FAILURES, PROPRIO_CHANNELS
from feelwm_jax.sim import control as ctl
from feelwm_jax.sim.env import BatchedEnv, EnvConfig, RoughTerrainEnv

DT = 0.01
T_STEPS = 80  # control steps (8 s)
CH = {name: i for i, name in enumerate(PROPRIO_CHANNELS)}

# name: (x, y, yaw, action (dx, dy, dpsi, dt))
# The park scenarios lie on the park route's line, which trees are kept 3 m away from.
SCENARIOS = {
    "rest": ((27.0, 15.6, 0.0), (0.0, 0.0, 0.0, 0.1)),
    "straight": ((3.0, 16.0, float(np.arctan2(2, 8))), (0.1, 0.0, 0.0, 0.1)),  # 1.0 m/s
    "turn": ((24.0, 15.0, 0.0), (0.0, 0.0, 0.05, 0.1)),  # 0.5 rad/s in place
    "side_slope": ((70.0, 10.0, 0.0), (0.05, 0.0, 0.0, 0.1)),  # along the 46 deg strip
    "rock": ((88.0, 14.0, 0.0), (0.05, 0.0, 0.0, 0.1)),  # toward the 0.35 m rock at (90, 14)
    "ditch": ((83.5, 10.0, 0.0), (0.06, 0.0, 0.0, 0.1)),  # into the 0.3 m ditch at x = 86
    "roots": ((35.0, 16.0, 0.0), (0.06, 0.0, 0.0, 0.1)),  # over the root ridges at x = 37
    "reverse": ((15.0, 16.0, float(np.arctan2(-4, 8))), (-0.05, 0.0, 0.0, 0.1)),  # -0.5 m/s
}
NAMES = list(SCENARIOS)


@pytest.fixture(scope="module")
def batch_env():
    return BatchedEnv(RoughTerrainEnv(EnvConfig(start="park"), num_worlds=len(SCENARIOS)))


@pytest.fixture(scope="module")
def start_state(batch_env):
    poses = jnp.array([SCENARIOS[n][0] for n in NAMES], jnp.float32)
    keys = jax.random.split(jax.random.key(0), len(NAMES))
    return batch_env.reset_at(keys, poses, jnp.zeros(len(NAMES), jnp.int32))


@pytest.fixture(scope="module")
def scenario_run(batch_env, start_state):
    actions = jnp.tile(jnp.array([SCENARIOS[n][1] for n in NAMES], jnp.float32)[None], (T_STEPS, 1, 1))
    _, traj = batch_env.rollout(start_state, actions)
    traj = jax.device_get(traj)
    # samples: [T, B, substeps, C] -> per-world 100 Hz series [B, T * substeps, C]
    traj["series"] = np.asarray(traj["sample"]).transpose(1, 0, 2, 3).reshape(len(NAMES), -1, len(PROPRIO_CHANNELS))
    return traj


def _first_failure(traj, name):
    w = NAMES.index(name)
    steps = np.nonzero(traj["done"][:, w])[0]
    if len(steps) == 0:
        return None, None
    flags = traj["failed"][steps[0], w]
    return [FAILURES[i] for i in np.nonzero(flags)[0]], float(traj["failure_time"][steps[0], w].max())


def test_settles_on_flat_ground_at_expected_height(batch_env, scenario_run):
    w = NAMES.index("rest")
    pose = scenario_run["pose"][-1, w]
    ground = float(batch_env.env.world.terrain.height_at(pose[0], pose[1]))
    # wheel radius 0.165 minus the suspension sag under a quarter of 53.5 kg (131 N / 6500 N/m = 2.0 cm)
    expected = 0.165 - 53.5 * 9.81 / 4 / 6500
    assert abs((pose[2] - ground) - expected) < 0.015, (pose[2] - ground, expected)
    assert np.all(np.abs(scenario_run["pose"][-10:, w, :2] - scenario_run["pose"][-1, w, :2]) < 0.01)


def test_imu_at_rest_reads_plus_g_on_the_vertical_axis(scenario_run):
    acc = scenario_run["series"][NAMES.index("rest"), -100:, CH["acc_x"]:CH["acc_z"] + 1]
    assert abs(np.linalg.norm(acc.mean(0)) - 9.81) < 0.1
    assert acc[:, 2].mean() > 9.6  # nearly level ground: the specific force points up the body z axis


def test_drives_straight_at_commanded_speed(scenario_run):
    s = scenario_run["series"][NAMES.index("straight"), -400:]
    assert abs(s[:, CH["ground_speed"]].mean() - 1.0) < 0.1
    assert abs(s[:, CH["vel_x"]].mean() - 1.0) < 0.1
    rev = scenario_run["series"][NAMES.index("reverse"), -400:]
    assert abs(rev[:, CH["vel_x"]].mean() + 0.5) < 0.05


def test_turns_in_place_at_commanded_rate(scenario_run):
    w = NAMES.index("turn")
    s = scenario_run["series"][w, -400:]
    assert abs(s[:, CH["gyro_z"]].mean() - 0.5) < 0.075
    start = np.asarray(SCENARIOS["turn"][0][:2])
    assert np.linalg.norm(scenario_run["pose"][-1, w, :2] - start) < 0.5  # in place, not driving off


def test_gyro_matches_finite_difference_of_attitude(scenario_run):
    s = scenario_run["series"][NAMES.index("roots")]
    s = s[20:-20]  # skip the drop-in
    rpy = np.unwrap(s[:, CH["roll"]:CH["yaw"] + 1], axis=0)
    gyro = s[:, CH["gyro_x"]:CH["gyro_z"] + 1]
    rate_fd = (rpy[2:] - rpy[:-2]) / (2 * DT)
    r, p = rpy[1:-1, 0], rpy[1:-1, 1]
    # Euler-angle rates from body rates (ZYX).
    g = gyro[1:-1]
    roll_dot = g[:, 0] + np.sin(r) * np.tan(p) * g[:, 1] + np.cos(r) * np.tan(p) * g[:, 2]
    pitch_dot = np.cos(r) * g[:, 1] - np.sin(r) * g[:, 2]
    yaw_dot = (np.sin(r) * g[:, 1] + np.cos(r) * g[:, 2]) / np.cos(p)
    pred = np.stack([roll_dot, pitch_dot, yaw_dot], -1)
    assert rate_fd[:, :2].std() > 0.05, "the roots should shake the robot"
    err = np.sqrt(np.mean((pred - rate_fd) ** 2, 0))
    scale = np.sqrt(np.mean(rate_fd**2, 0))
    assert np.all(err < 0.15 * scale + 0.01), (err, scale)


def test_side_slope_triggers_rollover(scenario_run):
    kinds, t = _first_failure(scenario_run, "side_slope")
    assert kinds == ["rollover"], kinds


def test_rock_triggers_collision(scenario_run):
    kinds, t = _first_failure(scenario_run, "rock")
    assert kinds == ["collision"], kinds


def test_ditch_triggers_stall(scenario_run):
    kinds, t = _first_failure(scenario_run, "ditch")
    assert kinds == ["stall"], kinds
    assert t > 2.0  # the stall monitor needs 2 s without motion


def test_safe_scenarios_do_not_fail(scenario_run):
    for name in ("rest", "straight", "turn", "roots", "reverse"):
        assert _first_failure(scenario_run, name) == (None, None), name


def test_failed_world_resets_and_the_next_episode_starts(scenario_run):
    w = NAMES.index("side_slope")
    done_at = int(np.nonzero(scenario_run["done"][:, w])[0][0])
    assert scenario_run["episode"][done_at, w] == 0
    assert scenario_run["episode"][done_at + 1, w] == 1
    assert scenario_run["time"][done_at + 1, w] == pytest.approx(0.1, abs=1e-4)
    assert not scenario_run["failed"][done_at + 1, w].any()


# ------------------------------------------------------------------------------------- batching, NaN


@pytest.fixture(scope="module")
def one_step(batch_env, start_state):
    actions = jnp.array([SCENARIOS[n][1] for n in NAMES], jnp.float32)
    return batch_env.step(start_state, actions), actions


def test_same_state_same_step(batch_env, start_state, one_step):
    again = batch_env.step(start_state, one_step[1])
    np.testing.assert_array_equal(np.asarray(again.data.qpos), np.asarray(one_step[0].data.qpos))
    np.testing.assert_array_equal(np.asarray(again.obs["proprio"]), np.asarray(one_step[0].obs["proprio"]))


def test_same_key_same_reset(batch_env):
    a = batch_env.reset_keys(jax.random.key(7))
    b = batch_env.reset_keys(jax.random.key(7))
    c = batch_env.reset_keys(jax.random.key(8))
    np.testing.assert_array_equal(np.asarray(a.data.qpos), np.asarray(b.data.qpos))
    assert not np.allclose(np.asarray(a.data.qpos), np.asarray(c.data.qpos))


def test_nan_in_one_world_resets_only_that_world(batch_env, start_state, one_step):
    clean, actions = one_step
    bad = 3
    qvel = start_state.data.qvel.at[bad].set(jnp.nan)
    poisoned = dataclasses.replace(start_state, data=start_state.data.replace(qvel=qvel))
    out = batch_env.step(poisoned, actions)
    failed = np.asarray(out.info["failed"])
    assert failed[bad, FAILURES.index("diverged")] and bool(out.done[bad])
    assert np.all(np.isfinite(np.asarray(out.data.qpos))) and np.all(np.isfinite(np.asarray(out.obs["proprio"])))
    others = [i for i in range(len(NAMES)) if i != bad]
    np.testing.assert_allclose(np.asarray(out.data.qpos)[others], np.asarray(clean.data.qpos)[others], atol=1e-6)
    # The next step starts that world over; the others carry on.
    nxt = batch_env.step(out, actions)
    assert int(nxt.info["episode"][bad]) == 1 and not bool(nxt.info["failed"][bad].any())
    assert np.all(np.asarray(nxt.info["episode"])[others] == 0)


def test_bad_actions_are_clipped_and_counted(batch_env, start_state, one_step):
    clean, actions = one_step
    bad_actions = actions.at[0].set(jnp.array([jnp.nan, 0.0, 0.0, 0.1])).at[1].set(jnp.array([50.0, 0, 0, 0.1]))
    out = batch_env.step(start_state, bad_actions)
    counts = np.asarray(out.metrics["bad_actions"])
    assert counts[0] == 1 and counts[1] == 1 and counts[2:].sum() == 0
    assert np.all(np.isfinite(np.asarray(out.data.qpos)))
    assert not np.asarray(out.info["failed"]).any()


def test_batched_world_equals_the_same_world_alone(batch_env, start_state, one_step):
    single = BatchedEnv(RoughTerrainEnv(batch_env.env.cfg, num_worlds=1))
    w = NAMES.index("roots")
    keys = jax.random.split(jax.random.key(0), len(NAMES))  # as start_state
    pose = jnp.array([SCENARIOS["roots"][0]], jnp.float32)
    sub = single.reset_at(keys[w:w + 1], pose, jnp.zeros(1, jnp.int32))
    np.testing.assert_array_equal(np.asarray(sub.data.qpos[0]), np.asarray(start_state.data.qpos[w]))
    out = single.step(sub, one_step[1][w:w + 1])
    np.testing.assert_allclose(np.asarray(out.data.qpos[0]), np.asarray(one_step[0].data.qpos[w]), atol=1e-5)
    np.testing.assert_allclose(np.asarray(out.obs["proprio"][0]), np.asarray(one_step[0].obs["proprio"][w]),
                               atol=1e-4)


# -------------------------------------------------------------------------------------------- camera


def test_camera_sees_the_painted_ditch_where_the_terrain_has_it(batch_env):
    """Texture orientation: facing the ditch at (86, 10) the ground ahead is dark mud; the same view
    mirrored in y (where a flipped texture would put the mud) is grass."""
    env = batch_env.env
    poses = jnp.array([[85.0, 10.0, 0.0], [85.0, 22.0, 0.0]] + [[3.0, 16.0, 0.0]] * (len(NAMES) - 2), jnp.float32)
    st = batch_env.reset_at(jax.random.split(jax.random.key(1), len(NAMES)), poses, jnp.zeros(len(NAMES), jnp.int32))
    st = batch_env.step(st, jnp.zeros((len(NAMES), 4)).at[:, 3].set(0.1))  # forward kinematics for the camera
    rgb, depth = batch_env.render(st)
    rgb, depth = np.asarray(rgb), np.asarray(depth)
    h, w = env.cfg.camera_size
    assert rgb.shape == (len(NAMES), h, w, 3) and rgb.dtype == np.uint8
    assert depth.shape == (len(NAMES), h, w) and np.all(depth >= 0)
    ground = lambda img: img[h // 2 + 4:, w // 4: 3 * w // 4].astype(float)
    mud, grass = ground(rgb[0]).mean(), ground(rgb[1]).mean()
    assert mud < 0.75 * grass, (mud, grass)
    # Depth grows toward the horizon on open ground.
    col = depth[2, :, w // 2]
    assert col[h - 1] < col[h // 2 + 2]
    assert 0.2 < col[h - 1] < 3.0


def test_control_helpers_roundtrip():
    cfg = ctl.ControlConfig()
    for v, om in [(0.8, 0.3), (-0.4, 0.2), (0.5, -0.6), (0.0, 0.7)]:
        a = ctl.twist_to_pose_change(jnp.asarray(v), jnp.asarray(om), jnp.asarray(0.1))
        v2, om2 = ctl.pose_change_to_twist(a, cfg)
        assert abs(float(v2) - v) < 1e-5 and abs(float(om2) - om) < 1e-5
    # The heading change is executed whatever the lateral part (a planner samples them independently).
    for dy in (-0.01, 0.0, 0.01):
        v2, om2 = ctl.pose_change_to_twist(jnp.array([0.05, dy, 0.06, 0.1]), cfg)
        assert abs(float(om2) - 0.6) < 1e-5 and abs(float(v2) - 0.5) < 1e-3
    act, bad = ctl.sanitize_action(jnp.array([jnp.inf, 0.0, 0.0, 0.1]), cfg)
    assert int(bad) == 1 and np.all(np.isfinite(np.asarray(act)))
