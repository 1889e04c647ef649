"""Semantic-source files -> per-point groups of one scene (what ``infer`` / ``visualize`` read beside a cloud).

One scene has at most one source (:class:`SemanticSource`):

* ``labels``: a per-point labels ``.npy`` (class names or ids; a label map JSON or ``"groups"``), read with the
  cloud by :func:`spatiallm_rgbb.data.ply.read_point_cloud`; ``label_property``: a per-point PLY property;
* ``layout``: a metric layout ``.txt`` in the cloud's frame, coloured by the oracle (:mod:`.oracle`);
* ``masks``: an ``.npz`` of 2D masks lifted through aligned point maps: ``point_map`` (V, H, W, 3) metres, optional
  ``valid`` (V, H, W), ``furniture`` / ``wall`` / ``opening`` (V, H, W) bool, ``image`` (V, H, W, 3); the views are
  fused on a voxel grid and each cloud point takes the lifted group of its voxel (none: other);
* ``target``: an ``.npy`` of point indices or an (N,) bool mask, or an ``.npz`` with ``point_map`` (H, W, 3),
  ``mask`` (H, W), optional ``valid``: the target's points get ``target_group``, the rest black.

:func:`scene_groups` dispatches; every reader raises ValueError / FileNotFoundError naming the file.
"""

from __future__ import annotations

import os
import warnings
from dataclasses import dataclass
from typing import Any, Dict, List, Optional, Sequence, Tuple

import numpy as np

from .groups import labels_to_groups, load_label_map
from .lift import View, lift_views
from ..layout.text import read_layout_text
from .oracle import DEFAULT_BOX_MARGIN, oracle_from_text
from .target import target_groups_from_indices, target_groups_from_point_map
from .voxel import voxel_lookup

SOURCE_KINDS: Tuple[str, ...] = ("labels", "label_property", "layout", "masks", "target")
#: file extensions of each file-backed kind, in the order they are looked for beside a cloud
SOURCE_EXTENSIONS: Dict[str, Tuple[str, ...]] = {
    "labels": (".npy",), "layout": (".txt",), "masks": (".npz",), "target": (".npy", ".npz"),
}
_MASK_ARRAYS = ("point_map", "valid", "furniture", "wall", "opening", "image")


@dataclass
class SemanticSource:
    """One scene's semantic source.

    Attributes:
        kind: one of :data:`SOURCE_KINDS`, or None (every point black).
        path: the file (for ``label_property``: unused).
        label_map: for labels: a JSON path, a mapping, or ``"groups"``.
        label_property: the PLY property name for ``kind == "label_property"``.
        target_group: the active group of a target-only input.
        box_margin: for ``layout``: metres added to each box half-extent by the oracle (the commands'
            ``--box_margin``; validated where the oracle reads it, :func:`~spatiallm_rgbb.data.oracle.oracle_labels`).
    """

    kind: Optional[str] = None
    path: Optional[str] = None
    label_map: Any = None
    label_property: Optional[str] = None
    target_group: str = "furniture"
    box_margin: float = DEFAULT_BOX_MARGIN


def source_file_for(folder: str, kind: str, cloud_path: str) -> str:
    """The ``<cloud stem>.<ext>`` file of ``kind`` in ``folder`` for one cloud of a folder input.

    Raises:
        FileNotFoundError: the folder holds no such file (names every candidate).
    """
    stem = os.path.splitext(os.path.basename(cloud_path))[0]
    candidates = [os.path.join(folder, stem + ext) for ext in SOURCE_EXTENSIONS[kind]]
    for c in candidates:
        if os.path.isfile(c):
            return c
    raise FileNotFoundError(f"--{kind}: no {' or '.join(candidates)} for {cloud_path}")


def load_npz(path: str) -> Dict[str, np.ndarray]:
    """All arrays of a plain (no pickled objects) ``.npz`` archive."""
    if not os.path.isfile(path):
        raise FileNotFoundError(f"file not found: {path}")
    try:
        with np.load(path, allow_pickle=False) as data:
            return {k: data[k] for k in data.files}
    except (ValueError, OSError, EOFError) as exc:
        raise ValueError(f"{path}: not a readable npz archive ({exc})") from None
    except Exception as exc:  # zipfile.BadZipFile and friends from a truncated archive
        raise ValueError(f"{path}: not a readable npz archive ({type(exc).__name__}: {exc})") from None


def _mask_views(path: str, arrays: Dict[str, np.ndarray]) -> List[View]:
    if "point_map" not in arrays:
        raise ValueError(f"{path}: a masks archive needs 'point_map' (V, H, W, 3); it has {sorted(arrays)}")
    if arrays["point_map"].ndim == 3:
        arrays = {k: v[None] for k, v in arrays.items()}
    pm = arrays["point_map"]
    if pm.ndim != 4 or pm.shape[-1] != 3:
        raise ValueError(f"{path}: point_map must have shape (V, H, W, 3) or (H, W, 3), got {pm.shape}")
    unknown = sorted(set(arrays) - set(_MASK_ARRAYS))
    if unknown:
        raise ValueError(f"{path}: unknown arrays {unknown}; expected {', '.join(_MASK_ARRAYS)}")
    for k in _MASK_ARRAYS[1:]:
        if k in arrays and tuple(arrays[k].shape[:3]) != tuple(pm.shape[:3]):
            raise ValueError(f"{path}: {k!r} has shape {arrays[k].shape}, expected (V, H, W) = {pm.shape[:3]}")
    extras = [k for k in _MASK_ARRAYS[1:] if k in arrays]
    return [View(point_map=pm[v], **{k: arrays[k][v] for k in extras}, name=f"{path} view {v}")
            for v in range(pm.shape[0])]


def lifted_groups(points: np.ndarray, path: str, voxel_size: float, precedence=None) -> Tuple[np.ndarray, List[str]]:
    """(N,) groups of ``points`` from an npz of views lifted on a grid of ``voxel_size`` metres, and notes."""
    views = _mask_views(path, load_npz(path))
    lift = lift_views(views, voxel_size=voxel_size, precedence=precedence)
    query = np.floor(np.asarray(points, dtype=np.float64) / voxel_size).astype(np.int64)
    groups = voxel_lookup(lift.voxels, np.asarray(lift.groups, dtype=np.int64), query, 0)
    hit = voxel_lookup(lift.voxels, np.ones(len(lift.voxels), dtype=bool), query, False)
    notes = [] if hit.all() else [
        f"{path}: {int((~hit).sum())} of {len(hit)} points lie in no lifted voxel ({voxel_size} m) and stay black"
    ]
    return groups, notes


def target_groups(points: np.ndarray, path: str, group: str, voxel_size: float) -> np.ndarray:
    """(N,) target-only groups from an ``.npy`` of indices / bool mask or an ``.npz`` point map + mask."""
    n = int(np.asarray(points).shape[0])
    if path.endswith(".npz"):
        arrays = load_npz(path)
        missing = [k for k in ("point_map", "mask") if k not in arrays]
        if missing:
            raise ValueError(f"{path}: a target archive needs 'point_map' and 'mask'; missing {missing}")
        try:
            return target_groups_from_point_map(points, arrays["point_map"], arrays["mask"], arrays.get("valid"),
                                                voxel_size=voxel_size, group=group)
        except ValueError as exc:
            raise ValueError(f"{path}: {exc}") from None
    if not os.path.isfile(path):
        raise FileNotFoundError(f"target file not found: {path}")
    try:
        idx = np.load(path, allow_pickle=False)
    except (ValueError, OSError, EOFError) as exc:
        raise ValueError(f"{path}: not a readable .npy array ({exc})") from None
    if idx.ndim != 1:
        raise ValueError(f"{path}: target must be a 1-D array of point indices or an (N,) bool mask, got shape "
                         f"{idx.shape}")
    if idx.dtype == bool and idx.shape[0] != n:
        raise ValueError(f"{path}: target mask has {idx.shape[0]} entries for {n} points")
    try:
        return target_groups_from_indices(n, idx, group)
    except (ValueError, TypeError) as exc:
        raise ValueError(f"{path}: {exc}") from None


def _layout_groups(points: np.ndarray, path: str, precedence, box_margin: float) -> Tuple[np.ndarray, List[str]]:
    text = read_layout_text(path, "--layout")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        res = oracle_from_text(points, text, source=path, precedence=precedence, box_margin=box_margin)
    return res.groups, list(res.warnings)


def scene_groups(cloud, source: SemanticSource, voxel_size: float, precedence=None) -> Tuple[Optional[np.ndarray], List[str]]:
    """(N,) int64 group ids of a read cloud (``CloudData``) from its source; ``(None, [])`` for no source.

    Args:
        cloud: has ``points`` (N, 3) metres, ``labels`` (read labels or None) and ``path``.
        voxel_size: metres, the lifting / target association grid (the host's grid size).

    Returns:
        ``(groups, notes)``; notes are warnings to show (layout parse problems, unlifted points).
    """
    pts = cloud.points
    where = source.path or getattr(cloud, "path", None) or "point cloud"
    if source.kind is None:
        return None, []
    if source.kind in ("labels", "label_property"):
        lm = source.label_map
        if isinstance(lm, str) and lm != "groups":
            lm = load_label_map(lm)
        if cloud.labels is None:
            raise ValueError(f"{where}: no labels were read")
        return labels_to_groups(cloud.labels, lm, num_points=pts.shape[0], where=where), []
    if source.kind == "layout":
        return _layout_groups(pts, source.path, precedence, source.box_margin)
    if source.kind == "masks":
        return lifted_groups(pts, source.path, voxel_size, precedence)
    if source.kind == "target":
        return target_groups(pts, source.path, source.target_group, voxel_size), []
    raise ValueError(f"unknown semantic source kind {source.kind!r}; expected one of {SOURCE_KINDS}")


__all__: Sequence[str] = [
    "SOURCE_EXTENSIONS",
    "SOURCE_KINDS",
    "SemanticSource",
    "lifted_groups",
    "load_npz",
    "scene_groups",
    "source_file_for",
    "target_groups",
]
