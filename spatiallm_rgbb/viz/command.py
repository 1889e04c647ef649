"""``spatiallm-rgbb visualize``: look at a cloud, its RGBB code, the ground truth and a prediction in rerun.

    spatiallm-rgbb visualize -p scene.ply -l scene.txt --pred pred.txt              # spawns the rerun viewer
    spatiallm-rgbb visualize -p scene.ply -l scene.txt --save scene.rrd            # or write a recording
    spatiallm-rgbb visualize -p scene.ply --labels labels.npy --label_map map.json --pred pred.txt --headless

Like SpatialLM's visualize.py: -p/--point_cloud, -l/--layout, --radius, --max_points and rerun's own flags
(--save FILE, --spawn, --serve, --headless, --connect ...). Added: --pred (a predicted layout, drawn beside the
ground truth in other colours) and the semantic sources of infer (--labels / --label_property with --label_map,
--masks, --target; without one the -l layout is the oracle source). Everything is in the input frame: the cloud
as read, layouts in metres in the same frame (infer writes its predictions there).

Entities: world/points/original and world/points/rgbb (the cloud in its colours and in its code, toggle either in
the viewer), world/gt/... and world/pred/... (walls as quads, doors / windows as thin boxes on their walls, boxes
as oriented boxes labelled with their class).
"""

from __future__ import annotations

import argparse
import sys
import warnings
from typing import Dict, Optional, Sequence

import numpy as np

from ..cliutils import require
from ..data.oracle import DEFAULT_BOX_MARGIN, oracle_labels
from ..data.ply import read_point_cloud
from ..data.preprocess import DEFAULT_NUM_BINS, grid_size_for
from ..data.sources import SemanticSource, scene_groups
from ..layout import Layout
from ..layout.text import read_layout_text
from .scene import log_cloud, log_layout

APP_ID = "spatiallm_rgbb"


def read_layout(path: str, flag: str) -> Layout:
    """A metric layout file (unparsable lines warn; NaN / inf numbers are refused)."""
    text = read_layout_text(path, flag)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        lay = Layout.from_text(text, source=path)
    bad = [w for w in lay.warnings if "not a finite number" in w.reason]
    if bad:
        raise ValueError(f"{path}: {len(bad)} entities have NaN / inf numbers (line {bad[0].line_number}: "
                         f"{bad[0].reason.replace('skipped: ', '')}); every number must be finite")
    for w in caught:
        print(f"warning: {w.message}", file=sys.stderr)
    return lay


def _source(args: argparse.Namespace) -> SemanticSource:
    given = [k for k in ("labels", "label_property", "masks", "target") if getattr(args, k, None)]
    if len(given) > 1:
        raise ValueError(f"give at most one semantic source, got {', '.join('--' + k for k in given)}")
    if args.label_map is not None and (not given or given[0] not in ("labels", "label_property")):
        raise ValueError("--label_map applies to --labels / --label_property")
    if given:
        kind = given[0]
        return SemanticSource(kind=kind, path=getattr(args, kind) if kind != "label_property" else None,
                              label_map=args.label_map, label_property=args.label_property,
                              target_group=args.target_group)
    if args.layout:
        return SemanticSource(kind="layout", path=args.layout, box_margin=args.box_margin)
    return SemanticSource()


def _subsample(n: int, max_points: int, seed: int = 0) -> np.ndarray:
    if max_points <= 0 or n <= max_points:
        return np.arange(n)
    return np.sort(np.random.default_rng(seed).choice(n, size=max_points, replace=False))


def visualize(args: argparse.Namespace) -> Dict[str, int]:
    """Read the inputs, log them (rerun set up from ``args`` by ``rr.script_setup``); returns {entity: count}."""
    rr = require("rerun", "spatiallm-rgbb visualize", extra="viz")
    if args.radius <= 0 or not np.isfinite(args.radius):
        raise ValueError(f"--radius must be a positive number of metres, got {args.radius}")
    source = _source(args)
    gt = read_layout(args.layout, "--layout") if args.layout else None
    pred = read_layout(args.pred, "--pred") if args.pred else None
    cloud = read_point_cloud(args.point_cloud, label_property=args.label_property,
                             labels_path=args.labels if source.kind == "labels" else None,
                             nonfinite="drop")  # for viewing, NaN / inf rows are dropped with a warning line
    if source.kind == "layout":  # the oracle on the layout read above (its parse warnings already printed)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            res = oracle_labels(cloud.points, gt, precedence=args.precedence, box_margin=source.box_margin,
                                where=args.point_cloud)
        groups, notes = res.groups, res.warnings
    else:
        groups, notes = scene_groups(cloud, source, grid_size_for(args.num_bins), precedence=args.precedence)
    for note in notes:
        print(f"warning: {note}", file=sys.stderr)
    keep = _subsample(len(cloud.points), args.max_points)
    rr.script_setup(args, APP_ID)
    try:
        rr.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        counts = log_cloud(rr, cloud.points[keep], cloud.colors_or_black[keep],
                           None if groups is None else groups[keep], args.radius)
        for role, lay in (("gt", gt), ("pred", pred)):
            if lay is not None:
                counts.update(log_layout(rr, lay, role))
    finally:
        if getattr(args, "save", None) or getattr(args, "stdout", False):
            rr.disconnect()  # flush and close the file / pipe now (rerun 0.21 has no other flush)
        rr.script_teardown(args)
    return counts


def add_arguments(p: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Add the ``visualize`` options (and rerun's own) to a parser."""
    p.add_argument("-p", "--point_cloud", required=True, help="the point cloud (PLY)")
    p.add_argument("-l", "--layout", default=None,
                   help="ground-truth layout .txt in metres (drawn as world/gt; the oracle source without another)")
    p.add_argument("--pred", default=None, help="predicted layout .txt in metres, input frame (drawn as world/pred)")
    p.add_argument("--radius", type=float, default=0.01, help="point radius in metres")
    p.add_argument("--max_points", type=int, default=1_000_000,
                   help="show at most this many points (a seeded uniform subset); 0: all")
    p.add_argument("--num_bins", type=int, default=DEFAULT_NUM_BINS,
                   help="host num_bins: the grid (32 m / num_bins) that lifts masks and targets")
    src = p.add_argument_group("semantic source (at most one; default: the -l layout as oracle)")
    src.add_argument("--labels", default=None, help="per-point labels .npy (class names or integer ids)")
    src.add_argument("--label_property", default=None, help="per-point label property of the PLY")
    src.add_argument("--label_map", default=None, help="JSON {class name or id: group or class name}, or 'groups'")
    src.add_argument("--masks", default=None, help="lifted 2D masks: .npz with point_map, valid, furniture, wall, opening")
    src.add_argument("--target", default=None, help="target-only: .npy point indices / bool mask")
    src.add_argument("--target_group", default="furniture", choices=["furniture", "wall", "opening"],
                     help="the group of a target-only input")
    src.add_argument("--precedence", default="opening,furniture,wall", help="overlap / tie precedence, highest first")
    src.add_argument("--box_margin", type=float, default=DEFAULT_BOX_MARGIN,
                     help="oracle: metres added to each box's half-extents")
    try:
        rr = require("rerun", "spatiallm-rgbb visualize", extra="viz")
    except ImportError:
        p.add_argument("--save", default=None, help="write a .rrd recording (needs spatiallm-rgbb[viz])")
        p.add_argument("--headless", action="store_true", help="do not show a viewer (needs spatiallm-rgbb[viz])")
        return p
    rr.script_add_args(p)
    return p


def register(subparsers) -> argparse.ArgumentParser:
    """Add the ``visualize`` subcommand; dispatch with :func:`run`."""
    p = subparsers.add_parser("visualize", help="view a cloud, its RGBB code, ground truth and prediction in rerun",
                              description=__doc__)
    return add_arguments(p)


def run(args: argparse.Namespace) -> int:
    """Run ``visualize``; prints what was logged; returns 0 (errors reach the CLI's top-level handler)."""
    counts = visualize(args)
    print("logged " + ", ".join(f"{k} ({v})" for k, v in counts.items()))
    return 0


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Standalone entry: ``python -m spatiallm_rgbb.viz.command ...`` (same as ``spatiallm-rgbb visualize``)."""
    from ..cli import main as cli_main

    return cli_main(["visualize", *(sys.argv[1:] if argv is None else argv)])


if __name__ == "__main__":
    sys.exit(main())
