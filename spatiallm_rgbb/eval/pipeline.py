"""The one-call evaluation: metadata CSV + folders -> the result dict (tables, reports, slices).

:func:`evaluate` reads the inputs (:mod:`.inputs`), scores every scene (:func:`.metrics.run_evaluation`),
averages (:func:`.metrics.summarize`), adds the failure slices (:mod:`.slices`) and prints the report
(:mod:`.report`). Every input is checked before the first scene is scored (see :mod:`.inputs`).
"""

from __future__ import annotations

from collections import Counter
from typing import Mapping, Optional, Sequence

from .inputs import read_label_mapping, read_metadata
from .metrics import DEFAULT_THRESHOLDS, run_evaluation, summarize
from .report import print_report
from .slices import compute_slices, point_counts_from_metadata


def evaluate(
    metadata_csv: str,
    gt_dir: str,
    pred_dir: str,
    label_mapping: Optional[str] = None,
    label_from: str = "spatiallm59",
    label_to: str = "spatiallm20",
    corrected_distance: bool = False,
    corrected_box_z: bool = False,
    box_classes: Optional[Sequence[str]] = None,
    thresholds: Sequence[float] = DEFAULT_THRESHOLDS,
    point_counts: Optional[Mapping[str, int]] = None,
    slices: bool = True,
    verbose: bool = True,
    return_run: bool = False,
):
    """Evaluate predictions against ground truth with SpatialLM's protocol (see the module docstring).

    Args:
        metadata_csv: CSV with an ``id`` column (and optionally a point-count column
            ``num_points``/``point_count``/``n_points`` for the low-support slice).
        gt_dir, pred_dir: folders of ``<id>.txt`` layouts (metres).
        label_mapping: TSV mapping ``label_from`` -> ``label_to`` names (SpatialLM's
            ``benchmark_categories.tsv``); ``None`` evaluates class names as written (``_`` -> space).
        corrected_distance: use |plane distance| (the official script's test is signed).
        corrected_box_z: use the true z intervals of boxes (the official ``bbox`` z overlap is shifted).
        box_classes: classes to evaluate; default SpatialLM's 20 with a mapping, else all GT classes.
        thresholds: IoU thresholds; 0.25 and 0.5 by default (more for F1-vs-IoU curves).
        point_counts: ``{scene_id: points}``, overrides the metadata column, for the low-support slice.
        slices: add failure-mode slices (:mod:`.slices`) under ``"slices"``.
        verbose: print the tables and the input reports.
        return_run: also return the :class:`EvalRun` (``(result, run)``).

    Returns:
        dict (JSON-serialisable): ``per_class[name]["f1@0.25" | "f1@0.5" | "miss@0.25" | ...]``,
        ``mean["layout" | "boxes"]``, ``num_scenes``, ``layout_classes``, ``box_classes``,
        ``settings``, the reports (``missing_predictions``, ``parse_warnings``, ``unknown_classes``,
        ``excluded_layout``, ``degenerate_planes``, ``raised_to_minimum_scale``) and ``slices``.

    Raises:
        FileNotFoundError / NotADirectoryError / ValueError naming the argument, file, row or line
        (see :mod:`.inputs` and :func:`.metrics.run_evaluation`), all before the first scene is scored.
    """
    rows = read_metadata(metadata_csv)
    scene_ids = [r["id"] for r in rows]
    class_map = read_label_mapping(label_mapping, label_from, label_to) if label_mapping else None
    counts = None
    if slices:
        counts = dict(point_counts) if point_counts is not None else point_counts_from_metadata(rows)
    run = run_evaluation(
        scene_ids, gt_dir, pred_dir, class_map, box_classes, thresholds, corrected_distance, corrected_box_z
    )
    run.settings.update({"label_from": label_from, "label_to": label_to, "metadata": str(metadata_csv)})
    duplicates = sorted(k for k, n in Counter(scene_ids).items() if n > 1)
    run.reports["duplicate_scene_ids"] = duplicates  # evaluated once per row, as the official script does

    result = summarize(run)
    result.update({
        "layout_classes": list(run.layout_classes),
        "box_classes": list(run.box_classes),
        "settings": run.settings,
        **run.reports,
    })
    if slices:
        result["slices"] = compute_slices(run, counts)
    if verbose:
        print_report(result)
    return (result, run) if return_run else result
