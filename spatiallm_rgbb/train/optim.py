"""The plugin's own optimizer group: its learning rate apart from the host's (LoRA+-style, no Trainer subclass).

New parameters added to a pretrained host often need a larger learning rate than the host is fine-tuned with:
the code columns, the deltas, the router and the ratio head start from scratch, while SpatialLM fine-tunes at
1e-5. :func:`rgbb_parameter_groups` splits a wrapped model's trainable parameters into the Trainer's own groups
(weight decay / no decay, by the Trainer's rule) for the host and the same two for the plugin at the plugin's
learning rate (:func:`plugin_learning_rate`: ``RGBBConfig.plugin_lr``, or ``plugin_lr_ratio`` x the host's lr).
:func:`create_rgbb_optimizer` builds the optimizer the stock Trainer would build (``args.optim`` and its
arguments) over those groups::

    trainer = Trainer(model=model, args=args, ..., optimizers=(create_rgbb_optimizer(model, args), None))

The Trainer's learning-rate scheduler scales every group by the same factor, so warm-up and decay apply to both
learning rates alike. Each group carries a ``"name"`` (``host_decay``, ``host_no_decay``, ``rgbb_decay``,
``rgbb_no_decay``); empty groups are left out.
"""

from __future__ import annotations

import math
from typing import Any, Dict, List, Optional

import torch
from torch import nn

from ..config import RGBBConfig
from ..wrap import get_plugin

__all__ = ["create_rgbb_optimizer", "plugin_learning_rate", "rgbb_parameter_groups"]


def plugin_learning_rate(config: RGBBConfig, host_lr: float) -> float:
    """The plugin group's learning rate: ``plugin_lr_ratio * host_lr`` when the ratio is set, else ``plugin_lr``,
    else (both None) ``host_lr``."""
    if config.plugin_lr_ratio is not None:
        return float(config.plugin_lr_ratio) * float(host_lr)
    if config.plugin_lr is not None:
        return float(config.plugin_lr)
    return float(host_lr)


def _decay_names(model: nn.Module) -> set:
    """Names of the parameters the stock Trainer applies weight decay to (its own rule, for this version)."""
    from transformers import Trainer

    return set(Trainer.get_decay_parameter_names(None, model))


def rgbb_parameter_groups(model: nn.Module, lr: float, weight_decay: float = 0.0,
                          plugin_lr: Optional[float] = None) -> List[Dict[str, Any]]:
    """Parameter groups of a wrapped ``model`` (or a PEFT / DDP container holding it): the host's trainable
    parameters at ``lr``, the plugin's at ``plugin_lr`` (default :func:`plugin_learning_rate` of the plugin's
    config), each split into weight decay / no decay as the stock Trainer splits them.

    Raises:
        ValueError: ``model`` is not wrapped; a learning rate that is not a positive finite number.
    """
    for name, value in (("lr", lr), ("plugin_lr", plugin_lr)):
        if value is None and name == "plugin_lr":
            continue
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value <= 0:
            raise ValueError(f"rgbb_parameter_groups: {name} must be a positive finite number, got {value!r}")
    plugin = get_plugin(model)
    if plugin_lr is None:
        plugin_lr = plugin_learning_rate(plugin.config, lr)
    mine = {id(p) for p in plugin.parameters()}
    decay = _decay_names(model)
    buckets: Dict[str, List[torch.nn.Parameter]] = {k: [] for k in ("host_decay", "host_no_decay", "rgbb_decay",
                                                                     "rgbb_no_decay")}
    for name, p in model.named_parameters():
        if not p.requires_grad:
            continue
        owner = "rgbb" if id(p) in mine else "host"
        buckets[f"{owner}_{'decay' if name in decay else 'no_decay'}"].append(p)
    groups = []
    for key, params in buckets.items():
        if params:
            groups.append({"params": params, "name": key, "lr": float(plugin_lr if key.startswith("rgbb") else lr),
                           "weight_decay": 0.0 if key.endswith("no_decay") else float(weight_decay)})
    return groups


def create_rgbb_optimizer(model: nn.Module, args: Any, plugin_lr: Optional[float] = None) -> torch.optim.Optimizer:
    """The optimizer the stock ``transformers.Trainer`` builds for ``args`` (``args.optim``, its betas, eps, ...),
    over :func:`rgbb_parameter_groups` (host at ``args.learning_rate``, plugin at ``plugin_lr`` or the config's).

    Pass it as ``Trainer(..., optimizers=(create_rgbb_optimizer(model, args), None))``; the Trainer still builds
    the scheduler from ``args``.
    """
    from transformers import Trainer

    groups = rgbb_parameter_groups(model, args.learning_rate, args.weight_decay, plugin_lr)
    optimizer_cls, kwargs = Trainer.get_optimizer_cls_and_kwargs(args, model)
    kwargs = {k: v for k, v in kwargs.items() if k not in ("params", "model")}
    return optimizer_cls(groups, **kwargs)
