"""Prediction metrics on host arrays: failure-risk ROC AUC, rank correlation and R^2 of physical features."""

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
    r = ranks(scores)  # ties count one half
    return float((r[labels].sum() - n_pos * (n_pos + 1) / 2.0) / (n_pos * n_neg))


def ranks(x) -> np.ndarray:
    """1-based ranks of a 1-d array, ties given their average rank."""
    x = np.asarray(x, np.float64).ravel()
    order = np.argsort(x, kind="mergesort")
    _, first, counts = np.unique(x[order], return_index=True, return_counts=True)
    out = np.empty(len(x), np.float64)
    out[order] = np.repeat(first + (counts - 1) / 2.0 + 1.0, counts)
    return out


def spearman(a, b) -> float:
    """Spearman rank correlation of two 1-d arrays (Pearson on average ranks). NaN when either is constant."""
    ra, rb = ranks(a), ranks(b)
    if ra.shape != rb.shape:
        raise ValueError(f"spearman: shapes {ra.shape} and {rb.shape} differ")
    ra, rb = ra - ra.mean(), rb - rb.mean()
    denom = np.sqrt(np.sum(ra * ra) * np.sum(rb * rb))
    return float(np.sum(ra * rb) / denom) if denom > 0 else float("nan")


def r2_score(target, pred, axis: int = 0) -> np.ndarray:
    """Coefficient of determination per channel (reduced over ``axis``)."""
    target = np.asarray(target, np.float64)
    pred = np.asarray(pred, np.float64)
    ss_res = np.sum((target - pred) ** 2, axis=axis)
    ss_tot = np.sum((target - np.mean(target, axis=axis, keepdims=True)) ** 2, axis=axis)
    return 1.0 - ss_res / np.maximum(ss_tot, 1e-12)
