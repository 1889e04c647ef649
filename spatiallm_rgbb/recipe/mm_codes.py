"""The code columns in SpatialLM's own point-cloud path (its collator's ``SpatialLMPlugin``), added at runtime.

SpatialLM's ``SpatialLMPlugin._get_mm_inputs`` reads each PLY (``get_points_and_colors``), optionally augments it
(colour / jitter / elastic, ``do_augmentation``), rotates it about z and scales it about its bounding-box centre,
builds ``{"coord", "color"}`` dicts and calls ``_regularize_point_clouds`` -> ``_preprocess_point_cloud`` per scene:
``PositiveShift``, ``NormalizeColor`` and a train-mode ``GridSample`` (one RANDOM point per voxel) over the keys
``("coord", "color")``, then rows ``[grid, xyz, rgb]``.

:func:`rgbb_plugin_class` subclasses that class (its code is not copied; every step above still runs as SpatialLM
wrote it) and adds, per scene:

1. the points exactly as read, recorded by a pass-through wrapper of the module's ``get_points_and_colors``
   (copied before SpatialLM's in-place augmentation can touch them);
2. their (N, 3) code from the record's semantic source (:mod:`.scene_codes`), computed on those points, i.e.
   before augmentation, and attached to the scene's dict as ``"code"`` row-aligned with ``"coord"`` (SpatialLM's
   augmentations, rotation and scale move points but keep their number and order; a change of count raises);
3. ``"code"`` added to the GridSample's keys, so the voxel keeps the code of the very point whose xyz and colour it
   keeps (the same random index);
4. rows ``[grid, xyz, rgb, code]``: 12 columns, NaN-padded by SpatialLM's own padding, cast by its collator.
"""

from __future__ import annotations

import contextlib
import threading
from typing import Any, Callable, Dict, Iterator, List, Optional, Sequence, Tuple

import numpy as np

from .scene_codes import CodeCache

_ACTIVE = threading.local()


def recording_reader(original: Callable) -> Callable:
    """A pass-through ``get_points_and_colors`` that also appends a copy of what it returns to the active record."""

    def get_points_and_colors(*args: Any, **kwargs: Any):
        points, colors = original(*args, **kwargs)
        record = getattr(_ACTIVE, "record", None)
        if record is not None:
            record.append(np.array(points, dtype=np.float64, copy=True))
        return points, colors

    get_points_and_colors.__wrapped__ = original  # type: ignore[attr-defined]
    get_points_and_colors.__rgbb_recorder__ = True  # type: ignore[attr-defined]
    return get_points_and_colors


@contextlib.contextmanager
def recording(record: List[np.ndarray]) -> Iterator[List[np.ndarray]]:
    """While active, every wrapped read on this thread appends its points (N, 3) to ``record``."""
    previous = getattr(_ACTIVE, "record", None)
    _ACTIVE.record = record
    try:
        yield record
    finally:
        _ACTIVE.record = previous


class _Capture:
    """Wraps SpatialLM's ``Compose`` transform and keeps the dict it returned last (to read its ``code``)."""

    def __init__(self, transform: Callable[[dict], dict]) -> None:
        self.transform = transform
        self.last: Optional[dict] = None

    def __call__(self, data: dict) -> dict:
        self.last = self.transform(data)
        return self.last

    def __getattr__(self, name: str) -> Any:  # ``transforms`` etc. of the wrapped Compose
        if name in ("transform", "last") or name.startswith("__"):
            raise AttributeError(name)
        return getattr(self.transform, name)


def add_code_key(transform: Any) -> int:
    """Add ``"code"`` to the keys of every GridSample inside SpatialLM's ``Compose``; returns how many.

    Raises:
        ValueError: no GridSample found (SpatialLM's transform changed: the code could not follow the voxels).
    """
    found = 0
    for t in getattr(transform, "transforms", []):
        if type(t).__name__ == "GridSample":
            keys = tuple(t.keys)
            if "code" not in keys:
                t.keys = keys + ("code",)
            found += 1
    if not found:
        raise ValueError("SpatialLM's point transform holds no GridSample: the RGBB code cannot follow its voxels "
                         f"(transforms: {[type(t).__name__ for t in getattr(transform, 'transforms', [])]})")
    return found


def rgbb_plugin_class(base: type, cache: CodeCache) -> type:
    """A subclass of SpatialLM's ``SpatialLMPlugin`` that adds the code columns (see the module docstring)."""

    class RGBBSpatialLMPlugin(base):  # type: ignore[misc, valid-type]
        """SpatialLM's plugin, its rows widened to ``[grid, xyz, rgb, code]`` (12 columns)."""

        def __init__(self, *args: Any, **kwargs: Any) -> None:
            super().__init__(*args, **kwargs)
            add_code_key(self.transform)
            self.transform = _Capture(self.transform)
            self._rgbb_cache = cache
            self._rgbb_batch: Optional[Tuple[Sequence[Any], Sequence[str], List[np.ndarray]]] = None

        def _get_mm_inputs(self, batched_messages, point_clouds):
            raw: List[np.ndarray] = []
            self._rgbb_batch = (list(batched_messages), list(point_clouds), raw)
            try:
                with recording(raw):
                    return super()._get_mm_inputs(batched_messages, point_clouds)
            finally:
                self._rgbb_batch = None

        def _regularize_point_clouds(self, point_clouds, **kwargs):
            if self._rgbb_batch is not None:
                attach_codes(point_clouds, *self._rgbb_batch, cache=self._rgbb_cache)
            return super()._regularize_point_clouds(point_clouds, **kwargs)

        def _preprocess_point_cloud(self, point_cloud: dict, **kwargs) -> np.ndarray:
            rows = super()._preprocess_point_cloud(point_cloud, **kwargs)
            out = self.transform.last if isinstance(self.transform, _Capture) else point_cloud
            code = None if out is None else out.get("code")
            if code is None:  # a cloud that came without a recorded read: black
                code = np.zeros((len(rows), 3), dtype=np.float32)
            if len(code) != len(rows):
                raise ValueError(f"RGBB code rows {len(code)} != SpatialLM's point rows {len(rows)} after GridSample")
            return np.concatenate([rows, np.asarray(code, dtype=rows.dtype)], axis=1)

    RGBBSpatialLMPlugin.__qualname__ = f"RGBB{base.__name__}"
    return RGBBSpatialLMPlugin


def attach_codes(point_clouds: Sequence[dict], messages: Sequence[Any], paths: Sequence[str],
                 raw: Sequence[np.ndarray], cache: CodeCache) -> None:
    """Give scene ``i``'s dict its ``"code"`` (N_i, 3), computed on ``raw[i]`` (the points as read).

    Raises:
        ValueError: the number of reads, paths and scenes differ, or a scene's point count changed between the
            read and the GridSample (the code could not stay row-aligned with its points).
    """
    if not (len(point_clouds) == len(raw) == len(paths)):
        raise ValueError(f"RGBB code: {len(point_clouds)} point clouds, {len(raw)} recorded reads, {len(paths)} paths "
                         "in one batch (each record must have exactly one point cloud)")
    for i, cloud in enumerate(point_clouds):
        coord = cloud["coord"]
        if len(coord) != len(raw[i]):
            raise ValueError(f"{paths[i]}: {len(raw[i])} points read but {len(coord)} after SpatialLM's augmentation; "
                             "the RGBB code can only follow augmentations that keep every point")
        cloud["code"] = cache.codes(raw[i], paths[i], messages[i])


__all__ = ["add_code_key", "attach_codes", "recording", "recording_reader", "rgbb_plugin_class"]
