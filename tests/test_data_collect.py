"""`feelwm collect` end to end on a tiny run (one MJX compilation for the whole file), its resume, and the
episode split on synthetic chunk logs."""

import contextlib
import hashlib
import io
import json

import numpy as np
import pytest

from feelwm_jax import geometry as geo
from feelwm_jax.cli import main
from feelwm_jax.data import collect as collect_mod
from feelwm_jax.data import mcap_io
from feelwm_jax.data.mcap_io import read_episode
from feelwm_jax.schema import FAILURES, PROPRIO_CHANNELS

CH = {n: i for i, n in enumerate(PROPRIO_CHANNELS)}

ARGS = ["collect", "--robot", "husky", "--route", "park", "--worlds", "2", "--seconds", "1"]


def _run(argv):
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = main(argv)
    return rc, out.getvalue(), err.getvalue()


def _digest(path):
    return hashlib.sha256(path.read_bytes()).hexdigest(), path.stat().st_mtime_ns


@pytest.fixture(scope="module")
def collected(tmp_path_factory):
    """One collection run (2 worlds, 1 s episodes, 2 episodes), keeping the records the collector wrote."""
    out = tmp_path_factory.mktemp("collect") / "episodes"
    written = {}
    real = mcap_io.write_episode

    def capture(path, record, validate=True):
        written[path.name] = record
        return real(path, record, validate)

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(mcap_io, "write_episode", capture)
        rc, stdout, stderr = _run([*ARGS, "--episodes", "2", "--out", str(out)])
    assert rc == 0, stderr
    return out, written, stdout, stderr


def test_collect_writes_finished_episodes_with_progress_and_summary(collected):
    out, written, stdout, stderr = collected
    names = sorted(p.name for p in out.glob("*.mcap"))
    assert names == ["episode_00000.mcap", "episode_00001.mcap"] == sorted(written)
    assert "[collect]" in stderr and "2/2 episodes" in stderr and "wall" in stderr and "failures" in stderr
    assert "2 episodes in" in stdout and "failures: rollover" in stdout and "positive rate:" in stdout
    summary = json.loads((out / "collect_summary.json").read_text())
    assert summary["episodes"] == 2 and set(summary["failures"]) == set(FAILURES)
    assert 0.0 <= summary["positive_fraction_1s"] <= 1.0
    for name in names:
        rec = read_episode(out / name)
        a = len(rec.action_times)
        assert len(rec.sample_times) == 10 * a and len(rec.frame_times) == a and rec.rgb.shape == (a, 64, 64, 3)
        assert rec.meta["robot"] == "husky" and rec.meta["route"] == "park" and rec.meta["start"] == "park"
        assert rec.meta["round"] == "0" and rec.meta["seed"] == "0" and int(rec.meta["episode_id"]) == int(name[8:13])
        assert json.loads(rec.meta["env_config"])["episode_seconds"] == 1.0
        assert set(json.loads(rec.meta["versions"])) >= {"feelwm_jax", "mujoco", "jax"}
        assert rec.end_reason in (*FAILURES, "timeout", "arrived", "left_map")
        # An episode ends where done is set: at the time limit, or earlier through a failure / the goal.
        assert a * 0.1 <= 1.1 + 1e-6 and (rec.end_reason != "timeout" or a * 0.1 >= 1.0 - 1e-6)
        if not rec.failures and a * 0.1 >= 1.0 - 1e-6 and rec.end_reason != "arrived":
            assert rec.end_reason == "timeout"  # the float32 clock may read 0.99999 s: still the time limit
        assert rec.rgb.std() > 5 and 0 <= rec.depth.min() and rec.depth.max() <= 30.0 + 1e-3


def test_the_file_gives_back_what_the_collector_wrote(collected):
    """Every channel the collector wrote comes back from the file, ground speed recomputed from /odom + /imu."""
    out, written, _, _ = collected
    for name, sim in written.items():
        back = read_episode(out / name)
        np.testing.assert_allclose(back.samples, sim.samples, atol=1e-5, rtol=1e-5)
        g = CH["ground_speed"]
        np.testing.assert_allclose(back.samples[:, g], sim.samples[:, g], atol=1e-5)  # ground speed, exact def
        np.testing.assert_allclose(back.positions, sim.positions, atol=1e-6)
        np.testing.assert_array_equal(back.actions, sim.actions)
        np.testing.assert_array_equal(back.rgb, sim.rgb)
        assert np.abs(back.depth - sim.depth).max() <= 0.5e-3 + 1e-6
        assert back.failures == [(k, pytest.approx(t)) for k, t in sim.failures]
        assert np.isfinite(back.samples).all() and back.samples[:, CH["ground_speed"]].max() > 0.05


def test_odometry_moves_as_the_logged_velocity_says(collected):
    """The simulator's streams agree with each other: the base positions (/odom) advance by the body-frame
    velocity (/imu's velocimeter) rotated by the logged roll, pitch and yaw, sample by sample."""
    out, _, _, _ = collected
    for name in sorted(p.name for p in out.glob("*.mcap")):
        rec = read_episode(out / name)
        s = rec.samples.astype(np.float64)
        q = geo.quat_from_rpy(s[:, [CH["roll"], CH["pitch"], CH["yaw"]]])
        v_world = geo.rotate_body_to_world(q, s[:, [CH["vel_x"], CH["vel_y"], CH["vel_z"]]])
        step = np.diff(rec.positions[:, :2], axis=0)  # m per 10 ms sample
        predicted = 0.5 * (v_world[1:, :2] + v_world[:-1, :2]) * 0.01  # trapezoid over the sample interval
        path = np.linalg.norm(step, axis=1).sum()
        assert path > 0.05, name  # it drove
        # The IMU sits 0.1 m above the base: body rotation adds a little velocity the base does not have.
        assert np.linalg.norm(step.sum(0) - predicted.sum(0)) < 0.05 * path + 0.005, name
        assert np.median(np.linalg.norm(step - predicted, axis=1)) < 2e-3, name


def test_rerun_resumes_without_duplicating(collected):
    out, _, _, _ = collected
    before = {p.name: _digest(p) for p in out.glob("*.mcap")}
    rc, stdout, stderr = _run([*ARGS, "--episodes", "3", "--out", str(out)])
    assert rc == 0, stderr
    after = {p.name: _digest(p) for p in out.glob("*.mcap")}
    assert sorted(after) == ["episode_00000.mcap", "episode_00001.mcap", "episode_00002.mcap"]
    assert {k: after[k] for k in before} == before  # the first two are neither rewritten nor touched
    assert "1 new this run, round 1" in stdout
    new = read_episode(out / "episode_00002.mcap")
    assert new.meta["round"] == "1" and new.meta["episode_id"] == "2"
    for name in before:  # a new episode, not a replay of round 0's
        old = read_episode(out / name)
        k = min(len(old.samples), len(new.samples))
        assert not np.allclose(old.samples[:k], new.samples[:k])
    rc, stdout, _ = _run([*ARGS, "--episodes", "3", "--out", str(out)])  # already complete: nothing to do
    assert rc == 0 and "0 new this run" in stdout and len(list(out.glob("*.mcap"))) == 3
    # A folder collected with other settings is not silently extended.
    rc, _, stderr = _run([*ARGS[:-1], "2", "--episodes", "4", "--out", str(out)])
    assert rc == 2 and "was collected with" in stderr and len(list(out.glob("*.mcap"))) == 3


def test_refuses_unknown_route_and_robot(tmp_path):
    rc, _, err = _run(["collect", "--route", "moon", "--episodes", "1", "--out", str(tmp_path)])
    assert rc == 2 and "unknown route 'moon'" in err and "park" in err and "forest" in err
    rc, _, err = _run(["collect", "--world", "moon", "--episodes", "1", "--out", str(tmp_path)])  # its old name
    assert rc == 2 and "unknown route 'moon'" in err
    rc, _, err = _run(["collect", "--robot", "spot", "--route", "park", "--episodes", "1", "--out", str(tmp_path)])
    assert rc == 2 and "unknown robot 'spot'" in err and "husky" in err
    rc, _, err = _run(["collect", "--route", "park", "--episodes", "0", "--out", str(tmp_path)])
    assert rc == 2 and "--episodes must be positive" in err


def _fake_log(done: np.ndarray) -> dict:
    t, b = done.shape
    step = np.broadcast_to(np.arange(t)[:, None], (t, b))
    return {"done": done, "step": step.copy(), "world": np.broadcast_to(np.arange(b), (t, b)).copy()}


def test_split_chunk_cuts_at_done_and_keeps_the_running_episode():
    buffers = [collect_mod._WorldBuffer() for _ in range(2)]
    done = np.zeros((5, 2), bool)
    done[1, 0] = done[4, 0] = done[3, 1] = True
    eps = collect_mod.split_chunk(buffers, _fake_log(done))
    assert [(t, w) for t, w, _ in eps] == [(1, 0), (3, 1), (4, 0)]
    assert [list(s["step"]) for _, _, s in eps] == [[0, 1], [0, 1, 2, 3], [2, 3, 4]]
    assert all((s["world"] == w).all() for _, w, s in eps)
    done2 = np.zeros((3, 2), bool)
    done2[0, 1] = True
    eps = collect_mod.split_chunk(buffers, _fake_log(done2))  # world 1's episode spans the two chunks
    assert [(t, w) for t, w, _ in eps] == [(0, 1)] and list(eps[0][2]["step"]) == [4, 0]
    assert [len(b.parts) for b in buffers] == [1, 1]  # world 0: 3 steps running; world 1: 2 steps running


def test_positive_samples_counts_the_second_before_a_failure():
    assert collect_mod.positive_samples(300, []) == 0
    assert collect_mod.positive_samples(300, [2.5]) == 101  # t = 1.50 .. 2.50 s
    assert collect_mod.positive_samples(300, [0.5]) == 50  # clipped at the episode start
    assert collect_mod.positive_samples(300, [2.5, 2.6]) == 111
