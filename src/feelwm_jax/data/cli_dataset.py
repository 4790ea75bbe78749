"""``feelwm build-dataset``."""

from __future__ import annotations

import json
import sys


def cmd_build_dataset(args) -> int:
    from feelwm_jax import encoders
    from feelwm_jax.config import get_preset
    from feelwm_jax.data.dataset import DatasetError, build_dataset

    if (args.hazard_target is None) != (args.hazard_threshold is None):
        print("error: --hazard-target and --hazard-threshold go together", file=sys.stderr)
        return 2
    options = {}
    if args.encoder.startswith("patch_"):
        options = encoders.options_for(get_preset(args.preset).model)
    try:
        manifest = build_dataset(args.episodes, args.out, args.encoder, args.weights,
                                 label_interval=args.label_interval, val_fraction=args.val_fraction,
                                 split_seed=args.split_seed, encoder_options=options,
                                 hazard=(args.hazard_target, args.hazard_threshold) if args.hazard_target else None)
    except (DatasetError, FileNotFoundError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    summary = {"out": args.out, "frames": manifest["frames"], "episodes": len(manifest["episodes"]),
               "val_episodes": sum(e["split"] == "val" for e in manifest["episodes"]),
               "skipped": manifest["skipped"], "positive_fraction_train": manifest["positive_fraction_train"],
               "encoder": manifest["encoder"]["name"]}
    print(json.dumps(summary))
    return 0


def register(sub) -> None:
    from feelwm_jax.config import PRESETS

    b = sub.add_parser("build-dataset", help="encode recorded MCAP episodes into a training dataset")
    b.add_argument("episodes", help="folder of *.mcap episodes (feelwm collect)")
    b.add_argument("--encoder", required=True, help="frozen encoder (see feelwm encode --help)")
    b.add_argument("--weights", default=None, help="encoder weights file; a fitted patch encoder is fitted on the "
                   "dataset's training frames and stored with it when omitted")
    b.add_argument("--preset", choices=sorted(PRESETS), default="cpu",
                   help="model preset whose token grid and width a patch encoder produces")
    b.add_argument("--out", required=True, help="dataset folder to create")
    b.add_argument("--label-interval", type=float, default=1.0, help="s before a failure that count as unsafe")
    b.add_argument("--val-fraction", type=float, default=0.1)
    b.add_argument("--split-seed", type=int, default=0)
    b.add_argument("--hazard-target", default=None, help="real logs: label frames whose raw target channel "
                   "(roughness, angular_instability, slip, slope) exceeds --hazard-threshold as failures")
    b.add_argument("--hazard-threshold", type=float, default=None)
    b.set_defaults(func=cmd_build_dataset)
