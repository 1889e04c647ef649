"""Trainable-parameter accounting, like PEFT's ``print_trainable_parameters`` with a per-part breakdown."""

from __future__ import annotations

from collections import OrderedDict
from typing import Dict, Tuple

from torch import nn

from .module import PLUGIN_ATTR
from .containers import unwrapped_host, wrapped_host_or_none


def _host(model: nn.Module) -> nn.Module:
    """The wrapped host, else the container level holding ``point_backbone`` (see ``unwrapped_host``)."""
    host = wrapped_host_or_none(model)
    return host if host is not None else unwrapped_host(model)


def parameter_breakdown(model: nn.Module) -> "OrderedDict[str, Tuple[int, int]]":
    """``{part: (trainable, total)}`` for the plugin's parts, the point encoder, the projector and the rest.

    Plugin parts: ``rgbb.code_stem`` (the stem's 3 code columns), ``rgbb.shift.deltas`` (phi_k),
    ``rgbb.shift.router``, ``rgbb.shift.ratio_head`` (auxiliary head). Parameters shared by several names are
    counted once.
    """
    host = _host(model)
    plugin = getattr(host, PLUGIN_ATTR, None)
    backbone_attr = plugin.config.backbone_attr if plugin is not None else "point_backbone"
    projector_attr = plugin.config.projector_attr if plugin is not None else "point_proj"
    parts: "OrderedDict[str, list]" = OrderedDict()

    def part_of(name: str) -> str:
        if name.startswith(PLUGIN_ATTR + "."):
            pieces = name.split(".")
            return ".".join(pieces[:3]) if pieces[1] == "shift" else ".".join(pieces[:2])
        if name.startswith(backbone_attr + "."):
            return f"{backbone_attr} (point encoder)"
        if name.startswith(projector_attr + "."):
            return f"{projector_attr} (projector)"
        return "language model"

    seen = set()
    for name, p in host.named_parameters():
        if id(p) in seen:
            continue
        seen.add(id(p))
        key = part_of(name.replace("base_model.model.", ""))
        entry = parts.setdefault(key, [0, 0])
        entry[1] += p.numel()
        if p.requires_grad:
            entry[0] += p.numel()
    return OrderedDict((k, (v[0], v[1])) for k, v in parts.items())


def count_plugin_parameters(model: nn.Module) -> int:
    """Number of parameters the RGBB adapter adds (code columns and shift module)."""
    return sum(total for part, (_, total) in parameter_breakdown(model).items() if part.startswith(PLUGIN_ATTR + "."))


def print_trainable_parameters(model: nn.Module) -> Dict[str, Tuple[int, int]]:
    """Print ``trainable params: X || all params: Y || trainable%: Z`` and the breakdown; returns the breakdown."""
    parts = parameter_breakdown(model)
    trainable = sum(t for t, _ in parts.values())
    total = sum(a for _, a in parts.values())
    width = max(len(k) for k in parts) if parts else 10
    print(f"trainable params: {trainable:,d} || all params: {total:,d} || trainable%: {100.0 * trainable / max(total, 1):.4f}")
    for part, (t, a) in parts.items():
        print(f"  {part:<{width}}  trainable {t:>13,d} / {a:>13,d}")
    return dict(parts)
