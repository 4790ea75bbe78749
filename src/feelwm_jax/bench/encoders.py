"""Encoder throughput (images/s, compile apart) and the goal-ranking comparison of the cheap encoders.

``bench_encoders`` prints as one JSON object through ``feelwm bench encoders``: DINOv2 at random init
per architecture and input size (and its achieved GFLOP/s against a matmul timed in the same process),
the patch encoders at 64 x 64 RGB-D per batch size, the host-side preprocessing, and
``compare_patch_encoders``: the ranking accuracy of every cheap candidate on synthetic routes and (with
``rendered``) on simulator frames along the routes (``rendered_ranking``), with each candidate's paired
difference to the best one (the rendered one is what chose ``encoders.DEFAULT_CPU``).
"""

from __future__ import annotations

import dataclasses
import time

import jax
import jax.numpy as jnp
import numpy as np

from feelwm_jax import encoders
from feelwm_jax.bench import ranking, rendered_routes, synthetic_frames
from feelwm_jax.bench.timing import machine, matmul_peak_gflops, progress, time_compiled
from feelwm_jax.encoders import dinov2, patch, preprocess

# Token grid x width of the world-model presets the cheap encoders feed (config.cpu / config.tiny).
PRESET_SIZES = {"cpu": (4, 64), "tiny": (2, 16)}
FIT_SEEDS = (100, 101, 102)  # routes the fitted candidates are fitted on; evaluation uses seeds 0 .. n-1


def _rate(batch: int, timing: dict) -> dict:
    return {"compile_s": round(timing["compile_s"], 3), "step_ms_median": round(1e3 * timing["step_s_median"], 3),
            "images_per_s": round(batch / timing["step_s_median"], 2)}


def bench_dinov2(archs, sizes, batch: int, iters: int, peak: float) -> list[dict]:
    rows = []
    for arch in archs:
        cfg = dinov2.config(arch)
        params = jax.jit(dinov2.init_params, static_argnums=1)(jax.random.key(0), cfg)
        fn = jax.jit(lambda p, x, cfg=cfg: dinov2.encode(p, x, cfg))
        for size in sizes:
            progress(f"dinov2 {arch} at {size} px, batch {batch}")
            x = jax.random.normal(jax.random.key(1), (batch, size, size, 3))
            timing = time_compiled(fn, (params, x), iters)
            gflop = dinov2.flops_per_image(cfg, size, size) / 1e9
            achieved = gflop * batch / timing["step_s_median"]
            gh, gw = cfg.grid(size, size)
            rows.append({"encoder": f"dinov2_{arch}", "image_size": size, "batch": batch, "tokens": gh * gw,
                         "dim": cfg.dim, **_rate(batch, timing), "gflop_per_image": round(gflop, 3),
                         "achieved_gflops": round(achieved, 2), "mfu": round(achieved / peak, 3)})
            progress(f"  {rows[-1]['images_per_s']} images/s (compile {rows[-1]['compile_s']} s)")
        del params
    return rows


def bench_patch(batches, iters: int) -> list[dict]:
    rows = []
    grid, dim = PRESET_SIZES["cpu"]
    for kind in patch.KINDS:
        cfg = patch.PatchConfig(kind=kind, grid=grid, dim=dim)
        # Fitted kinds: timing needs only the shapes; a PCA of random frames stands in for a real fit.
        params = (patch.fit_pca(np.random.default_rng(0).random((32, 64, 64, 4), np.float32), cfg)
                  if kind in patch.FITTED else patch.init_params(cfg))
        fn = jax.jit(lambda p, x, cfg=cfg: patch.encode(p, x, cfg))
        for b in batches:
            x = jax.random.uniform(jax.random.key(2), (b, 64, 64, 4))
            rows.append({"encoder": f"patch_{kind}", "image_size": 64, "batch": b, "tokens": cfg.num_tokens,
                         "dim": cfg.dim, **_rate(b, time_compiled(fn, (params, x), iters))})
        rates = ", ".join(f"batch {r['batch']} {r['images_per_s']:.0f}/s" for r in rows[-len(batches):])
        progress(f"patch_{kind}: {rates}")
    return rows


def bench_preprocess(batch: int = 64, reps: int = 3) -> list[dict]:
    """Host-side preparation of 64 x 64 sim frames: to DINOv2's 224 px, and to the patch encoders' RGB-D."""
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 256, (batch, 64, 64, 3), dtype=np.uint8)
    depth = rng.uniform(0.5, 20.0, (batch, 64, 64)).astype(np.float32)
    rows = []
    for name, fn in (("imagenet_224_from_64", lambda: preprocess.imagenet(rgb, 224)),
                     ("rgbd_64", lambda: preprocess.rgbd_frames(rgb, depth, 64))):
        fn()
        t0 = time.perf_counter()
        for _ in range(reps):
            fn()
        rows.append({"step": name, "batch": batch, "images_per_s": round(batch * reps / (time.perf_counter() - t0), 1)})
    return rows


def synthetic_routes(seeds, cfg: synthetic_frames.SceneConfig | None = None):
    """[(rgbd inputs [T, S, S, 4], poses [T, 3])] for the given route seeds."""
    cfg = cfg or synthetic_frames.SceneConfig()
    out = []
    for seed in seeds:
        rgb, depth, poses = synthetic_frames.synthetic_route(seed, cfg)
        out.append((np.asarray(preprocess.rgbd(rgb, depth)), poses))
    return out


def _choice(table: list[dict], best: str) -> str:
    """The rule that picks the CPU default: the highest pair accuracy, unless the best training-free
    candidate is within one paired standard error of it."""
    if next(r for r in table if r["encoder"] == best)["training_free"]:
        return best
    free = max((r for r in table if r["training_free"]), key=lambda r: r["pair_accuracy"])
    return free["encoder"] if -free["diff_vs_best"] <= (free["diff_se"] or 0.0) else best


def compare_patch_encoders(folds, sizes: dict = PRESET_SIZES, **ranking_kwargs) -> dict:
    """Ranking accuracy of every patch-encoder kind per preset size, and each one's paired difference
    (mean and standard error over routes) to the best kind at that size.

    ``folds``: [(eval routes, fit frames [T, S, S, 4])]: the fitted kinds are fitted once per fold on its
    fit frames and evaluated on its routes; the counts of all folds are pooled.
    """
    out = {}
    for preset, (grid, dim) in sizes.items():
        rows = {}
        for kind in patch.KINDS:
            cfg = patch.PatchConfig(kind=kind, grid=grid, dim=dim)
            counts = []
            for eval_routes, fit_frames in folds:
                params = patch.fit_pca(fit_frames, cfg) if kind in patch.FITTED else patch.init_params(cfg)
                counts += ranking.route_counts(lambda p, x, cfg=cfg: patch.encode(p, x, cfg), params, eval_routes,
                                               **ranking_kwargs)
            res = ranking.summarize(counts)
            res["per_route"] = [c["wins"] / c["pairs"] for c in counts if c["pairs"]]  # same routes for all kinds
            rows[f"patch_{kind}"] = res
            progress(f"ranking {preset} patch_{kind}: pair {res['pair_accuracy']:.3f} "
                     f"retrieval {res['retrieval_accuracy']:.3f}")
        best = max(rows, key=lambda k: rows[k]["pair_accuracy"])
        table = []
        for name, res in rows.items():
            diff = np.array(res["per_route"]) - np.array(rows[best]["per_route"])
            se = float(diff.std(ddof=1) / np.sqrt(len(diff))) if len(diff) > 1 else None
            table.append({"encoder": name, "training_free": name.removeprefix("patch_") not in patch.FITTED,
                          "pair_accuracy": round(res["pair_accuracy"], 4),
                          "retrieval_accuracy": round(res["retrieval_accuracy"], 4),
                          "route_std": round(float(np.std(res["per_route"])), 4),
                          "diff_vs_best": round(float(diff.mean()), 4), "diff_se": None if se is None else round(se, 4),
                          "routes_better_than_best": int(np.sum(diff > 0))})
        out[preset] = {"grid": grid, "dim": dim, "best": best, "choice": _choice(table, best),
                       "goals": rows[best]["goals"], "pairs": rows[best]["pairs"], "candidates": table}
    return out


def _baselines(eval_routes) -> dict:
    """Reference points: input-blind tokens (0.5 by construction), and one token of the frame's mean
    RGB-D (no spatial layout at all)."""
    grid, dim = PRESET_SIZES["cpu"]
    blind = ranking.evaluate(lambda p, x: jnp.ones((x.shape[0], grid * grid, dim)), {}, eval_routes)
    cfg = patch.PatchConfig(kind="pool", grid=1, dim=patch.CHANNELS)
    mean = ranking.evaluate(lambda p, x: patch.encode(p, x, cfg), patch.init_params(cfg), eval_routes)
    return {"constant_tokens": round(blind["pair_accuracy"], 4), "frame_mean_rgbd": round(mean["pair_accuracy"], 4)}


def rendered_ranking(cfg=None) -> dict:
    """The same comparison on simulator frames (``rendered_routes``), leave-one-route-out: the fitted
    kinds are fitted on the other routes' frames (every 2nd frame) and evaluated on this route's
    segments. Near frames must come from another drive than the goal (``ranking`` groups)."""

    cfg = cfg or rendered_routes.DriveConfig(routes=("forest", "hill", "park"), seconds=22.0)
    t0 = time.perf_counter()
    segments = rendered_routes.drive_reference(cfg, log=progress)
    drive_s = time.perf_counter() - t0
    names = list(dict.fromkeys(s.route for s in segments))
    if len(names) < 2:
        raise ValueError("the leave-one-route-out fit needs segments on at least two routes")
    folds = []
    for name in names:
        evals = rendered_routes.ranking_inputs([s for s in segments if s.route == name], cross_drive=True)
        fit = rendered_routes.ranking_inputs([s for s in segments if s.route != name], every=2)
        folds.append((evals, np.concatenate([x for x, _ in fit])))
    all_eval = [r for evals, _ in folds for r in evals]
    return {
        "frames": "sim RoughTerrainEnv camera, 64x64 RGB-D, reference-line follower (rendered_routes.drive_reference)",
        "drive": {**dataclasses.asdict(cfg), "wall_s": round(drive_s, 1)},
        "fit": "leave-one-route-out: fitted kinds fitted on every 2nd frame of the other routes",
        "near": "other drives only (cross_drive)",
        "segments": [{"route": s.route, "start_s": s.start_s, "frames": len(s.poses), "ended": list(s.ended)}
                     for s in segments],
        "frames_total": int(sum(len(s.poses) for s in segments)),
        "near_m": 1.0, "far_m": 4.0, **compare_patch_encoders(folds),
        "baselines": _baselines(all_eval),
    }


def bench_encoders(dino_archs=("vits14", "vitb14"), dino_sizes=(224, 112), dino_batch: int = 8,
                   patch_batches=(1, 64, 256), iters: int = 5, ranking_routes: int = 12, throughput: bool = True,
                   rendered: bool = False) -> dict:
    result = {"benchmark": "encoders", "machine": machine(), "default_cpu_encoder": encoders.DEFAULT_CPU}
    if throughput:
        peak = matmul_peak_gflops()
        result["peak_gflops"] = round(peak, 2)
        result["patch"] = bench_patch(list(patch_batches), iters)
        result["preprocess"] = bench_preprocess()
        result["dinov2"] = bench_dinov2(list(dino_archs), list(dino_sizes), dino_batch, iters, peak)
    if ranking_routes:
        progress(f"rendering {ranking_routes} + {len(FIT_SEEDS)} synthetic routes")
        t0 = time.perf_counter()
        eval_routes = synthetic_routes(range(ranking_routes))
        fit_frames = np.concatenate([x for x, _ in synthetic_routes(FIT_SEEDS)])
        progress(f"rendered in {time.perf_counter() - t0:.1f} s")
        result["ranking"] = {
            "frames": "synthetic_frames.synthetic_route, 64x64 RGB-D, seeds 0..n-1 (fitted kinds: seeds 100-102)",
            "routes": ranking_routes, "frames_per_route": len(eval_routes[0][1]),
            "near_m": 1.0, "far_m": 4.0, **compare_patch_encoders([(eval_routes, fit_frames)]),
            "baselines": _baselines(eval_routes),
        }
    if rendered:
        result["ranking_rendered"] = rendered_ranking()
    return result
