"""Hook objects and the one runtime that attaches and detaches them (accelerate's ``add_hook_to_module`` style).

A :class:`ModelHook` is a small object with ``pre_forward`` and / or ``post_forward``; a :class:`ForwardWrapHook`
wraps a module's ``forward`` itself (for callers that invoke ``model.forward(...)`` directly, e.g. peft < 0.14,
which module hooks would miss). :class:`HookRuntime` owns every hook it attached, in order, and removes them in
reverse order: ``attach`` and ``detach`` are symmetric, and after ``remove_all`` the modules' hook dicts and
``forward`` are exactly as before.
"""

from __future__ import annotations

import functools
import inspect
from dataclasses import dataclass, field
from typing import Any, Dict, List, Optional, Tuple

from torch import nn

__all__ = ["ForwardWrapHook", "HookRuntime", "ModelHook", "forward_argument", "forward_signature"]


def forward_signature(module: nn.Module) -> Optional[inspect.Signature]:
    """``inspect.signature(module.forward)``, or None where it cannot be read (for :func:`forward_argument`)."""
    try:
        return inspect.signature(module.forward)
    except (TypeError, ValueError):
        return None


def forward_argument(signature: Optional[inspect.Signature], name: str, args: Tuple[Any, ...],
                     kwargs: Dict[str, Any]) -> Any:
    """The value a forward call passed for parameter ``name``, by keyword or by position (None if not passed)."""
    if name in kwargs:
        return kwargs[name]
    if args and signature is not None:
        try:
            return signature.bind_partial(*args).arguments.get(name)
        except TypeError:
            return None
    return None


class ModelHook:
    """Base of the plugin's module hooks: override :meth:`pre_forward` and / or :meth:`post_forward`.

    Attributes:
        prepend: register ``post_forward`` before the module's other forward hooks (it then sees the module's own
            output, before e.g. ``swap_backbone``'s output conversion).
        with_kwargs: ``post_forward`` also receives the call's keyword arguments:
            ``post_forward(module, args, kwargs, output)``.
    """

    prepend: bool = False
    with_kwargs: bool = False

    def pre_forward(self, module: nn.Module, args: Tuple[Any, ...]) -> Optional[Tuple[Any, ...]]:
        """Before ``module.forward``: return new positional args, or None to keep them."""
        return None

    def post_forward(self, module: nn.Module, args: Tuple[Any, ...], output: Any) -> Any:
        """After ``module.forward``: return a new output, or None to keep it."""
        return None


class ForwardWrapHook:
    """Base of a hook that wraps ``module.forward`` (keyword arguments included): override :meth:`before` and
    :meth:`after`, or :meth:`call` to run something else than the previous forward."""

    def call(self, module: nn.Module, previous: Any, args: Tuple[Any, ...], kwargs: Dict[str, Any]) -> Any:
        """Run the wrapped call: by default the forward that was there before."""
        return previous(*args, **kwargs)

    def before(self, module: nn.Module, args: Tuple[Any, ...], kwargs: Dict[str, Any]) -> None:
        return None

    def after(self, module: nn.Module, args: Tuple[Any, ...], kwargs: Dict[str, Any], output: Any) -> Any:
        """Return a new output, or None to keep it."""
        return None


def _overrides(hook: Any, name: str, base: type) -> bool:
    return getattr(type(hook), name) is not getattr(base, name)


def _wrapped_forward(hook: ForwardWrapHook, module: nn.Module, previous: Any, *args: Any, **kwargs: Any) -> Any:
    hook.before(module, args, kwargs)
    output = hook.call(module, previous, args, kwargs)
    replaced = hook.after(module, args, kwargs, output)
    return output if replaced is None else replaced


@dataclass
class _Attached:
    module: nn.Module
    hook: Any
    handles: List[Any] = field(default_factory=list)  # torch RemovableHandles
    previous_forward: Any = None  # forward wraps: what was there before
    had_instance_forward: bool = False
    wrapper: Any = None


class HookRuntime:
    """Every hook one owner (the plugin of a wrapped host, or a ``swap_backbone``) attached, removable as one."""

    def __init__(self) -> None:
        self._attached: List[_Attached] = []

    def __len__(self) -> int:
        return len(self._attached)

    def attached(self, module: nn.Module, kind: type) -> bool:
        """Whether a hook of type ``kind`` is attached to ``module`` by this runtime."""
        return any(a.module is module and isinstance(a.hook, kind) for a in self._attached)

    def add(self, module: nn.Module, hook: ModelHook) -> ModelHook:
        """Register ``hook.pre_forward`` / ``hook.post_forward`` (whichever it overrides) on ``module``."""
        if not isinstance(hook, ModelHook):
            raise TypeError(f"HookRuntime.add expects a ModelHook, got {type(hook).__name__}")
        entry = _Attached(module, hook)
        if _overrides(hook, "pre_forward", ModelHook):
            entry.handles.append(module.register_forward_pre_hook(hook.pre_forward))
        if _overrides(hook, "post_forward", ModelHook):
            entry.handles.append(module.register_forward_hook(hook.post_forward, prepend=hook.prepend,
                                                              with_kwargs=hook.with_kwargs))
        self._attached.append(entry)
        return hook

    def wrap_forward(self, module: nn.Module, hook: ForwardWrapHook) -> ForwardWrapHook:
        """Replace ``module.forward`` by ``hook.before``, the previous forward, ``hook.after``.

        The wrapper is a ``functools.partial`` (a deep copy of the model runs the copy) carrying the previous
        forward's ``__wrapped__``, name and docstring, so ``inspect.signature(module.forward)`` is unchanged.
        """
        if not isinstance(hook, ForwardWrapHook):
            raise TypeError(f"HookRuntime.wrap_forward expects a ForwardWrapHook, got {type(hook).__name__}")
        had_instance_forward = "forward" in module.__dict__
        previous = module.forward
        wrapper = functools.update_wrapper(functools.partial(_wrapped_forward, hook, module, previous), previous)
        module.forward = wrapper
        self._attached.append(_Attached(module, hook, previous_forward=previous,
                                        had_instance_forward=had_instance_forward, wrapper=wrapper))
        return hook

    def remove(self, hook: Any) -> None:
        """Detach one hook (and only it)."""
        for i in range(len(self._attached) - 1, -1, -1):
            if self._attached[i].hook is hook:
                self._detach(self._attached[i])
                del self._attached[i]
                return
        raise ValueError(f"{type(hook).__name__} is not attached by this HookRuntime")

    def remove_all(self) -> None:
        """Detach every hook, last attached first."""
        while self._attached:
            self._detach(self._attached[-1])  # raises before touching anything if a forward was re-wrapped
            self._attached.pop()

    @staticmethod
    def _detach(entry: _Attached) -> None:
        for handle in entry.handles:
            handle.remove()
        if entry.wrapper is None:
            return
        module = entry.module
        if module.__dict__.get("forward") is not entry.wrapper:
            raise RuntimeError(
                f"{type(module).__name__}.forward was wrapped again after spatiallm_rgbb attached its hook; remove "
                "that wrapper (e.g. accelerate's remove_hook_from_module) first"
            )
        if entry.had_instance_forward:
            module.forward = entry.previous_forward
        else:
            del module.forward
