"""The ``feelwm`` command: one table of commands, each implemented by a module of this package.

A module registers its commands with ``register(add)``: ``add(path)`` returns the argparse parser of the
command at ``path`` (e.g. ``("bench", "sim")``), its help text taken from ``COMMANDS``, and the module sets
``func`` on it. Only the module of the command being run is imported, so ``feelwm --help`` and an
unrelated command never import MuJoCo or the model; the modules themselves import the library at their
top. Errors a user can fix raise ``UserError``: ``main`` prints ``error: ...`` on stderr and returns 2.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence


class UserError(Exception):
    """A mistake in the command line or its inputs: printed as ``error: <message>``, exit code 2."""


# Command groups and their help.
GROUPS = {
    ("bench",): "benchmarks that print JSON",
    ("eval",): "evaluations",
    ("import",): "driving logs recorded by others -> episode MCAPs for build-dataset",
}

# Every command: its path, the module of this package that implements it, and its help (shown in listings).
COMMANDS: dict[tuple[str, ...], tuple[str, str]] = {
    ("sim",): ("sim", "drive the exploratory policy in B MJX worlds; write a video and a map"),
    ("collect",): ("data", "record exploratory driving in B MJX worlds, one MCAP file per episode"),
    ("import", "ros"): ("data", "ROS 1 bags or ROS 2 bags (MCAP, SQLite) with standard message types"),
    ("import", "tartandrive"): ("data", "TartanDrive 2.0 run folders (per-modality timestamps.txt + .npy, "
                                        "image_left_color.tar)"),
    ("encode",): ("encoders", "encode images into frozen-encoder patch tokens (.npy)"),
    ("fit-encoder",): ("eval", "train the patch_conv encoder on rendered views of other terrain seeds"),
    ("build-dataset",): ("data", "encode recorded MCAP episodes into a training dataset"),
    ("build-views",): ("data", "render counterfactual endpoint views of a simulated dataset for training"),
    ("train",): ("train", "train a world model and write checkpoints"),
    ("config",): ("train", "print a preset's config and parameter count"),
    ("eval", "closed-loop"): ("eval", "closed-loop navigation on the sim routes with image goals"),
    ("eval", "fidelity"): ("eval", "does a world model predict what its actions do, and rank the planner's "
                                   "candidates as the world does? (held-out loss vs copy baseline, action-shuffle "
                                   "gap, candidate-ranking Spearman and risk AUC on simulator states)"),
    ("eval", "physical"): ("eval", "the physical future (paper Fig. 3): R^2 of the predicted proprio features and "
                                   "the failure-risk AUC per lead time, within the supervision horizon and beyond, "
                                   "mean +- std over the checkpoints of each variant"),
    ("eval", "open-loop"): ("eval", "open-loop planning against recorded trajectories (paper Table 1, NWM's "
                                    "protocol): ADE, RTE, ATE of each model's CEM plan toward the goal image, and two "
                                    "model-free rows, on fixed seeded queries of the validation split"),
    ("bench", "train-step"): ("train", "train_step compile time and samples/s"),
    ("bench", "planner"): ("train", "CEM replanning speed vs a PyTorch reference, and scaling"),
    ("bench", "sim"): ("sim", "env step vs raw mjx.step, render frames/s, C MuJoCo"),
    ("bench", "encoders"): ("encoders", "encoder images/s (compile apart) and the cheap encoders' frame ranking"),
    ("bench", "goal-signal"): ("eval", "does the planner's goal similarity on TRUE views pick the candidate nearest "
                                       "the goal? (no model)"),
    ("bench", "closed-loop"): ("eval", "closed-loop env-steps/s and its physics/render/encode/plan shares"),
    ("demo",): ("demo", "the main job end to end on the embedded default (< 20 min on a 2-core CPU)"),
}


def _selected(argv: Sequence[str]) -> tuple[str, ...] | None:
    """The command path ``argv`` starts with, if any."""
    for path in sorted(COMMANDS, key=len, reverse=True):
        if tuple(argv[: len(path)]) == path:
            return path
    return None


def build_parser(modules: Sequence[str] | None = None) -> argparse.ArgumentParser:
    """The parser with every command listed; the commands of ``modules`` (default: all) get their arguments."""
    parser = argparse.ArgumentParser(prog="feelwm", description="Feel-WM world model in pure JAX")
    subparsers = {(): parser.add_subparsers(dest="command", required=True, metavar="COMMAND")}
    nodes: dict[tuple[str, ...], argparse.ArgumentParser] = {}

    def node(path: tuple[str, ...]) -> argparse.ArgumentParser:
        if path not in nodes:
            parent = path[:-1]
            if parent not in subparsers:
                subparsers[parent] = node(parent).add_subparsers(dest="_".join(parent), required=True,
                                                                 metavar="COMMAND")
            help_text = GROUPS[path] if path in GROUPS else COMMANDS[path][1]
            nodes[path] = subparsers[parent].add_parser(path[-1], help=help_text)
        return nodes[path]

    for path in COMMANDS:  # listed in the table's order
        node(path)
    for name in dict.fromkeys(modules if modules is not None else (m for m, _ in COMMANDS.values())):
        mine = {p for p, (m, _) in COMMANDS.items() if m == name}

        def add(path: tuple[str, ...], _mine=mine, _name=name) -> argparse.ArgumentParser:
            if path not in _mine:
                raise KeyError(f"cli.{_name} registers {path}, which COMMANDS gives to another module or lacks")
            return node(path)

        importlib.import_module(f"{__name__}.{name}").register(add)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    path = _selected(argv)
    parser = build_parser([] if path is None else [COMMANDS[path][0]])
    args = parser.parse_args(argv)
    try:
        return args.func(args)
    except UserError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
