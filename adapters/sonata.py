"""Sonata (as vendored in SpatialLM1.1) and look-alikes: the encoder returns a bare token tensor."""

from __future__ import annotations

from torch import nn

from .base import BackboneAdapter
from .registry import register_adapter


def _build_sonata_like(**kwargs) -> nn.Module:
    from ..models.sonata_like import sonata_like_tiny

    return sonata_like_tiny(**kwargs)


@register_adapter("sonata", builder=_build_sonata_like)
class SonataAdapter(BackboneAdapter):
    """Sonata: stem ``embedding.stem.linear``, optional Fourier re-encoding (``input_proj``), tensor output."""

    @classmethod
    def matches(cls, backbone: nn.Module) -> bool:
        if not cls.has_stem(backbone):
            return False
        name = type(backbone).__name__.lower()
        return "sonata" in name or hasattr(backbone, "enable_fourier_encode")
