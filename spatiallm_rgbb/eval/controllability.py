"""Controllability of target-only semantic injection over an intensity sweep."""

from __future__ import annotations

import glob
import math
import os
from collections import Counter
from typing import Mapping, Optional, Sequence, Union

import numpy as np

from ..layout.entities import Bbox
from .inputs import check_folder, check_threshold, load_layout, read_label_mapping, scene_file
from .iou import MINIMUM_SCALE, box_iou_matrix, with_minimum_scale
from .matching import match
from .metrics import map_box_classes

DEFAULT_INTENSITIES: tuple[float, ...] = (1.0, 0.75, 0.5, 0.25)


def intensity_key(s: float) -> str:
    """``"1"``, ``"0.75"``, ...: the key of an intensity in the result."""
    return f"{float(s):g}"


def _finite(value: object, what: str) -> float:
    """``float(value)`` if finite, else ``ValueError`` naming ``what``."""
    try:
        number = float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        raise ValueError(f"{what} must be a number, got {value!r}") from None
    if isinstance(value, bool) or not math.isfinite(number):
        raise ValueError(f"{what} must be a finite number, got {value!r}")
    return number


def _intensity_dir(root: str, s: float) -> str:
    names = [f"{s:g}", repr(float(s)), f"{100 * s:g}", f"{100 * s:g}pct"]
    for name in names:
        path = os.path.join(root, name)
        if os.path.isdir(path):
            return path
    raise FileNotFoundError(f"no prediction folder for intensity {s:g} under {root!r}; tried {names}")


def evaluate_controllability(
    pred_dirs: Union[str, Mapping[float, str]],
    target_dir: str,
    scene_ids: Optional[Sequence[str]] = None,
    intensities: Sequence[float] = DEFAULT_INTENSITIES,
    gt_dir: Optional[str] = None,
    label_mapping: Optional[str] = None,
    label_from: str = "spatiallm59",
    label_to: str = "spatiallm20",
    iou_threshold: float = 0.25,
    same_class: bool = True,
    reference: float = 1.0,
    corrected_box_z: bool = False,
    minimum_scale: float = MINIMUM_SCALE,
) -> dict:
    """Target hit-rate, target-only success, delta-FP and precision drop for each intensity.

    Data layout on disk::

        <target_dir>/<scene_id>.txt          layout text with exactly one ``Bbox`` line: the target
                                             (wall/door/window lines are ignored)
        <pred_root>/<intensity>/<scene_id>.txt   predictions with target-only injection at that
                                             intensity; folder named "1", "0.75", "0.5", "0.25"
                                             (also "1.0" or percent "100", "75", ... are found)
        <gt_dir>/<scene_id>.txt              optional full ground truth of the scene

    ``pred_dirs`` is either ``<pred_root>`` or a mapping ``{intensity: folder}``. ``scene_ids``
    defaults to the target files' names. A missing prediction file is an empty prediction (listed
    under ``missing_predictions``). Boxes are renamed through the label mapping (``_`` -> space,
    unmapped ones dropped and counted) and raised to the 0.1 m minimum scale, as in the evaluation.

    Per scene, with the predicted boxes P (all classes) and the target T:

    * hit: some box of P (of T's class when ``same_class``) has 3D IoU >= ``iou_threshold`` with T;
    * success: ``len(P) == 1`` and hit;
    * non-target false positives: without ``gt_dir``, ``len(P) - hit``; with ``gt_dir``, the boxes
      of P left unmatched by per-class Hungarian matching against the full GT at ``iou_threshold``;
    * true positives for precision: hit (without ``gt_dir``) or the full-GT matches.

    Per intensity: ``hit_rate`` and ``success_rate`` (fractions of scenes), ``fp_per_scene`` (mean
    non-target FP), ``precision`` (pooled TP / pooled predicted boxes; None without predictions),
    ``delta_fp`` = fp_per_scene - fp_per_scene at ``reference`` and ``precision_drop`` = precision at
    ``reference`` - precision (None when the reference is not in the sweep).

    Raises (before any scene is scored) ``ValueError`` for an ``iou_threshold`` outside (0, 1], a
    non-finite intensity / reference / minimum scale, or a scene id resolving outside its folder;
    ``FileNotFoundError`` / ``NotADirectoryError`` naming a folder argument that is not a folder or a
    missing target / ground-truth file; ``ValueError`` for a target file without exactly one box.
    """
    iou_threshold, intensities, reference, minimum_scale = _check_numbers(iou_threshold, intensities, reference,
                                                                          minimum_scale)
    folders = _prediction_folders(pred_dirs, target_dir, gt_dir, intensities)
    class_map = read_label_mapping(label_mapping, label_from, label_to) if label_mapping else None
    scene_ids = _scene_ids(scene_ids, target_dir, gt_dir, folders)

    unmapped: Counter = Counter()
    targets, gts = _read_targets(scene_ids, target_dir, gt_dir, class_map, unmapped, minimum_scale)
    parse_warnings: list[dict] = []
    score = dict(iou_threshold=iou_threshold, same_class=same_class, corrected_box_z=corrected_box_z)
    per_intensity = {
        intensity_key(s): _score_intensity(s, folders[s], scene_ids, targets, gts if gt_dir is not None else None,
                                           class_map, unmapped, minimum_scale, parse_warnings, **score)
        for s in intensities
    }
    _add_deltas(per_intensity, per_intensity.get(intensity_key(reference)))
    return {
        "intensities": [intensity_key(s) for s in intensities],
        "reference": intensity_key(reference),
        "per_intensity": per_intensity,
        "scene_ids": scene_ids,
        "unmapped_classes": dict(sorted(unmapped.items())),
        "parse_warnings": parse_warnings,
        "settings": {
            "iou_threshold": iou_threshold,
            "same_class": same_class,
            "full_gt": gt_dir is not None,
            "corrected_box_z": corrected_box_z,
            "minimum_scale": minimum_scale,
        },
    }


def _check_numbers(iou_threshold, intensities, reference, minimum_scale) -> tuple:
    """The numeric arguments, checked: IoU in (0, 1], finite intensities (at least one), reference and scale."""
    iou_threshold = check_threshold(iou_threshold, "iou_threshold")
    intensities = [_finite(s, "intensities entry") for s in intensities]
    if not intensities:
        raise ValueError("intensities must list at least one value")
    reference = _finite(reference, "reference")
    minimum_scale = _finite(minimum_scale, "minimum_scale")
    if minimum_scale < 0:
        raise ValueError(f"minimum_scale must be >= 0, got {minimum_scale!r}")
    return iou_threshold, intensities, reference, minimum_scale


def _prediction_folders(pred_dirs: Union[str, Mapping[float, str]], target_dir: str, gt_dir: Optional[str],
                        intensities: Sequence[float]) -> dict:
    """``{intensity: prediction folder}``, every folder argument checked."""
    check_folder(target_dir, "target_dir")
    if gt_dir is not None:
        check_folder(gt_dir, "gt_dir")
    if isinstance(pred_dirs, (str, os.PathLike)):
        pred_root = check_folder(os.fspath(pred_dirs), "pred_root")
        return {s: _intensity_dir(pred_root, s) for s in intensities}
    given = {_finite(k, "pred_dirs key"): v for k, v in pred_dirs.items()}
    lacking = [s for s in intensities if s not in given]
    if lacking:
        raise ValueError(f"pred_dirs has no folder for intensities {lacking}; it has {sorted(given)}")
    return {s: check_folder(given[s], f"prediction folder of intensity {s:g}") for s in intensities}


def _scene_ids(scene_ids: Optional[Sequence[str]], target_dir: str, gt_dir: Optional[str], folders: dict) -> list:
    """The scenes (default: the target files' names), every id checked against every folder before the work."""
    if scene_ids is None:
        scene_ids = sorted(os.path.splitext(os.path.basename(p))[0] for p in glob.glob(os.path.join(glob.escape(target_dir), "*.txt")))
        if not scene_ids:
            raise FileNotFoundError(f"no target files <scene_id>.txt in {target_dir!r}")
    scene_ids = list(scene_ids)
    if not scene_ids:
        raise ValueError("scene_ids lists no scenes")
    for sid in scene_ids:
        scene_file(target_dir, sid, "target_dir")
        if gt_dir is not None:
            scene_file(gt_dir, sid, "gt_dir")
        for s, folder in folders.items():
            scene_file(folder, sid, f"prediction folder of intensity {s:g}")
    return scene_ids


def _read_targets(scene_ids: Sequence[str], target_dir: str, gt_dir: Optional[str], class_map, unmapped: Counter,
                  minimum_scale: float) -> tuple:
    """``({scene: target Bbox}, {scene: full-GT boxes})`` (the second empty without ``gt_dir``)."""
    targets: dict[str, Bbox] = {}
    gts: dict[str, list[Bbox]] = {}
    for sid in scene_ids:
        path = scene_file(target_dir, sid, "target_dir")
        lay = load_layout(path)
        if lay is None:
            raise FileNotFoundError(f"target file {path!r} does not exist")
        boxes = map_box_classes(lay.bboxes, class_map, unmapped)
        if len(lay.bboxes) != 1 or len(boxes) != 1:
            raise ValueError(
                f"target file {path!r} must hold exactly one (mapped) Bbox line; found {len(lay.bboxes)} box(es), "
                f"{len(boxes)} after the label mapping"
            )
        targets[sid] = with_minimum_scale(boxes, minimum_scale)[0]
        if gt_dir is not None:
            gpath = scene_file(gt_dir, sid, "gt_dir")
            glay = load_layout(gpath)
            if glay is None:
                raise FileNotFoundError(f"ground-truth file {gpath!r} does not exist")
            gts[sid] = with_minimum_scale(map_box_classes(glay.bboxes, class_map, unmapped), minimum_scale)
    return targets, gts


def _score_intensity(s: float, folder: str, scene_ids: Sequence[str], targets: dict, gts: Optional[dict], class_map,
                     unmapped: Counter, minimum_scale: float, parse_warnings: list, iou_threshold: float,
                     same_class: bool, corrected_box_z: bool) -> dict:
    """One intensity's entry (see :func:`evaluate_controllability`); appends to ``parse_warnings``."""
    hits = successes = fp_total = tp_total = pred_total = 0
    missing: list[str] = []
    for sid in scene_ids:
        path = scene_file(folder, sid, f"prediction folder of intensity {s:g}")
        lay = load_layout(path)
        if lay is None:
            missing.append(sid)
            preds: list[Bbox] = []
        else:
            parse_warnings += [
                {"file": path, "line_number": w.line_number, "line": w.line, "reason": w.reason} for w in lay.warnings
            ]
            preds = with_minimum_scale(map_box_classes(lay.bboxes, class_map, unmapped), minimum_scale)
        target = targets[sid]
        cands = [p for p in preds if p.class_name == target.class_name] if same_class else preds
        hit = bool(cands) and bool(np.any(box_iou_matrix(cands, [target], corrected_box_z)[:, 0] >= iou_threshold))
        hits += hit
        successes += hit and len(preds) == 1
        pred_total += len(preds)
        tp = int(hit) if gts is None else _full_gt_tp(preds, gts[sid], iou_threshold, corrected_box_z)
        tp_total += tp
        fp_total += len(preds) - tp
    n = len(scene_ids)
    return {
        "intensity": s,
        "num_scenes": n,
        "hit_rate": hits / n,
        "success_rate": successes / n,
        "fp_per_scene": fp_total / n,
        "precision": tp_total / pred_total if pred_total else None,
        "num_pred": pred_total,
        "missing_predictions": missing,
    }


def _full_gt_tp(preds: list, gt: list, iou_threshold: float, corrected_box_z: bool) -> int:
    """Predicted boxes matched (per class, Hungarian) against the scene's full ground truth."""
    tp = 0
    for name in {b.class_name for b in preds}:
        p = [b for b in preds if b.class_name == name]
        g = [b for b in gt if b.class_name == name]
        tp += match(box_iou_matrix(p, g, corrected_box_z), iou_threshold).tuple.tp
    return tp


def _add_deltas(per_intensity: dict, ref: Optional[dict]) -> None:
    """``delta_fp`` and ``precision_drop`` of every entry against the reference entry (None without it)."""
    for entry in per_intensity.values():
        entry["delta_fp"] = entry["fp_per_scene"] - ref["fp_per_scene"] if ref else None
        entry["precision_drop"] = (
            ref["precision"] - entry["precision"]
            if ref and ref["precision"] is not None and entry["precision"] is not None
            else None
        )


def format_controllability(result: dict) -> str:
    """A table: intensity | hit-rate | success | FP/scene | delta-FP | precision | precision drop."""
    from .report import ascii_table

    f = lambda v: "--" if v is None else f"{v:.4f}"  # noqa: E731
    rows = [["Intensity", "Hit-rate", "Target-only success", "FP/scene", "Delta-FP", "Precision", "Precision drop"]]
    for key in result["intensities"]:
        e = result["per_intensity"][key]
        rows.append([key, f(e["hit_rate"]), f(e["success_rate"]), f(e["fp_per_scene"]), f(e["delta_fp"]),
                     f(e["precision"]), f(e["precision_drop"])])
    lines = [ascii_table(rows)]
    for key in result["intensities"]:
        miss = result["per_intensity"][key]["missing_predictions"]
        if miss:
            lines.append(f"intensity {key}: missing prediction files for {len(miss)} scene(s), counted as empty: {miss}")
    if result["unmapped_classes"]:
        lines.append(f"boxes with classes not in the label mapping (dropped): {result['unmapped_classes']}")
    if result["parse_warnings"]:
        lines.append(f"{len(result['parse_warnings'])} prediction line(s) skipped or partly read (see parse_warnings)")
    return "\n".join(lines)
