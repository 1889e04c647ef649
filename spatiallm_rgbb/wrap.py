"""The single entry point: ``wrap`` a loaded SpatialLM-style host in place, ``unwrap`` it back.

``wrap`` registers the plugin module as ``host.rgbb`` and attaches, symmetrically removable:

1. :class:`~spatiallm_rgbb.hooks.feature.CodeInputHook` - forward pre-hook on the backbone;
2. :class:`~spatiallm_rgbb.hooks.feature.StemCodeHook` - forward hook on the backbone's stem Linear;
3. :class:`~spatiallm_rgbb.hooks.shift.SemanticShiftHook` - forward hook on the backbone (first in line);
4. the adapter's read-only capture hook on the final encoder stage;
5. :class:`~spatiallm_rgbb.hooks.loss.RegularizerLossHook` - wraps the host's ``forward`` (accelerate-style,
   restored on removal), since libraries such as peft < 0.14 call ``model.forward`` directly.

Nothing of the host is replaced or resized: ``unwrap`` removes every hook and the ``rgbb`` module and leaves the
state dict exactly as it was.
"""

from __future__ import annotations

import os
from typing import Any, Dict, Optional, Union

import torch
from torch import nn

from .adapter_io import read_adapter
from .adapters import detect_adapter, get_adapter
from .config import RGBBConfig
from .containers import find_wrapped_host, is_wrapped
from .hooks.feature import CodeInputHook, StemCodeHook
from .hooks.loss import RegularizerLossHook
from .hooks.shift import SemanticShiftHook
from .module import FORBIDDEN_SUBSTRINGS, PLUGIN_ATTR, RGBBAdapterModule


def _host_part(model: nn.Module, attr: str, what: str) -> nn.Module:
    part = getattr(model, attr, None)
    if not isinstance(part, nn.Module):
        raise AttributeError(
            f"{type(model).__name__} has no {what} module at attribute {attr!r} (got {type(part).__name__}); set "
            f"RGBBConfig({'backbone_attr' if what == 'point encoder' else 'projector_attr'}=...) to the attribute your host uses"
        )
    return part


def projector_in_features(projector: nn.Module) -> int:
    """Input width C of the projector: a Linear's ``in_features``, or the first Linear of a Sequential."""
    if isinstance(projector, nn.Linear):
        return projector.in_features
    for layer in projector.modules():
        if isinstance(layer, nn.Linear):
            return layer.in_features
    raise TypeError(f"cannot find the input width of the projector {type(projector).__name__}: it holds no nn.Linear")


def get_plugin(model: nn.Module) -> RGBBAdapterModule:
    """The ``rgbb`` module of a wrapped model (also through a PEFT or DDP wrapper)."""
    return getattr(find_wrapped_host(model), PLUGIN_ATTR)


def wrap(
    model: nn.Module,
    config: Optional[RGBBConfig] = None,
    adapter: Optional[Union[str, os.PathLike]] = None,
) -> nn.Module:
    """Add the RGBB adapter to a loaded host, in place; returns the same object.

    Args:
        model: a SpatialLM-style causal LM with a point encoder and a projector (see ``RGBBConfig``).
        config: the adapter configuration (default ``RGBBConfig()``); not allowed together with ``adapter``.
        adapter: a directory written by :func:`spatiallm_rgbb.save_adapter` to restore (config and weights).

    Raises:
        ValueError: the model is already wrapped, or the saved adapter does not fit this host.
    """
    if is_wrapped(model):
        raise ValueError(
            f"{type(model).__name__} is already wrapped with spatiallm_rgbb; call spatiallm_rgbb.unwrap(model) first"
        )
    saved = None
    if adapter is not None:
        if config is not None:
            raise ValueError("pass either config= or adapter= (the saved adapter carries its own config), not both")
        saved = read_adapter(adapter)
        config = saved.config
    config = config or RGBBConfig()

    plugin = attach(model, config)
    if saved is not None:
        try:
            saved.load_into(model, plugin)
        except Exception:
            unwrap(model)
            raise
    return model


def attach(model: nn.Module, config: RGBBConfig) -> RGBBAdapterModule:
    """Build the plugin module for ``model`` and register it with its hooks (the body of :func:`wrap`)."""
    backbone = _host_part(model, config.backbone_attr, "point encoder")
    projector = _host_part(model, config.projector_attr, "projector")
    adapter = detect_adapter(backbone) if config.backbone_adapter == "auto" else get_adapter(config.backbone_adapter)
    stem = adapter.stem(backbone, config.stem_path)
    token_width = projector_in_features(projector)

    plugin = RGBBAdapterModule(
        config,
        stem_width=stem.out_features,
        token_width=token_width,
        base_in_channels=stem.in_features,
        adapter_name=adapter.name,
    ).to(device=stem.weight.device, dtype=torch.float32)
    plugin.set_trainable(True)  # every plugin parameter, the code columns unless config.train_code_stem is False
    for name, _ in plugin.named_parameters(prefix=PLUGIN_ATTR):
        bad = [s for s in FORBIDDEN_SUBSTRINGS if s in name]
        if bad:  # a guard for future edits: freezing recipes would silently freeze this parameter
            raise AssertionError(f"plugin parameter {name!r} contains {bad}, which host freezing recipes match")
    model.add_module(PLUGIN_ATTR, plugin)

    runtime = plugin.runtime
    handles = plugin.handles
    handles.append(backbone.register_forward_pre_hook(CodeInputHook(adapter, runtime, stem.in_features, plugin)))
    handles.append(stem.register_forward_hook(StemCodeHook(runtime, plugin)))
    if plugin.shift is not None:
        handles.append(backbone.register_forward_hook(SemanticShiftHook(adapter, runtime, plugin.shift, config), prepend=True))
    else:
        handles.append(backbone.register_forward_hook(_FramePopHook(runtime), prepend=True))
    handles.extend(adapter.attach(backbone, runtime))
    loss_hook = RegularizerLossHook(runtime, config, model)
    handles.append(loss_hook.attach(model))
    return plugin


class _FramePopHook:
    """With the shift off, only pop the call frame the input hook pushed."""

    def __init__(self, runtime):
        self.runtime = runtime

    def __call__(self, module, args, output):
        if self.runtime.frames:
            self.runtime.frames.pop()
        return None


def unwrap(model: nn.Module) -> nn.Module:
    """Remove every hook and module ``wrap`` added; the host's state dict is again exactly the original."""
    if not is_wrapped(model):
        raise ValueError(f"{type(model).__name__} is not wrapped with spatiallm_rgbb")
    host = find_wrapped_host(model)
    plugin: RGBBAdapterModule = getattr(host, PLUGIN_ATTR)
    for handle in reversed(plugin.handles):
        handle.remove()
    plugin.handles.clear()
    plugin.runtime.frames.clear()
    plugin.runtime.scene_stats.clear()
    delattr(host, PLUGIN_ATTR)
    return model


def last_loss_terms(model: nn.Module) -> Dict[str, Any]:
    """The loss terms of the last training forward, detached.

    Keys: ``loss`` (total), ``loss_ar`` (the host's own loss), ``loss_ratio``, ``loss_budget``, ``entropy``,
    ``routing_mass`` (3,) mean router weight per group (furniture, wall, opening), ``scenes``,
    ``foreground_scenes``, ``share`` (the weight the regularizers got: this micro-batch's share of the label tokens
    when the Trainer passes ``num_items_in_batch``, else 1). Empty before the first forward with labels.
    """
    return dict(get_plugin(model).runtime.last_terms)
