"""Reading the evaluation inputs: metadata CSV, label-mapping TSV and per-scene layout files.

Formats (SpatialLM-Testset):

* metadata CSV: header row with an ``id`` column (others, e.g. ``pcd``, ``layout``, are kept);
  one scene per row; the layout of scene ``ID`` is ``<dir>/ID.txt``. ids are read as text (the
  official script reads them with pandas, which would turn an all-numeric id column into integers
  and drop leading zeros; ids here are used exactly as written).
* label mapping TSV (``benchmark_categories.tsv``): tab-separated with a header; columns
  ``label_from`` (e.g. ``spatiallm59``) and ``label_to`` (e.g. ``spatiallm20``); rows where either
  is empty are skipped. Keys are matched against ``class_name.replace("_", " ")``.

Checks (all raise before any scene is evaluated, naming the argument and the value):

* a folder argument (``gt_dir``, ``pred_dir``, ``target_dir``) must exist and be a folder
  (``FileNotFoundError`` / ``NotADirectoryError``);
* a scene id must stay inside its folder: ``<dir>/<id>.txt`` is resolved lexically (``..`` and
  absolute ids are refused with ``ValueError``; symlinks inside the folder are followed as usual);
* an IoU threshold must be a finite number in (0, 1] (``ValueError``);
* an output file's folder must exist and the path must not be a folder (checked before the work).
"""

from __future__ import annotations

import csv
import io
import math
import os
from typing import Iterable, Optional

from ..layout.scene import Layout


def check_folder(path: str, what: str) -> str:
    """``path`` if it is an existing folder; else ``FileNotFoundError`` / ``NotADirectoryError``
    naming ``what`` (e.g. ``"pred_dir"``) and the path."""
    if path is None or (isinstance(path, str) and not path.strip()):
        raise ValueError(f"{what} is empty; expected a folder of <scene_id>.txt layouts")
    path = os.fspath(path)
    if not os.path.exists(path):
        raise FileNotFoundError(f"{what} {path!r} does not exist")
    if not os.path.isdir(path):
        raise NotADirectoryError(f"{what} {path!r} is not a folder")
    return path


def scene_file(folder: str, scene_id: str, what: str) -> str:
    """``<folder>/<scene_id>.txt``; ``ValueError`` when the id is empty, holds a NUL byte or
    resolves (lexically) outside ``folder`` (``../x``, an absolute path)."""
    if not isinstance(scene_id, str) or not scene_id or "\x00" in scene_id:
        raise ValueError(f"scene id {scene_id!r} is not a usable file name (in {what} {folder!r})")
    path = os.path.join(folder, f"{scene_id}.txt")
    root = os.path.abspath(folder)
    resolved = os.path.abspath(path)
    if os.path.isabs(scene_id) or os.path.commonpath([root, resolved]) != root or resolved == root:
        raise ValueError(
            f"scene id {scene_id!r} resolves to {resolved!r}, outside {what} {folder!r}; ids must name files inside it"
        )
    return path


def check_threshold(value: object, what: str = "IoU threshold") -> float:
    """``float(value)`` when it is a finite number in (0, 1]; else ``ValueError`` naming ``what``."""
    if isinstance(value, bool):
        raise ValueError(f"{what} must be a number in (0, 1], got {value!r}")
    try:
        number = float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        raise ValueError(f"{what} must be a number in (0, 1], got {value!r}") from None
    if not (math.isfinite(number) and 0.0 < number <= 1.0):
        raise ValueError(f"{what} must be in (0, 1], got {value!r}")
    return number


def check_thresholds(values: Iterable[object], what: str = "thresholds") -> tuple[float, ...]:
    """Every entry through :func:`check_threshold`; ``ValueError`` when there is none."""
    if isinstance(values, (str, bytes)) or not hasattr(values, "__iter__"):
        raise ValueError(f"{what} must be a list of IoU thresholds in (0, 1], got {values!r}")
    out = tuple(check_threshold(v, f"{what} entry") for v in values)
    if not out:
        raise ValueError(f"{what} must list at least one IoU threshold")
    return out


def check_output_file(path: Optional[str], what: str) -> None:
    """Before the work: ``path``'s folder must exist and ``path`` must not be a folder (``None`` is fine)."""
    if path is None:
        return
    path = os.fspath(path)
    parent = os.path.dirname(path) or "."
    if not os.path.isdir(parent):
        raise FileNotFoundError(f"{what} {path!r}: its folder {parent!r} does not exist")
    if os.path.isdir(path):
        raise IsADirectoryError(f"{what} {path!r} is a folder; expected a file path")


def check_output_folder(path: Optional[str], what: str) -> None:
    """Before the work: ``path`` may be created (its parent exists) or is a folder already."""
    if path is None:
        return
    path = os.fspath(path)
    if os.path.exists(path) and not os.path.isdir(path):
        raise NotADirectoryError(f"{what} {path!r} exists and is not a folder")
    parent = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(parent):
        raise FileNotFoundError(f"{what} {path!r}: its parent folder {parent!r} does not exist")


def _read_text(path: str, what: str) -> str:
    """UTF-8 text of ``path`` (a BOM is dropped); ``ValueError`` naming the file when it is not UTF-8."""
    if not os.path.exists(path):
        raise FileNotFoundError(f"{what} {path!r} does not exist")
    if not os.path.isfile(path):
        raise IsADirectoryError(f"{what} {path!r} is not a file")
    with open(path, "rb") as fh:
        raw = fh.read()
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise ValueError(f"{what} {path!r} is not UTF-8 text (byte {exc.start}: {exc.reason})") from None
    if "\x00" in text:
        raise ValueError(f"{what} {path!r} holds NUL bytes; expected CSV/TSV text")
    return text


def read_metadata(path: str) -> list[dict[str, str]]:
    """Rows of the metadata CSV as dicts (ids stripped of surrounding spaces).

    Raises ``FileNotFoundError`` / ``ValueError`` naming the file, the row and what was expected.
    """
    text = _read_text(path, "metadata CSV")
    reader = csv.DictReader(io.StringIO(text, newline=""))
    try:
        if reader.fieldnames is None or "id" not in [f.strip() for f in reader.fieldnames]:
            raise ValueError(f"metadata CSV {path!r} needs an 'id' column; header is {reader.fieldnames}")
        rows = []
        for number, row in enumerate(reader, start=2):
            row = {(k or "").strip(): (v if isinstance(v, str) else "") for k, v in row.items()}
            scene_id = row["id"].strip()
            if not scene_id:
                raise ValueError(f"metadata CSV {path!r} row {number}: empty scene id")
            row["id"] = scene_id
            rows.append(row)
    except csv.Error as exc:
        raise ValueError(f"metadata CSV {path!r} is not valid CSV: {exc}") from None
    if not rows:
        raise ValueError(f"metadata CSV {path!r} lists no scenes")
    return rows


def read_label_mapping(path: str, label_from: str = "spatiallm59", label_to: str = "spatiallm20") -> dict[str, str]:
    """``{from_name: to_name}`` from a tab-separated mapping file (rows with an empty side skipped)."""
    text = _read_text(path, "label mapping file")
    mapping: dict[str, str] = {}
    reader = csv.DictReader(io.StringIO(text, newline=""), delimiter="\t")
    try:
        columns = reader.fieldnames or []
        for name in (label_from, label_to):
            if name not in columns:
                raise ValueError(f"label mapping {path!r} has no column {name!r}; columns are {columns}")
        for row in reader:
            src, dst = row[label_from], row[label_to]
            if not isinstance(src, str) or not isinstance(dst, str) or src == "" or dst == "":
                continue
            mapping[src] = dst
    except csv.Error as exc:
        raise ValueError(f"label mapping {path!r} is not valid TSV: {exc}") from None
    return mapping


def load_layout(path: str) -> Optional[Layout]:
    """Parse ``path`` leniently (malformed lines skipped and collected in ``layout.warnings``, not
    emitted); ``None`` when the file is absent. A file that is not UTF-8 text raises
    :class:`~spatiallm_rgbb.layout.LayoutParseError` (a ``ValueError``) naming it."""
    if not os.path.exists(path):
        return None
    if os.path.isdir(path):
        raise IsADirectoryError(f"layout {path!r} is a folder; expected a <scene_id>.txt file")
    return Layout.from_file(path, warn=False)
