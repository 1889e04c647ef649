"""JSON artefacts of the benchmark, written crash-safely with :mod:`spatiallm_rgbb.atomic_io`."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from ..atomic_io import atomic_write_json, atomic_write_text


def _plain(o: Any) -> Any:
    """``o`` with numpy scalars / arrays / paths made JSON types and NaN / inf floats as None (strict JSON)."""
    if isinstance(o, dict):
        return {str(k): _plain(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_plain(v) for v in o]
    if isinstance(o, np.ndarray):
        return _plain(o.tolist())
    if isinstance(o, (np.integer,)):
        return int(o)
    if isinstance(o, (np.floating, float)):
        v = float(o)
        return v if math.isfinite(v) else None
    if isinstance(o, (np.bool_,)):
        return bool(o)
    if isinstance(o, Path):
        return str(o)
    return o


def write_json(path: Path, data: Any) -> Path:
    """Write ``data`` as indented JSON to ``path`` atomically (parent folders created; NaN -> null)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    return atomic_write_json(path, _plain(data))


def write_text(path: Path, text: str) -> Path:
    """Write ``text`` to ``path`` atomically (parent folders created)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    return atomic_write_text(path, text)
