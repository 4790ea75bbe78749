"""The legged env (``EnvConfig(robot="anymal")``): the ANYmal-C-class model on the offroad map under the trot,
behind the same reset/step API as the wheeled robot.

As in test_sim_physics, the scenarios are worlds of ONE batched rollout (module fixture), compiled once.
"""

import dataclasses
import types

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from feelwm_jax import geometry as geo
from feelwm_jax.schema import ANYMAL
from feelwm_jax.sim.env import BatchedEnv, EnvConfig, RoughTerrainEnv

T_STEPS = 50  # control steps (5 s)
CH = {name: i for i, name in enumerate(ANYMAL.proprio_channels)}

# name: (x, y, yaw, action (dx, dy, dpsi, dt)); on the park route's line, kept clear of trees.
SCENARIOS = {
    "rest": ((27.0, 15.6, 0.0), (0.0, 0.0, 0.0, 0.1)),
    "walk": ((3.0, 16.0, float(np.arctan2(2, 8))), (0.05, 0.0, 0.0, 0.1)),  # 0.5 m/s
    "turn": ((24.0, 15.0, 0.0), (0.0, 0.0, 0.05, 0.1)),  # 0.5 rad/s on the spot
    "tipped": ((20.0, 15.0, 0.0), (0.0, 0.0, 0.0, 0.1)),  # starts rolled 80 deg onto its side
}
NAMES = list(SCENARIOS)


@pytest.fixture(scope="module")
def benv():
    return BatchedEnv(RoughTerrainEnv(EnvConfig(robot="anymal", start="park"), num_worlds=len(SCENARIOS)))


@pytest.fixture(scope="module")
def start(benv):
    poses = jnp.array([SCENARIOS[n][0] for n in NAMES], jnp.float32)
    state = benv.reset_at(jax.random.split(jax.random.key(0), len(NAMES)), poses, jnp.zeros(len(NAMES), jnp.int32))
    i = NAMES.index("tipped")
    qpos = state.data.qpos
    quat = geo.quat_from_rpy(jnp.array([np.deg2rad(80.0), 0.0, 0.0]), jnp)
    qpos = qpos.at[i, 3:7].set(quat).at[i, 2].add(0.2)
    return dataclasses.replace(state, data=state.data.replace(qpos=qpos))


@pytest.fixture(scope="module")
def run(benv, start):
    actions = jnp.tile(jnp.array([SCENARIOS[n][1] for n in NAMES], jnp.float32)[None], (T_STEPS, 1, 1))
    final, traj = benv.rollout(start, actions)
    traj = jax.device_get(traj)
    traj["qpos"], traj["qvel"] = np.asarray(final.data.qpos), np.asarray(final.data.qvel)
    traj["series"] = np.asarray(traj["sample"]).transpose(1, 0, 2, 3).reshape(len(NAMES), -1, len(CH))
    return traj


def _ended(traj, name):
    """(step the first episode ended or None, the failure kinds set then)."""
    w = NAMES.index(name)
    steps = np.nonzero(traj["done"][:, w])[0]
    if len(steps) == 0:
        return None, []
    return int(steps[0]), [ANYMAL.failures[i] for i in np.nonzero(traj["failed"][steps[0], w])[0]]


def test_schema_and_sample_layout(benv, run):
    env = benv.env
    assert env.schema is ANYMAL and env.mj_model.nu == 12 and env.mj_model.opt.timestep == pytest.approx(0.01)
    assert run["series"].shape == (len(NAMES), T_STEPS * env.cfg.substeps, 65)
    contacts = run["series"][..., CH["contact_LF"]:CH["contact_RH"] + 1]
    assert set(np.unique(contacts)) <= {0.0, 1.0}


def test_stands_and_trots_on_the_spot(benv, run):
    w = NAMES.index("rest")
    assert _ended(run, "rest")[0] is None
    s = run["series"][w, -100:]  # the last second
    pose = run["pose"][:, w]
    ground = float(benv.env.ground_height(pose[-1, 0], pose[-1, 1]))
    assert 0.48 < pose[-1, 2] - ground < 0.6  # the trunk at its standing height over the terrain
    assert np.hypot(*(pose[-1, :2] - pose[0, :2])) < 0.3
    # The joint channels are the joints (actuator order = qpos order).
    # MuJoCo computes sensors in a step's forward pass, before integrating: a sample lags qpos by one step.
    q, qd = s[-1, CH["q_LF_HAA"]:CH["q_LF_HAA"] + 12], s[-1, CH["qd_LF_HAA"]:CH["qd_LF_HAA"] + 12]
    assert np.all(np.abs(q - run["qpos"][w, 7:19]) <= 1.5 * np.abs(qd) * 0.01 + 2e-3)
    assert np.abs(qd).max() > 0.1  # the legs move (the trot steps in place)
    feet = s[:, CH["foot_vx_LF"]:CH["foot_vz_RH"] + 1].reshape(-1, 4, 3)
    contact = s[:, CH["contact_LF"]:CH["contact_RH"] + 1] > 0
    assert contact.sum(1).mean() >= 2.0  # a trot keeps a diagonal pair down
    speed = np.hypot(feet[..., 0], feet[..., 1])
    # Measured here: stance feet slide at a median 0.10 m/s (0.03 on a flat plane), swinging feet move at ~0.5.
    assert np.median(speed[contact]) < 0.15 and np.median(speed[contact]) < 0.5 * np.median(speed[~contact])


def test_walks_forward_and_turns_left(benv, run):
    assert _ended(run, "walk")[0] is None and _ended(run, "turn")[0] is None
    pose = run["pose"][:, NAMES.index("walk")]
    heading = SCENARIOS["walk"][0][2]
    along = (pose[-1, 0] - pose[0, 0]) * np.cos(heading) + (pose[-1, 1] - pose[0, 1]) * np.sin(heading)
    assert along > 1.2  # 0.5 m/s asked for 5 s (measured about 0.4 m/s once walking)
    yaw = np.unwrap(run["pose"][:, NAMES.index("turn"), 5])
    assert yaw[-1] - yaw[0] > 1.0  # 0.5 rad/s asked, to the left


def test_tipped_trunk_is_a_rollover_and_a_stride_is_not(run):
    step, kinds = _ended(run, "tipped")
    assert step is not None and step <= 2 and "rollover" in kinds
    w = NAMES.index("walk")  # the walking world tilts on each stride but is never flagged
    assert not run["failed"][:, w].any()


def test_fall_is_the_trunk_sinking_to_the_ground(benv, start):
    env = benv.env
    qpos = start.data.qpos[NAMES.index("rest")]  # the monitor reads the trunk's position only
    assert not bool(env.body.extra_failures(types.SimpleNamespace(qpos=qpos))["fall"])
    low = qpos.at[2].set(env.ground_height(qpos[0], qpos[1]) + 0.2)
    assert bool(env.body.extra_failures(types.SimpleNamespace(qpos=low))["fall"])


def test_collect_build_dataset_and_train_the_legged_robot(tmp_path):
    """`feelwm collect --robot anymal` -> build-dataset -> train at a tiny size: the legged episode form (65
    channels, 12-joint /joint_states, foot topics), its five targets, and a model sized from the manifest."""
    import contextlib
    import io
    import json

    from feelwm_jax.cli import main
    from feelwm_jax.data.mcap_io import read_episode

    def run(argv):
        with contextlib.redirect_stdout(io.StringIO()) as out, contextlib.redirect_stderr(io.StringIO()):
            assert main(argv) == 0
        return out.getvalue()

    eps, ds = tmp_path / "episodes", tmp_path / "ds"
    run(["collect", "--robot", "anymal", "--route", "park", "--worlds", "2", "--seconds", "1", "--episodes", "2",
         "--out", str(eps)])
    rec = read_episode(sorted(eps.glob("*.mcap"))[0])
    assert rec.meta["robot"] == "anymal" and rec.samples.shape == (100, 65) and rec.end_reason == "timeout"
    assert np.isfinite(rec.samples).all() and rec.rgb.std() > 5
    run(["build-dataset", str(eps), "--encoder", "patch_dct", "--preset", "tiny", "--out", str(ds)])
    manifest = json.loads((ds / "manifest.json").read_text())
    assert manifest["robot"] == "anymal" and len(manifest["proprio_channels"]) == 65
    assert manifest["target_names"] == list(ANYMAL.targets)
    summary = json.loads(run(["train", "--dataset", str(ds), "--preset", "tiny", "--steps", "3", "--batch-size", "4",
                              "--out", str(tmp_path / "run")]).strip().splitlines()[-1])
    assert summary["steps"] == 3 and np.isfinite(summary["final_loss"])


def test_reference_follower_asks_the_legged_robot_its_own_speed(benv, start):
    """The reference follower's default speed is the robot's (the trot rolled over on forest at Husky's 0.6)."""
    from feelwm_jax.sim.explore import reference_action, reference_speed

    env = benv.env
    asked = lambda speed: jax.vmap(lambda s: reference_action(env, None, s, speed)[0])(start)
    np.testing.assert_allclose(asked(None), asked(reference_speed("anymal")))
    assert not np.allclose(asked(None), asked(0.6))
    with pytest.raises(ValueError, match="no reference speed"):
        reference_speed("rover")
