"""Adapter artefacts, ``save_pretrained``-style: ``rgbb_config.json`` beside ``rgbb_adapter.safetensors``.

The JSON holds the ``RGBBConfig`` and the widths the weights were made for (base input channels, stem width,
token width, backbone adapter), so loading into a host they do not fit fails with a message naming both widths.
With ``include_projector=True`` the projector's weights travel too (keys prefixed ``projector.``), which is what
a LoRA or projector-only fine-tune needs to be restored.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Dict, Union

import torch
from torch import nn

from .config import RGBBConfig

CONFIG_NAME = "rgbb_config.json"
WEIGHTS_NAME = "rgbb_adapter.safetensors"
FORMAT_VERSION = 1
PROJECTOR_PREFIX = "projector."


def save_adapter(model: nn.Module, directory: Union[str, os.PathLike], include_projector: bool = False) -> Path:
    """Write the adapter of a wrapped model to ``directory`` (created if missing).

    Args:
        model: a model wrapped with :func:`spatiallm_rgbb.wrap` (PEFT / DDP containers are looked through).
        directory: output folder.
        include_projector: also save the host's projector weights.

    Returns:
        The directory path.
    """
    from safetensors.torch import save_file

    from . import __version__
    from .wrap import _unwrap_containers, get_plugin, is_wrapped

    plugin = get_plugin(model)
    host = next(m for m in _unwrap_containers(model) if is_wrapped(m))
    out = Path(directory)
    out.mkdir(parents=True, exist_ok=True)
    tensors: Dict[str, torch.Tensor] = {k: v.detach().to("cpu", torch.float32).contiguous() for k, v in plugin.state_dict().items()}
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
        "includes_projector": bool(include_projector),
    }
    save_file(tensors, str(out / WEIGHTS_NAME), metadata={"format": "pt", "spatiallm_rgbb": str(FORMAT_VERSION)})
    (out / CONFIG_NAME).write_text(json.dumps(meta, indent=2, sort_keys=True) + "\n")
    return out


@dataclass
class SavedAdapter:
    """A saved adapter read from disk (see :func:`read_adapter`)."""

    directory: Path
    meta: dict
    tensors: Dict[str, torch.Tensor]

    @property
    def config(self) -> RGBBConfig:
        return RGBBConfig.from_dict(self.meta["rgbb_config"])

    def load_into(self, model: nn.Module, plugin: nn.Module) -> None:
        """Check the widths against the freshly attached plugin, then load the weights (strictly)."""
        for key in ("base_in_channels", "stem_width", "token_width"):
            saved, here = int(self.meta[key]), int(getattr(plugin, key))
            if saved != here:
                raise ValueError(
                    f"the adapter in {self.directory} was saved for {key.replace('_', ' ')} {saved}, but this host has "
                    f"{here}; it cannot be loaded into a host of another width"
                )
        own = {k: v for k, v in self.tensors.items() if not k.startswith(PROJECTOR_PREFIX)}
        expected = plugin.state_dict()
        missing = sorted(set(expected) - set(own))
        unexpected = sorted(set(own) - set(expected))
        if missing or unexpected:
            raise ValueError(
                f"the adapter weights in {self.directory / WEIGHTS_NAME} do not match its config: "
                f"missing {missing}, unexpected {unexpected}"
            )
        for k, v in own.items():
            if tuple(v.shape) != tuple(expected[k].shape):
                raise ValueError(f"{k}: saved shape {tuple(v.shape)} but the adapter expects {tuple(expected[k].shape)}")
        plugin.load_state_dict(own, strict=True)
        projector_sd = {k[len(PROJECTOR_PREFIX):]: v for k, v in self.tensors.items() if k.startswith(PROJECTOR_PREFIX)}
        if projector_sd:
            projector = getattr(model, plugin.config.projector_attr)
            current = projector.state_dict()
            for k, v in projector_sd.items():
                if k not in current or tuple(current[k].shape) != tuple(v.shape):
                    raise ValueError(
                        f"saved projector weight {k} of shape {tuple(v.shape)} does not fit the host's projector "
                        f"({tuple(current[k].shape) if k in current else 'no such key'})"
                    )
            projector.load_state_dict({k: v.to(current[k].dtype) for k, v in projector_sd.items()}, strict=True)


def read_adapter(directory: Union[str, os.PathLike]) -> SavedAdapter:
    """Read ``rgbb_config.json`` and ``rgbb_adapter.safetensors`` from ``directory``."""
    from safetensors.torch import load_file

    path = Path(directory)
    config_path, weights_path = path / CONFIG_NAME, path / WEIGHTS_NAME
    for p in (config_path, weights_path):
        if not p.is_file():
            raise FileNotFoundError(f"{p} not found: an adapter directory holds {CONFIG_NAME} and {WEIGHTS_NAME}")
    meta = json.loads(config_path.read_text())
    if int(meta.get("format_version", -1)) > FORMAT_VERSION:
        raise ValueError(
            f"{config_path} has format version {meta.get('format_version')}; this spatiallm_rgbb reads up to {FORMAT_VERSION}"
        )
    for key in ("rgbb_config", "base_in_channels", "stem_width", "token_width"):
        if key not in meta:
            raise ValueError(f"{config_path} lacks the field {key!r}; was it written by spatiallm_rgbb.save_adapter?")
    return SavedAdapter(directory=path, meta=meta, tensors=load_file(str(weights_path)))
