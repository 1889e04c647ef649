"""SpatialLM-protocol evaluation: per-class F1 at IoU 0.25 / 0.5, Miss@0.25, means.

:func:`run_evaluation` (and :func:`spatiallm_rgbb.eval.pipeline.evaluate` on top of it) takes the same
inputs as SpatialLM's ``eval.py`` (metadata CSV, GT and prediction
folders of ``<id>.txt`` layouts, optional label mapping) and reproduces its numbers:

* layout classes wall/door/window: walls with an xy extent <= 1e-6 m are left out, and so are
  doors/windows whose wall is missing or left out; thin-plane 2D IoU (:mod:`.iou`);
* box classes: names mapped with ``class_name.replace("_", " ")`` through the label mapping (unmapped
  boxes dropped), only the evaluated class list kept (SpatialLM's 20 ``OBJECTS`` when a mapping is
  given), every scale raised to 0.1 m, oriented 3D IoU;
* per class and scene: Hungarian matching (:mod:`.matching`), F1; scenes where both sides are empty
  are masked; a class's F1 is the mean over its unmasked scenes.

Additions (not in the official script): Miss@t per class = GT elements left unmatched at IoU t over
all GT elements of the class (pooled over scenes); means over layout classes and over box classes
(of the classes with a value); and reports of everything that changed what was counted: missing
prediction files (empty predictions), skipped text lines, unmapped / not-evaluated box classes,
left-out walls and openings, degenerate rectangles (where the official script would abort) and boxes
raised to the minimum scale.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field
from typing import Mapping, Optional, Sequence

import numpy as np

from ..layout.categories import LAYOUT_CLASSES, SPATIALLM_EVAL_20
from ..layout.entities import Bbox
from ..layout.scene import Layout
from .inputs import check_folder, check_thresholds, load_layout, scene_file
from .iou import (
    DISTANCE_TOLERANCE,
    MINIMUM_SCALE,
    PARALLEL_TOLERANCE,
    ZERO_TOLERANCE,
    box_iou_matrix,
    plane_iou_matrix,
    with_minimum_scale,
)
from .matching import EvalTuple, Match, masked_mean_f1, match

DEFAULT_THRESHOLDS: tuple[float, ...] = (0.25, 0.5)
POINT_COUNT_COLUMNS: tuple[str, ...] = ("num_points", "point_count", "n_points")


def metric_key(name: str, threshold: float) -> str:
    """``"f1@0.25"``-style key."""
    return f"{name}@{threshold:g}"


@dataclass
class ClassResult:
    """One class in one scene: counts, matches per threshold, and GT opening widths (m) for slices."""

    num_pred: int
    num_gt: int
    matches: dict[float, Match]
    gt_widths: Optional[np.ndarray] = None


@dataclass
class SceneResult:
    scene_id: str
    classes: dict[str, ClassResult]
    num_gt_boxes: int


@dataclass
class EvalRun:
    """Everything :func:`run_evaluation` computed, before averaging (used by slices and plots)."""

    scenes: list[SceneResult]
    thresholds: tuple[float, ...]
    layout_classes: tuple[str, ...]
    box_classes: tuple[str, ...]
    reports: dict
    settings: dict
    gt_layouts: dict[str, Layout] = field(default_factory=dict)
    pred_layouts: dict[str, Layout] = field(default_factory=dict)


def _is_valid_wall(w) -> bool:
    extent_x = max(max(w.ax, w.bx) - min(w.ax, w.bx), 0)
    extent_y = max(max(w.ay, w.by) - min(w.ay, w.by), 0)
    return extent_x > ZERO_TOLERANCE or extent_y > ZERO_TOLERANCE


def _layout_elements(layout: Layout, excluded: Counter) -> dict[str, list[tuple[object, np.ndarray]]]:
    """Per layout class: (entity, corners (4, 3)) of the elements SpatialLM evaluates, in file order."""
    lookup = layout.wall_lookup()
    out: dict[str, list] = {"wall": [], "door": [], "window": []}
    for w in layout.walls:
        if _is_valid_wall(w):
            out["wall"].append((w, w.corners()))
        else:
            excluded["zero_length_walls"] += 1
    for o in [*layout.doors, *layout.windows]:
        wall = lookup.get(o.wall_id)
        if wall is None or not _is_valid_wall(wall):
            excluded[f"{o.entity_label}s_on_missing_or_zero_length_walls"] += 1
            continue
        out[o.entity_label].append((o, o.corners(wall)))
    return out


def map_box_classes(
    boxes: Sequence[Bbox], class_map: Optional[Mapping[str, str]], unmapped: Counter
) -> list[Bbox]:
    """Boxes renamed through the mapping (``_`` -> space first); unmapped ones dropped and counted."""
    out = []
    for b in boxes:
        key = b.class_name.replace("_", " ")
        target = key if class_map is None else class_map.get(key)
        if not target:
            unmapped[b.class_name] += 1
            continue
        out.append(Bbox(b.id, target, b.position_x, b.position_y, b.position_z, b.angle_z, b.scale_x, b.scale_y, b.scale_z))
    return out


def _count_small(boxes: Sequence[Bbox], minimum_scale: float) -> int:
    return sum(1 for b in boxes if min(b.scale_x, b.scale_y, b.scale_z) < minimum_scale)


def run_evaluation(
    scene_ids: Sequence[str],
    gt_dir: str,
    pred_dir: str,
    class_map: Optional[Mapping[str, str]] = None,
    box_classes: Optional[Sequence[str]] = None,
    thresholds: Sequence[float] = DEFAULT_THRESHOLDS,
    corrected_distance: bool = False,
    corrected_box_z: bool = False,
    minimum_scale: float = MINIMUM_SCALE,
    parallel_tolerance: float = PARALLEL_TOLERANCE,
    dist_tolerance: float = DISTANCE_TOLERANCE,
) -> EvalRun:
    """Evaluate every scene; see the module docstring. ``box_classes=None`` means SpatialLM's 20
    classes when ``class_map`` is given (as the official script, whatever the mapping's target
    names; others are reported as not evaluated), else every class name found in the ground truth.
    Without a mapping, given ``box_classes`` are normalised ``_`` -> space like the box names.

    Raises (before any scene is scored) ``FileNotFoundError`` / ``NotADirectoryError`` when
    ``gt_dir`` or ``pred_dir`` is not a folder, ``ValueError`` for a threshold outside (0, 1], a scene
    id that resolves outside the folders, or when not one scene has a prediction file (a wrong
    ``pred_dir`` would otherwise score 0 everywhere), and ``FileNotFoundError`` listing the scenes
    whose GT file is missing. Missing prediction files of some scenes are evaluated as empty
    predictions and listed in ``reports["missing_predictions"]``. Malformed lines (including NaN/inf
    numbers and negative sizes) are skipped and listed in ``reports["parse_warnings"]`` with file
    and line.
    """
    thresholds = check_thresholds(thresholds)
    for name, value in (("scene_ids", scene_ids), ("box_classes", box_classes)):
        if isinstance(value, (str, bytes)):
            raise TypeError(f"{name} must be a list of names, got the single string {value!r}")
    check_folder(gt_dir, "gt_dir")
    check_folder(pred_dir, "pred_dir")
    scene_ids = list(scene_ids)
    if not scene_ids:
        raise ValueError("scene_ids lists no scenes")
    gts, preds, missing_pred, parse_warnings = _read_scenes(scene_ids, gt_dir, pred_dir)

    unmapped = {"pred": Counter(), "gt": Counter()}
    mapped = {side: {sid: map_box_classes(lay.bboxes, class_map, unmapped[side]) for sid, lay in src.items()}
              for side, src in (("pred", preds), ("gt", gts))}
    box_classes = _box_classes(box_classes, class_map, mapped["gt"])
    tally = _Tally()
    options = dict(thresholds=thresholds, corrected_distance=corrected_distance, corrected_box_z=corrected_box_z,
                   minimum_scale=minimum_scale, parallel_tolerance=parallel_tolerance, dist_tolerance=dist_tolerance)
    scenes = [_score_scene(sid, {side: mapped[side][sid] for side in ("pred", "gt")}, preds[sid], gts[sid],
                           box_classes, tally, **options) for sid in scene_ids]

    reports = {
        "missing_predictions": missing_pred,
        "parse_warnings": parse_warnings,
        "unknown_classes": {
            "unmapped": {k: dict(sorted(v.items())) for k, v in unmapped.items()},
            "not_evaluated": {k: dict(sorted(v.items())) for k, v in tally.not_evaluated.items()},
        },
        "excluded_layout": {k: dict(sorted(v.items())) for k, v in tally.excluded.items()},
        "degenerate_planes": tally.degenerate,
        "raised_to_minimum_scale": tally.small,
    }
    settings = {
        "thresholds": list(thresholds),
        "corrected_distance": bool(corrected_distance),
        "corrected_box_z": bool(corrected_box_z),
        "minimum_scale": minimum_scale,
        "parallel_tolerance": parallel_tolerance,
        "dist_tolerance": dist_tolerance,
        "label_mapping": class_map is not None,
    }
    return EvalRun(scenes, thresholds, LAYOUT_CLASSES, box_classes, reports, settings, gts, preds)


def _read_scenes(scene_ids: Sequence[str], gt_dir: str, pred_dir: str) -> tuple:
    """``(gts, preds, missing_predictions, parse_warnings)``: every scene's layouts, a missing prediction as an
    empty layout. Raises when a GT file is missing or when not one scene has a prediction file."""
    paths = {sid: (scene_file(gt_dir, sid, "gt_dir"), scene_file(pred_dir, sid, "pred_dir")) for sid in scene_ids}
    gts: dict[str, Layout] = {}
    preds: dict[str, Layout] = {}
    missing_gt, missing_pred, parse_warnings = [], [], []
    for sid in scene_ids:
        gt_path, pred_path = paths[sid]
        gt = load_layout(gt_path)
        if gt is None:
            missing_gt.append(sid)
            continue
        pred = load_layout(pred_path)
        if pred is None:
            missing_pred.append(sid)
            pred = Layout(source=pred_path)
        for lay in (gt, pred):
            parse_warnings += [
                {"file": lay.source, "line_number": w.line_number, "line": w.line, "reason": w.reason}
                for w in lay.warnings
            ]
        gts[sid], preds[sid] = gt, pred
    if missing_gt:
        raise FileNotFoundError(
            f"{len(missing_gt)} scene(s) listed in the metadata have no ground-truth file in {gt_dir!r}: "
            f"{missing_gt[:10]}{' ...' if len(missing_gt) > 10 else ''}"
        )
    if len(missing_pred) == len(scene_ids):
        raise ValueError(
            f"pred_dir {pred_dir!r} holds no prediction file for any of the {len(scene_ids)} scene(s) "
            f"(expected <scene_id>.txt, e.g. {paths[scene_ids[0]][1]!r}); is it the right folder?"
        )
    return gts, preds, missing_pred, parse_warnings


def _box_classes(box_classes: Optional[Sequence[str]], class_map: Optional[Mapping[str, str]],
                 mapped_gt: Mapping[str, list]) -> tuple:
    """The evaluated box classes (see :func:`run_evaluation`), in order, without duplicates."""
    if box_classes is None:
        if class_map is not None:
            box_classes = SPATIALLM_EVAL_20
        else:
            box_classes = sorted({b.class_name for boxes in mapped_gt.values() for b in boxes})
    elif class_map is None:  # names are compared after SpatialLM's "_" -> " " normalisation
        box_classes = [c.replace("_", " ") for c in box_classes]
    box_classes = tuple(dict.fromkeys(box_classes))
    overlap = set(box_classes) & set(LAYOUT_CLASSES)
    if overlap:
        raise ValueError(f"box classes {sorted(overlap)} collide with the layout class names {LAYOUT_CLASSES}")
    return box_classes


@dataclass
class _Tally:
    """What :func:`run_evaluation` reports beside the scores, summed over the scenes."""

    not_evaluated: dict = field(default_factory=lambda: {"pred": Counter(), "gt": Counter()})
    small: dict = field(default_factory=lambda: {"pred": 0, "gt": 0})
    excluded: dict = field(default_factory=lambda: {"pred": Counter(), "gt": Counter()})
    degenerate: list = field(default_factory=list)


def _score_scene(sid: str, mapped: Mapping[str, list], pred: Layout, gt: Layout, box_classes: tuple, tally: _Tally,
                 thresholds: Sequence[float], corrected_distance: bool, corrected_box_z: bool, minimum_scale: float,
                 parallel_tolerance: float, dist_tolerance: float) -> "SceneResult":
    """One scene's matches per layout and box class at every threshold (the tally collects its reports)."""
    evaluated = set(box_classes)
    boxes = {}
    for side in ("pred", "gt"):
        kept = []
        for b in mapped[side]:
            if b.class_name in evaluated:
                kept.append(b)
            else:
                tally.not_evaluated[side][b.class_name] += 1
        tally.small[side] += _count_small(kept, minimum_scale)
        boxes[side] = with_minimum_scale(kept, minimum_scale)
    elements = {side: _layout_elements(lay, tally.excluded[side]) for side, lay in (("pred", pred), ("gt", gt))}

    classes: dict[str, ClassResult] = {}
    for name in LAYOUT_CLASSES:
        p, g = elements["pred"][name], elements["gt"][name]
        iou, bad = plane_iou_matrix(
            [c for _, c in p], [c for _, c in g], parallel_tolerance, dist_tolerance, corrected_distance
        )
        if bad:
            tally.degenerate.append({
                "scene": sid, "class": name, "pairs": len(bad),
                "pred_ids": sorted({p[i][0].id for i, _ in bad}),
                "gt_ids": sorted({g[j][0].id for _, j in bad}),
            })
        widths = np.array([float(e.width) for e, _ in g]) if name != "wall" else None
        classes[name] = ClassResult(len(p), len(g), {t: match(iou, t) for t in thresholds}, widths)
    for name in box_classes:
        p = [b for b in boxes["pred"] if b.class_name == name]
        g = [b for b in boxes["gt"] if b.class_name == name]
        iou = box_iou_matrix(p, g, corrected_z=corrected_box_z)
        classes[name] = ClassResult(len(p), len(g), {t: match(iou, t) for t in thresholds})
    return SceneResult(sid, classes, len(boxes["gt"]))


def summarize(run: EvalRun, scene_ids: Optional[Sequence[str]] = None) -> dict:
    """Per-class metrics and class means over all scenes of ``run`` (or only ``scene_ids``).

    Returns ``{"num_scenes", "per_class": {name: {...}}, "mean": {"layout": {...}, "boxes": {...}}}``;
    per class: ``kind``, ``f1@t`` (None when every scene is masked), ``miss@t`` (None without GT),
    ``num_scenes`` (unmasked), ``num_gt``, ``num_pred``, ``tp@t``.
    """
    chosen = None if scene_ids is None else set(scene_ids)
    scenes = [s for s in run.scenes if chosen is None or s.scene_id in chosen]
    per_class: dict[str, dict] = {}
    for kind, names in (("layout", run.layout_classes), ("box", run.box_classes)):
        for name in names:
            rows = [s.classes[name] for s in scenes]
            entry: dict = {"kind": kind}
            num_gt = sum(r.num_gt for r in rows)
            for t in run.thresholds:
                tuples = [r.matches[t].tuple for r in rows]
                tp = sum(x.tp for x in tuples)
                entry[metric_key("f1", t)] = masked_mean_f1(tuples)
                entry[metric_key("miss", t)] = (num_gt - tp) / num_gt if num_gt > 0 else None
                entry[metric_key("tp", t)] = tp
            entry["num_scenes"] = sum(1 for r in rows if not (r.num_pred == 0 and r.num_gt == 0))
            entry["num_gt"] = num_gt
            entry["num_pred"] = sum(r.num_pred for r in rows)
            per_class[name] = entry
    mean = {
        "layout": class_mean(per_class, run.layout_classes, run.thresholds),
        "boxes": class_mean(per_class, run.box_classes, run.thresholds),
    }
    return {"num_scenes": len(scenes), "per_class": per_class, "mean": mean}


def class_mean(per_class: Mapping[str, Mapping], names: Sequence[str], thresholds: Sequence[float]) -> dict:
    """Mean of ``f1@t`` and ``miss@t`` over ``names`` (classes with a value); with the class count."""
    out: dict = {}
    for t in thresholds:
        for metric in ("f1", "miss"):
            key = metric_key(metric, t)
            values = [per_class[n][key] for n in names if per_class[n][key] is not None]
            out[key] = float(np.mean(values)) if values else None
            out[f"num_classes_{key}"] = len(values)
    return out
