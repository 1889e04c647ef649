"""SpatialLM's freezing recipes as one argument: ``apply_freezing(model, recipe)``.

SpatialLM (``tuner/framework/adapter.py``) freezes every parameter whose name *contains* one of a set of
substrings:

=========================  =========================================  ==========================================
recipe                     frozen (substring of the parameter name)   trains
=========================  =========================================  ==========================================
``"full"``                 nothing                                    everything
``"train_proj_only"``      ``point_backbone``, ``model``, ``lm_head``  the projector
``"freeze_point_tower"``   ``point_backbone``                          LLM + projector
``"freeze_language_tower"`` ``model``, ``lm_head``                     point encoder + projector
=========================  =========================================  ==========================================

Names are the host's own (looked up through PEFT / DDP containers, whose ``base_model.model.`` prefix would
otherwise match ``model`` everywhere). The plugin's ``rgbb.*`` parameters avoid those substrings on purpose and
are always set trainable here, whatever the recipe; the stem's code columns as ``RGBBConfig.train_code_stem``
says (default ``"auto"``: only in the recipes that train the point encoder, ``full`` and
``freeze_language_tower``). Unlike SpatialLM, which only ever freezes, every other parameter is set to
``not frozen``, so the result does not depend on what was trainable before.
"""

from __future__ import annotations

from typing import Dict, Optional, Tuple

from torch import nn

from ..module import PLUGIN_ATTR
from ..containers import carries_plugin, unwrapped_host, wrapped_host_or_none

FREEZING_RECIPES: Dict[str, Tuple[str, ...]] = {
    "full": (),
    "train_proj_only": ("point_backbone", "model", "lm_head"),
    "freeze_point_tower": ("point_backbone",),
    "freeze_language_tower": ("model", "lm_head"),
}


def _host(model: nn.Module) -> nn.Module:
    """The wrapped host, else the innermost container level (PEFT / DDP looked through), else ``model``."""
    host = wrapped_host_or_none(model)
    return host if host is not None else unwrapped_host(model)


def apply_freezing(model: nn.Module, recipe: Optional[str] = "full") -> Dict[str, int]:
    """Set ``requires_grad`` by a SpatialLM freezing recipe (table in the module docstring).

    Args:
        model: the host (wrapped or not), or a PEFT / DDP container around it.
        recipe: a key of :data:`FREEZING_RECIPES`; ``None`` means ``"full"``.

    Returns:
        ``{"trainable": n, "frozen": n, "plugin_trainable": n}`` parameter counts (unique tensors).

    Raises:
        ValueError: unknown recipe, or a model with LoRA layers.
    """
    recipe = "full" if recipe is None else recipe
    if recipe not in FREEZING_RECIPES:
        raise ValueError(f"unknown freezing recipe {recipe!r}; expected one of {sorted(FREEZING_RECIPES)}")
    forbidden = FREEZING_RECIPES[recipe]
    if any("lora_" in n for n, _ in model.named_parameters()):
        raise ValueError(
            "apply_freezing is for full fine-tuning: this model has LoRA layers, and the recipe would unfreeze their "
            "base weights; with LoRA choose what trains with apply_lora(train_projector=..., train_adapter=...)"
        )
    host = _host(model)
    for name, p in host.named_parameters():
        if not name.startswith(PLUGIN_ATTR + "."):  # the plugin's flags are set below
            p.requires_grad_(not any(s in name for s in forbidden))
    if carries_plugin(host):  # after the host's flags: train_code_stem="auto" follows the point encoder's
        getattr(host, PLUGIN_ATTR).set_trainable(True, host=host)
    counts = {"trainable": 0, "frozen": 0, "plugin_trainable": 0}
    seen = set()
    for name, p in host.named_parameters():
        if id(p) in seen:
            continue
        seen.add(id(p))
        counts["trainable" if p.requires_grad else "frozen"] += p.numel()
        if name.startswith(PLUGIN_ATTR + ".") and p.requires_grad:
            counts["plugin_trainable"] += p.numel()
    return counts
