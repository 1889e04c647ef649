"""``eval`` and ``control-eval`` subcommands for the ``spatiallm-rgbb`` console script.

Wire with::

    from spatiallm_rgbb.eval import command
    command.register(subparsers)                  # adds "eval", sets func=command.run
    command.register_controllability(subparsers)  # adds "control-eval", sets func=command.run_controllability
    ...
    return args.func(args)
"""

from __future__ import annotations

import argparse
import os
import sys

from ..atomic_io import atomic_write_json
from ..layout.categories import CATEGORY_SETS
from .inputs import check_output_file, check_output_folder, check_threshold

#: what a command reports as bad input (exit code 2, one ``error:`` line) rather than a traceback
BAD_INPUT_ERRORS: tuple[type[BaseException], ...] = (OSError, ValueError, TypeError)


def _error(command: str, exc: BaseException) -> int:
    """Print the one-line ``error:`` message of ``exc`` for ``command``; returns exit code 2."""
    message = " ".join(str(exc).split()) or type(exc).__name__
    print(f"spatiallm-rgbb {command}: error: {message}", file=sys.stderr)
    return 2


def _classes(value: list[str] | None):
    if not value:
        return None
    if len(value) == 1 and value[0] in CATEGORY_SETS:
        return CATEGORY_SETS[value[0]]
    return value


def register(subparsers) -> argparse.ArgumentParser:
    """Add the ``eval`` subcommand to an argparse ``subparsers`` object; returns its parser."""
    p = subparsers.add_parser(
        "eval",
        help="SpatialLM-protocol evaluation (per-class F1 @0.25/@0.5, Miss@0.25)",
        description="Evaluate predicted layouts against ground truth exactly as SpatialLM's eval.py does.",
    )
    p.add_argument("--metadata", required=True, help="metadata CSV with an 'id' column (SpatialLM test.csv)")
    p.add_argument("--gt_dir", required=True, help="folder of ground-truth <id>.txt layouts")
    p.add_argument("--pred_dir", required=True, help="folder of predicted <id>.txt layouts")
    p.add_argument("--label_mapping", default=None, help="TSV label mapping (benchmark_categories.tsv)")
    p.add_argument("--label_from", default="spatiallm59", help="source-name column of the label mapping")
    p.add_argument("--label_to", default="spatiallm20", help="target-name column of the label mapping")
    p.add_argument("--box_classes", nargs="+", default=None,
                   help="box classes to evaluate, or one of " + ", ".join(CATEGORY_SETS))
    p.add_argument("--json", default=None, help="write the full result as JSON here")
    p.add_argument("--corrected_distance", action="store_true",
                   help="use |plane distance| (the official test is signed)")
    p.add_argument("--corrected_box_z", action="store_true",
                   help="use true z intervals for box IoU (the official bbox package shifts them by h/2)")
    p.add_argument("--plot_dir", default=None,
                   help="also write f1_vs_iou.png here (evaluates thresholds 0.05..0.95 as well)")
    p.add_argument("--quiet", action="store_true", help="print nothing but errors")
    p.set_defaults(func=run)
    return p


def run(args: argparse.Namespace) -> int:
    """Run the ``eval`` subcommand; returns the process exit code (0 ok, 2 bad input).

    The output paths (``--json``, ``--plot_dir``) are checked before the work; the JSON is written
    atomically (a kill leaves the old file or the new one, never half of it).
    """
    from .metrics import DEFAULT_THRESHOLDS
    from .pipeline import evaluate
    from .report import print_report

    thresholds = list(DEFAULT_THRESHOLDS)
    if getattr(args, "plot_dir", None):
        thresholds += [round(t, 2) for t in (0.05 * k for k in range(1, 20)) if round(t, 2) not in thresholds]
    try:
        check_output_file(args.json, "--json")
        check_output_folder(getattr(args, "plot_dir", None), "--plot_dir")
        result = evaluate(
            args.metadata, args.gt_dir, args.pred_dir,
            label_mapping=args.label_mapping, label_from=args.label_from, label_to=args.label_to,
            corrected_distance=args.corrected_distance, corrected_box_z=getattr(args, "corrected_box_z", False),
            box_classes=_classes(getattr(args, "box_classes", None)), thresholds=thresholds, verbose=False,
        )
        if args.json:
            atomic_write_json(args.json, result, indent=2)
        if getattr(args, "plot_dir", None):
            from .plots import plot_f1_vs_iou

            os.makedirs(args.plot_dir, exist_ok=True)
            plot_f1_vs_iou(result, os.path.join(args.plot_dir, "f1_vs_iou.png"))
    except BAD_INPUT_ERRORS as exc:
        return _error("eval", exc)
    if not getattr(args, "quiet", False):
        print_report(result)  # after the files: a closed stdout (| head) loses only the printout
    return 0


def register_controllability(subparsers) -> argparse.ArgumentParser:
    """Add the ``control-eval`` subcommand; returns its parser."""
    p = subparsers.add_parser(
        "control-eval",
        help="target-only controllability over an intensity sweep",
        description="Hit-rate, target-only success, delta-FP and precision drop per injection intensity.",
    )
    p.add_argument("--pred_root", required=True, help="folder with one sub-folder of <id>.txt per intensity")
    p.add_argument("--target_dir", required=True, help="folder of <id>.txt files holding the single target Bbox")
    p.add_argument("--gt_dir", default=None, help="optional full ground truth (for FP/precision against all objects)")
    p.add_argument("--intensities", nargs="+", type=float, default=[1.0, 0.75, 0.5, 0.25],
                   help="injection intensities of the sweep (one prediction sub-folder each)")
    p.add_argument("--reference", type=float, default=1.0, help="intensity the deltas are measured against")
    p.add_argument("--iou", type=float, default=0.25, help="IoU threshold for a hit, in (0, 1]")
    p.add_argument("--any_class", action="store_true", help="a hit may have any class")
    p.add_argument("--label_mapping", default=None, help="TSV label mapping (benchmark_categories.tsv)")
    p.add_argument("--label_from", default="spatiallm59", help="source-name column of the label mapping")
    p.add_argument("--label_to", default="spatiallm20", help="target-name column of the label mapping")
    p.add_argument("--json", default=None, help="write the full result as JSON here")
    p.add_argument("--plot", default=None, help="write the control-strength curve PNG here")
    p.set_defaults(func=run_controllability)
    return p


def run_controllability(args: argparse.Namespace) -> int:
    """Run the ``control-eval`` subcommand; returns the exit code (0 ok, 2 bad input).

    ``--iou`` must lie in (0, 1]; ``--json`` and ``--plot`` are checked before the work and the JSON
    is written atomically.
    """
    from .controllability import evaluate_controllability, format_controllability

    try:
        check_threshold(args.iou, "--iou")
        check_output_file(args.json, "--json")
        check_output_file(args.plot, "--plot")
        result = evaluate_controllability(
            args.pred_root, args.target_dir, intensities=args.intensities, gt_dir=args.gt_dir,
            label_mapping=args.label_mapping, label_from=args.label_from, label_to=args.label_to,
            iou_threshold=args.iou, same_class=not args.any_class, reference=args.reference,
        )
        if args.json:
            atomic_write_json(args.json, result, indent=2)
        if args.plot:
            from .plots import plot_control_curve

            plot_control_curve(result, args.plot)
    except BAD_INPUT_ERRORS as exc:
        return _error("control-eval", exc)
    print(format_controllability(result))  # after the files (see run)
    return 0
