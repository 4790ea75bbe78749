"""The non-learned trot (``sim.locomotion``) on flat ground in C MuJoCo, printed as JSON: velocity tracking per
command range and falls under random commands.

    python benchmarks/locomotion.py --json
    python benchmarks/locomotion.py --random-minutes 10 --json

Tracking: 12 s per command (ramped in over 1 s, scored after 2 s), forward speed and yaw rate averaged over one
gait period, mean and RMS error against the command (``locomotion.tracking_error``). Random commands: vx in
[0, 0.8] m/s and yaw rate in [-0.8, 0.8] rad/s, a new one every 2-4 s; a fall is the trunk's up-vector below
0.5 (60 deg), after which the robot restarts from the keyframe. Targets (issue 16): RMS <= 0.1 m/s for vx in
[0, 0.8], <= 0.15 rad/s for yaw rates in [-0.8, 0.8], no falls in 10 minutes.

Standing: 5 s from the standing keyframe, (a) under the trot at a zero command (how the robot stands in every
env: the trot steps on the spot) and (b) passive, the position servos holding the keyframe's joint angles with
no controller; trunk height change against the keyframe and horizontal drift after 5 s. Targets (issue 16):
within 2 cm, drift <= 5 cm.
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np


def standing(model, control, seconds: float = 5.0) -> dict:
    """Trunk height change (m) against the keyframe and horizontal drift (m) after ``seconds``: under the trot at a
    zero command, and passive (the servos holding the keyframe's angles, no controller)."""
    import mujoco

    from feelwm_jax.sim import locomotion as lo

    d = mujoco.MjData(model)
    mujoco.mj_resetDataKeyframe(model, d, 0)
    z0, xy0 = float(d.qpos[2]), d.qpos[:2].copy()
    for _ in range(int(round(seconds / model.opt.timestep))):
        mujoco.mj_step(model, d)
    passive = {"dz_m": float(d.qpos[2]) - z0, "drift_m": float(np.linalg.norm(d.qpos[:2] - xy0))}
    run = lo.track_in_mujoco(model, lambda t: (0.0, 0.0, 0.0), seconds, control=control)
    trot = {"dz_m": float(run["pos"][-1, 2]) - z0, "drift_m": float(np.linalg.norm(run["pos"][-1, :2] - xy0)),
            "max_drift_m": float(np.max(np.linalg.norm(run["pos"][:, :2] - xy0, axis=1)))}
    r4 = lambda x: {k: round(v, 4) for k, v in x.items()}
    return {"seconds": seconds, "keyframe_z_m": z0, "trot_zero_command": r4(trot), "passive_keyframe": r4(passive),
            "trot_meets_targets": abs(trot["dz_m"]) <= 0.02 and trot["max_drift_m"] <= 0.05}


def main(argv=None) -> int:
    import jax

    from feelwm_jax.bench.timing import machine, progress
    from feelwm_jax.sim import locomotion as lo

    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--seconds", type=float, default=12.0, help="per tracked command")
    p.add_argument("--random-minutes", type=float, default=10.0)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", action="store_true")
    args = p.parse_args(argv)

    cfg = lo.TrotConfig()
    model = lo.flat_ground_model()
    control = jax.jit(lambda t, q, v, w, c: lo.trot_control(cfg, t, q, v, w, c))
    result = {"benchmark": "locomotion", "machine": machine(), "config": cfg.__dict__, "ground": "flat",
              "targets": {"vx_rms": 0.1, "wz_rms": 0.15, "falls_per_10_min": 0, "stand_dz_m": 0.02,
                          "stand_drift_m": 0.05}, "forward": [], "turning": []}
    t0 = time.perf_counter()
    result["standing"] = standing(model, control)
    progress(f"[bench locomotion] standing 5 s: trot at zero command dz {result['standing']['trot_zero_command']}, "
             f"passive keyframe {result['standing']['passive_keyframe']}")
    for kind, cmds in (("forward", [(v, 0.0, 0.0) for v in (0.0, 0.2, 0.4, 0.6, 0.8)]),
                       ("turning", [(0.0, 0.0, w) for w in (-0.8, -0.4, 0.4, 0.8)] + [(0.4, 0.0, 0.5)])):
        for cmd in cmds:
            run = lo.track_in_mujoco(model, lambda t, c=cmd: np.asarray(c) * min(1.0, t), args.seconds, cfg,
                                     control=control)
            err = lo.tracking_error(run)
            result[kind].append({"cmd": list(cmd), **{k: round(v, 4) for k, v in err.items()}})
            progress(f"[bench locomotion] {cmd}: vx {err['vx_mean']:.3f} (rms {err['vx_rms']:.3f}), "
                     f"wz {err['wz_mean']:.3f} (rms {err['wz_rms']:.3f}), tilt {err['max_tilt_deg']:.0f} deg")
    rng = np.random.default_rng(args.seed)
    total, falls, segment = args.random_minutes * 60.0, 0, 60.0
    for start in np.arange(0.0, total, segment):  # one-minute runs: a fall ends the run, the next restarts
        switch = np.cumsum(rng.uniform(2.0, 4.0, 40))
        cmds = np.stack([rng.uniform(0, 0.8, 40), np.zeros(40), rng.uniform(-0.8, 0.8, 40)], -1)
        run = lo.track_in_mujoco(model, lambda t, s=switch, c=cmds: c[np.searchsorted(s, t)] * min(1.0, t),
                                 min(segment, total - start), cfg, control=control)
        falls += int((run["up"] < 0.5).any())
    result["random"] = {"minutes": args.random_minutes, "falls": falls, "runs": int(np.ceil(total / segment))}
    result["wall_s"] = round(time.perf_counter() - t0, 1)
    print(json.dumps(result) if args.json else json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
