"""The training yaml of ``spatiallm-rgbb train``: SpatialLM's keys unchanged, plus an optional ``rgbb:`` block.

``spatiallm-rgbb train CONFIG.yaml [key=value ...]`` reads the file and the overrides exactly as SpatialLM's
``train.py`` does (``yaml.safe_load`` of the file, ``OmegaConf.from_cli`` of the overrides, ``OmegaConf.merge``;
``.json`` files too), then takes the ``rgbb:`` block out before SpatialLM's own argument parser sees the rest.
Overrides reach the block with dotted keys: ``rgbb.alpha=0.2 rgbb.semantic_source=labels``.

The block holds:

* every :class:`~spatiallm_rgbb.config.RGBBConfig` field (``alpha``, ``lambda_ratio``, ..., the plugin's learning
  rate fields once the config has them);
* ``semantic_source``: where each point's code comes from: ``oracle`` (default; the layout in the record's gpt
  turn, labelled by :mod:`spatiallm_rgbb.data.oracle` in metres on the points as read, before augmentation),
  ``labels`` (``labels/<id>.npy`` beside ``pcd/<id>.ply``: one group id per point, 0 other, 1 furniture, 2 wall,
  3 opening) or ``none`` (every code black, zero columns);
* ``box_margin``: metres added to each box's half-extents by the oracle (default the oracle's 3 cm);
* ``enabled``: ``false`` runs SpatialLM's recipe unchanged through this command (no plugin; a baseline).

Unknown keys in the block are refused, naming the valid ones.
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, List, Mapping, Optional, Sequence, Tuple

from ..config import RGBBConfig

SEMANTIC_SOURCES = ("oracle", "labels", "none")
#: keys of the ``rgbb:`` block that are not RGBBConfig fields
RECIPE_KEYS = ("enabled", "semantic_source", "box_margin")
BLOCK = "rgbb"


@dataclass
class RecipeOptions:
    """What the ``rgbb:`` block says.

    Attributes:
        config: the adapter's configuration (the block's RGBBConfig fields, defaults for the others).
        semantic_source: ``oracle`` / ``labels`` / ``none`` (see the module docstring).
        box_margin: the oracle's box margin in metres, or None for its default.
        enabled: False: no plugin at all (SpatialLM's recipe as it is).
    """

    config: RGBBConfig = field(default_factory=RGBBConfig)
    semantic_source: str = "oracle"
    box_margin: Optional[float] = None
    enabled: bool = True

    def to_dict(self) -> Dict[str, Any]:
        """JSON-ready: the block as it would be written back."""
        out = {"enabled": self.enabled, "semantic_source": self.semantic_source, "box_margin": self.box_margin}
        out.update(self.config.to_dict())
        return out


def valid_block_keys() -> List[str]:
    """Every key the ``rgbb:`` block accepts, sorted."""
    return sorted(set(RECIPE_KEYS) | {f.name for f in dataclasses.fields(RGBBConfig)})


def parse_rgbb_block(block: Any, source: str = "rgbb") -> RecipeOptions:
    """The ``rgbb:`` block (a mapping, or None / absent for the defaults) -> :class:`RecipeOptions`.

    Raises:
        ValueError: the block is not a mapping, holds an unknown key (named with the valid ones), or a value
            is out of range (named with its key).
    """
    if block is None:
        return RecipeOptions()
    if not isinstance(block, Mapping):
        raise ValueError(f"{source}: the 'rgbb' block must be a mapping of keys, got {type(block).__name__} "
                         f"{block!r}")
    unknown = sorted(str(k) for k in block if k not in valid_block_keys())
    if unknown:
        raise ValueError(f"{source}: unknown key(s) {', '.join(BLOCK + '.' + k for k in unknown)} in the 'rgbb' "
                         f"block; valid keys: {', '.join(valid_block_keys())}")
    values = dict(block)
    enabled = values.pop("enabled", True)
    if not isinstance(enabled, bool):
        raise ValueError(f"{source}: rgbb.enabled must be true or false, got {enabled!r}")
    semantic_source = values.pop("semantic_source", "oracle")
    if semantic_source not in SEMANTIC_SOURCES:
        raise ValueError(f"{source}: rgbb.semantic_source must be one of {', '.join(SEMANTIC_SOURCES)}, got "
                         f"{semantic_source!r}")
    box_margin = values.pop("box_margin", None)
    if box_margin is not None and (isinstance(box_margin, bool) or not isinstance(box_margin, (int, float))
                                   or not math.isfinite(box_margin) or box_margin < 0):
        raise ValueError(f"{source}: rgbb.box_margin must be a non-negative number of metres, got {box_margin!r}")
    try:
        config = RGBBConfig.from_dict(values)
    except (TypeError, ValueError) as err:
        raise ValueError(f"{source}: the 'rgbb' block: {err}") from None
    return RecipeOptions(config, semantic_source, None if box_margin is None else float(box_margin), enabled)


def _omegaconf():
    try:
        import omegaconf
    except ImportError:
        from ..cliutils import MissingDependency

        raise MissingDependency(
            "reading SpatialLM's training yaml needs omegaconf (one of SpatialLM's training extras): "
            "pip install omegaconf 'datasets<=3.6.0' 'accelerate<=1.7.0' wandb"
        ) from None
    return omegaconf


def read_config_file(path: str) -> Dict[str, Any]:
    """The yaml / json file as a dict (SpatialLM's ``read_args`` reads the same two kinds).

    Raises:
        FileNotFoundError: no such file. ValueError: another suffix, unparsable, or not a mapping.
    """
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"training config {path}: no such file")
    if p.suffix not in (".yaml", ".yml", ".json"):
        raise ValueError(f"training config {path}: expected a .yaml, .yml or .json file (as SpatialLM's train.py)")
    text = p.read_text(encoding="utf-8")
    try:
        if p.suffix == ".json":
            data = json.loads(text)
        else:
            import yaml

            data = yaml.safe_load(text)
    except Exception as exc:  # noqa: BLE001 - yaml / json parser errors, named with the file
        raise ValueError(f"training config {path}: not readable: {' '.join(str(exc).split())}") from None
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ValueError(f"training config {path}: expected a mapping of keys at the top, got {type(data).__name__}")
    return data


def merge_overrides(data: Dict[str, Any], overrides: Sequence[str]) -> Dict[str, Any]:
    """``data`` with SpatialLM's ``key=value`` overrides merged in (``OmegaConf.from_cli`` + ``merge``).

    Raises:
        ValueError: an override without ``=``.
    """
    bad = [o for o in overrides if "=" not in o or o.startswith("=")]
    if bad:
        raise ValueError(f"overrides must be key=value (as SpatialLM's train.py takes them), got {bad}")
    if not overrides:
        return dict(data)
    oc = _omegaconf().OmegaConf
    merged = oc.merge(oc.create(data), oc.from_cli(list(overrides)))
    return oc.to_container(merged)


def load_recipe_args(config_path: str, overrides: Sequence[str] = ()) -> Tuple[Dict[str, Any], RecipeOptions]:
    """Read the training config and overrides; returns ``(SpatialLM's arguments dict, RecipeOptions)``.

    The first is what SpatialLM's ``run_exp(args)`` takes (the ``rgbb`` block removed); the second the plugin's.
    """
    data = merge_overrides(read_config_file(config_path), overrides)
    block = data.pop(BLOCK, None)
    return data, parse_rgbb_block(block, source=str(config_path))


__all__ = [
    "RECIPE_KEYS",
    "RecipeOptions",
    "SEMANTIC_SOURCES",
    "load_recipe_args",
    "merge_overrides",
    "parse_rgbb_block",
    "read_config_file",
    "valid_block_keys",
]
