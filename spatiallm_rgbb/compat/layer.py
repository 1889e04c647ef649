"""Enable / disable the opt-in compatibility fixes (a process-wide, exactly reversible set of patches).

::

    from spatiallm_rgbb import compat

    with compat.enabled("cpu"):          # only the fixes this machine needs; one warning line each
        model = AutoModelForCausalLM.from_pretrained(path)   # SpatialLM builds Sonata without flash_attn
        model.generate(...)
    # every patched attribute is the original object again

    compat.enable("cpu"); ...; compat.disable()              # the same without a with-block
"""

from __future__ import annotations

import contextlib
import logging
import threading
from dataclasses import dataclass, field
from typing import Dict, Iterator, List, Optional, Sequence, Union

import torch

from spatiallm_rgbb.compat.fixes import FIXES, CompatFix, Target
from spatiallm_rgbb.compat.patching import PatchSet

logger = logging.getLogger("spatiallm_rgbb.compat")

_LOCK = threading.RLock()
_ACTIVE: Dict[str, PatchSet] = {}  # fix name -> its patches, in the order applied


@dataclass
class CompatSession:
    """What one :func:`enable` call applied (``applied``: fix names; ``messages``: the logged lines)."""

    applied: List[str] = field(default_factory=list)
    messages: List[str] = field(default_factory=list)
    closed: bool = False

    def close(self) -> None:
        """Undo the fixes this call applied (newest first); fixes applied by other calls stay. Idempotent."""
        if not self.closed:
            self.closed = True
            _restore(list(reversed(self.applied)))


def resolve_target(device: Union[None, str, torch.device] = None) -> Target:
    """The device type the model will run on: ``None`` / "auto" -> cuda when available, else cpu.

    Raises:
        ValueError: a device string torch does not know.
    """
    if device is None or (isinstance(device, str) and device == "auto"):
        return Target("cuda" if torch.cuda.is_available() else "cpu")
    try:
        return Target(torch.device(device).type)
    except (RuntimeError, TypeError) as e:
        raise ValueError(f"compat: device must be 'auto', 'cpu', 'cuda' or 'cuda:N', got {device!r} ({e})") from None


def _known(fixes: Optional[Sequence[str]]) -> List[CompatFix]:
    if fixes is None:
        return list(FIXES)
    by_name = {f.name: f for f in FIXES}
    unknown = [n for n in fixes if n not in by_name]
    if unknown:
        raise ValueError(f"compat: unknown fix name(s) {unknown}; known: {sorted(by_name)}")
    return [by_name[n] for n in fixes]


def needed(device: Union[None, str, torch.device] = None,
           fixes: Optional[Sequence[str]] = None) -> Dict[str, Optional[str]]:
    """For each fix: why it is needed on ``device`` (a reason), or None when it is not. Changes nothing."""
    target = resolve_target(device)
    return {f.name: f.check(target) for f in _known(fixes)}


def enable(device: Union[None, str, torch.device] = None, fixes: Optional[Sequence[str]] = None) -> CompatSession:
    """Apply each fix that ``device`` needs and is not active yet; log one warning line per applied fix.

    Args:
        device: where the model runs ("auto" / None, "cpu", "cuda[:N]", a torch.device).
        fixes: restrict to these fix names (default: all; see :data:`spatiallm_rgbb.compat.FIXES`).

    Returns:
        a :class:`CompatSession`; its ``close()`` undoes exactly what this call applied.
    """
    target = resolve_target(device)
    session = CompatSession()
    with _LOCK:
        for fix in _known(fixes):
            if fix.name in _ACTIVE or fix.check(target) is None:
                continue
            patches = PatchSet()
            try:
                message = fix.apply(patches, target)
            except Exception:
                patches.restore()
                raise
            _ACTIVE[fix.name] = patches
            session.applied.append(fix.name)
            session.messages.append(message)
            logger.warning("compat fix %s: %s", fix.name, message)
    return session


def _restore(names: Sequence[str]) -> None:
    errors: List[BaseException] = []
    with _LOCK:
        for name in names:
            patches = _ACTIVE.pop(name, None)
            if patches is None:
                continue
            try:
                patches.restore()
            except Exception as e:  # noqa: BLE001  (undo the others, then report)
                errors.append(e)
    if errors:
        raise errors[0]


def disable() -> List[str]:
    """Undo every active fix, newest first; return their names."""
    with _LOCK:
        names = list(reversed(list(_ACTIVE)))
        _restore(names)
    return names


def active() -> List[str]:
    """The names of the fixes in force, in the order they were applied."""
    with _LOCK:
        return list(_ACTIVE)


@contextlib.contextmanager
def enabled(device: Union[None, str, torch.device] = None,
            fixes: Optional[Sequence[str]] = None) -> Iterator[CompatSession]:
    """``with enabled(device): ...``: :func:`enable` on entry, undo what it applied on exit (also on an error)."""
    session = enable(device, fixes)
    try:
        yield session
    finally:
        session.close()
