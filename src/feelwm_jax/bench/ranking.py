"""Goal-similarity ranking: does an encoder's patch-token similarity say "near the goal"?

The planner scores candidates by goal similarity, the mean over patches of the cosine between a
predicted frame's tokens and the goal frame's tokens. A frozen encoder is fit for planning only if
that similarity ranks a frame taken near the goal pose above frames taken far from it. On frames along
a route (rendered by the simulator, or ``synthetic_frames``), for each goal frame g:

- near frames: other frames within ``near_m`` metres of g's position and ``near_yaw`` rad of its heading;
- far frames: frames more than ``far_m`` metres from it (frames in between are left out);
- with ``groups`` (which drive each frame is from, for routes driven several times), near frames
  must come from another drive than the goal: the goal image was recorded on an earlier drive;
- pair accuracy: the fraction of (near, far) pairs whose near frame scores higher (ties count half),
  averaged over all pairs of all goals (an AUC);
- retrieval accuracy: the fraction of goals whose best-scoring near-or-far frame is a near one.

Shapes: T frames, N patch tokens, E token dim.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from feelwm_jax.geometry import wrap_angle


def goal_similarity(tokens: jax.Array, goal: jax.Array, eps: float = 1e-8) -> jax.Array:
    """tokens [..., N, E], goal [N, E] -> mean per-patch cosine [...]."""
    num = jnp.sum(tokens * goal, axis=-1)
    den = jnp.linalg.norm(tokens, axis=-1) * jnp.linalg.norm(goal, axis=-1)
    return jnp.mean(num / jnp.maximum(den, eps), axis=-1)


def ranking_counts(tokens: np.ndarray, poses: np.ndarray, goal_indices, near_m: float = 1.0,
                   far_m: float = 4.0, near_yaw: float = 0.35, groups: np.ndarray | None = None) -> dict:
    """Pair wins / pairs and retrievals / goals for one route. tokens [T, N, E], poses [T, 3] (x, y, yaw),
    groups [T] (optional: near frames must be from another group than the goal)."""
    tokens, poses = np.asarray(tokens, np.float32), np.asarray(poses, np.float64)
    if tokens.ndim != 3 or poses.shape != (tokens.shape[0], 3):
        raise ValueError(f"need tokens [T, N, E] and poses [T, 3], got {tokens.shape} and {poses.shape}")
    if groups is not None and np.shape(groups) != (tokens.shape[0],):
        raise ValueError(f"groups must be [T] = [{tokens.shape[0]}], got {np.shape(groups)}")
    sims = np.asarray(jax.vmap(lambda g: goal_similarity(tokens, g))(tokens[np.asarray(goal_indices)]))
    wins = pairs = hits = goals = 0.0
    for row, g in zip(sims, goal_indices, strict=True):
        dist = np.linalg.norm(poses[:, :2] - poses[g, :2], axis=1)
        near = (dist < near_m) & (np.abs(wrap_angle(poses[:, 2] - poses[g, 2])) < near_yaw)
        near[g] = False
        if groups is not None:
            near &= groups != groups[g]
        far = dist > far_m
        if not near.any() or not far.any():
            continue
        sn, sf = row[near][:, None], row[far][None, :]
        wins += float(np.sum(sn > sf) + 0.5 * np.sum(sn == sf))
        pairs += sn.size * sf.size
        hits += float(row[near].max() > row[far].max())
        goals += 1
    return {"wins": wins, "pairs": pairs, "hits": hits, "goals": goals}


def ranking_accuracy(tokens: np.ndarray, poses: np.ndarray, goal_indices, **kwargs) -> dict:
    """{pair_accuracy, retrieval_accuracy, goals, pairs} for one route (see the module docstring)."""
    return summarize([ranking_counts(tokens, poses, goal_indices, **kwargs)])


def summarize(counts: list[dict]) -> dict:
    """Pool the counts of several routes."""
    total = {k: sum(c[k] for c in counts) for k in ("wins", "pairs", "hits", "goals")}
    if total["pairs"] == 0:
        raise ValueError("no goal had both near and far frames: check the poses and near_m / far_m")
    return {
        "pair_accuracy": total["wins"] / total["pairs"],
        "retrieval_accuracy": total["hits"] / total["goals"],
        "goals": int(total["goals"]),
        "pairs": int(total["pairs"]),
    }


def goal_indices(num_frames: int, every: int = 8, skip: int = 4) -> list[int]:
    """Goals spread along a route, keeping ``skip`` frames clear of each end."""
    return list(range(skip, num_frames - skip, every))


def route_counts(encode, params, routes, every: int = 8, batch: int = 256, **kwargs) -> list[dict]:
    """``ranking_counts`` of one encoder per route [(images [T, H, W, C] as ``encode`` takes them,
    poses [T, 3]) or (images, poses, groups [T])]; goals every ``every``-th frame."""
    fn = jax.jit(encode)
    counts = []
    for images, poses, *groups in routes:
        tokens = np.concatenate([np.asarray(fn(params, images[i:i + batch])) for i in range(0, len(images), batch)])
        counts.append(ranking_counts(tokens, poses, goal_indices(len(poses), every), groups=(groups or [None])[0],
                                     **kwargs))
    return counts


def evaluate(encode, params, routes, every: int = 8, batch: int = 256, **kwargs) -> dict:
    """Ranking of one encoder over routes (as ``route_counts`` takes them): the pooled accuracies
    (``summarize``) and ``per_route`` pair accuracies. Feed it simulator renders
    (``rendered_routes.ranking_inputs``) as well as synthetic frames."""
    counts = route_counts(encode, params, routes, every, batch, **kwargs)
    out = summarize(counts)
    out["per_route"] = [c["wins"] / c["pairs"] if c["pairs"] else None for c in counts]
    return out
