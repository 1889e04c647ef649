"""Adapter artefacts, ``save_pretrained``-style: ``rgbb_config.json`` beside ``rgbb_adapter.safetensors``.

Format 1 (``format_version: 1``; every file written so far):

- ``rgbb_config.json``: ``format_version`` (int), ``spatiallm_rgbb_version`` (str), ``rgbb_config`` (the
  :class:`RGBBConfig` fields), ``backbone_adapter`` (the backbone adapter name that was in use), the widths the
  weights were made for (``base_in_channels``, ``stem_width``, ``token_width``) and ``includes_projector``;
- ``rgbb_adapter.safetensors``: float32 tensors ``code_stem.weight`` and, with the shift on,
  ``shift.deltas.*``, ``shift.router.*``, ``shift.ratio_head.*``; with ``include_projector=True`` also the
  projector's weights under ``projector.*``;
- ``README.md``: a short model card (what host, which config, how to load); not read back.

The pair is written into a temporary sibling folder and swapped in atomically
(:func:`spatiallm_rgbb.atomic_io.atomic_directory`): after a kill at any moment the folder holds the complete old
adapter or the complete new one. Reading is strict: missing, unknown or wrong-typed fields, NaN / inf or integer
tensors and unreadable files raise a ``ValueError`` naming the file and the field.
"""

from __future__ import annotations

import json
import os
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Dict, List, Union

import torch
from torch import nn

from ._version import __version__
from .atomic_io import atomic_directory, recover_directory
from .config import RGBBConfig
from .containers import find_wrapped_host
from .hub_ids import HUB_ORG_NAME
from .module import PLUGIN_ATTR
from .plugin_state import PROJECTOR_PREFIX, WIDTH_KEYS, check_tensors, load_plugin_state

__all__ = [
    "CONFIG_NAME", "FORMAT_VERSION", "MODEL_CARD_NAME", "PROJECTOR_PREFIX", "SavedAdapter", "WEIGHTS_NAME",
    "read_adapter", "resolve_adapter_path", "rgbb_keys_in", "save_adapter",
]

CONFIG_NAME = "rgbb_config.json"
WEIGHTS_NAME = "rgbb_adapter.safetensors"
MODEL_CARD_NAME = "README.md"
FORMAT_VERSION = 1
_CARD_MARK = "<!-- written by spatiallm_rgbb.save_adapter -->"
_META_FIELDS = ("format_version", "spatiallm_rgbb_version", "rgbb_config", "backbone_adapter", "base_in_channels",
                "stem_width", "token_width", "includes_projector")
_REQUIRED_META = tuple(k for k in _META_FIELDS if k != "spatiallm_rgbb_version")
PathLike = Union[str, os.PathLike]


def _model_card(meta: Dict[str, Any]) -> str:
    cfg = meta["rgbb_config"]
    rows = "\n".join(f"| `{k}` | `{json.dumps(v)}` |" for k, v in sorted(cfg.items()))
    return f"""{_CARD_MARK}
# RGBB adapter (spatiallm-rgbb {meta['spatiallm_rgbb_version']})

Coarse semantic (RGBB) injection for a SpatialLM-style point-LLM: the stem's 3 code columns and
{'the routed semantic shift' if cfg['use_shift'] else 'no semantic shift'}{' plus the projector weights' if meta['includes_projector'] else ''}.

- backbone adapter: `{meta['backbone_adapter']}`
- host widths: base input channels {meta['base_in_channels']}, stem width {meta['stem_width']}, token width {meta['token_width']}
- files: `{CONFIG_NAME}` (format {meta['format_version']}), `{WEIGHTS_NAME}`

## Load

```python
import spatiallm_rgbb
model = spatiallm_rgbb.wrap(model, adapter="path/to/this/folder")  # or a Hub id "org/name"
```

## Config

| field | value |
|---|---|
{rows}
"""


def save_adapter(model: nn.Module, directory: PathLike, include_projector: bool = False,
                 host_saved: bool = False) -> Path:
    """Write the adapter of a wrapped model to ``directory`` (created, with its parents, if missing), atomically.

    Args:
        model: a model wrapped with :func:`spatiallm_rgbb.wrap` (PEFT / DDP containers are looked through).
        directory: output folder; other files in it are kept.
        include_projector: also save the host's projector weights.
        host_saved: the caller saves the host's weights beside the adapter (a Trainer checkpoint, a recipe's
            ``output_dir``): no warning when they changed since ``wrap``.

    Returns:
        The directory path.

    Warns:
        UserWarning (once per wrapped model): host weights changed since ``wrap`` (a full fine-tune): the adapter
        alone does not reproduce this model; save the host too.
    """
    from safetensors.torch import save_file

    if not isinstance(include_projector, bool):
        raise TypeError(f"include_projector must be True or False, got {type(include_projector).__name__}")
    host = find_wrapped_host(model)
    plugin = getattr(host, PLUGIN_ATTR)
    if not host_saved:
        _warn_if_host_changed(plugin, include_projector)
    out = Path(directory)
    out.parent.mkdir(parents=True, exist_ok=True)
    tensors: Dict[str, torch.Tensor] = {
        k: v.detach().to("cpu", torch.float32).contiguous() for k, v in plugin.state_dict().items()
    }
    if include_projector:
        projector = getattr(host, plugin.config.projector_attr)
        for k, v in projector.state_dict().items():
            tensors[PROJECTOR_PREFIX + k] = v.detach().to("cpu").contiguous()
    meta = {
        "format_version": FORMAT_VERSION,
        "spatiallm_rgbb_version": __version__,
        "rgbb_config": plugin.config.to_dict(),
        "backbone_adapter": plugin.adapter_name,
        "base_in_channels": plugin.base_in_channels,
        "stem_width": plugin.stem_width,
        "token_width": plugin.token_width,
        "includes_projector": include_projector,
    }
    card = out / MODEL_CARD_NAME
    keep_card = card.is_file() and not card.read_text(errors="replace").startswith(_CARD_MARK)  # the user's own
    with atomic_directory(out) as tmp:
        save_file(tensors, str(tmp / WEIGHTS_NAME), metadata={"format": "pt", "spatiallm_rgbb": str(FORMAT_VERSION)})
        (tmp / CONFIG_NAME).write_text(json.dumps(meta, indent=2, sort_keys=True) + "\n")
        if not keep_card:
            (tmp / MODEL_CARD_NAME).write_text(_model_card(meta))
    return out


def _warn_if_host_changed(plugin: nn.Module, include_projector: bool) -> None:
    skip = (plugin.config.projector_attr + ".",) if include_projector else ()
    changed = plugin.changed_host_weights(skip)
    if not changed or plugin._warned_host_changed:
        return
    plugin._warned_host_changed = True
    shown = ", ".join(changed[:3]) + (", ..." if len(changed) > 3 else "")
    warnings.warn(
        f"save_adapter: {len(changed)} host weight tensors changed since wrap ({shown}): a full fine-tune; the "
        "adapter alone does not reproduce this model in a fresh host. Save the host too (model.save_pretrained(dir), "
        "then wrap(AutoModelForCausalLM.from_pretrained(dir), adapter=...)), or train the adapter with frozen host "
        "weights (spatiallm_rgbb.train.apply_freezing / apply_lora)",
        UserWarning, stacklevel=3,
    )


@dataclass
class SavedAdapter:
    """A saved adapter read (and validated) from disk by :func:`read_adapter`."""

    directory: Path
    meta: dict
    tensors: Dict[str, torch.Tensor]
    config: RGBBConfig

    def load_into(self, model: nn.Module, plugin: nn.Module) -> None:
        """Check the backbone adapter and widths against the freshly attached plugin, then load the weights
        (strictly, see :func:`spatiallm_rgbb.plugin_state.load_plugin_state`)."""
        if self.meta["backbone_adapter"] != plugin.adapter_name:
            raise ValueError(
                f"the adapter in {self.directory} was saved with backbone adapter {self.meta['backbone_adapter']!r}, "
                f"but this host's encoder uses {plugin.adapter_name!r}; set RGBBConfig(backbone_adapter=...) or load "
                "it into a host with the same encoder family"
            )
        load_plugin_state(
            model, plugin, self.tensors, source=str(self.directory / WEIGHTS_NAME),
            widths={k: self.meta[k] for k in WIDTH_KEYS}, strict=True,
        )


def resolve_adapter_path(adapter: PathLike) -> Path:
    """A local adapter folder, or a Hub id ``org/name`` resolved through ``huggingface_hub.snapshot_download``
    (which serves the local HF cache when ``HF_HUB_OFFLINE=1``)."""
    if isinstance(adapter, (bytes, bytearray)) or not isinstance(adapter, (str, os.PathLike)):
        raise TypeError(f"adapter must be a folder path or a Hub id 'org/name', got {type(adapter).__name__}")
    path = Path(adapter)
    if path.exists() or not HUB_ORG_NAME.match(str(adapter)):
        return path
    try:
        from huggingface_hub import snapshot_download
    except ImportError as err:  # pragma: no cover - transformers depends on huggingface_hub
        raise FileNotFoundError(f"{adapter} is no local folder, and huggingface_hub is not installed to fetch it") from err
    try:
        return Path(snapshot_download(str(adapter), allow_patterns=[CONFIG_NAME, WEIGHTS_NAME, MODEL_CARD_NAME]))
    except Exception as err:
        raise FileNotFoundError(
            f"{adapter} is neither a local adapter folder nor a Hub repository that could be fetched or found in the "
            f"local HF cache ({type(err).__name__}: {str(err).splitlines()[0] if str(err) else ''})"
        ) from None


def _check_meta(meta: Any, path: Path) -> None:
    if not isinstance(meta, dict):
        raise ValueError(f"{path}: expected a JSON object at the top level, got {type(meta).__name__}")
    version = meta.get("format_version")
    if isinstance(version, bool) or not isinstance(version, int):
        raise ValueError(f"{path}: field 'format_version' must be an integer, got {version!r}")
    if not 1 <= version <= FORMAT_VERSION:
        raise ValueError(f"{path} has format version {version}; this spatiallm_rgbb reads 1 to {FORMAT_VERSION}")
    missing = [k for k in _REQUIRED_META if k not in meta]
    if missing:
        raise ValueError(f"{path} lacks the fields {missing}; was it written by spatiallm_rgbb.save_adapter?")
    unknown = sorted(set(meta) - set(_META_FIELDS))
    if unknown:
        raise ValueError(f"{path} has unknown fields {unknown}; format {version} has {list(_META_FIELDS)}")
    for key in WIDTH_KEYS:
        v = meta[key]
        if isinstance(v, bool) or not isinstance(v, int) or v < 1:
            raise ValueError(f"{path}: field {key!r} must be a positive integer, got {v!r}")
    if not isinstance(meta["backbone_adapter"], str) or not meta["backbone_adapter"]:
        raise ValueError(f"{path}: field 'backbone_adapter' must be a non-empty string, got {meta['backbone_adapter']!r}")
    if not isinstance(meta["includes_projector"], bool):
        raise ValueError(f"{path}: field 'includes_projector' must be true or false, got {meta['includes_projector']!r}")
    if "spatiallm_rgbb_version" in meta and not isinstance(meta["spatiallm_rgbb_version"], str):
        raise ValueError(f"{path}: field 'spatiallm_rgbb_version' must be a string")


def _read_weights(path: Path) -> Dict[str, torch.Tensor]:
    from safetensors.torch import load_file

    try:
        return load_file(str(path))
    except Exception as err:  # safetensors raises SafetensorError / OSError / ValueError for a bad file
        raise ValueError(f"{path} is not a readable safetensors file ({type(err).__name__}: {err})") from None


def read_adapter(directory: PathLike) -> SavedAdapter:
    """Read and validate ``rgbb_config.json`` and ``rgbb_adapter.safetensors`` from ``directory``.

    ``directory`` may be a Hub id ``org/name`` (see :func:`resolve_adapter_path`).

    Raises:
        FileNotFoundError: the folder or one of the two files is missing.
        ValueError: anything in them is malformed (the message names the file and the field).
    """
    path = resolve_adapter_path(directory)
    recover_directory(path)
    config_path, weights_path = path / CONFIG_NAME, path / WEIGHTS_NAME
    for p in (config_path, weights_path):
        if not p.is_file():
            raise FileNotFoundError(f"{p} not found: an adapter directory holds {CONFIG_NAME} and {WEIGHTS_NAME}")
    try:
        meta = json.loads(config_path.read_bytes().decode("utf-8"))
    except (UnicodeDecodeError, ValueError) as err:
        raise ValueError(f"{config_path} is not valid JSON: {err}") from None
    _check_meta(meta, config_path)
    config = RGBBConfig.from_saved(meta["rgbb_config"], source=str(config_path))
    tensors = _read_weights(weights_path)
    check_tensors(tensors, str(weights_path))
    has_projector = any(k.startswith(PROJECTOR_PREFIX) for k in tensors)
    if has_projector != meta["includes_projector"]:
        raise ValueError(
            f"{config_path} says includes_projector: {json.dumps(meta['includes_projector'])}, but {weights_path} "
            f"{'holds' if has_projector else 'holds no'} projector tensors ({PROJECTOR_PREFIX}*)"
        )
    return SavedAdapter(directory=path, meta=meta, tensors=tensors, config=config)


def rgbb_keys_in(folder: PathLike) -> List[str]:
    """The ``rgbb.*`` tensor names in a ``save_pretrained`` folder's safetensors weights (header only): the plugin's
    weights saved with a wrapped host, which a stock ``from_pretrained`` drops."""
    from safetensors import safe_open

    root = Path(os.fspath(folder))
    index = root / "model.safetensors.index.json"
    if index.is_file():
        names = list(json.loads(index.read_text(encoding="utf-8")).get("weight_map", {}))
    elif (root / "model.safetensors").is_file():
        with safe_open(str(root / "model.safetensors"), framework="pt") as f:
            names = list(f.keys())
    else:
        return []
    return sorted(n for n in names if n.startswith("rgbb.") or ".rgbb." in n)
