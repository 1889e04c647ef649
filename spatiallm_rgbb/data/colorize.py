"""``spatiallm-rgbb colorize``: colour a point cloud with its RGBB code, from a layout or labels.

Command line::

    spatiallm-rgbb colorize --pcd scene.ply --layout scene.txt --out scene_rgbb.ply --png scene.png
    spatiallm-rgbb colorize --pcd scene.ply --labels labels.npy --label_map map.json --out scene_rgbb.ply

Steps: read the cloud (open3d); the groups come from the layout (oracle rules of
:mod:`~spatiallm_rgbb.data.oracle`) or from per-point labels (a ``.npy`` or a PLY property, mapped
by :mod:`~spatiallm_rgbb.data.groups`); optionally SpatialLM's cleanup (labels kept); the output PLY
holds the points with colours = code * 255 and the group ids as property ``rgbb_group``; the PNG
previews the grid-sampled cloud the model will see (host grid 32 m / num_bins, code carried by the
voxel rule). Python: :func:`colorize`.
"""

from __future__ import annotations

import argparse
import io
import os
import sys
import tempfile
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, List, Mapping, Optional, Sequence, Union

import numpy as np

from ..atomic_io import atomic_write_bytes
from ..codes import GROUP_NAMES
from ..layout import Layout
from ..layout.text import read_layout_text
from .groups import GroupLike, default_label_map, labels_to_groups, load_label_map, normalize_class_name, parse_precedence
from .oracle import DEFAULT_BOX_MARGIN, DEFAULT_FLOOR_BAND, oracle_labels
from .ply import cleanup as do_cleanup
from .ply import NonFinitePointsError, read_point_cloud, write_point_cloud
from .preprocess import DEFAULT_NUM_BINS, grid_size_for, preprocess_point_cloud
from .sources import SemanticSource
from .voxel import VOXEL_RULES


@dataclass
class ColorizeReport:
    """What :func:`colorize` did.

    Attributes:
        num_points: points read.
        num_written: points written (after dropping non-finite rows and the optional cleanup).
        num_dropped_nonfinite: rows dropped for non-finite coordinates (only with drop_nonfinite).
        point_counts: points written per group (other, furniture, wall, opening).
        num_voxels: rows the model would get at num_bins.
        voxel_counts: those rows per group.
        out: the PLY written; png: the preview written (or None).
        warnings: layout parse warnings and oracle notes.
    """

    num_points: int
    num_written: int
    num_dropped_nonfinite: int
    point_counts: List[int]
    num_voxels: int
    voxel_counts: List[int]
    out: str
    png: Optional[str]
    warnings: List[str] = field(default_factory=list)

    def summary(self) -> str:
        def fmt(c):
            return ", ".join(f"{GROUP_NAMES[k]} {c[k]}" for k in (1, 2, 3, 0))
        lines = [
            f"read {self.num_points} points; wrote {self.num_written} to {self.out}",
            f"  points per group: {fmt(self.point_counts)}",
            f"  model input: {self.num_voxels} voxels ({fmt(self.voxel_counts)})",
        ]
        if self.num_dropped_nonfinite:
            lines.append(f"  dropped {self.num_dropped_nonfinite} rows with non-finite coordinates")
        if self.png:
            lines.append(f"  preview: {self.png}")
        return "\n".join(lines)


def _same_file(a: Union[str, os.PathLike], b: Union[str, os.PathLike]) -> bool:
    """True when two paths name the same file (also through a symlink or a relative path)."""
    pa, pb = Path(a), Path(b)
    try:
        if pa.exists() and pb.exists():
            return os.path.samefile(pa, pb)
    except OSError:
        pass
    return os.path.realpath(pa) == os.path.realpath(pb)


def check_outputs(inputs: Mapping[str, Optional[str]], outputs: Mapping[str, Optional[str]]) -> None:
    """Refuse an output that is one of the inputs or another output, or whose folder does not exist.

    Args:
        inputs / outputs: {flag name -> path or None}; checked before any work is done.
    """
    outs = [(k, v) for k, v in outputs.items() if v is not None]
    for name, path in outs:
        for in_name, in_path in inputs.items():
            if in_path is not None and _same_file(path, in_path):
                raise ValueError(
                    f"{name} {path!r} is the same file as {in_name} {in_path!r}: refusing to overwrite an input; "
                    "give another output path"
                )
        parent = Path(path).parent
        if not parent.is_dir():
            raise FileNotFoundError(f"{name} {path!r}: its folder {str(parent)!r} does not exist")
        if Path(path).is_dir():
            raise IsADirectoryError(f"{name} {path!r} is a folder; expected a file path")
    for i, (name, path) in enumerate(outs):
        for other_name, other in outs[i + 1:]:
            if _same_file(path, other):
                raise ValueError(f"{name} and {other_name} are the same file {path!r}; give two different paths")


def write_atomically(path: Union[str, os.PathLike], writer: Callable[[str], object]) -> str:
    """Run ``writer(tmp_path)`` into a temporary file, then swap it in over ``path`` atomically.

    For writers that only take a file name (open3d, matplotlib): the file is written in a private
    temporary folder, read back and written with :func:`~spatiallm_rgbb.atomic_io.atomic_write_bytes`,
    so a kill at any moment leaves the old file or the new one, never half of one.
    """
    suffix = Path(path).suffix
    with tempfile.TemporaryDirectory(prefix="rgbb-colorize-") as tmp:
        t = os.path.join(tmp, "out" + suffix)
        writer(t)
        with open(t, "rb") as f:
            data = f.read()
    atomic_write_bytes(path, data)
    return str(path)


def layout_notes(layout: Layout, where: str) -> List[str]:
    """Notices about a layout the oracle can use but that likely is not what the user meant."""
    notes: List[str] = []
    if not layout.entities():
        notes.append(f"{where}: the layout has no walls, doors, windows or boxes: every point is other (black)")
    known = default_label_map()
    unknown = sorted({b.class_name for b in layout.bboxes if normalize_class_name(b.class_name) not in known})
    if unknown:
        notes.append(f"{where}: box classes that are no known SpatialLM / ARKitScenes category: {unknown}; "
                     "coloured as furniture (check the spelling, or pass per-point labels with --label_map)")
    return notes


def _read(pcd: str, label_property: Optional[str], labels: Optional[str], drop_nonfinite: bool):
    """(points, colours, labels, points in the file, rows dropped for non-finite coordinates)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the drop is reported in the summary
        try:
            cloud = read_point_cloud(pcd, label_property=label_property, labels_path=labels,
                                     nonfinite="drop" if drop_nonfinite else "error")
        except NonFinitePointsError as exc:
            # the reader names its Python argument; a colorize user needs the flag
            raise NonFinitePointsError(exc.path, exc.count, exc.total, exc.first_row,
                                       hint="pass --drop_nonfinite") from None
    n_bad = int(cloud.num_nonfinite)
    pts = cloud.points
    return pts, cloud.colors_or_black, cloud.labels, pts.shape[0] + n_bad, n_bad


def _oracle_groups(pts: np.ndarray, source: SemanticSource, prec, floor_band: float):
    layout_path = source.path
    text = read_layout_text(layout_path, "--layout")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # collected as notes below
        lay = Layout.from_text(text, source=layout_path)
        res = oracle_labels(pts, lay, precedence=prec, box_margin=source.box_margin, floor_band=floor_band,
                            where=layout_path)
    nonfinite = [w for w in lay.warnings if "not a finite number" in w.reason]
    if nonfinite:  # the parser skips such a line; its points would silently lose their colour
        shown = "; ".join(f"line {w.line_number}: {w.reason.replace('skipped: ', '')}" for w in nonfinite[:3])
        raise ValueError(
            f"{layout_path}: {len(nonfinite)} entities have NaN / inf numbers ({shown}); every number must be "
            "finite (metres, radians)"
        )
    notes = [f"{layout_path}:{w.line_number}: {w.reason}" for w in lay.warnings]
    notes += layout_notes(lay, layout_path)
    return res.groups, notes + res.warnings, lay


def colorize(
    pcd: str,
    out: str,
    layout: Optional[str] = None,
    labels: Optional[str] = None,
    label_property: Optional[str] = None,
    label_map: Optional[Union[str, Mapping[str, GroupLike]]] = None,
    png: Optional[str] = None,
    num_bins: int = DEFAULT_NUM_BINS,
    precedence: Union[str, Sequence[GroupLike], None] = None,
    voxel_rule: str = "majority",
    cleanup: bool = False,
    drop_nonfinite: bool = False,
    groups_out: Optional[str] = None,
    box_margin: float = DEFAULT_BOX_MARGIN,
    floor_band: float = DEFAULT_FLOOR_BAND,
) -> ColorizeReport:
    """Colour ``pcd`` by its RGBB code and write ``out`` (and ``png``); see the module docstring.

    Every output is written atomically and may not be one of the inputs (checked before any work).

    Args:
        pcd: input point cloud (PLY; colours 0..255).
        out: output PLY (colours = code * 255, property ``rgbb_group``).
        layout: SpatialLM layout text in metres (the oracle source), or
        labels: a side ``.npy`` of per-point labels, or
        label_property: a per-point PLY property holding labels.
        label_map: a JSON file path or a mapping {class name or id -> group or class name}; the
            string ``"groups"`` means integer labels already are group ids.
        png: optional preview PNG.
        num_bins: host num_bins (grid 32 m / num_bins) for the cleanup voxel and the preview.
        precedence: overlap / tie precedence, highest first (``"opening,furniture,wall"``).
        voxel_rule: how a voxel's code is chosen: majority (default), precedence, kept.
        cleanup: apply SpatialLM's cleanup (voxel downsample at the grid size + outlier removal) first.
        drop_nonfinite: drop and count rows with non-finite coordinates instead of failing.
        groups_out: optional ``.npy`` of the written points' group ids.
        box_margin: oracle: metres added to each box's half-extents (see :mod:`.oracle`).
        floor_band: oracle: points this close (m) to the floor level are other (0: off).
    """
    _check_arguments(pcd, out, layout, labels, label_property, label_map, png, groups_out)
    prec = parse_precedence(precedence)
    pts, colors, labs, n, n_bad = _read(pcd, label_property, labels, drop_nonfinite)

    notes: List[str] = []
    lay: Optional[Layout] = None
    if layout is not None:
        groups, notes, lay = _oracle_groups(pts, SemanticSource("layout", layout, box_margin=box_margin), prec,
                                            floor_band)
    else:
        lm = load_label_map(label_map) if isinstance(label_map, str) and label_map != "groups" else label_map
        groups = labels_to_groups(labs, lm, num_points=pts.shape[0], where=labels or f"{pcd}:{label_property}")

    if cleanup:
        cr = do_cleanup(pts, grid_size_for(num_bins), colors=colors, groups=groups, precedence=prec, where=pcd)
        pts, colors, groups = cr.points, cr.colors, cr.groups

    pre = preprocess_point_cloud(pts, colors, groups=groups, num_bins=num_bins, rule=voxel_rule,
                                 precedence=prec, where=pcd)
    _write_outputs(out, groups_out, png, pts, groups, pre,
                   f"{Path(pcd).name}: RGBB input at num_bins={num_bins} (input frame)", lay)
    return ColorizeReport(
        num_points=n,
        num_written=int(pts.shape[0]),
        num_dropped_nonfinite=n_bad,
        point_counts=[int(x) for x in np.bincount(groups, minlength=4)],
        num_voxels=int(pre.point_cloud.shape[0]),
        voxel_counts=[int(x) for x in np.bincount(pre.groups, minlength=4)],
        out=str(out),
        png=png,
        warnings=notes,
    )


def _check_arguments(pcd, out, layout, labels, label_property, label_map, png, groups_out) -> None:
    """Exactly one semantic source, ``--label_map`` only with labels, no output that is an input."""
    sources = [x is not None for x in (layout, labels, label_property)]
    if sum(sources) != 1:
        raise ValueError("give exactly one semantic source: --layout, --labels or --label_property")
    if layout is not None and label_map is not None:
        raise ValueError("--label_map applies to --labels / --label_property, not to --layout")
    inputs = {"--pcd": pcd, "--layout": layout, "--labels": labels,
              "--label_map": label_map if isinstance(label_map, str) and label_map != "groups" else None}
    check_outputs(inputs, {"--out": out, "--png": png, "--groups_out": groups_out})


def _write_outputs(out: str, groups_out: Optional[str], png: Optional[str], pts: np.ndarray, groups: np.ndarray,
                   pre, title: str, lay: Optional[Layout]) -> None:
    """The coloured PLY, the optional groups ``.npy`` and the optional preview PNG, each written atomically."""
    write_atomically(out, lambda t: write_point_cloud(t, pts, groups=groups))
    if groups_out:
        buf = io.BytesIO()
        np.save(buf, groups.astype(np.int64))
        atomic_write_bytes(groups_out, buf.getvalue())
    if png:
        from .preview import render_preprocessed

        write_atomically(png, lambda t: render_preprocessed(t, pre, title=title, layout=lay))


def add_arguments(p: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Add the ``colorize`` options to a parser."""
    p.add_argument("--pcd", required=True, help="input point cloud (PLY)")
    p.add_argument("--out", required=True, help="output PLY: colours = RGBB code * 255, property rgbb_group")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--layout", help="SpatialLM layout .txt in metres (oracle source)")
    src.add_argument("--labels", help="per-point labels .npy (class names or integer ids)")
    src.add_argument("--label_property", help="per-point label property of the PLY")
    p.add_argument("--label_map", help="JSON {class name or id: group or class name}, or 'groups'")
    p.add_argument("--png", help="preview PNG of the model's input (top + oblique view)")
    p.add_argument("--num_bins", type=int, default=DEFAULT_NUM_BINS, help="host num_bins (grid 32 m / num_bins)")
    p.add_argument("--precedence", default="opening,furniture,wall",
                   help="overlap / tie precedence, highest first")
    p.add_argument("--voxel_rule", default="majority", choices=VOXEL_RULES, help="voxel code rule")
    p.add_argument("--cleanup", action="store_true", help="apply SpatialLM's cleanup first (labels kept)")
    p.add_argument("--drop_nonfinite", action="store_true", help="drop and count non-finite rows")
    p.add_argument("--groups_out", help="also save the written points' group ids as .npy")
    p.add_argument("--box_margin", type=float, default=DEFAULT_BOX_MARGIN,
                   help="oracle: metres added to each box's half-extents (scanned surfaces lie just outside boxes)")
    p.add_argument("--floor_band", type=float, default=DEFAULT_FLOOR_BAND,
                   help="oracle: points this close (m) to the floor level are other; 0 turns the floor rule off")
    return p


def register(subparsers) -> argparse.ArgumentParser:
    """Add the ``colorize`` subcommand to an argparse subparsers object; dispatch with :func:`run`."""
    p = subparsers.add_parser("colorize", help="colour a point cloud with its RGBB code (from a layout or labels)",
                              description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_arguments(p)
    p.set_defaults(func=run)
    return p


def run(args: argparse.Namespace) -> int:
    """Run ``colorize`` from parsed arguments; prints a summary; returns 0, or 2 on bad input."""
    try:
        rep = colorize(
            pcd=args.pcd, out=args.out, layout=args.layout, labels=args.labels,
            label_property=args.label_property, label_map=args.label_map, png=args.png,
            num_bins=args.num_bins, precedence=args.precedence, voxel_rule=args.voxel_rule,
            cleanup=args.cleanup, drop_nonfinite=args.drop_nonfinite, groups_out=args.groups_out,
            box_margin=args.box_margin, floor_band=args.floor_band,
        )
    except (ValueError, FileNotFoundError, OSError) as e:
        print(f"spatiallm-rgbb colorize: error: {e}", file=sys.stderr)
        return 2
    for w in rep.warnings:
        print(f"warning: {w}", file=sys.stderr)
    print(rep.summary())
    return 0


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Standalone entry: ``python -m spatiallm_rgbb.data.colorize ...``."""
    p = add_arguments(argparse.ArgumentParser(prog="spatiallm-rgbb colorize", description=__doc__,
                                              formatter_class=argparse.RawDescriptionHelpFormatter))
    return run(p.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
