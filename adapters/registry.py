"""The backbone-adapter registry (Pointcept-style): ``@register_adapter("name", priority=...)`` adds a class.

Detection (:func:`detect_adapter`) asks the registered adapters in priority order (highest first; equal
priorities in registration order) whether they recognise an encoder. The module functions are the one door: the
registry object behind them is private. Built-ins: ``sonata`` and ``utonia`` at
priority 0, the generic ``stem_path`` fallback at :data:`FALLBACK_PRIORITY` (always last). A user adapter
registered with the default priority 0 is asked after the built-ins and before the fallback; give it a priority
above 0 to be asked first.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Dict, List, Optional, Type

from torch import nn

from .base import BackboneAdapter

__all__ = [
    "AdapterLookupError", "DEFAULT_PRIORITY", "FALLBACK_PRIORITY", "build_backbone", "detect_adapter", "get_adapter",
    "register_adapter", "registered_adapters", "unregister_adapter",
]

DEFAULT_PRIORITY = 0
FALLBACK_PRIORITY = -1000

HOW_TO_REGISTER = (
    "register one with "
    "@spatiallm_rgbb.adapters.register_adapter('my_encoder', builder=build_my_encoder) on a BackboneAdapter "
    "subclass whose classmethod matches(backbone) recognises your encoder (builder is optional), and override "
    "stem_path / token_features / replace_features / token_batch where your encoder differs"
)


class AdapterLookupError(KeyError, ValueError):
    """No adapter (or builder) of that name, or none recognises an encoder. A ``KeyError`` and a ``ValueError``;
    unlike a plain ``KeyError`` its message prints as written (no quotes, no ``\\n`` escapes)."""

    def __str__(self) -> str:
        return str(self.args[0]) if self.args else ""


@dataclass(frozen=True)
class _Entry:
    cls: Type[BackboneAdapter]
    priority: int
    order: int
    builder: Optional[Callable[..., nn.Module]]


class _AdapterRegistry:
    """Name -> backbone adapter class, with detection priorities and optional builders."""

    def __init__(self) -> None:
        self._entries: Dict[str, _Entry] = {}
        self._counter = 0

    def register(self, name: str, cls: type, builder: Optional[Callable[..., nn.Module]] = None,
                 priority: int = DEFAULT_PRIORITY, override: bool = False) -> type:
        """Register ``cls`` under ``name`` (sets ``cls.name``).

        Raises:
            TypeError: ``cls`` is not a :class:`BackboneAdapter` subclass, ``name`` not a non-empty string, or
                ``priority`` not an int.
            ValueError: ``name`` is taken and ``override`` is False.
        """
        if not isinstance(name, str) or not name:
            raise TypeError(f"a backbone adapter name must be a non-empty string, got {name!r}")
        if not (isinstance(cls, type) and issubclass(cls, BackboneAdapter)):
            raise TypeError(
                f"register_adapter({name!r}) expects a subclass of spatiallm_rgbb.adapters.BackboneAdapter, got "
                f"{cls!r}"
            )
        if isinstance(priority, bool) or not isinstance(priority, int):
            raise TypeError(f"register_adapter({name!r}): priority must be an int, got {priority!r}")
        if builder is not None and not callable(builder):
            raise TypeError(f"register_adapter({name!r}): builder must be callable, got {type(builder).__name__}")
        if name in self._entries and not override:
            raise ValueError(
                f"a backbone adapter named {name!r} is already registered ({self._entries[name].cls.__name__}); "
                "pass override=True to replace it or unregister_adapter it first"
            )
        cls.name = name
        self._counter += 1
        self._entries[name] = _Entry(cls, int(priority), self._counter, builder)
        return cls

    def unregister(self, name: str) -> type:
        """Remove ``name``; returns its class."""
        if name not in self._entries:
            raise AdapterLookupError(f"no backbone adapter named {name!r} to unregister; registered: {self.names()}")
        return self._entries.pop(name).cls

    def names(self) -> List[str]:
        """Registered names in detection order (priority, then registration)."""
        return [n for n, _ in sorted(self._entries.items(), key=lambda kv: (-kv[1].priority, kv[1].order))]

    def _lookup(self, name: str) -> _Entry:
        if name not in self._entries:
            raise AdapterLookupError(f"no backbone adapter named {name!r}; registered: {self.names()}; {HOW_TO_REGISTER}")
        return self._entries[name]

    def get(self, name: str) -> BackboneAdapter:
        """An instance of the adapter registered as ``name``."""
        return self._lookup(name).cls()

    def detect(self, backbone: nn.Module) -> BackboneAdapter:
        """The first adapter, in detection order, whose ``matches(backbone)`` is true."""
        for name in self.names():
            cls = self._entries[name].cls
            if cls.matches(backbone):
                return cls()
        raise AdapterLookupError(
            f"no registered backbone adapter recognises {type(backbone).__name__}; registered: {self.names()}; "
            f"{HOW_TO_REGISTER}"
        )

    def build(self, name: str, **kwargs) -> nn.Module:
        """Build the backbone registered with a builder under ``name``."""
        entry = self._lookup(name)
        if entry.builder is None:
            with_builder = [n for n in self.names() if self._entries[n].builder is not None]
            raise AdapterLookupError(
                f"no backbone builder registered as {name!r} (names with a builder: {with_builder}); pass module= "
                "with a loaded encoder instead"
            )
        return entry.builder(**kwargs)


_REGISTRY = _AdapterRegistry()


def register_adapter(name: str, builder: Optional[Callable[..., nn.Module]] = None, override: bool = False,
                     priority: int = DEFAULT_PRIORITY):
    """Class decorator registering a :class:`BackboneAdapter` under ``name`` in the registry.

    Args:
        name: the name used by ``RGBBConfig(backbone_adapter=name)`` and ``swap_backbone(model, name)``.
        builder: optional callable ``(**kwargs) -> nn.Module`` that builds this backbone (for ``swap_backbone``
            without ``module=``).
        override: replace an existing registration of the same name instead of raising.
        priority: detection priority (higher is asked first; the generic fallback sits at -1000).
    """

    def decorator(cls):
        return _REGISTRY.register(name, cls, builder=builder, priority=priority, override=override)

    return decorator


def unregister_adapter(name: str) -> type:
    """Remove ``name`` from the registry; returns its class."""
    return _REGISTRY.unregister(name)


def registered_adapters() -> List[str]:
    """Names of the registered adapters, in detection order."""
    return _REGISTRY.names()


def get_adapter(name: str) -> BackboneAdapter:
    """An instance of the adapter registered as ``name`` (:class:`AdapterLookupError` if none)."""
    return _REGISTRY.get(name)


def detect_adapter(backbone: nn.Module) -> BackboneAdapter:
    """The first registered adapter, in detection order, that recognises ``backbone``."""
    return _REGISTRY.detect(backbone)


def build_backbone(name: str, **kwargs) -> nn.Module:
    """Build the backbone registered with a builder under ``name``."""
    return _REGISTRY.build(name, **kwargs)
