"""Failure-mode slices of an evaluation run, reported beside the full-set metrics.

Quartiles are ``numpy.percentile`` (linear interpolation) of the values over the evaluated scenes;
boundary ties are included (``<= Q1`` / ``>= Q3``); slices may overlap.

* ``thin_openings``: GT doors/windows whose width (span along the wall, m) is <= Q1 of all GT door
  and window widths (pooled). Matching is the full-scene matching; reported: per class (door,
  window, both) the slice's GT count, ``recall@t`` and ``miss@t``, beside the full-set ``miss@t``.
* ``cluttered``: scenes whose GT furniture count (evaluated GT boxes) is >= Q3; full metrics
  (:func:`~spatiallm_rgbb.eval.metrics.summarize`) over those scenes.
* ``low_support``: scenes whose point count is <= Q1; needs a count for every scene (from a metadata
  column ``num_points``/``point_count``/``n_points`` or a dict), otherwise the slice says why it is
  missing.
"""

from __future__ import annotations

from typing import Mapping, Optional, Sequence

import numpy as np

from .metrics import POINT_COUNT_COLUMNS, EvalRun, metric_key, summarize


def quartiles(values: Sequence[float]) -> tuple[float, float]:
    """(Q1, Q3) of ``values`` (numpy linear percentile); ``ValueError`` if empty."""
    arr = np.asarray(values, dtype=float)
    if arr.size == 0:
        raise ValueError("quartiles of an empty set")
    q1, q3 = np.percentile(arr, [25, 75])
    return float(q1), float(q3)


def point_counts_from_metadata(rows: Sequence[Mapping[str, str]]) -> Optional[dict[str, int]]:
    """``{id: count}`` from the first point-count column present in the metadata rows, else None.

    Raises ``ValueError`` naming the row when a count is not a non-negative integer."""
    if not rows:
        return None
    column = next((c for c in POINT_COUNT_COLUMNS if c in rows[0]), None)
    if column is None:
        return None
    counts = {}
    for number, row in enumerate(rows, start=2):
        text = (row.get(column) or "").strip()
        try:
            value = int(float(text))
        except ValueError:
            raise ValueError(f"metadata row {number} (id {row['id']!r}): {column}={text!r} is not a number") from None
        if value < 0:
            raise ValueError(f"metadata row {number} (id {row['id']!r}): {column}={value} is negative")
        counts[row["id"]] = value
    return counts


def thin_openings(run: EvalRun) -> dict:
    """The thin-openings slice (see the module docstring)."""
    widths = [w for s in run.scenes for n in ("door", "window") for w in s.classes[n].gt_widths]
    if not widths:
        return {"skipped": "no GT doors or windows"}
    q1, _ = quartiles(widths)
    out: dict = {"rule": "GT door/window width <= Q1 of all GT door+window widths", "q1_width_m": q1}
    per_class: dict[str, dict] = {}
    pooled = {t: [0, 0] for t in run.thresholds}  # t -> [matched in slice, slice size]
    for name in ("door", "window"):
        entry: dict = {}
        n_slice = 0
        for t in run.thresholds:
            hit = total = full_hit = full_total = 0
            for s in run.scenes:
                r = s.classes[name]
                in_slice = r.gt_widths <= q1
                matched = r.matches[t].gt_matched
                hit += int(np.sum(matched & in_slice))
                total += int(np.sum(in_slice))
                full_hit += int(np.sum(matched))
                full_total += r.num_gt
            n_slice = total
            pooled[t][0] += hit
            pooled[t][1] += total
            entry[metric_key("recall", t)] = hit / total if total else None
            entry[metric_key("miss", t)] = (total - hit) / total if total else None
            entry[metric_key("full_miss", t)] = (full_total - full_hit) / full_total if full_total else None
        entry["num_gt"] = n_slice
        per_class[name] = entry
    both: dict = {"num_gt": pooled[run.thresholds[0]][1]}
    for t, (hit, total) in pooled.items():
        both[metric_key("recall", t)] = hit / total if total else None
        both[metric_key("miss", t)] = (total - hit) / total if total else None
    per_class["opening"] = both
    out["per_class"] = per_class
    return out


def _scene_slice(run: EvalRun, ids: list[str], rule: str, bound_name: str, bound: float) -> dict:
    summary = summarize(run, ids)
    return {"rule": rule, bound_name: bound, "scene_ids": ids, **summary}


def cluttered(run: EvalRun) -> dict:
    """The cluttered-furniture slice (see the module docstring)."""
    counts = [s.num_gt_boxes for s in run.scenes]
    _, q3 = quartiles(counts)
    ids = [s.scene_id for s in run.scenes if s.num_gt_boxes >= q3]
    return _scene_slice(run, ids, "GT furniture instances per scene >= Q3", "q3_instances", q3)


def low_support(run: EvalRun, point_counts: Optional[Mapping[str, int]]) -> dict:
    """The low-support slice (see the module docstring)."""
    if point_counts is None:
        return {"skipped": "no point counts (metadata column num_points/point_count/n_points or point_counts=)"}
    missing = sorted({s.scene_id for s in run.scenes} - set(point_counts))
    if missing:
        return {"skipped": f"point counts missing for {len(missing)} scene(s): {missing[:10]}"}
    q1, _ = quartiles([point_counts[s.scene_id] for s in run.scenes])
    ids = [s.scene_id for s in run.scenes if point_counts[s.scene_id] <= q1]
    return _scene_slice(run, ids, "points per scene <= Q1", "q1_points", q1)


def compute_slices(run: EvalRun, point_counts: Optional[Mapping[str, int]] = None) -> dict:
    """All three slices: ``{"thin_openings", "cluttered", "low_support"}``."""
    return {
        "thin_openings": thin_openings(run),
        "cluttered": cluttered(run),
        "low_support": low_support(run, point_counts),
    }
