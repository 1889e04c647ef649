"""Finding the wrapped host inside whatever holds it: PEFT, DDP / DataParallel, accelerate, or a user's module.

One implementation for the whole package (``save_adapter``, the freezing recipes, the callbacks, ``infer``):

1. the model itself, then what the common containers hold, breadth first: ``.module`` (DDP, DataParallel,
   accelerate's wrappers), ``.base_model`` and ``.base_model.model`` (PEFT's ``PeftModel`` -> tuner -> host),
   ``get_base_model()`` (PEFT); never a bare ``.model`` (a causal LM's own transformer lives there);
2. else the first wrapped submodule in ``model.modules()`` order (any other container).
"""

from __future__ import annotations

from collections import deque
from typing import Iterator, Optional

from torch import nn

from .module import PLUGIN_ATTR, RGBBAdapterModule

__all__ = ["carries_plugin", "find_wrapped_host", "is_wrapped", "iter_containers", "unwrapped_host",
           "wrapped_host_or_none"]



def carries_plugin(module: nn.Module) -> bool:
    """Whether ``module`` itself (not something inside it) carries the RGBB plugin as ``module.rgbb``."""
    return isinstance(getattr(module, PLUGIN_ATTR, None), RGBBAdapterModule)


def iter_containers(model: nn.Module) -> Iterator[nn.Module]:
    """``model``, then every module reachable through the container attributes (breadth first, each once)."""
    seen = set()
    queue = deque([model])
    while queue:
        m = queue.popleft()
        if not isinstance(m, nn.Module) or id(m) in seen:
            continue
        seen.add(id(m))
        yield m
        own = m.__dict__.get("_modules", {})
        base = own.get("base_model")
        children = [own.get("module"), base, base.__dict__.get("_modules", {}).get("model") if base is not None else None]
        getter = getattr(type(m), "get_base_model", None)
        if callable(getter):
            try:
                children.append(m.get_base_model())
            except Exception:  # a get_base_model that needs state the container lacks: skip it
                pass
        queue.extend(c for c in children if isinstance(c, nn.Module))


def wrapped_host_or_none(model: nn.Module) -> Optional[nn.Module]:
    """The module that carries the plugin (see the module docstring for the search order), or None."""
    if not isinstance(model, nn.Module):
        return None
    for m in iter_containers(model):
        if carries_plugin(m):
            return m
    for m in model.modules():
        if carries_plugin(m):
            return m
    return None


def find_wrapped_host(model: nn.Module) -> nn.Module:
    """The host that :func:`spatiallm_rgbb.wrap` wrapped, found inside ``model`` (itself or any container).

    Raises:
        TypeError: ``model`` is not an ``nn.Module``.
        ValueError: nothing inside ``model`` is wrapped.
    """
    if not isinstance(model, nn.Module):
        raise TypeError(f"expected a torch.nn.Module (a host or a PEFT / DDP container), got {type(model).__name__}")
    host = wrapped_host_or_none(model)
    if host is None:
        raise ValueError(
            f"{type(model).__name__} holds no model wrapped with spatiallm_rgbb.wrap; call spatiallm_rgbb.wrap(host) first"
        )
    return host


def unwrapped_host(model: nn.Module, backbone_attr: str = "point_backbone") -> nn.Module:
    """For a model that is not wrapped: the container level that holds ``backbone_attr`` as a submodule, else the
    innermost level (PEFT / DDP looked through), else ``model``."""
    levels = list(iter_containers(model)) if isinstance(model, nn.Module) else [model]
    with_backbone = [m for m in levels if backbone_attr in m.__dict__.get("_modules", {})]
    return with_backbone[0] if with_backbone else levels[-1]


def is_wrapped(model: nn.Module) -> bool:
    """Whether ``model``, or a host inside it (PEFT, DDP, ...), carries an RGBB adapter."""
    return wrapped_host_or_none(model) is not None
