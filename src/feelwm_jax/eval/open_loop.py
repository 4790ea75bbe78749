"""Open-loop planning against recorded trajectories (the paper's Table 1, NWM's protocol).

A query is a moment of a held-out episode: T context frames ending at the present frame (one camera period
apart, as in the closed loop), and the goal image, the frame recorded ``horizon_s`` later. Each method plans
H steps (``step_durations_s``, summing to ``horizon_s``) from the context toward the goal; its waypoints (the
pose at the end of each step, in the present robot frame) are compared with the recorded poses at the same
times. Nothing is executed, so only goal-image following is measured.

Methods: every checkpoint through the planner's CEM (the same prior, candidates, noise and keys for every model;
``lambda_fail`` = 0 by default, as the paper's open-loop table plans on goal similarity alone), and two
model-free rows: the planner's straight-line prior (its mean rates, unplanned) and constant velocity (the
recorded motion of the last context step, held).

Metrics per query (positions in metres, no alignment, as NWM computes them with ``evo``), for waypoints
p_1..p_H against the recorded q_1..q_H, with p_0 = q_0 the present pose:

* ADE = mean_k |p_k - q_k|; FDE = |p_H - q_H|;
* ATE = sqrt(mean_k |p_k - q_k|^2) (evo's APE, translation part, RMSE);
* RTE = sqrt(mean_k |trans((Q_{k-1}^-1 Q_k)^-1 (P_{k-1}^-1 P_k))|^2), k = 1..H (evo's RPE, translation part,
  delta 1 waypoint, RMSE), with P_k, Q_k the SE(2) poses.

Queries are a JSON file (``make_queries`` / ``load_queries``), so models evaluated apart see identical queries.
"""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path

import jax
import numpy as np

from feelwm_jax import plan as plan_mod
from feelwm_jax import planner_model
from feelwm_jax.data.dataset import load_manifest, open_arrays
from feelwm_jax.geometry import integrate_pose_changes, pose_change

CAMERA_HZ = 10.0  # frames per second of the datasets (the control rate of the recorded driving)
QUERY_FORMAT = 1


# ----------------------------------------------------------------------------------------------
# Queries


def _frames(seconds: float, what: str) -> int:
    f = seconds * CAMERA_HZ
    if abs(f - round(f)) > 1e-6 or round(f) < 1:
        raise ValueError(f"{what} {seconds:g} s is not a whole number of {1 / CAMERA_HZ:g} s frames")
    return int(round(f))


def make_queries(dataset, count: int | None = None, horizon_s: float | None = None, steps: int = 8,
                 context_frames: int = 4, seed: int = 0, step_durations_s: tuple[float, ...] | None = None) -> dict:
    """``count`` (default 100, the paper's) seeded queries from ``dataset``'s validation split (distinct present
    frames, drawn uniformly over every frame that has a full context with complete proprio windows and its goal
    inside the episode). The horizon defaults to the step durations' sum, or the paper's 3.2 s."""

    count = 100 if count is None else count
    if horizon_s is None:
        horizon_s = sum(step_durations_s) if step_durations_s else 3.2
    durations = tuple(step_durations_s) if step_durations_s else (horizon_s / steps,) * steps
    if len(durations) != steps or abs(sum(durations) - horizon_s) > 1e-6:
        raise ValueError(f"the step durations {durations} must be {steps} steps summing to {horizon_s:g} s")
    for d in durations:
        _frames(d, "a step duration")
    goal_f = _frames(horizon_s, "the horizon")
    manifest = load_manifest(dataset)
    window_valid = np.asarray(open_arrays(dataset, manifest)["window_valid"])
    candidates = []
    for ep in manifest["episodes"]:
        if ep["split"] != "val":
            continue
        a, b = ep["start"], ep["start"] + ep["frames"]
        present = np.arange(a + context_frames - 1, b - goal_f)
        ok = np.all([window_valid[present - k] for k in range(context_frames)], axis=0) if present.size else []
        candidates.extend(int(p) for p in present[np.asarray(ok, bool)])
    if len(candidates) < count:
        raise ValueError(f"{dataset}: its validation split offers {len(candidates)} query frames (full context and "
                         f"a goal {horizon_s:g} s ahead inside the episode), {count} asked")
    rng = np.random.default_rng(seed)
    chosen = np.sort(rng.choice(np.asarray(candidates), size=count, replace=False))
    return {"format": QUERY_FORMAT, "dataset": str(dataset), "dataset_frames": int(manifest["frames"]),
            "dataset_created": manifest.get("created"), "horizon_s": horizon_s,
            "step_durations_s": list(durations), "context_frames": context_frames,
            "context_dt_s": 1.0 / CAMERA_HZ, "seed": seed, "present_frames": [int(p) for p in chosen]}


def load_queries(path, dataset) -> dict:
    """A query file, checked against ``dataset`` (the frames it indexes must be that dataset's)."""

    q = json.loads(Path(path).read_text())
    if q.get("format") != QUERY_FORMAT:
        raise ValueError(f"{path}: query format {q.get('format')}, this code reads {QUERY_FORMAT}")
    manifest = load_manifest(dataset)
    if q["dataset_frames"] != manifest["frames"] or q.get("dataset_created") != manifest.get("created"):
        raise ValueError(f"{path} indexes a dataset of {q['dataset_frames']} frames built {q.get('dataset_created')}; "
                         f"{dataset} has {manifest['frames']} built {manifest.get('created')}: make new queries")
    return q


def check_query_request(q: dict, path, count: int | None = None, horizon_s: float | None = None,
                        step_durations_s=None) -> None:
    """Refuse a reused query file whose count, horizon or step durations disagree with the ones asked for
    (None: not asked): the file fixes all three, and silently planning its protocol instead of the asked one
    reports a table under the wrong horizon."""

    asked = {"count": count, "horizon_s": horizon_s,
             "step_durations_s": None if step_durations_s is None else [float(d) for d in step_durations_s]}
    held = {"count": len(q["present_frames"]), "horizon_s": float(q["horizon_s"]),
            "step_durations_s": [float(d) for d in q["step_durations_s"]]}
    for key, want in asked.items():
        have = held[key]
        if want is not None and (np.shape(want) != np.shape(have) or not np.allclose(want, have, atol=1e-6)):
            raise ValueError(f"{path} holds queries with {key} {have}, {want} asked: give another --queries-file "
                             "(or --out) to draw new ones, or leave the option out to reuse these")


@dataclasses.dataclass
class QueryInputs:
    """Everything a method sees or is judged by, per query (host arrays, leading axis Q)."""

    tokens: np.ndarray  # [Q, T, N, E] context tokens
    proprio: np.ndarray  # [Q, T, W, C] standardized context proprio windows
    past_actions: np.ndarray  # [Q, T-1, 4] recorded pose changes between the context frames
    goal_tokens: np.ndarray  # [Q, N, E] the goal frame's tokens
    truth: np.ndarray  # [Q, H+1, 3] recorded poses at the waypoint times, in the present robot frame


def query_inputs(dataset, queries: dict) -> QueryInputs:
    manifest = load_manifest(dataset)
    a = open_arrays(dataset, manifest)
    t = queries["context_frames"]
    present = np.asarray(queries["present_frames"], np.int64)
    ctx = present[:, None] + np.arange(-(t - 1), 1)[None]  # [Q, T]
    offsets = np.concatenate([[0], np.cumsum([_frames(d, "a step") for d in queries["step_durations_s"]])])
    way = present[:, None] + offsets[None]  # [Q, H+1]
    goal = present + _frames(queries["horizon_s"], "the horizon")
    poses = np.asarray(a["poses"], np.float64)
    mean = np.asarray(manifest["proprio_stats"]["mean"], np.float32)
    std = np.asarray(manifest["proprio_stats"]["std"], np.float32)
    ctx_poses = poses[ctx]
    changes = pose_change(ctx_poses[:, :-1], ctx_poses[:, 1:])
    past = np.concatenate([changes, np.full(changes.shape[:-1] + (1,), queries["context_dt_s"])], -1)
    truth = pose_change(poses[present][:, None], poses[way])  # relative poses: the present frame at the origin
    return QueryInputs(np.asarray(a["tokens"][ctx.ravel()]).reshape(*ctx.shape, *a["tokens"].shape[1:]),
                       ((np.asarray(a["proprio"][ctx.ravel()]) - mean) / std).reshape(*ctx.shape,
                                                                                      *a["proprio"].shape[1:]),
                       past.astype(np.float32), np.asarray(a["tokens"][goal]), truth)


# ----------------------------------------------------------------------------------------------
# Metrics


def _se2(poses: np.ndarray) -> np.ndarray:
    """[..., 3] (x, y, yaw) -> [..., 3, 3] homogeneous matrices."""
    c, s = np.cos(poses[..., 2]), np.sin(poses[..., 2])
    m = np.zeros(poses.shape[:-1] + (3, 3))
    m[..., 0, 0], m[..., 0, 1], m[..., 1, 0], m[..., 1, 1] = c, -s, s, c
    m[..., :2, 2] = poses[..., :2]
    m[..., 2, 2] = 1.0
    return m


def trajectory_errors(plan: np.ndarray, truth: np.ndarray) -> dict[str, np.ndarray]:
    """ADE, FDE, ATE and RTE (see the module doc) per query, for waypoint poses plan, truth [Q, H+1, 3]
    (index 0: the present pose, the same for both)."""
    d = np.linalg.norm(plan[:, 1:, :2] - truth[:, 1:, :2], axis=-1)  # [Q, H]
    P, Q = _se2(plan), _se2(truth)
    rel_p = np.linalg.inv(P[:, :-1]) @ P[:, 1:]
    rel_q = np.linalg.inv(Q[:, :-1]) @ Q[:, 1:]
    e = np.linalg.inv(rel_q) @ rel_p
    rte = np.sqrt(np.mean(np.sum(e[..., :2, 2] ** 2, -1), -1))
    return {"ade": d.mean(-1), "fde": d[:, -1], "ate": np.sqrt(np.mean(d ** 2, -1)), "rte": rte}


def summarize(errors: dict[str, np.ndarray]) -> dict:
    return {k: {"mean": float(v.mean()), "sem": float(v.std(ddof=1) / np.sqrt(len(v))) if len(v) > 1 else None,
                "median": float(np.median(v))} for k, v in errors.items()}


# ----------------------------------------------------------------------------------------------
# Methods


def waypoints(actions: np.ndarray) -> np.ndarray:
    """Pose-change actions [Q, H, 4] -> waypoint poses [Q, H+1, 3] from the origin."""
    return np.stack([integrate_pose_changes(np.zeros(3), a) for a in np.asarray(actions, np.float64)])


def baseline_actions(kind: str, inputs: QueryInputs, pcfg: plan_mod.PlannerConfig) -> np.ndarray:
    """[Q, H, 4] actions of a model-free row: "prior" (the planner's prior mean rates) or "constant_velocity"
    (the rates of the last recorded context step, held)."""
    q, dts = len(inputs.truth), np.asarray(pcfg.step_durations_s)
    if kind == "prior":
        rates = np.broadcast_to(np.asarray(pcfg.prior_mean, np.float64), (q, len(dts), 3))
    elif kind == "constant_velocity":
        last = inputs.past_actions[:, -1].astype(np.float64)
        rates = np.broadcast_to((last[:, :3] / last[:, 3:4])[:, None], (q, len(dts), 3))
    else:
        raise ValueError(f"unknown baseline {kind!r}")
    return np.concatenate([rates * dts[None, :, None], np.broadcast_to(dts[None, :, None], (q, len(dts), 1))], -1)


def model_actions(params, model_cfg, inputs: QueryInputs, pcfg: plan_mod.PlannerConfig, lambda_fail: float,
                  seed: int = 0, chunk: int = 25) -> np.ndarray:
    """[Q, H, 4]: the CEM plan of each query (key ``seed`` + query index, the same for every model)."""
    planner = planner_model.make_batched_planner(model_cfg, pcfg)
    use_proprio = model_cfg.proprio_input
    encode = jax.jit(jax.vmap(
        lambda t, p, a: planner_model.model_context(params, model_cfg, t, p if use_proprio else None, a)))
    n = len(inputs.truth)
    out = []
    for s in range(0, n, chunk):
        idx = np.minimum(np.arange(s, s + chunk), n - 1)  # the last chunk padded: one compiled shape
        ctx = encode(inputs.tokens[idx], inputs.proprio[idx], inputs.past_actions[idx])
        keys = jax.vmap(jax.random.key)(np.arange(s, s + chunk) + seed)
        acts = np.asarray(planner(params, ctx, inputs.goal_tokens[idx], keys, lambda_fail).actions)
        out.append(acts[: min(chunk, n - s)])
    return np.concatenate(out)


def evaluate_open_loop(models: dict, dataset, queries: dict, out, pcfg: plan_mod.PlannerConfig,
                       lambda_fail: float = 0.0, seed: int = 0, log=print) -> dict:
    """Every model (name -> ``eval.models.LoadedModel``) and the two model-free rows on ``queries``. Writes
    ``out/open_loop.json`` (after each method), ``out/open_loop.md`` and ``out/open_loop_examples.png``."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    if tuple(queries["step_durations_s"]) != tuple(pcfg.step_durations_s):
        raise ValueError(f"the planner's steps {pcfg.step_durations_s} differ from the queries' "
                         f"{queries['step_durations_s']}")
    for name, m in models.items():
        if m.model_cfg.context_frames != queries["context_frames"]:
            raise ValueError(f"{name} takes {m.model_cfg.context_frames} context frames, the queries "
                             f"{queries['context_frames']}")
        planner_model.check_planner_matches_model(pcfg, m.model_cfg)
    inputs = query_inputs(dataset, queries)
    result = {"dataset": str(dataset), "queries": len(inputs.truth), "horizon_s": queries["horizon_s"],
              "step_durations_s": list(pcfg.step_durations_s), "lambda_fail": lambda_fail,
              "planner": {"candidates": pcfg.num_candidates, "iterations": pcfg.iterations,
                          "prior_mean": list(pcfg.prior_mean), "prior_std": list(pcfg.prior_std)},
              "methods": {}}
    paths = {"recorded": inputs.truth}

    def record(name, actions, wall):
        paths[name] = waypoints(actions)
        errs = trajectory_errors(paths[name], inputs.truth)
        result["methods"][name] = {**summarize(errs), "wall_s": round(wall, 2),
                                   "per_query": {k: [round(float(x), 4) for x in v] for k, v in errs.items()}}
        tmp = out / "open_loop.json.partial"
        tmp.write_text(json.dumps(result, indent=2))
        tmp.replace(out / "open_loop.json")
        s = result["methods"][name]
        log(f"[open-loop] {name}: ADE {s['ade']['mean']:.3f}  RTE {s['rte']['mean']:.3f}  "
            f"ATE {s['ate']['mean']:.3f} m  ({wall:.1f} s)")

    for kind, label in (("prior", "Straight-line prior"), ("constant_velocity", "Constant velocity")):
        record(label, baseline_actions(kind, inputs, pcfg), 0.0)
    for name, m in models.items():
        lam = lambda_fail if m.model_cfg.physical_heads else 0.0
        t0 = time.perf_counter()
        acts = model_actions(m.params, m.model_cfg, inputs, pcfg, lam, seed)
        record(name, acts, time.perf_counter() - t0)
    (out / "open_loop.md").write_text(table_markdown(result))
    plot_examples(paths, out / "open_loop_examples.png")
    return result


def table_markdown(result: dict) -> str:
    lines = [f"{result['queries']} queries, {result['horizon_s']:g} s horizon, metres (mean +- s.e.m.)", "",
             "| method | ADE | RTE | ATE | FDE |", "|---|---|---|---|---|"]

    def cell(stat: dict) -> str:
        return f"{stat['mean']:.3f}" + (f" +- {stat['sem']:.3f}" if stat["sem"] is not None else "")

    for name, s in result["methods"].items():
        lines.append(f"| {name} | " + " | ".join(cell(s[k]) for k in ("ade", "rte", "ate", "fde")) + " |")
    return "\n".join(lines) + "\n"


def plot_examples(paths: dict, path, count: int = 6):
    """The recorded path and every method's plan for the first ``count`` queries, in the present robot frame."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = min(count, len(paths["recorded"]))
    fig, axes = plt.subplots(1, n, figsize=(2.8 * n, 3.0), dpi=110, squeeze=False)
    for i, ax in enumerate(axes[0]):
        for j, (name, p) in enumerate(paths.items()):
            style = dict(color="k", lw=2) if name == "recorded" else dict(color=f"C{j}", lw=1)
            ax.plot(-p[i, :, 1], p[i, :, 0], "o-", ms=2, label=name, **style)  # forward up, left to the left
        ax.set(aspect="equal", title=f"query {i}", xlabel="right (m)")
        ax.grid(alpha=0.3)
    axes[0][0].set_ylabel("forward (m)")
    axes[0][0].legend(fontsize=6)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path
