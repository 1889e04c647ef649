"""Fine-tuning with SpatialLM's own recipe and the RGBB plugin on: ``spatiallm-rgbb train CONFIG.yaml``.

Modules: :mod:`.options` (the yaml, its overrides and the ``rgbb:`` block), :mod:`.launch` (importing SpatialLM's
tuner, torchrun relaunch, the DeepSpeed stage), :mod:`.preflight` (every dataset record checked before the work),
:mod:`.scene_codes` (a record's per-point code from the oracle / labels / none), :mod:`.mm_codes` (the code columns
in SpatialLM's point-cloud path), :mod:`.session` (the runtime patches of SpatialLM's tuner), :mod:`.outputs`
(adapter folders, complete-checkpoint markers, :func:`load_trained`), :mod:`.command` and :mod:`.worker`.

Nothing here imports SpatialLM at import time; nothing of SpatialLM's code is copied.
"""

from __future__ import annotations

from typing import Any


def load_trained(output_dir: Any, **kwargs: Any):
    """The trained wrapped model and tokenizer of an ``output_dir`` (see :func:`.outputs.load_trained`)."""
    from .outputs import load_trained as _load

    return _load(output_dir, **kwargs)


__all__ = ["load_trained"]
