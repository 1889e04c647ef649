"""Opt-in compatibility layer: run SpatialLM's real Sonata host on CPU / without flash_attn.

Nothing here is active until :func:`enable` (or ``with enabled(...)``, or ``spatiallm-rgbb infer --compat``).
Each fix checks whether this machine needs it (flash_attn importable? spconv version, CPU build, device, torch
threads?), applies only then, logs ONE warning line (logger ``spatiallm_rgbb.compat``) and is undone exactly by
:func:`disable` or on leaving the context manager. No upstream file is edited. See :mod:`.fixes` for what each fix
does and docs/real_spatiallm_check.md for the failures they answer.
"""

from spatiallm_rgbb.compat.fixes import FIXES, CompatFix, Target
from spatiallm_rgbb.compat.layer import CompatSession, active, disable, enable, enabled, needed, resolve_target
from spatiallm_rgbb.compat.patching import AttributePatch, PatchSet

__all__ = [
    "FIXES", "CompatFix", "Target", "CompatSession", "active", "disable", "enable", "enabled", "needed",
    "resolve_target", "AttributePatch", "PatchSet",
]
