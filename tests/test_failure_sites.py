"""experiments/failure_sites.py: failures inside a site box, their time, speed, reach and plan risk per method."""

import json
import sys
from pathlib import Path

import numpy as np
import pytest

from feelwm_jax.eval.episodes import EpisodeTrace, RouteResult
from feelwm_jax.eval.report import write_traces

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "experiments"))
import failure_sites as fs

DT = 0.1


def _trace(method, episode, xs, ys, risk, end="timeout", failure=None):
    """An episode with the metrics' boolean "failure" that to_json writes beside first_failure."""
    n = len(xs)
    poses = np.zeros((n, 6), np.float32)
    poses[:, 0], poses[:, 1] = xs, ys
    info = np.zeros((n, 3), np.float32)
    info[:, 1] = risk
    return EpisodeTrace(method=method, episode=episode, world=0, start_pose=np.array([0.0, 0.0, 0.0]),
                        poses=poses, acc_z=np.zeros(n * 10), goal_index=np.zeros(n, np.int32),
                        actions=np.zeros((n, 4), np.float32), end=end, failure=failure,
                        metrics={"failure": end == "failure"},
                        plan_info=info)


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """Two methods, two episodes each, driving east along y = 0 at 1 m/s (0.1 m per step from x = 0)."""
    out = tmp_path_factory.mktemp("cl")
    xs = 0.1 * np.arange(1, 61)  # 6 m in 6 s
    ramp = np.where(xs >= 4.0, 0.5, 0.1)  # the plans predict more risk from x = 4 m on
    traces = [
        _trace("A", 0, xs[:50], 0 * xs[:50], ramp[:50], "failure",
               {"kind": "collision", "time": 5.0, "x": 5.0, "y": 0.0}),  # in the box
        _trace("A", 1, xs[:30] / 2, 0 * xs[:30], ramp[:30], "failure",
               {"kind": "collision", "time": 3.0, "x": 1.5, "y": 0.0}),  # at half speed, outside the box
        _trace("B", 0, xs, 0 * xs, ramp),
        _trace("B", 1, xs[:20], 0 * xs[:20] + 2.0, ramp[:20], "failure",
               {"kind": "rollover", "time": 2.0, "x": 2.0, "y": 2.0}),
    ]
    result = RouteResult("forest", [], 2, traces, {}, goals=None)  # to_json reads neither goals nor aggregate
    write_traces(result, out / "traces_forest.npz")
    (out / "metrics.json").write_text(json.dumps({"routes": [result.to_json()]}))
    return out


def test_summary_counts_the_failures_in_the_box_and_the_figures_after_the_reach(run):
    with np.load(run / "traces_forest.npz") as z:
        traces = {k: z[k] for k in z.files}
    rows = json.loads((run / "metrics.json").read_text())["routes"][0]["per_episode"]
    s = fs.site_summary(rows, traces, site=(4.5, 5.5, -0.5, 0.5), reach_x=4.0, kind="collision")
    a, b = s["A"], s["B"]
    assert a["failures_by_kind"] == {"collision": 2} and b["failures_by_kind"] == {"rollover": 1}
    assert (a["counted"], a["counted_at_site"], a["counted_time_mean_s"]) == (2, 1, 4.0)
    assert (b["counted"], b["counted_at_site"], b["counted_time_mean_s"]) == (0, 0, None)  # a rollover
    assert a["reached"] == 1 and a["reach_time_mean_s"] == pytest.approx(4.0)  # the half-speed one never does
    assert b["reached"] == 1 and b["reach_time_mean_s"] == pytest.approx(4.0)
    assert a["speed_mean_m_s"] == pytest.approx(0.75, abs=1e-5)  # 1 and 0.5 m/s
    north = (np.hypot(0.1, 2.0) + 1.9) / 2.0  # episode 1 is traced 2 m north of its start: one 2 m first step
    assert b["speed_mean_m_s"] == pytest.approx((1.0 + north) / 2, abs=1e-5)
    assert a["plan_risk_after_reach"] == pytest.approx(0.5, abs=1e-6)
    every = fs.site_summary(rows, traces, site=(0.0, 10.0, 1.0, 3.0))
    assert every["B"]["counted"] == 1 and every["B"]["counted_at_site"] == 1  # any kind: the rollover counts
    assert every["A"]["counted_at_site"] == 0 and every["A"]["reached"] is None
    # a metrics.json written before 2026-12-23 (its boolean "failure" overwrote the kinds): the kind from the
    # booleans, the time from the duration (here 0.1 s past the failure, as a trace's last step can be)
    old = [{**{k: v for k, v in r.items() if k != "first_failure"}, **({r["first_failure"]["kind"]: True,
            "duration": r["first_failure"]["time"] + 0.1} if r["first_failure"] else {})} for r in rows]
    legacy = fs.site_summary(old, traces, site=(4.5, 5.5, -0.5, 0.5), kind="collision")
    assert legacy["A"]["counted_at_site"] == 1 and legacy["A"]["counted_time_mean_s"] == pytest.approx(4.1)
    assert legacy["B"]["failures_by_kind"] == {"rollover": 1}
    old[3]["fall"] = True  # B's rollover also fell: it still counts as a rollover
    both = fs.site_summary(old, traces, kind="rollover")["B"]
    assert both["failures_by_kind"] == {"rollover+fall": 1} and both["counted"] == 1
    with pytest.raises(ValueError, match="neither first_failure"):
        fs.site_summary([{"method": "A", "episode": 0, "end": "failure", "failure": True}], traces)


def test_cli_writes_the_table_and_json_and_refuses_bad_input(run, tmp_path, capsys):
    out = tmp_path / "sites.json"
    assert fs.main(["--run", str(run), "--route", "forest", "--site", "4.5", "5.5", "-0.5", "0.5",
                    "--reach-x", "4", "--kind", "collision", "--out", str(out)]) == 0
    assert "| A | 2 | collision: 2 | 2 | 1 | 4.0 | 1 | 4.0 | 0.75 | 0.500 |" in capsys.readouterr().out
    assert json.loads(out.read_text())["methods"]["A"]["counted_at_site"] == 1
    assert fs.main(["--run", str(run), "--route", "hill"]) == 2
    assert fs.main(["--run", str(tmp_path), "--route", "forest"]) == 2
    assert fs.main(["--run", str(run), "--route", "forest", "--site", "5", "4", "0", "1"]) == 2
    with pytest.raises(ValueError, match="no traced steps"):
        fs.episode_figures(np.zeros((0, 2)), np.zeros(2), DT, None, 1.0)
