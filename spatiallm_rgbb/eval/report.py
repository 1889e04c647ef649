"""Text tables and input reports for an :func:`~spatiallm_rgbb.eval.metrics.evaluate` result."""

from __future__ import annotations

from typing import Optional, Sequence

from .metrics import metric_key


def ascii_table(rows: Sequence[Sequence[object]]) -> str:
    """A boxed table like terminaltables' ``AsciiTable`` (first row is the header)."""
    cells = [[str(c) for c in row] for row in rows]
    widths = [max(len(r[i]) for r in cells) for i in range(len(cells[0]))]
    line = "+" + "+".join("-" * (w + 2) for w in widths) + "+"
    body = ["|" + "|".join(f" {c:<{w}} " for c, w in zip(r, widths)) + "|" for r in cells]
    return "\n".join([line, body[0], line, *body[1:], line])


def _fmt(value: Optional[float]) -> str:
    return "--" if value is None else f"{value:.4f}"


def class_table(result: dict, names: Sequence[str], title: str) -> str:
    """Rows ``name | F1 @.25 | F1 @.50 | Miss @.25`` (``--`` where SpatialLM prints a masked mean)."""
    thresholds = result["settings"]["thresholds"]
    headers = [title] + [f"F1 @{t:.2f}".replace("0.", ".") + " IoU" for t in thresholds[:2]]
    has_miss = 0.25 in thresholds
    if has_miss:
        headers.append("Miss @.25 IoU")
    rows = [headers]
    for name in names:
        e = result["per_class"][name]
        row = [name] + [_fmt(e[metric_key("f1", t)]) for t in thresholds[:2]]
        if has_miss:
            row.append(_fmt(e["miss@0.25"]))
        rows.append(row)
    return ascii_table(rows)


def input_report_lines(result: dict) -> list[str]:
    """One line per thing that changed what was counted (empty list when nothing did)."""
    lines = []
    missing = result.get("missing_predictions", [])
    if missing:
        lines.append(f"missing prediction files for {len(missing)} scene(s), counted as empty predictions: {missing}")
    warns = result.get("parse_warnings", [])
    if warns:
        lines.append(f"{len(warns)} layout line(s) skipped or partly read:")
        lines += [f"  {w['file']}:{w['line_number']}: {w['reason']}: {w['line'].strip()!r}" for w in warns[:50]]
        if len(warns) > 50:
            lines.append(f"  ... {len(warns) - 50} more (see parse_warnings in the JSON)")
    unknown = result.get("unknown_classes", {})
    for kind, label in (("unmapped", "not in the label mapping (dropped)"), ("not_evaluated", "not in the evaluated class list (excluded)")):
        for side in ("gt", "pred"):
            counts = unknown.get(kind, {}).get(side, {})
            if counts:
                lines.append(f"{side} boxes with classes {label}: {counts}")
    for side, counts in result.get("excluded_layout", {}).items():
        if counts:
            lines.append(f"{side} layout elements left out like SpatialLM: {counts}")
    for d in result.get("degenerate_planes", []):
        lines.append(
            f"scene {d['scene']} {d['class']}: {d['pairs']} zero-area rectangle pair(s) (pred ids {d['pred_ids']}, "
            f"gt ids {d['gt_ids']}) got IoU 0; SpatialLM's script would abort with an AssertionError here"
        )
    small = result.get("raised_to_minimum_scale", {})
    if any(small.values()):
        lines.append(f"boxes with a scale below {result['settings']['minimum_scale']} m raised to it: {small}")
    if result.get("duplicate_scene_ids"):
        lines.append(f"scene ids listed more than once (each row evaluated): {result['duplicate_scene_ids']}")
    return lines


def slice_lines(result: dict) -> list[str]:
    """Short summary of the slices beside the full-set means."""
    slices = result.get("slices")
    if not slices:
        return []
    full = result["mean"]
    lines = ["Failure slices (full set in brackets):"]
    thin = slices["thin_openings"]
    if "skipped" in thin:
        lines.append(f"  thin openings: skipped ({thin['skipped']})")
    else:
        for name in ("door", "window"):
            e = thin["per_class"][name]
            lines.append(
                f"  thin {name}s (width <= {thin['q1_width_m']:.3f} m): n={e['num_gt']} "
                f"miss@0.25 {_fmt(e.get('miss@0.25'))} [{_fmt(e.get('full_miss@0.25'))}]"
            )
    for key, label in (("cluttered", "cluttered scenes"), ("low_support", "low-support scenes")):
        s = slices[key]
        if "skipped" in s:
            lines.append(f"  {label}: skipped ({s['skipped']})")
            continue
        lines.append(
            f"  {label}: n={s['num_scenes']} layout F1@0.25 {_fmt(s['mean']['layout'].get('f1@0.25'))} "
            f"[{_fmt(full['layout'].get('f1@0.25'))}], box F1@0.25 {_fmt(s['mean']['boxes'].get('f1@0.25'))} "
            f"[{_fmt(full['boxes'].get('f1@0.25'))}]"
        )
    return lines


def format_report(result: dict) -> str:
    """Input reports, the layout and object tables (SpatialLM's two tables plus Miss), means, slices."""
    parts = [f"Evaluated {result['num_scenes']} scene(s)"] + input_report_lines(result)
    parts.append(class_table(result, result["layout_classes"], "Layouts"))
    parts.append(class_table(result, result["box_classes"], "Objects"))
    means = [["Mean", *(f"F1 @{t:g}" for t in result["settings"]["thresholds"][:2]), "Miss @0.25", "classes"]]
    for kind in ("layout", "boxes"):
        m = result["mean"][kind]
        means.append([kind, *(_fmt(m[metric_key("f1", t)]) for t in result["settings"]["thresholds"][:2]),
                      _fmt(m.get("miss@0.25")), m.get("num_classes_f1@0.25", "")])
    parts.append(ascii_table(means))
    parts += slice_lines(result)
    return "\n".join(parts)


def print_report(result: dict) -> None:
    print(format_report(result))
