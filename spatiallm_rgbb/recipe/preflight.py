"""Bad input found before the work: the records of SpatialLM's dataset checked before any model is loaded.

SpatialLM's own loader only warns about a point cloud it cannot find (``Media ... does not exist``) and fails
when the collator reaches that record, possibly hours in. :func:`check_datasets` reads ``dataset_info.json`` and
every record of the named datasets (``dataset``, ``eval_dataset``; comma-separated, local ``file_name`` entries)
and raises ONE clear error naming the dataset, the record and the file for

* a record without exactly one point cloud, or whose PLY is missing or unreadable (header and body checked by
  :func:`spatiallm_rgbb.data.ply.check_ply`, no full read);
* with ``semantic_source: oracle``: a gpt turn without ``<|layout_s|>...<|layout_e|>`` or with a line the layout
  parser cannot read;
* with ``semantic_source: labels``: a missing labels file, or one whose length differs from the PLY's vertex count.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Dict, List, Mapping, Optional

from .options import RecipeOptions
from .scene_codes import labels_path_for, layout_text_of

DATA_CONFIG = "dataset_info.json"


@dataclass
class PreflightReport:
    """What was checked: dataset names, records, point clouds."""

    datasets: List[str]
    records: int
    point_clouds: int


def _names(value: Any) -> List[str]:
    if value is None:
        return []
    if isinstance(value, (list, tuple)):
        return [str(v).strip() for v in value if str(v).strip()]
    return [v.strip() for v in str(value).split(",") if v.strip()]


def _dataset_info(dataset_dir: Path) -> Dict[str, Any]:
    path = dataset_dir / DATA_CONFIG
    if not path.is_file():
        raise FileNotFoundError(f"dataset_dir {dataset_dir}: no {DATA_CONFIG} (written by "
                                "python -m spatiallm.tuner.create_dataset)")
    try:
        info = json.loads(path.read_text(encoding="utf-8"))
    except ValueError as exc:
        raise ValueError(f"{path}: not JSON ({exc})") from None
    if not isinstance(info, dict):
        raise ValueError(f"{path}: expected a JSON object of datasets, got {type(info).__name__}")
    return info


def _records(dataset_dir: Path, name: str, entry: Mapping[str, Any]) -> Optional[List[Any]]:
    """The records of a local ``file_name`` dataset (None for hub datasets and folders: not checked here)."""
    if "hf_hub_url" in entry or "ms_hub_url" in entry or "file_name" not in entry:
        return None
    path = dataset_dir / str(entry["file_name"])
    if path.is_dir():
        return None
    if not path.is_file():
        raise FileNotFoundError(f"dataset {name}: {path} (its file_name in {DATA_CONFIG}) does not exist")
    try:
        records = json.loads(path.read_text(encoding="utf-8"))
    except ValueError as exc:
        raise ValueError(f"dataset {name}: {path} is not JSON ({exc})") from None
    if not isinstance(records, list):
        raise ValueError(f"dataset {name}: {path} must hold a JSON list of records, got {type(records).__name__}")
    return records


def _messages(record: Any, columns: Mapping[str, str], where: str) -> List[Dict[str, str]]:
    """The record's turns as ``{"role", "content"}`` (ShareGPT ``from`` / ``value`` read too)."""
    turns = record.get(columns.get("messages", "conversations"))
    if not isinstance(turns, list):
        raise ValueError(f"{where}: no list of turns under {columns.get('messages', 'conversations')!r}")
    return [{"role": t.get("from", t.get("role", "")), "content": t.get("value", t.get("content", ""))}
            for t in turns if isinstance(t, dict)]


def check_record(record: Any, columns: Mapping[str, str], media_dir: Path, options: RecipeOptions,
                 where: str) -> int:
    """Check one record (see the module docstring); returns the PLY's vertex count.

    Raises:
        FileNotFoundError / ValueError naming ``where`` (dataset and record index) and the file.
    """
    from ..data.ply import check_ply

    if not isinstance(record, dict):
        raise ValueError(f"{where}: expected a JSON object, got {type(record).__name__}")
    clouds = record.get(columns.get("point_clouds", "point_clouds"))
    clouds = [clouds] if isinstance(clouds, str) else clouds
    if not isinstance(clouds, list) or len(clouds) != 1:
        raise ValueError(f"{where}: expected exactly one point cloud, got {clouds!r}")
    path = media_dir / str(clouds[0])
    path = path if path.is_file() else Path(str(clouds[0]))
    if not path.is_file():
        raise FileNotFoundError(f"{where}: point cloud {clouds[0]} not found (looked in {media_dir})")
    try:
        count = check_ply(path)
    except (OSError, ValueError) as exc:
        raise ValueError(f"{where}: point cloud {path} is unreadable: {exc}") from None
    if options.semantic_source == "oracle":
        from ..layout import Layout

        text = layout_text_of(_messages(record, columns, where), f"{where} ({path})")
        try:
            Layout.from_text(text, source=f"{where} gpt turn", strict=True)
        except ValueError as exc:
            raise ValueError(f"{where}: the oracle cannot parse the gpt turn's layout: {exc}") from None
    elif options.semantic_source == "labels":
        from .scene_codes import labels_groups

        labels_groups(str(path), count)  # raises naming the labels file and both counts
    return count


def check_datasets(spl_args: Mapping[str, Any], options: RecipeOptions) -> PreflightReport:
    """Check every record of the datasets named in SpatialLM's arguments (see the module docstring)."""
    dataset_dir = Path(str(spl_args.get("dataset_dir", "data")))
    media_dir = Path(str(spl_args.get("media_dir") or dataset_dir))
    names = _names(spl_args.get("dataset")) + _names(spl_args.get("eval_dataset"))
    if not names or not options.enabled:
        return PreflightReport(names, 0, 0)
    info = _dataset_info(dataset_dir)
    records = clouds = 0
    for name in names:
        if name not in info:
            raise ValueError(f"dataset {name!r} is not in {dataset_dir / DATA_CONFIG} (it has {sorted(info)})")
        entry = info[name]
        rows = _records(dataset_dir, name, entry)
        for i, record in enumerate(rows or []):
            check_record(record, entry.get("columns", {}) or {}, media_dir, options, f"dataset {name} record {i}")
            clouds += 1
        records += len(rows or [])
    return PreflightReport(names, records, clouds)


def check_resume_config(output_dir: Any, options: RecipeOptions) -> None:
    """Refuse to resume a checkpoint whose saved adapter config differs from the ``rgbb:`` block's (named)."""
    from transformers.trainer_utils import get_last_checkpoint

    from ..adapter_io import read_adapter
    from .outputs import ADAPTER_SUBDIR

    if not output_dir or not os.path.isdir(str(output_dir)) or not options.enabled:
        return
    last = get_last_checkpoint(str(output_dir))
    if last is None or not (Path(last) / ADAPTER_SUBDIR).is_dir():
        return
    saved = read_adapter(Path(last) / ADAPTER_SUBDIR).config.to_dict()
    now = options.config.to_dict()
    diff = sorted(k for k in set(saved) | set(now) if saved.get(k) != now.get(k))
    if diff:
        raise ValueError(f"{last}: resuming a run whose adapter was saved with other RGBB settings "
                         f"({', '.join(f'{k}: saved {saved.get(k)!r}, now {now.get(k)!r}' for k in diff)}); "
                         "use the same rgbb block, or another output_dir")


__all__ = ["PreflightReport", "check_datasets", "check_record", "check_resume_config"]
