"""Exactly reversible attribute patches (the compatibility layer's only way to change third-party code).

An :class:`AttributePatch` remembers whether the owner (a module or a class) held the attribute *itself* (in its
``__dict__``) and the object it held. Restoring puts that very object back, or deletes the attribute when it was
inherited or absent, so after :meth:`PatchSet.restore` ``vars(owner)`` is what it was before, key for key and
object for object. Nothing is edited on disk.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Callable, List

_MISSING = object()


@dataclass
class AttributePatch:
    """One ``setattr(owner, name, new)`` that can be undone exactly.

    Attributes:
        owner: the module or class patched.
        name: the attribute name.
        original: what ``vars(owner)[name]`` held before (``_MISSING`` when the owner did not hold it itself, e.g. an
            inherited method or an absent attribute).
        new: the replacement set on the owner.
    """

    owner: Any
    name: str
    original: Any
    new: Any

    def restore(self) -> None:
        """Put the original back (or delete the attribute when the owner did not hold one itself).

        Raises:
            RuntimeError: when someone else replaced the attribute after this patch (restoring would drop their
                change); the attribute is then left as it is.
        """
        current = vars(self.owner).get(self.name, _MISSING)
        if current is not self.new:
            raise RuntimeError(
                f"cannot undo the compat patch of {_qualname(self.owner)}.{self.name}: it was replaced after the patch "
                f"(expected the patch object {self.new!r}, found {current!r})"
            )
        if self.original is _MISSING:
            delattr(self.owner, self.name)
        else:
            setattr(self.owner, self.name, self.original)


@dataclass
class PatchSet:
    """The patches of one fix, undone newest first."""

    patches: List[AttributePatch] = field(default_factory=list)
    _undo: List[Callable[[], None]] = field(default_factory=list)

    def setattr(self, owner: Any, name: str, new: Any) -> AttributePatch:
        """Set ``owner.name = new`` and record how to undo it."""
        patch = AttributePatch(owner, name, vars(owner).get(name, _MISSING), new)
        setattr(owner, name, new)
        self.patches.append(patch)
        self._undo.append(patch.restore)
        return patch

    def on_restore(self, fn: Callable[[], None]) -> None:
        """Run ``fn`` on restore (for state that is not an attribute, e.g. torch's thread count)."""
        self._undo.append(fn)

    def restore(self) -> None:
        """Undo every patch and callback, newest first; raise the first error after trying all of them."""
        errors: List[BaseException] = []
        for step in reversed(self._undo):
            try:
                step()
            except Exception as e:  # noqa: BLE001  (keep undoing the rest, report the first failure)
                errors.append(e)
        self.patches.clear()
        self._undo.clear()
        if errors:
            raise errors[0]


def _qualname(owner: Any) -> str:
    return getattr(owner, "__qualname__", None) or getattr(owner, "__name__", None) or type(owner).__name__
