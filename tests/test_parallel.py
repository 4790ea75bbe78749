"""Data-parallel training over devices (jax.sharding), on 4 host devices forced in a subprocess (the device
count is fixed when JAX starts): the sharded train step matches the one-device step on the same global batch,
compiles once, keeps the state replicated, refuses an indivisible batch, and its checkpoints load on one
device; ``feelwm train`` refuses bad device counts, and with ``--distributed`` trains in one process and in
two real processes alike. The sharded closed loop: tests/test_parallel_loop.py (its own file, so that the two
subprocess setups can run on different pytest workers)."""

import json
import os
import subprocess
import sys

import pytest

from sharded_checks import DISTRIBUTED_TRAIN, free_port, run_checks


@pytest.fixture(scope="module")
def train_result():
    """One process with the coordinator variables set (a 1-process distributed run) and 4 devices."""
    return run_checks("train", JAX_COORDINATOR_ADDRESS=f"127.0.0.1:{free_port()}", JAX_NUM_PROCESSES="1",
                      JAX_PROCESS_ID="0")


def test_sharded_train_step_matches_one_device(train_result):
    r = train_result
    assert r["devices"] == 4
    assert r["losses_one"] == pytest.approx(r["losses_four"], rel=1e-5)
    # Three AdamW steps from the same state: parameters agree to float tolerance (reduction order differs).
    assert r["param_max_diff"] < 1e-5 * max(1.0, r["param_max_abs"])
    assert r["opt_max_diff"] < 1e-5
    assert r["params_sharding_replicated"]
    assert r["compiles"] == 1  # three steps, one program


def test_sharded_eval_step_matches(train_result):
    a, b = train_result["eval_loss"]
    assert a == pytest.approx(b, rel=1e-5)
    assert train_result["eval_outputs_max_diff"] < 1e-4


def test_indivisible_batch_is_refused(train_result):
    msg = train_result["indivisible_error"]
    assert msg is not None and "6 cannot be split evenly over 4 devices" in msg and "8" in msg


def test_sharded_checkpoint_loads_on_one_device(train_result):
    assert train_result["checkpoint_max_diff"] == 0.0
    assert train_result["checkpoint_devices"] == [0]


def test_train_cli_refuses_bad_device_counts(train_result):
    assert train_result["cli_bad_rc"] == 2  # batch 6 over 4 devices
    assert train_result["cli_too_many_rc"] == 2  # 5 devices of 4


def test_distributed_flag_in_one_process(train_result):
    r = train_result["distributed"]
    assert r["rc"] == 0 and r["initialized"]
    assert r["summary_devices"]["processes"] == 1 and r["summary_devices"]["devices"] == 4  # all devices by default
    assert r["checkpoints"] == ["step_00000002"]
    assert r["again"] == {"process_index": 0, "process_count": 1, "local_devices": 4, "devices": 4}


def test_two_processes_train_like_one(train_result, tmp_path):
    """Two real processes on this host (2 devices each, JAX's CPU collectives) run the same training as one
    process over 4 devices: same held-out loss, one writer of checkpoints and summary."""
    port = free_port()
    procs = []
    for i in range(2):
        env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2",
                   JAX_COORDINATOR_ADDRESS=f"127.0.0.1:{port}", JAX_NUM_PROCESSES="2", JAX_PROCESS_ID=str(i))
        procs.append(subprocess.Popen([sys.executable, "-m", "feelwm_jax.cli", *DISTRIBUTED_TRAIN, "--out",
                                       str(tmp_path / "run")], env=env, stdout=subprocess.PIPE,
                                      stderr=subprocess.STDOUT, text=True))
    outs = [p.communicate(timeout=900)[0] for p in procs]
    for i, (p, out) in enumerate(zip(procs, outs, strict=True)):
        assert p.returncode == 0, f"process {i}:\n{out[-3000:]}"
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert summary["devices"]["processes"] == 2 and summary["devices"]["devices"] == 4
    assert summary["final_loss"] == pytest.approx(train_result["distributed"]["final_loss"], rel=1e-5)
    assert sorted(q.name for q in (tmp_path / "run" / "checkpoints").iterdir()) == ["step_00000002"]
