"""Loading plugin state into a wrapped host, with every check, in one place.

Used by :meth:`spatiallm_rgbb.adapter_io.SavedAdapter.load_into` (a saved adapter), :func:`swap_backbone` (the
weights that still fit after an encoder swap) and the Trainer-checkpoint helpers. Checks, in order:

1. the widths the weights were made for (base input channels, stem width, token width) against the plugin;
2. every tensor floating point and finite (an int64 or NaN tensor is refused, never cast or loaded);
3. the key set (strict) and every shape;
4. the projector tensors (keys prefixed ``projector.``) against the host's projector.
"""

from __future__ import annotations

from typing import Dict, List, Mapping, Optional

import torch
from torch import nn

__all__ = ["PROJECTOR_PREFIX", "WIDTH_KEYS", "check_tensors", "check_widths", "load_plugin_state"]

PROJECTOR_PREFIX = "projector."
WIDTH_KEYS = ("base_in_channels", "stem_width", "token_width")


def check_widths(widths: Mapping[str, int], plugin: nn.Module, source: str) -> None:
    """Refuse weights made for another host width (``widths``: the :data:`WIDTH_KEYS` as saved)."""
    for key in WIDTH_KEYS:
        saved, here = int(widths[key]), int(getattr(plugin, key))
        if saved != here:
            raise ValueError(
                f"the adapter in {source} was saved for {key.replace('_', ' ')} {saved}, but this host has {here}; "
                "it cannot be loaded into a host of another width"
            )


def check_tensors(tensors: Mapping[str, torch.Tensor], source: str) -> None:
    """Every tensor floating point and finite; the error names ``source`` and the key."""
    for key, value in tensors.items():
        if not isinstance(value, torch.Tensor):
            raise TypeError(f"{source}: {key} is a {type(value).__name__}, expected a torch.Tensor")
        if not value.is_floating_point():
            raise ValueError(f"{source}: tensor {key!r} has dtype {value.dtype}; adapter weights must be floating point")
        if not bool(torch.isfinite(value).all()):
            bad = int((~torch.isfinite(value)).sum())
            raise ValueError(f"{source}: tensor {key!r} holds {bad} NaN/inf values of {value.numel()}")


def _projector_state(tensors: Mapping[str, torch.Tensor]) -> Dict[str, torch.Tensor]:
    return {k[len(PROJECTOR_PREFIX):]: v for k, v in tensors.items() if k.startswith(PROJECTOR_PREFIX)}


def load_plugin_state(
    host: nn.Module,
    plugin: nn.Module,
    tensors: Mapping[str, torch.Tensor],
    source: str,
    widths: Optional[Mapping[str, int]] = None,
    strict: bool = True,
) -> List[str]:
    """Load ``tensors`` (plugin keys, optionally ``projector.*`` keys) into ``plugin`` and the host's projector.

    Args:
        host: the wrapped host (its projector is ``getattr(host, plugin.config.projector_attr)``).
        plugin: the freshly attached plugin module.
        tensors: the state to load.
        source: what the tensors came from, for the messages (a file or folder).
        widths: the saved :data:`WIDTH_KEYS`; checked first when given.
        strict: refuse missing / unexpected keys and shape mismatches (a saved adapter); ``False`` loads the keys
            whose shapes fit and keeps the plugin's own values for the others (``swap_backbone``).

    Returns:
        The plugin keys that kept the plugin's own (initial) values (always empty when strict).

    Raises:
        ValueError: a width, key, shape, dtype or finiteness mismatch; nothing is loaded then.
    """
    if widths is not None:
        check_widths(widths, plugin, source)
    check_tensors(tensors, source)
    own = {k: v for k, v in tensors.items() if not k.startswith(PROJECTOR_PREFIX)}
    expected = plugin.state_dict()
    missing = sorted(set(expected) - set(own))
    unexpected = sorted(set(own) - set(expected))
    misfit = sorted(k for k in set(own) & set(expected) if tuple(own[k].shape) != tuple(expected[k].shape))
    if strict and (missing or unexpected):
        raise ValueError(f"the adapter weights in {source} do not match its config: missing {missing}, unexpected {unexpected}")
    if strict and misfit:
        k = misfit[0]
        raise ValueError(f"{source}: {k}: saved shape {tuple(own[k].shape)} but the adapter expects {tuple(expected[k].shape)}")
    projector_sd = _projector_state(tensors)
    projector = getattr(host, plugin.config.projector_attr) if projector_sd else None
    if projector is not None:
        current = projector.state_dict()
        for k, v in projector_sd.items():
            if k not in current or tuple(current[k].shape) != tuple(v.shape):
                raise ValueError(
                    f"{source}: saved projector weight {k} of shape {tuple(v.shape)} does not fit the host's projector "
                    f"({tuple(current[k].shape) if k in current else 'no such key'})"
                )
        if strict and set(current) != set(projector_sd):
            raise ValueError(f"{source}: the saved projector lacks {sorted(set(current) - set(projector_sd))}")
    kept = {k: v for k, v in own.items() if k in expected and k not in misfit}
    plugin.load_state_dict({**expected, **kept}, strict=True)
    if projector is not None:
        projector.load_state_dict({k: v.to(current[k].dtype) for k, v in projector_sd.items()}, strict=True)
    return sorted(set(expected) - set(kept))
