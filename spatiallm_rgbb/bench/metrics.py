"""The benchmark's columns: a flat summary of one :func:`spatiallm_rgbb.eval.evaluate` result.

Keys (all floats in [0, 1] or None when the evaluated scenes hold nothing of that kind):

* ``wall_f1@0.25`` ... ``window_f1@0.5``: layout F1 per class (SpatialLM protocol: thin-plane 2D IoU);
* ``layout_f1@0.25`` / ``@0.5``: mean over wall, door, window; ``box_f1@0.25`` / ``@0.5``: mean over box classes;
* ``layout_miss@0.25`` / ``box_miss@0.25``: class-mean share of GT elements left unmatched at IoU 0.25;
  ``opening_miss@0.25``: doors and windows pooled;
* slices (not mutually exclusive, boundary ties included): ``thin_recall@0.5`` (GT doors/windows with width <=
  Q1, share matched at 2D IoU 0.5), ``cluttered_box_f1@0.25`` (scenes with furniture count >= Q3),
  ``lowsupport_box_f1@0.25`` (scenes with point count <= Q1);
* ``valid_line_rate``: share of generated non-empty lines that parse as layout entities (added by the runner);
* ``nll_wall`` / ``nll_opening`` / ``nll_door`` / ``nll_box`` / ``nll_all``: teacher-forced held-out next-token
  loss (nats per token) of the ground-truth answer, per kind of layout line (added by the runner; lower is better);
  ``<key>_other_scene``: the same with another test scene's points (the gap says how much a model reads its points);
* ``corr_<key>``: the F1 / miss columns evaluated with ``corrected_distance`` and ``corrected_box_z`` (the official
  plane test is signed, so a parallel wall on one side matches at any distance: a prior scores high there).
"""

from __future__ import annotations

from typing import Any, Dict, Mapping, Optional, Tuple

LAYOUT_CLASSES = ("wall", "door", "window")

# (key, short column label) in table order
METRICS: Tuple[Tuple[str, str], ...] = (
    ("wall_f1@0.25", "Wall F1@.25"),
    ("wall_f1@0.5", "Wall F1@.5"),
    ("door_f1@0.25", "Door F1@.25"),
    ("door_f1@0.5", "Door F1@.5"),
    ("window_f1@0.25", "Win F1@.25"),
    ("window_f1@0.5", "Win F1@.5"),
    ("layout_f1@0.25", "Layout F1@.25"),
    ("layout_f1@0.5", "Layout F1@.5"),
    ("box_f1@0.25", "Box F1@.25"),
    ("box_f1@0.5", "Box F1@.5"),
    ("layout_miss@0.25", "Layout Miss@.25"),
    ("opening_miss@0.25", "Opening Miss@.25"),
    ("box_miss@0.25", "Box Miss@.25"),
)
SLICE_METRICS: Tuple[Tuple[str, str], ...] = (
    ("thin_recall@0.5", "Thin openings: recall@.5 (2D)"),
    ("cluttered_box_f1@0.25", "Cluttered: box F1@.25"),
    ("lowsupport_box_f1@0.25", "Low support: box F1@.25"),
)
NLL_METRICS: Tuple[Tuple[str, str], ...] = (
    ("nll_wall", "NLL wall lines"),
    ("nll_opening", "NLL door/window lines"),
    ("nll_door", "NLL door lines"),
    ("nll_box", "NLL box lines"),
    ("nll_all", "NLL all"),
)
# the same held-out loss with another test scene's point cloud in place of the scene's own (OtherScenePoints):
# the gap to the real pairing is how much a model's answer depends on its point tokens at all
READING_METRICS: Tuple[Tuple[str, str], ...] = (
    ("nll_wall_other_scene", "NLL wall, other scene's points"),
    ("nll_opening_other_scene", "NLL door/window, other scene's points"),
    ("nll_door_other_scene", "NLL door, other scene's points"),
    ("nll_box_other_scene", "NLL box, other scene's points"),
    ("nll_all_other_scene", "NLL all, other scene's points"),
)
CORRECTED_PREFIX = "corr_"
# the corrected-protocol columns (corrected_distance + corrected_box_z), beside the official ones in every table
CORRECTED_METRICS: Tuple[Tuple[str, str], ...] = tuple(
    (CORRECTED_PREFIX + k, label.replace("F1", "F1c").replace("Miss", "Missc")) for k, label in METRICS
)
# metrics where lower is better
LOWER_IS_BETTER = frozenset({"layout_miss@0.25", "opening_miss@0.25", "box_miss@0.25", "nll_wall", "nll_opening",
                             "nll_door", "nll_box", "nll_all"}
                            | {CORRECTED_PREFIX + k for k in ("layout_miss@0.25", "opening_miss@0.25", "box_miss@0.25")})
# the comparisons of the honesty section: corrected F1 first (the constant-answer floor maxes out the official
# wall / layout F1), then the miss rates and the door-line loss
HEADLINE_METRICS = ("corr_wall_f1@0.25", "corr_door_f1@0.25", "corr_window_f1@0.25", "corr_layout_f1@0.25",
                    "corr_box_f1@0.25", "corr_opening_miss@0.25", "nll_door", "nll_opening", "nll_box")


def _get(d: Mapping[str, Any], *path: str) -> Optional[float]:
    cur: Any = d
    for p in path:
        if not isinstance(cur, Mapping) or p not in cur:
            return None
        cur = cur[p]
    return None if cur is None else float(cur)


def summary_metrics(result: Mapping[str, Any]) -> Dict[str, Optional[float]]:
    """The flat benchmark columns (module docstring) from an ``evaluate(...)`` result with slices."""
    out: Dict[str, Optional[float]] = {}
    per_class = result["per_class"]
    for name in LAYOUT_CLASSES:
        for t in ("0.25", "0.5"):
            out[f"{name}_f1@{t}"] = _get(per_class, name, f"f1@{t}")
    for t in ("0.25", "0.5"):
        out[f"layout_f1@{t}"] = _get(result, "mean", "layout", f"f1@{t}")
        out[f"box_f1@{t}"] = _get(result, "mean", "boxes", f"f1@{t}")
    out["layout_miss@0.25"] = _get(result, "mean", "layout", "miss@0.25")
    out["box_miss@0.25"] = _get(result, "mean", "boxes", "miss@0.25")
    gt = sum(int(per_class[n]["num_gt"]) for n in ("door", "window"))
    tp = sum(int(per_class[n]["tp@0.25"]) for n in ("door", "window"))
    out["opening_miss@0.25"] = (gt - tp) / gt if gt else None
    slices = result.get("slices") or {}
    out["thin_recall@0.5"] = _get(slices, "thin_openings", "per_class", "opening", "recall@0.5")
    out["cluttered_box_f1@0.25"] = _get(slices, "cluttered", "mean", "boxes", "f1@0.25")
    out["lowsupport_box_f1@0.25"] = _get(slices, "low_support", "mean", "boxes", "f1@0.25")
    return out
