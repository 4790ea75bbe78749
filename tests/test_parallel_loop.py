"""The compiled closed loop with its worlds split over 4 host devices (forced in a subprocess, see
tests/sharded_checks.py) drives the same trajectories as on one device, in one program; the closed-loop
benchmark reports the sharded loop; an indivisible world count is refused."""

import pytest

from sharded_checks import run_checks


@pytest.fixture(scope="module")
def loop_result():
    return run_checks("loop")


def test_sharded_closed_loop_gives_the_same_trajectories(loop_result):
    r = loop_result
    assert r["devices"] == 4 and r["state_split"]
    assert r["moved_m"] > 0.05  # the worlds drove: the comparison is not of standing robots
    assert r["pose_max_diff"] < 1e-4 and r["action_max_diff"] < 1e-4
    assert r["goal_index_equal"]
    assert r["compiles"] == 1  # two chunks, one program


def test_closed_loop_benchmark_reports_the_sharded_loop(loop_result):
    row = loop_result["bench_row"]
    assert loop_result["bench_devices"]["devices"] == 4
    assert row["env_steps_per_s"] > 0 and set(row["shares"]) == {"physics", "rendering", "encoding", "planning",
                                                                  "other"}
    sharded = row["sharded"]
    assert sharded["devices"] == 4 and sharded["env_steps_per_s"] > 0
    assert sharded["scaling_efficiency"] == pytest.approx(sharded["speedup_vs_one_device"] / 4, abs=2e-3)
    assert sharded["pose_max_abs_diff_vs_one_device"] < 1e-4


def test_indivisible_world_count_is_refused(loop_result):
    msg = loop_result["indivisible_error"]
    assert msg is not None and "worlds 6 cannot be split evenly over 4 devices" in msg
