"""Reading the evaluation inputs: metadata CSV, label-mapping TSV and per-scene layout files.

Formats (SpatialLM-Testset):

* metadata CSV: header row with an ``id`` column (others, e.g. ``pcd``, ``layout``, are kept);
  one scene per row; the layout of scene ``ID`` is ``<dir>/ID.txt``. ids are read as text (the
  official script reads them with pandas, which would turn an all-numeric id column into integers
  and drop leading zeros; ids here are used exactly as written).
* label mapping TSV (``benchmark_categories.tsv``): tab-separated with a header; columns
  ``label_from`` (e.g. ``spatiallm59``) and ``label_to`` (e.g. ``spatiallm20``); rows where either
  is empty are skipped. Keys are matched against ``class_name.replace("_", " ")``.
"""

from __future__ import annotations

import csv
import os
from typing import Optional

from ..layout.entities import Layout


def read_metadata(path: str) -> list[dict[str, str]]:
    """Rows of the metadata CSV as dicts (ids stripped of surrounding spaces).

    Raises ``FileNotFoundError`` / ``ValueError`` naming the file, the row and what was expected.
    """
    if not os.path.isfile(path):
        raise FileNotFoundError(f"metadata CSV {path!r} does not exist")
    with open(path, newline="", encoding="utf-8") as fh:
        reader = csv.DictReader(fh)
        if reader.fieldnames is None or "id" not in [f.strip() for f in reader.fieldnames]:
            raise ValueError(f"metadata CSV {path!r} needs an 'id' column; header is {reader.fieldnames}")
        rows = []
        for number, row in enumerate(reader, start=2):
            row = {(k or "").strip(): (v or "") for k, v in row.items()}
            scene_id = row["id"].strip()
            if not scene_id:
                raise ValueError(f"metadata CSV {path!r} row {number}: empty scene id")
            row["id"] = scene_id
            rows.append(row)
    if not rows:
        raise ValueError(f"metadata CSV {path!r} lists no scenes")
    return rows


def read_label_mapping(path: str, label_from: str = "spatiallm59", label_to: str = "spatiallm20") -> dict[str, str]:
    """``{from_name: to_name}`` from a tab-separated mapping file (rows with an empty side skipped)."""
    if not os.path.isfile(path):
        raise FileNotFoundError(f"label mapping file {path!r} does not exist")
    mapping: dict[str, str] = {}
    with open(path, newline="", encoding="utf-8") as fh:
        reader = csv.DictReader(fh, delimiter="\t")
        columns = reader.fieldnames or []
        for name in (label_from, label_to):
            if name not in columns:
                raise ValueError(f"label mapping {path!r} has no column {name!r}; columns are {columns}")
        for row in reader:
            src, dst = row[label_from], row[label_to]
            if src is None or dst is None or src == "" or dst == "":
                continue
            mapping[src] = dst
    return mapping


def load_layout(path: str) -> Optional[Layout]:
    """Parse ``path`` (warnings collected on the layout, not emitted); ``None`` when the file is absent."""
    if not os.path.isfile(path):
        return None
    return Layout.from_file(path, warn=False)
