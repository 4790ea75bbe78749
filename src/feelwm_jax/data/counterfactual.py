"""Counterfactual endpoint views (ours, simulation only): what the camera would have seen had the robot driven
another action sequence from a recorded moment.

Recorded driving holds one future per moment; the planner asks the model about 64 candidate futures from every
state it meets. Where the data never turned away from its line, the model's views of large turns are guesses
(README: "Hill's timeouts"). In simulation the truth of any candidate's endpoint view is one render away: the
view at its kinematic endpoint, exactly what the true-view oracle and the fidelity benchmark's ranking score.

``eval.counterfactual_views.build_counterfactual_views`` (``feelwm build-views``) draws present frames of a
dataset's training split (with the context and schedule of the planner's rollouts), candidates as the
planner's first CEM iteration draws them (``plan.planner_prior_actions``; candidate 0 is the recorded future),
renders each endpoint in the dataset's
world (``sim.views``) and encodes it with the dataset's own encoder. ``CounterfactualSource`` wraps the
training source and adds a ``Views`` batch to every training batch; the train step fits the model's
autoregressive endpoint under those actions to the rendered view (``TrainConfig.counterfactual_weight``).

A render at a recorded pose differs from the recorded frame (the body rests on the terrain instead of
pitching with the drive; depth is not quantised to millimetres): ``render_check`` in the summary measures that
gap in the planner's goal distance against the gap between frames 1 s apart, so a wrong world shows.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from feelwm_jax.batch import Views
from feelwm_jax.data.dataset import DatasetError

FORMAT = "feelwm-counterfactual-views-1"


class CounterfactualSource:
    """A training source with counterfactual views: ``iterate`` yields the base source's batches, each with
    ``views`` (a ``Views`` of ``per_batch`` anchors drawn afresh every step, one candidate each).
    Held-out batches (``batch(i, stream=1)``) are the base source's, unchanged."""

    def __init__(self, base, path, per_batch: int, risk_per_batch: int = 0):
        path = Path(path)
        summary_file = path / "summary.json"
        if not summary_file.exists():
            raise DatasetError(f"{path}: no summary.json; build it with feelwm build-views")
        self.summary = json.loads(summary_file.read_text())
        if self.summary.get("format") != FORMAT:
            raise DatasetError(f"{path}: not a counterfactual-views folder ({self.summary.get('format')!r})")
        if Path(self.summary["dataset"]).resolve() != Path(base.path).resolve():
            raise DatasetError(f"{path} was built from {self.summary['dataset']}, the run trains on {base.path}")
        if self.summary.get("dataset_created") != base.manifest.get("created"):
            raise DatasetError(f"{path} was built from another build of {base.path} (created "
                               f"{self.summary.get('dataset_created')}, now {base.manifest.get('created')})")
        sched = tuple(self.summary["schedule"])
        if sched not in [tuple(s) for s in base.schedules]:
            raise DatasetError(f"{path}: its schedule {sched} is not one the run samples ({base.schedules})")
        if per_batch < 1 or risk_per_batch < 0:
            raise ValueError(f"need per_batch >= 1 and risk_per_batch >= 0, got {per_batch}, {risk_per_batch}")
        self.base, self.path, self.per_batch = base, path, int(per_batch)
        self.risk_per_batch = int(risk_per_batch)
        self.pattern = len(base.dts) + [tuple(s) for s in base.schedules].index(sched)
        with np.load(path / "views.npz") as z:
            self.present, self.end = z["present"], z["end"]
            self.actions, self.end_tokens = z["actions"], z["end_tokens"]
            # The risk pool (build-views --risk-candidates): its first candidates are the rendered ones.
            self.risk_actions = z["risk_actions"] if "risk_actions" in z.files else None
            self.risk_labels = z["risk_labels"].astype(bool) if "risk_labels" in z.files else None
        if self.risk_per_batch and self.risk_labels is None:
            raise DatasetError(f"{path} has no risk pool: rebuild it with feelwm build-views --risk-candidates N")
        if self.risk_labels is not None:
            hit = self.risk_labels.any(-1).reshape(-1)  # [M * K] flat (anchor, candidate)
            self.hit_pairs, self.miss_pairs = np.flatnonzero(hit), np.flatnonzero(~hit)
            if self.risk_per_batch and not (self.hit_pairs.size and self.miss_pairs.size):
                raise DatasetError(f"{path}: the risk pool needs candidates that hit and ones that do not "
                                   f"({self.hit_pairs.size} hit, {self.miss_pairs.size} do not)")
        self.positive_fraction = base.positive_fraction

    def describe(self) -> dict:
        out = {**self.base.describe(), "counterfactual_views": str(self.path), "views_per_batch": self.per_batch,
               "views_anchors": int(len(self.present)), "views_candidates": int(self.actions.shape[1])}
        if self.risk_labels is not None:
            out.update(risk_views_per_batch=self.risk_per_batch, risk_candidates=int(self.risk_labels.shape[1]),
                       risk_hit_fraction=round(float(self.hit_pairs.size / self.risk_labels[..., 0].size), 4))
        return out

    def batch(self, step: int, *, stream: int = 0):
        return self.base.batch(step, stream=stream)

    def views(self, step: int) -> Views:
        rng = np.random.default_rng([self.base.seed, 3, step])
        i = rng.integers(len(self.present), size=self.per_batch)
        j = rng.integers(self.actions.shape[1], size=self.per_batch)
        future, end_tokens = self.actions[i, j], np.asarray(self.end_tokens[i, j], np.float32)
        labels = has_view = None
        if self.risk_labels is not None:
            labels, has_view = self.risk_labels[i, j], np.ones(self.per_batch, bool)
            if self.risk_per_batch:
                # Half the risk-only samples from candidates that hit, half from the rest (2-3 % hit).
                n_hit = self.risk_per_batch // 2
                pairs = np.concatenate([rng.choice(self.hit_pairs, n_hit),
                                        rng.choice(self.miss_pairs, self.risk_per_batch - n_hit)])
                ri, rj = np.divmod(pairs, self.risk_labels.shape[1])
                i = np.concatenate([i, ri])
                future = np.concatenate([future, self.risk_actions[ri, rj]])
                end_tokens = np.concatenate([end_tokens, np.zeros((len(ri), *end_tokens.shape[1:]), np.float32)])
                labels = np.concatenate([labels, self.risk_labels[ri, rj]])
                has_view = np.concatenate([has_view, np.zeros(len(ri), bool)])
            labels, has_view = labels.astype(np.float32), has_view.astype(np.float32)
        rec = self.base.assemble(np.full(len(i), self.pattern), self.present[i], self.end[i])
        t = self.base.model_cfg.context_frames
        actions = np.concatenate([rec.actions[:, :t - 1], future], axis=1)
        return Views(rec.tokens, rec.proprio, np.ascontiguousarray(actions, np.float32),
                     np.ascontiguousarray(end_tokens), labels, has_view)

    def iterate(self, start_step: int = 0):
        for step, b in enumerate(self.base.iterate(start_step), start=start_step):
            yield b._replace(views=self.views(step))
