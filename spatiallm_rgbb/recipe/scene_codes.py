"""Per-point codes of one training record of SpatialLM's dataset, before any augmentation.

A record of ``create_dataset``'s ShareGPT json has a human turn with ``<point_cloud>``, a gpt turn
``<|layout_s|>{layout}<|layout_e|>`` (SpatialLM's language, metres, the frame of the PLY) and
``point_clouds: ["pcd/<id>.ply"]``. The groups of its points (0 other, 1 furniture, 2 wall, 3 opening) come from

* ``oracle``: :func:`spatiallm_rgbb.data.oracle.oracle_labels` on the gpt turn's layout (less the boxes SpatialLM
  drops from the target) and the points as read;
* ``labels``: ``<dataset>/labels/<id>.npy`` beside ``<dataset>/pcd/<id>.ply`` (one group id 0..3 or one class name
  per point, in the PLY's vertex order);
* ``none``: every point other (a black code).

:func:`groups_to_codes` then gives the (N, 3) code. Everything here is numpy; no SpatialLM import.
"""

from __future__ import annotations

import os
from collections import OrderedDict
from pathlib import Path
from typing import Dict, Optional, Sequence, Tuple

import numpy as np

from ..codes import groups_to_codes
from ..data.groups import labels_to_groups
from ..data.ply import load_labels

LAYOUT_S = os.environ.get("LAYOUT_S_PLACEHOLDER", "<|layout_s|>")
LAYOUT_E = os.environ.get("LAYOUT_E_PLACEHOLDER", "<|layout_e|>")


def layout_text_of(messages: Sequence[Dict[str, str]], where: str) -> str:
    """The layout between ``<|layout_s|>`` and ``<|layout_e|>`` of the first message holding both.

    Raises:
        ValueError: no message holds a layout (named with ``where``).
    """
    for message in messages:
        content = message.get("content", "") if isinstance(message, dict) else ""
        if LAYOUT_S in content and LAYOUT_E in content:
            start = content.index(LAYOUT_S) + len(LAYOUT_S)
            return content[start:content.index(LAYOUT_E)]
    raise ValueError(f"{where}: no turn holds a layout between {LAYOUT_S} and {LAYOUT_E} (the oracle needs the "
                     "gpt turn create_dataset writes)")


def labels_path_for(pcd_path: str) -> Path:
    """``<dataset>/labels/<id>.npy`` for ``<dataset>/pcd/<id>.ply``."""
    p = Path(pcd_path)
    return p.parent.parent / "labels" / (p.stem + ".npy")


def oracle_groups_from_text(points: np.ndarray, text: str, where: str,
                            box_margin: Optional[float] = None) -> np.ndarray:
    """(N,) int64 oracle groups of ``points`` (N, 3) metres from SpatialLM layout text in metres.

    The text is parsed strictly: a line the parser cannot read raises (naming ``where`` and the line), since the
    model would silently train on codes that miss that entity. Boxes SpatialLM drops from the target (at most 100
    points inside the box grown by 0.15 m, :func:`spatiallm_rgbb.data.augment.drop_sparse_boxes`, counted here on
    the points as read) colour nothing, so the code never names furniture the target does not hold.
    """
    from ..data.augment import drop_sparse_boxes
    from ..data.oracle import oracle_labels
    from ..layout import Layout

    layout = drop_sparse_boxes(Layout.from_text(text, source=where, strict=True), points)
    kwargs = {} if box_margin is None else {"box_margin": float(box_margin)}
    return oracle_labels(points, layout, where=where, **kwargs).groups


def labels_groups(pcd_path: str, num_points: int) -> np.ndarray:
    """(num_points,) int64 groups from the labels file beside the record's PLY.

    Raises:
        FileNotFoundError: no labels file (named). ValueError: wrong length or unknown values (named).
    """
    path = labels_path_for(pcd_path)
    if not path.is_file():
        raise FileNotFoundError(f"{pcd_path}: semantic_source 'labels' needs {path} (one group id 0..3 or class name "
                                "per point of the PLY)")
    arr = load_labels(path, num_points=num_points)
    return labels_to_groups(arr, label_map=None if arr.dtype.kind in "USO" else "groups", num_points=num_points,
                            where=str(path))


def scene_groups(source: str, points: np.ndarray, pcd_path: str, messages: Sequence[Dict[str, str]],
                 box_margin: Optional[float] = None) -> np.ndarray:
    """(N,) int64 groups of one record's points (N, 3) metres, as read from its PLY (before augmentation)."""
    if source == "none":
        return np.zeros(len(points), dtype=np.int64)
    if source == "labels":
        return labels_groups(pcd_path, len(points))
    if source == "oracle":
        return oracle_groups_from_text(points, layout_text_of(messages, pcd_path), pcd_path, box_margin)
    raise ValueError(f"semantic_source must be oracle, labels or none, got {source!r}")


class CodeCache:
    """Groups per (PLY path, modification time, layout text): a record's code is the same every epoch.

    At most ``size`` scenes are kept (least recently used dropped first).
    """

    def __init__(self, source: str, box_margin: Optional[float] = None, size: int = 256) -> None:
        self.source, self.box_margin, self.size = source, box_margin, int(size)
        self._store: "OrderedDict[Tuple[str, float, int, str], np.ndarray]" = OrderedDict()

    def codes(self, points: np.ndarray, pcd_path: str, messages: Sequence[Dict[str, str]]) -> np.ndarray:
        """(N, 3) float32 codes of the record's points (N, 3) metres as read."""
        text = layout_text_of(messages, pcd_path) if self.source == "oracle" else ""
        try:
            mtime = os.path.getmtime(pcd_path)
        except OSError:
            mtime = -1.0
        key = (str(pcd_path), mtime, len(points), text)
        groups = self._store.get(key)
        if groups is None:
            groups = scene_groups(self.source, points, pcd_path, messages, self.box_margin)
            self._store[key] = groups
            while len(self._store) > self.size:
                self._store.popitem(last=False)
        else:
            self._store.move_to_end(key)
        return np.asarray(groups_to_codes(groups), dtype=np.float32)


__all__ = ["CodeCache", "labels_groups", "labels_path_for", "layout_text_of", "oracle_groups_from_text",
           "scene_groups"]
