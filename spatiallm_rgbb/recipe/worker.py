"""One torchrun rank of ``spatiallm-rgbb train`` (``python -m spatiallm_rgbb.recipe.worker CONFIG [key=value ...]``).

The parent command already checked the input; each rank parses the same yaml and overrides again (cheap), imports
SpatialLM's tuner (from ``SPATIALLM_SRC`` / ``PYTHONPATH``, set by the parent), and runs SpatialLM's ``run_exp``
with the plugin switched on (:func:`train_here`). ``SPATIALLM_RGBB_COMPAT=1`` enables :mod:`spatiallm_rgbb.compat`.
"""

from __future__ import annotations

import os
import sys
from typing import Any, Dict, List, Optional


def train_here(spl_args: Dict[str, Any], options: Any, tuner: Any, compat: bool = False) -> None:
    """SpatialLM's ``run_exp(spl_args)`` in this process with the plugin on (and compat fixes when asked)."""
    from .session import run_recipe

    session = None
    if compat:
        from .. import compat as compat_layer

        session = compat_layer.enable("cuda" if _cuda() else "cpu")
    try:
        run_recipe(spl_args, options, tuner)
    finally:
        if session is not None:
            session.close()


def _cuda() -> bool:
    import torch

    return torch.cuda.is_available()


def main(argv: Optional[List[str]] = None) -> int:
    from .launch import COMPAT_ENV, import_tuner
    from .options import load_recipe_args

    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv:
        print("usage: python -m spatiallm_rgbb.recipe.worker CONFIG.yaml [key=value ...]", file=sys.stderr)
        return 2
    spl_args, options = load_recipe_args(argv[0], argv[1:])
    tuner = import_tuner(None)
    train_here(spl_args, options, tuner, compat=os.environ.get(COMPAT_ENV) == "1")
    return 0


if __name__ == "__main__":
    sys.exit(main())
