"""Backbone adapters (shipped as ``spatiallm_rgbb.adapters``) and their registry.

Detection order: by priority (``register_adapter(..., priority=)``), then registration: ``sonata``, ``utonia``,
user adapters of the default priority, and the generic ``stem_path`` fallback always last.
"""

from .base import BackboneAdapter, resolve_path
from .registry import (
    FALLBACK_PRIORITY,
    AdapterLookupError,
    build_backbone,
    detect_adapter,
    get_adapter,
    register_adapter,
    registered_adapters,
    unregister_adapter,
)
from . import sonata as _sonata  # noqa: F401  (registers "sonata")
from . import utonia as _utonia  # noqa: F401  (registers "utonia")
from . import generic as _generic  # noqa: F401  (registers "stem_path", the fallback)
from .sonata import SonataAdapter
from .generic import StemPathAdapter
from .utonia import UtoniaAdapter

__all__ = [
    "AdapterLookupError",
    "BackboneAdapter",
    "FALLBACK_PRIORITY",
    "SonataAdapter",
    "StemPathAdapter",
    "UtoniaAdapter",
    "build_backbone",
    "detect_adapter",
    "get_adapter",
    "register_adapter",
    "registered_adapters",
    "resolve_path",
    "unregister_adapter",
]
