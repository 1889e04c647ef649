"""Fallback adapter for any encoder with the PTv3-family stem path (lowest priority, so it is asked last)."""

from __future__ import annotations

from torch import nn

from .base import BackboneAdapter
from .registry import FALLBACK_PRIORITY, register_adapter


@register_adapter("stem_path", priority=FALLBACK_PRIORITY)
class StemPathAdapter(BackboneAdapter):
    """Fallback for any encoder with the PTv3-family stem path whose output is a tensor or has ``feat``."""

    @classmethod
    def matches(cls, backbone: nn.Module) -> bool:
        return cls.has_stem(backbone)
