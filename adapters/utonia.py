"""Utonia (Pointcept PTv3 with 3D rotary embedding) and look-alikes: ``enc_mode`` returns the point structure."""

from __future__ import annotations

from torch import nn

from .base import BackboneAdapter
from .registry import register_adapter


def _build_utonia_like(**kwargs) -> nn.Module:
    from ..models.utonia_like import utonia_like_tiny

    return utonia_like_tiny(**kwargs)


@register_adapter("utonia", builder=_build_utonia_like)
class UtoniaAdapter(BackboneAdapter):
    """Utonia / PTv3: stem ``embedding.stem.linear``; tokens in the returned point's ``feat``, scenes in ``batch``."""

    @classmethod
    def matches(cls, backbone: nn.Module) -> bool:
        if not cls.has_stem(backbone):
            return False
        name = type(backbone).__name__.lower()
        return "utonia" in name or "pointtransformerv3" in name or hasattr(backbone, "enc_mode")
