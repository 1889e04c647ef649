"""The single entry point: ``wrap`` a loaded SpatialLM-style host in place, ``unwrap`` it back.

``wrap`` registers the plugin module as ``host.rgbb`` and, through the plugin's one
:class:`~spatiallm_rgbb.hooks.runtime.HookRuntime` (``plugin.hooks``), attaches:

1. :class:`~spatiallm_rgbb.hooks.feature.BackboneCallHook` on the backbone: code columns off ``feat``, the call
   frame pushed before and popped after the call, the :class:`~spatiallm_rgbb.hooks.shift.SemanticShiftStage`
   run on the output (first in line among the backbone's forward hooks);
2. :class:`~spatiallm_rgbb.hooks.feature.StemCodeHook` on the backbone's stem Linear;
3. the backbone adapter's read-only capture hooks (e.g. on the final encoder stage);
4. :class:`~spatiallm_rgbb.hooks.loss.RegularizerLossHook`, which wraps the host's ``forward`` (accelerate-style,
   signature kept, restored on removal), since libraries such as peft < 0.14 call ``model.forward`` directly.

Nothing of the host is replaced or resized: ``unwrap`` detaches every hook (``plugin.hooks.remove_all()``) and
removes the ``rgbb`` module, leaving the state dict exactly as it was.

Two kinds of "adapter" meet here: the *backbone adapter* (``spatiallm_rgbb.adapters``, structural knowledge of
an encoder family) and the saved *RGBB adapter* (``wrap(model, adapter=folder)``, this plugin's weights).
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
from .hooks.feature import BackboneCallHook, StemCodeHook
from .hooks.loss import RegularizerLossHook
from .hooks.shift import SemanticShiftStage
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
        adapter: the saved RGBB adapter to restore (config and weights): a folder written by
            :func:`spatiallm_rgbb.save_adapter`, or a Hub id ``"org/name"`` (``huggingface_hub.snapshot_download``;
            offline, the local HF cache serves).

    Raises:
        TypeError: ``model`` is not an ``nn.Module`` or ``config`` not an :class:`RGBBConfig`.
        ValueError: the model is already wrapped, or the saved adapter is malformed or does not fit this host.
        FileNotFoundError: no such adapter folder (or Hub repository).
    """
    if is_wrapped(model):
        raise ValueError(
            f"{type(model).__name__} is already wrapped with spatiallm_rgbb; call spatiallm_rgbb.unwrap(model) first"
        )
    if not isinstance(model, nn.Module):
        raise TypeError(f"wrap expects a torch.nn.Module (a loaded host), got {type(model).__name__}")
    if config is not None and not isinstance(config, RGBBConfig):
        raise TypeError(f"config must be a spatiallm_rgbb.RGBBConfig, got {type(config).__name__}")
    rgbb_adapter = None
    if adapter is not None:
        if config is not None:
            raise ValueError("pass either config= or adapter= (the saved adapter carries its own config), not both")
        rgbb_adapter = read_adapter(adapter)
        config = rgbb_adapter.config
    config = config or RGBBConfig()

    plugin = attach(model, config)
    if rgbb_adapter is not None:
        try:
            rgbb_adapter.load_into(model, plugin)
        except Exception:
            unwrap(model)
            raise
    plugin.remember_host_weights(model)  # save_adapter warns when a full fine-tune changed them
    return model


def attach(model: nn.Module, config: RGBBConfig) -> RGBBAdapterModule:
    """Build the plugin module for ``model`` and register it with its hooks (the body of :func:`wrap`)."""
    backbone = _host_part(model, config.backbone_attr, "point encoder")
    projector = _host_part(model, config.projector_attr, "projector")
    if config.backbone_adapter == "auto":
        backbone_adapter = detect_adapter(backbone)
    else:
        backbone_adapter = get_adapter(config.backbone_adapter)
    stem = backbone_adapter.stem(backbone, config.stem_path)
    token_width = projector_in_features(projector)

    plugin = RGBBAdapterModule(
        config,
        stem_width=stem.out_features,
        token_width=token_width,
        base_in_channels=stem.in_features,
        adapter_name=backbone_adapter.name,
    ).to(device=stem.weight.device, dtype=torch.float32)
    plugin.init_code_columns(stem.weight)  # config.code_init; a saved adapter loaded after this overwrites them
    plugin.set_trainable(True, host=model)  # every plugin parameter; the code columns as config.train_code_stem says
    for name, _ in plugin.named_parameters(prefix=PLUGIN_ATTR):
        bad = [s for s in FORBIDDEN_SUBSTRINGS if s in name]
        if bad:  # a guard for future edits: freezing recipes would silently freeze this parameter
            raise AssertionError(f"plugin parameter {name!r} contains {bad}, which host freezing recipes match")
    model.add_module(PLUGIN_ATTR, plugin)

    state, hooks = plugin.state, plugin.hooks
    stage = SemanticShiftStage(backbone_adapter, state, plugin.shift, config) if plugin.shift is not None else None
    hooks.add(backbone, BackboneCallHook(backbone_adapter, state, stem.in_features, plugin, stage))
    hooks.add(stem, StemCodeHook(state, plugin))
    for module, hook in backbone_adapter.capture_hooks(backbone, state):
        hooks.add(module, hook)
    hooks.wrap_forward(model, RegularizerLossHook(state, config, model, stem.in_features))
    return plugin


def unwrap(model: nn.Module) -> nn.Module:
    """Remove every hook and module ``wrap`` added; the host's state dict is again exactly the original."""
    if not is_wrapped(model):
        raise ValueError(f"{type(model).__name__} is not wrapped with spatiallm_rgbb")
    host = find_wrapped_host(model)
    plugin: RGBBAdapterModule = getattr(host, PLUGIN_ATTR)
    plugin.hooks.remove_all()
    plugin.state.reset()
    delattr(host, PLUGIN_ATTR)
    return model


def last_loss_terms(model: nn.Module) -> Dict[str, Any]:
    """The loss terms of the last training forward, detached.

    Keys: ``loss`` (total), ``loss_ar`` (the host's own loss), ``loss_ratio``, ``loss_budget``, ``entropy``,
    ``routing_mass`` (3,) mean router weight per group (furniture, wall, opening), ``scenes``,
    ``foreground_scenes``, ``share`` (the weight the regularizers got: this micro-batch's share of the label tokens
    when the Trainer passes ``num_items_in_batch``, else 1). Empty before the first forward with labels.
    """
    return dict(get_plugin(model).state.last_terms)
