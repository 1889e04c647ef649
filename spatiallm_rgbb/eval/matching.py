"""Hungarian matching and per-scene F1 exactly as SpatialLM's ``eval.py`` counts true positives.

SpatialLM builds a (P, G) cost matrix of ``1e6`` (float32) with ``-1`` where IoU > threshold, runs
``scipy.optimize.linear_sum_assignment`` on it, and counts the assigned pairs whose IoU is
>= threshold. Every row (or column) is assigned, so a pair with IoU exactly at the threshold can
still count when the solver happens to pick it among the equal ``1e6`` costs; using the same matrix
and solver reproduces that choice. The threshold is compared in the IoU matrix's own dtype (float32
for planes, float64 for boxes), as torch does with a Python scalar.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import linear_sum_assignment

LARGE_COST_VALUE: float = 1e6


@dataclass(frozen=True)
class EvalTuple:
    """True positives and counts of one class in one scene (SpatialLM's ``EvalTuple``)."""

    tp: int
    num_pred: int
    num_gt: int

    @property
    def precision(self) -> float:
        return self.tp / self.num_pred if self.num_pred > 0 else 0

    @property
    def recall(self) -> float:
        return self.tp / self.num_gt if self.num_gt > 0 else 0

    @property
    def f1(self) -> float:
        p, r = self.precision, self.recall
        return (2 * p * r) / (p + r) if (p + r) > 0 else 0

    @property
    def masked(self) -> bool:
        """True when both sides are empty: the scene is left out of this class's average."""
        return self.num_pred == 0 and self.num_gt == 0


@dataclass(frozen=True)
class Match:
    """Result of matching one IoU matrix at one threshold.

    ``pred_matched`` (P,) / ``gt_matched`` (G,) bool: the element is in a counted true-positive pair;
    ``pairs``: the counted (pred index, gt index) pairs.
    """

    tuple: EvalTuple
    pred_matched: np.ndarray
    gt_matched: np.ndarray
    pairs: list[tuple[int, int]]


def match(iou: np.ndarray, threshold: float) -> Match:
    """Match a (P, G) IoU matrix (float32 or float64) at ``threshold`` the way SpatialLM does."""
    iou = np.asarray(iou)
    if iou.ndim != 2:
        raise ValueError(f"IoU matrix must be 2-D (num_pred, num_gt), got shape {iou.shape}")
    num_pred, num_gt = iou.shape
    pred_matched = np.zeros(num_pred, dtype=bool)
    gt_matched = np.zeros(num_gt, dtype=bool)
    if num_pred == 0 or num_gt == 0:
        return Match(EvalTuple(0, num_pred, num_gt), pred_matched, gt_matched, [])
    if not np.issubdtype(iou.dtype, np.floating):
        iou = iou.astype(np.float32)
    thr = iou.dtype.type(threshold)
    cost = np.full((num_pred, num_gt), LARGE_COST_VALUE, dtype=np.float32)
    cost[iou > thr] = -1
    rows, cols = linear_sum_assignment(cost)
    keep = iou[rows, cols] >= thr
    rows, cols = rows[keep], cols[keep]
    pred_matched[rows] = True
    gt_matched[cols] = True
    return Match(
        EvalTuple(int(keep.sum()), num_pred, num_gt),
        pred_matched,
        gt_matched,
        [(int(r), int(c)) for r, c in zip(rows, cols)],
    )


def masked_mean_f1(tuples: list[EvalTuple]) -> float | None:
    """Mean F1 over the scenes that are not masked (``np.ma`` as SpatialLM), ``None`` if all are."""
    if not tuples:
        return None
    value = np.ma.masked_where([t.masked for t in tuples], [t.f1 for t in tuples]).mean()
    if value is np.ma.masked:
        return None
    return float(value)
