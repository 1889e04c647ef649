"""From the labels users already have to the four RGBB groups.

Group ids come from :mod:`spatiallm_rgbb.codes`: 0 other, 1 furniture, 2 wall, 3 opening.

Three kinds of per-point labels are handled:

* class names (strings): mapped through a label map {class name -> group}; SpatialLM's 59
  fine-grained box categories, its 20 evaluation categories and ARKitScenes' 17 box classes map
  to ``furniture`` out of the box,
  ``wall`` to ``wall``, ``door`` / ``window`` to ``opening``, and a few background names (floor,
  ceiling, other, ...) to ``other``;
* class ids (integers): mapped through a map {class id -> class name or group};
* instance ids (integers) with a map {instance id -> class name or group}.

Class names are compared after :func:`normalize_class_name` (case, ``_``, ``-`` and runs of
spaces do not matter), so ``"Dining_Table"``, ``"dining table"`` and ``"dining-table"`` are the
same name. Unknown names or ids raise a ``ValueError`` that lists every one of them with its
number of points and first row.

Precedence (which group wins where several claim a point or a voxel) is a permutation of the
three foreground groups, highest first; ``other`` is always lowest. The default is
``("opening", "furniture", "wall")``.
"""

from __future__ import annotations

import json
import os
import re
from typing import Dict, Mapping, Optional, Sequence, Tuple, Union

import numpy as np

from ..codes import FURNITURE, GROUP_NAMES, OPENING, OTHER, WALL
from ..layout.categories import ARKITSCENES_17, SPATIALLM_59, SPATIALLM_EVAL_20

GroupLike = Union[str, int]

GROUP_IDS: Dict[str, int] = {name: i for i, name in enumerate(GROUP_NAMES)}

DEFAULT_PRECEDENCE: Tuple[str, str, str] = ("opening", "furniture", "wall")

#: SpatialLM's 59 box categories, its 20 evaluation categories and ARKitScenes' 17 box classes
#: (all furniture here), from :mod:`spatiallm_rgbb.layout.categories`.
SPATIALLM_59_CATEGORIES: Tuple[str, ...] = SPATIALLM_59
SPATIALLM_20_CATEGORIES: Tuple[str, ...] = SPATIALLM_EVAL_20
ARKITSCENES_17_CATEGORIES: Tuple[str, ...] = ARKITSCENES_17

#: Names that map to a layout group or to ``other`` out of the box.
LAYOUT_AND_BACKGROUND_NAMES: Dict[str, str] = {
    "wall": "wall",
    "walls": "wall",
    "door": "opening",
    "doors": "opening",
    "window": "opening",
    "windows": "opening",
    "doorframe": "opening",
    "door frame": "opening",
    "opening": "opening",
    "furniture": "furniture",
    "bbox": "furniture",
    "box": "furniture",
    "other": "other",
    "others": "other",
    "background": "other",
    "floor": "other",
    "ceiling": "other",
    "unknown": "other",
    "unlabeled": "other",
    "unlabelled": "other",
}

_SEP = re.compile(r"[\s_\-]+")


def normalize_class_name(name: str) -> str:
    """Lower-case, trim, and turn every run of spaces / ``_`` / ``-`` into one space."""
    return _SEP.sub(" ", str(name).strip().lower()).strip()


def group_id(value: GroupLike, where: str = "group") -> int:
    """A group name (``"furniture"``, ...) or id (0..3) -> the group id.

    Raises:
        ValueError: for anything else, naming ``where``.
    """
    if isinstance(value, (bool, np.bool_)):
        raise ValueError(f"{where}: expected a group name {GROUP_NAMES} or id 0..3, got {value!r}")
    if isinstance(value, (int, np.integer)):
        if 0 <= int(value) <= 3:
            return int(value)
        raise ValueError(f"{where}: group id must be in 0..3 {GROUP_NAMES}, got {int(value)}")
    key = normalize_class_name(value)
    if key in GROUP_IDS:
        return GROUP_IDS[key]
    raise ValueError(f"{where}: expected a group name {GROUP_NAMES} or id 0..3, got {value!r}")


def default_label_map() -> Dict[str, int]:
    """The out-of-the-box class-name map: normalized class name -> group id.

    SpatialLM's 59 and 20 box categories and ARKitScenes' 17 -> furniture; wall -> wall; door, window -> opening;
    floor, ceiling, other, background, unknown, ... -> other.
    """
    out: Dict[str, int] = {}
    for name in SPATIALLM_59_CATEGORIES + SPATIALLM_20_CATEGORIES + ARKITSCENES_17_CATEGORIES:
        out[normalize_class_name(name)] = FURNITURE
    for name, grp in LAYOUT_AND_BACKGROUND_NAMES.items():
        out[normalize_class_name(name)] = GROUP_IDS[grp]
    return out


def _resolve_value(value: GroupLike, defaults: Mapping[str, int], where: str) -> int:
    """A map value: a group name / id, or a class name known to ``defaults``."""
    if isinstance(value, (int, np.integer)) and not isinstance(value, (bool, np.bool_)):
        return group_id(value, where)
    key = normalize_class_name(value)
    if key in GROUP_IDS:
        return GROUP_IDS[key]
    if key in defaults:
        return int(defaults[key])
    raise ValueError(
        f"{where}: {value!r} is neither a group name {GROUP_NAMES} nor a known class name "
        "(SpatialLM's 59/20 categories, wall, door, window, floor, ceiling, other)"
    )


def build_label_map(
    user_map: Optional[Mapping[str, GroupLike]] = None, include_defaults: bool = True
) -> Dict[str, int]:
    """Class-name map used by :func:`names_to_groups`.

    Args:
        user_map: {class name -> group name, group id, or a known class name such as ``"sofa"``};
            entries override the defaults.
        include_defaults: start from :func:`default_label_map` (True) or from nothing.

    Returns:
        {normalized class name -> group id}.
    """
    defaults = default_label_map()
    out: Dict[str, int] = dict(defaults) if include_defaults else {}
    for name, value in (user_map or {}).items():
        out[normalize_class_name(name)] = _resolve_value(value, defaults, f"label map entry {name!r}")
    return out


def _unknown_error(kind: str, where: str, uniq: np.ndarray, first: np.ndarray, inverse: np.ndarray,
                   unknown_pos: np.ndarray, known_hint: str) -> ValueError:
    counts = np.bincount(inverse, minlength=len(uniq))
    items = [f"{uniq[i].item()!r} ({int(counts[i])} points, first at row {int(first[i])})" for i in unknown_pos]
    total = int(counts[unknown_pos].sum())
    shown = ", ".join(items[:20]) + (f", ... and {len(items) - 20} more" if len(items) > 20 else "")
    return ValueError(
        f"{where}: {len(items)} unknown {kind} ({total} of {len(inverse)} points): {shown}. {known_hint}"
    )


def names_to_groups(
    names: Union[Sequence[str], np.ndarray],
    label_map: Optional[Mapping[str, GroupLike]] = None,
    include_defaults: bool = True,
    where: str = "labels",
) -> np.ndarray:
    """Per-point class names -> (N,) int64 group ids.

    Args:
        names: (N,) class names.
        label_map: extra / overriding entries, see :func:`build_label_map`.
        include_defaults: also use the out-of-the-box names.
        where: a name (e.g. the file) for error messages.

    Raises:
        ValueError: listing every unknown name with its point count and first row.
    """
    arr = np.asarray(names)
    if arr.ndim != 1:
        raise ValueError(f"{where}: expected (N,) class names, got shape {arr.shape}")
    if arr.size == 0:
        return np.zeros(0, dtype=np.int64)
    lut = build_label_map(label_map, include_defaults)
    uniq, first, inverse = np.unique(arr.astype(str), return_index=True, return_inverse=True)
    inverse = inverse.reshape(-1)
    uniq_groups = np.array([lut.get(normalize_class_name(u), -1) for u in uniq], dtype=np.int64)
    unknown = np.flatnonzero(uniq_groups < 0)
    if unknown.size:
        raise _unknown_error(
            "class names", where, uniq, first, inverse, unknown,
            "Add them to the label map ({name: 'furniture' | 'wall' | 'opening' | 'other'}).",
        )
    return uniq_groups[inverse]


def ids_to_groups(
    ids: Union[Sequence[int], np.ndarray],
    id_map: Mapping[int, GroupLike],
    where: str = "labels",
    kind: str = "class ids",
) -> np.ndarray:
    """Per-point integer labels (class or instance ids) -> (N,) int64 group ids.

    Args:
        ids: (N,) integer labels.
        id_map: {id -> group name / id, or a known class name such as ``"sofa"``}. Map background
            ids (e.g. -1 or 0) explicitly, e.g. ``{-1: "other"}``.
        where: a name for error messages.
        kind: what the ids are, for error messages ("class ids", "instance ids").

    Raises:
        ValueError: listing every id missing from ``id_map`` with its point count and first row.
    """
    arr = np.asarray(ids)
    if arr.ndim != 1:
        raise ValueError(f"{where}: expected (N,) {kind}, got shape {arr.shape}")
    if arr.size == 0:
        return np.zeros(0, dtype=np.int64)
    if not np.issubdtype(arr.dtype, np.integer):
        if not np.issubdtype(arr.dtype, np.floating) or not np.all(np.isfinite(arr)) or np.any(np.mod(arr, 1)):
            raise ValueError(f"{where}: expected integer {kind}, got dtype {arr.dtype}")
        arr = arr.astype(np.int64)
    defaults = default_label_map()
    lut = {int(k): _resolve_value(v, defaults, f"{where}: map entry {k!r}") for k, v in id_map.items()}
    uniq, first, inverse = np.unique(arr.astype(np.int64), return_index=True, return_inverse=True)
    inverse = inverse.reshape(-1)
    uniq_groups = np.array([lut.get(int(u), -1) for u in uniq], dtype=np.int64)
    unknown = np.flatnonzero(uniq_groups < 0)
    if unknown.size:
        raise _unknown_error(kind, where, uniq, first, inverse, unknown,
                             "Add them to the id map ({id: group or class name}).")
    return uniq_groups[inverse]


def labels_to_groups(
    labels: Union[Sequence, np.ndarray],
    label_map: Optional[Union[Mapping, str]] = None,
    num_points: Optional[int] = None,
    where: str = "labels",
) -> np.ndarray:
    """Per-point labels of any supported kind -> (N,) int64 group ids.

    Args:
        labels: (N,) class names (strings) or integer class / instance ids.
        label_map: for names: {name -> group or class name} added to the defaults; for integers:
            {id -> group or class name} (required), or the string ``"groups"`` meaning the integers
            already are group ids 0..3. JSON files give keys as strings: integer-looking keys are
            converted for integer labels.
        num_points: if given, the number of points the labels must match.
        where: a name (e.g. the file) for error messages.
    """
    arr = np.asarray(labels)
    if arr.ndim != 1:
        raise ValueError(f"{where}: expected (N,) per-point labels, got shape {arr.shape}")
    if num_points is not None and arr.shape[0] != num_points:
        raise ValueError(f"{where}: {arr.shape[0]} labels for {num_points} points; expected one label per point")
    if arr.dtype.kind in ("U", "S", "O"):
        if isinstance(label_map, str):
            raise ValueError(f"{where}: label_map={label_map!r} applies to integer labels, got class names")
        return names_to_groups(arr, label_map, where=where)
    if isinstance(label_map, str):
        if label_map != "groups":
            raise ValueError(f"{where}: label_map must be a mapping or 'groups', got {label_map!r}")
        return ids_to_groups(arr, {i: i for i in range(4)}, where=where, kind="group ids (expected 0..3)")
    if label_map is None:
        raise ValueError(
            f"{where}: integer labels need a map {{id -> group or class name}} (or label_map='groups' "
            f"if they already are group ids 0..3); got none"
        )
    id_map = {}
    for k, v in label_map.items():
        try:
            id_map[int(k)] = v
        except (TypeError, ValueError):
            raise ValueError(f"{where}: integer labels need integer map keys, got key {k!r}") from None
    return ids_to_groups(arr, id_map, where=where)


def load_label_map(path: Union[str, os.PathLike]) -> Union[Dict[str, GroupLike], str]:
    """Read a label map from a JSON file: an object {class name or id -> group or class name}.

    The file may also hold the JSON string ``"groups"`` (integer labels are group ids).
    """
    try:
        with open(path, "r", encoding="utf-8") as f:
            data = json.load(f)
    except FileNotFoundError:
        raise FileNotFoundError(f"label map file not found: {path}") from None
    except json.JSONDecodeError as e:
        raise ValueError(f"{path}: not valid JSON ({e})") from None
    if data == "groups":
        return "groups"
    if not isinstance(data, dict):
        raise ValueError(f"{path}: expected a JSON object {{class name or id: group}}, got {type(data).__name__}")
    return data


def parse_precedence(precedence: Union[str, Sequence[GroupLike], None] = None) -> Tuple[int, int, int]:
    """A precedence spec -> the three foreground group ids, highest first.

    Args:
        precedence: ``None`` (default ``opening > furniture > wall``), a comma-separated string
            (``"opening,furniture,wall"``), or a sequence of group names / ids. It must name each of
            furniture, wall and opening exactly once (``other`` is always lowest).
    """
    if precedence is None:
        precedence = DEFAULT_PRECEDENCE
    if isinstance(precedence, str):
        precedence = [p for p in (s.strip() for s in precedence.replace(">", ",").split(",")) if p]
    ids = tuple(group_id(p, "precedence") for p in precedence)
    if sorted(ids) != [FURNITURE, WALL, OPENING]:
        names = [GROUP_NAMES[i] for i in ids]
        raise ValueError(
            f"precedence must name furniture, wall and opening once each (highest first), got {names}"
        )
    return ids  # type: ignore[return-value]


def precedence_rank(precedence: Union[str, Sequence[GroupLike], None] = None) -> np.ndarray:
    """(4,) int64 rank per group id: 3 for the highest-precedence group, ..., 0 for ``other``."""
    order = parse_precedence(precedence)
    rank = np.zeros(4, dtype=np.int64)
    for r, g in zip((3, 2, 1), order):
        rank[g] = r
    rank[OTHER] = 0
    return rank


def apply_precedence(claims: Mapping[int, np.ndarray], num_points: int,
                     precedence: Union[str, Sequence[GroupLike], None] = None) -> np.ndarray:
    """Resolve overlapping per-group claims into (N,) group ids.

    Args:
        claims: {group id -> (N,) bool mask of the points that group claims} for foreground groups.
        num_points: N.
        precedence: see :func:`parse_precedence`.

    Returns:
        (N,) int64: the highest-precedence claiming group per point, 0 (other) where none claims.
    """
    order = parse_precedence(precedence)
    out = np.zeros(num_points, dtype=np.int64)
    for g in reversed(order):
        m = claims.get(g)
        if m is None:
            continue
        m = np.asarray(m, dtype=bool)
        if m.shape != (num_points,):
            raise ValueError(f"claim mask for {GROUP_NAMES[g]} has shape {m.shape}, expected ({num_points},)")
        out[m] = g
    return out
