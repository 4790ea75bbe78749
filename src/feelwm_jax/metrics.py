"""Prediction metrics on host arrays: failure-risk ROC AUC and R^2 of physical features."""

from __future__ import annotations

import numpy as np


def roc_auc(labels, scores) -> float:
    """Area under the ROC curve (Mann-Whitney U; ties count one half). NaN when a class is empty."""
    labels = np.asarray(labels, bool).ravel()
    scores = np.asarray(scores, np.float64).ravel()
    if labels.shape != scores.shape:
        raise ValueError(f"labels {labels.shape} and scores {scores.shape} differ in shape")
    n_pos, n_neg = int(labels.sum()), int((~labels).sum())
    if n_pos == 0 or n_neg == 0:
        return float("nan")
    order = np.argsort(scores, kind="mergesort")
    sorted_scores = scores[order]
    ranks = np.empty(len(scores), np.float64)
    # Average ranks over ties so that equal scores contribute one half.
    _, first, counts = np.unique(sorted_scores, return_index=True, return_counts=True)
    avg = first + (counts - 1) / 2.0 + 1.0
    ranks[order] = np.repeat(avg, counts)
    return float((ranks[labels].sum() - n_pos * (n_pos + 1) / 2.0) / (n_pos * n_neg))


def r2_score(target, pred, axis: int = 0) -> np.ndarray:
    """Coefficient of determination per channel (reduced over ``axis``)."""
    target = np.asarray(target, np.float64)
    pred = np.asarray(pred, np.float64)
    ss_res = np.sum((target - pred) ** 2, axis=axis)
    ss_tot = np.sum((target - np.mean(target, axis=axis, keepdims=True)) ** 2, axis=axis)
    return 1.0 - ss_res / np.maximum(ss_tot, 1e-12)
