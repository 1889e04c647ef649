"""SpatialLM-protocol evaluation: F1/Miss per class, controllability, failure slices, plots."""

from .controllability import evaluate_controllability
from .iou import box_iou_3d, box_iou_matrix, plane_iou_2d, plane_iou_matrix, with_minimum_scale
from .matching import EvalTuple, match
from .metrics import run_evaluation, summarize
from .pipeline import evaluate
from .slices import compute_slices

__all__ = [
    "evaluate", "run_evaluation", "summarize", "evaluate_controllability", "compute_slices",
    "box_iou_3d", "box_iou_matrix", "plane_iou_2d", "plane_iou_matrix", "with_minimum_scale",
    "EvalTuple", "match",
]
