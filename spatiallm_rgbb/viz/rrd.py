"""Read a written ``.rrd`` back: which entities it holds and how many instances each logged.

Works with rerun-sdk 0.21 (SpatialLM's pin: ``rerun.dataframe.load_recording``) and with the newest releases
(``rerun.chunk.RrdReader``).
"""

from __future__ import annotations

import os
from typing import Dict, Union

from ..cliutils import require

PathLike = Union[str, os.PathLike]


def _count(value) -> int:
    """Instances in one cell: a list-like of rows (or a nested list of one batch), 0 for null."""
    if value is None:
        return 0
    if isinstance(value, (list, tuple)):
        return len(value)
    try:
        return len(value)
    except TypeError:
        return 1


def _read_chunks(rr, path: str) -> Dict[str, Dict[str, int]]:
    out: Dict[str, Dict[str, int]] = {}
    for chunk in rr.chunk.RrdReader(path).stream():
        entity = chunk.entity_path.lstrip("/")
        batch = chunk.to_record_batch()
        for name, column in zip(batch.schema.names, batch.columns):
            if ":" not in name or name.startswith(("rerun.", "log_", "RowId")):
                continue
            comp = name.split(":")[-1]
            n = sum(_count(v) for v in column.to_pylist())
            slot = out.setdefault(entity, {})
            slot[comp] = max(slot.get(comp, 0), n)
    return out


def _read_dataframe(rr, path: str) -> Dict[str, Dict[str, int]]:
    rec = rr.dataframe.load_recording(path)
    out: Dict[str, Dict[str, int]] = {}
    table = rec.view(index="log_time", contents="/**").select_static().read_all()
    for name, column in zip(table.schema.names, table.columns):
        if ":" not in name:
            continue
        entity, comp = name.split(":", 1)
        n = sum(_count(v) for v in column.to_pylist())
        out.setdefault(entity.lstrip("/"), {})[comp.split(".")[-1].split(":")[-1]] = n
    return out


def read_rrd(path: PathLike) -> Dict[str, Dict[str, int]]:
    """{entity path (no leading slash) -> {component name -> instances}} of the static data in ``path``.

    Component names are the short ones (``Position3D``, ``positions``, ``HalfSize3D``, ``half_sizes`` ...,
    depending on the rerun version); use :func:`entity_counts` for one number per entity.
    """
    rr = require("rerun", "reading a rerun recording", extra="viz")
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"rerun recording not found: {path}")
    if hasattr(rr, "chunk") and hasattr(rr.chunk, "RrdReader"):
        return _read_chunks(rr, path)
    require("rerun.dataframe", "reading a rerun recording", extra="viz")
    return _read_dataframe(rr, path)


def entity_counts(path: PathLike) -> Dict[str, int]:
    """{entity path -> instances}: the largest component count of each entity (points, boxes, mesh vertices)."""
    return {e: max(c.values()) if c else 0 for e, c in read_rrd(path).items()}
