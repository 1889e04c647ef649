"""Name-to-adapter table (Pointcept-style): ``@register_adapter("name")`` adds an adapter class."""

from __future__ import annotations

from typing import Callable, Dict, List, Optional, Type

from torch import nn

_ADAPTERS: Dict[str, Type["BackboneAdapter"]] = {}  # noqa: F821 (forward reference, see base.py)
_BUILDERS: Dict[str, Callable[..., nn.Module]] = {}

HOW_TO_REGISTER = (
    "register one with\n"
    "    from spatiallm_rgbb.adapters import BackboneAdapter, register_adapter\n"
    "    @register_adapter('my_encoder', builder=build_my_encoder)  # builder is optional\n"
    "    class MyAdapter(BackboneAdapter):\n"
    "        @classmethod\n"
    "        def matches(cls, backbone): return isinstance(backbone, MyEncoder)\n"
    "and override stem_path / token_features / replace_features / token_batch where your encoder differs"
)


def register_adapter(name: str, builder: Optional[Callable[..., nn.Module]] = None, override: bool = False):
    """Class decorator registering a :class:`BackboneAdapter` under ``name``.

    Args:
        name: the name used by ``RGBBConfig(backbone_adapter=name)`` and ``swap_backbone(model, name)``.
        builder: optional callable ``(**kwargs) -> nn.Module`` that builds this backbone (for ``swap_backbone``
            without ``module=``).
        override: replace an existing registration of the same name instead of raising.
    """

    def decorator(cls):
        if name in _ADAPTERS and not override:
            raise KeyError(f"a backbone adapter named {name!r} is already registered ({_ADAPTERS[name].__name__})")
        cls.name = name
        _ADAPTERS[name] = cls
        if builder is not None:
            _BUILDERS[name] = builder
        return cls

    return decorator


def registered_adapters() -> List[str]:
    """Names of the registered adapters, in registration (= detection priority) order."""
    return list(_ADAPTERS)


def get_adapter(name: str) -> "BackboneAdapter":  # noqa: F821
    """An instance of the adapter registered as ``name``."""
    if name not in _ADAPTERS:
        raise KeyError(f"no backbone adapter named {name!r}; registered: {registered_adapters()}; {HOW_TO_REGISTER}")
    return _ADAPTERS[name]()


def detect_adapter(backbone: nn.Module) -> "BackboneAdapter":  # noqa: F821
    """The first registered adapter whose ``matches(backbone)`` is true (most specific adapters register first)."""
    for cls in _ADAPTERS.values():
        if cls.matches(backbone):
            return cls()
    raise TypeError(
        f"no registered backbone adapter recognises {type(backbone).__name__}; registered: {registered_adapters()}; "
        f"{HOW_TO_REGISTER}"
    )


def build_backbone(name: str, **kwargs) -> nn.Module:
    """Build the backbone registered with a builder under ``name``."""
    if name not in _BUILDERS:
        with_builder = sorted(_BUILDERS)
        raise KeyError(
            f"no backbone builder registered as {name!r} (names with a builder: {with_builder}); pass module= with a "
            "loaded encoder instead"
        )
    return _BUILDERS[name](**kwargs)
