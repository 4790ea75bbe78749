"""The non-learned trot (``sim.locomotion``): leg kinematics against MuJoCo, and the tracker driving the
ANYmal-C-class model in C MuJoCo on a flat plane (the jitted controller at 50 Hz, physics at 500 Hz)."""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from feelwm_jax.sim import locomotion as lo


@pytest.fixture(scope="module")
def world():
    m = lo.flat_ground_model()
    cfg = lo.TrotConfig()
    control = jax.jit(lambda t, q, v, w, c: lo.trot_control(cfg, t, q, v, w, c))
    return m, control


def test_kinematics_match_mujoco_and_ik_inverts_them(world):
    m, _ = world
    d = mujoco.MjData(m)
    rng = np.random.default_rng(0)
    for _ in range(5):
        q = lo.STAND_Q + rng.uniform(-0.3, 0.3, (4, 3))
        d.qpos[:] = 0
        d.qpos[3], d.qpos[7:] = 1.0, q.ravel()
        mujoco.mj_forward(m, d)
        feet = np.stack([d.geom_xpos[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, f"{leg}_foot")] for leg in lo.LEGS])
        np.testing.assert_allclose(np.asarray(lo.foot_positions(jnp.asarray(q))), feet, atol=1e-6)
        np.testing.assert_allclose(np.asarray(lo.leg_ik(jnp.asarray(feet))), q, atol=1e-5)


def _drive(world, cmd, seconds):
    """(trunk positions [K, 3], yaws [K], lowest up-vector z) of trotting, the command ramped in over 1 s."""
    m, control = world
    run = lo.track_in_mujoco(m, lambda t: np.asarray(cmd) * min(1.0, t), seconds, control=control)
    return run["pos"], run["yaw"], run["up"].min()


def test_trot_in_place_forward_and_turning(world):
    pos, yaw, up = _drive(world, (0.0, 0.0, 0.0), 5.0)
    assert up > 0.95 and np.hypot(*pos[-1, :2]) < 0.3 and abs(pos[-1, 2] - 0.56) < 0.05  # trots on the spot
    # Upright throughout: the trunk tilts <= 8 deg (measured; 22-28 deg when the feet were levelled in pitch and
    # roll, see TrotConfig.level_pitch), so up > 0.97 (14 deg); a fall is > 60.
    pos, yaw, up = _drive(world, (0.5, 0.0, 0.0), 10.0)
    # Walks forward at the asked speed: measured 4.38 m in 10 s (ramped in over 1 s); 3.3 m without the speed
    # integral (TrotConfig.speed_ki = 0), when the trunk made 0.37 m/s of 0.5 asked.
    assert up > 0.97 and pos[-1, 0] > 3.8
    pos, _, _ = _drive(world, (0.5, 0.0, 0.0), 16.0)
    at_5m = int(np.argmax(pos[:, 0] > 5.0))
    assert pos[at_5m, 0] > 5.0 and np.abs(pos[:at_5m + 1, 1]).max() < 0.3  # 5 m straight (measured: 0.28 m off)
    _, yaw, up = _drive(world, (0.0, 0.0, 0.8), 8.0)
    assert up > 0.97 and yaw[-1] > 3.0  # a positive yaw-rate command turns left (measured 5.8 rad in 8 s)
    _, yaw, up = _drive(world, (0.3, 0.0, -0.5), 8.0)
    assert up > 0.97 and yaw[-1] < -2.0  # and a negative one right (-3.6 rad)


def test_command_filter_integrates_the_speed_shortfall_within_its_bound():
    cfg = lo.TrotConfig()
    step = jax.jit(lambda s, c, m: lo.filter_command(cfg, s, c, m, 0.02))
    state = jnp.zeros(lo.FILTER_STATE)
    for _ in range(25):  # 0.5 s asked 0.4 m/s (reached after the 0.4 s slew), measured standing still
        tracked, state = step(state, jnp.array([0.4, 0.0, 0.0]), jnp.array([0.0, 0.0]))
    assert float(tracked[0]) == pytest.approx(0.4 + cfg.speed_ki * (0.4 * 0.5 - 0.5 * 0.4 * 0.4), abs=0.01)
    for _ in range(100):  # the integral saturates at speed_integral_max
        tracked, state = step(state, jnp.array([0.4, 0.0, 0.0]), jnp.array([0.0, 0.0]))
    assert float(tracked[0]) == pytest.approx(0.4 + cfg.speed_ki * cfg.speed_integral_max, abs=1e-5)
    assert float(tracked[2]) == 0.0  # no yaw error, no yaw correction
    for _ in range(50):  # measured faster than asked: the boost unwinds
        tracked, state = step(state, jnp.array([0.4, 0.0, 0.0]), jnp.array([0.6, 0.0]))
    assert float(tracked[0]) < 0.4 + cfg.speed_ki * cfg.speed_integral_max - 0.15


def test_tracking_error_of_a_known_run():
    t = np.arange(1, 201) * 0.02
    run = {"t": t, "pos": np.stack([0.5 * t, 0 * t, 0 * t + 0.5], -1), "yaw": 0.0 * t, "up": np.ones_like(t),
           "cmd": np.tile([0.6, 0.0, 0.0], (len(t), 1))}
    err = lo.tracking_error(run)
    assert err["vx_mean"] == pytest.approx(0.5) and err["vx_rms"] == pytest.approx(0.1) and err["wz_rms"] == 0.0


def test_terrain_bench_helpers_on_known_inputs():
    """benchmarks/legged_terrain.py's pieces: the slope strips, the tracking error and the fall count."""
    from feelwm_jax.bench import legged

    t = legged.slope_terrain((0.0, 20.0))
    assert float(t.height_at(10.0, 8.0)) == pytest.approx(0.0)
    assert float(t.height_at(10.0, 24.0)) - float(t.height_at(5.0, 24.0)) == pytest.approx(5 * np.tan(np.deg2rad(20)),
                                                                                         rel=1e-4)
    starts = legged.slope_starts((0.0, 20.0), 2)
    assert len(starts) == 12 and all(16.0 * (a > 0) < y < 16.0 * (1 + (a > 0)) for a, _, _, y, _ in starts)
    # One world walking +x at 0.4 m/s for 3 s under a 0.5 m/s command, a second one still: both scored after 1 s.
    n, dt = 30, 0.1
    x = np.stack([0.4 * dt * np.arange(1, n + 1), np.zeros(n)], -1)
    pose = np.zeros((n, 2, 6))
    pose[:, 0, :2] = x
    log = {"pose": pose, "command": np.tile([[0.5, 0.0], [0.0, 0.0]], (n, 1, 1)), "episode": np.zeros((n, 2), int),
           "time": np.tile(dt * np.arange(1, n + 1)[:, None], (1, 2))}
    tr = legged._tracking(log, dt, settle_s=1.0)
    np.testing.assert_allclose(tr["vx_err"].reshape(-1, 2)[:, 0], -0.1, atol=1e-9)
    np.testing.assert_allclose(tr["vx_err"].reshape(-1, 2)[:, 1], 0.0, atol=1e-9)
    kinds = ("rollover", "fall", "collision")
    done = np.zeros((n, 2), bool)
    failed = np.zeros((n, 2, 3), bool)
    done[5, 0], failed[5, 0] = True, [True, True, False]  # rolled and fell: one fall
    done[9, 1], failed[9, 1, 2] = True, True  # a collision: not a fall
    counts, falls = legged._failures({"done": done, "failed": failed}, kinds)
    assert counts == {"rollover": 1, "fall": 1, "collision": 1} and falls == 1
