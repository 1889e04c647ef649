"""PEP 562 lazy exports for a package ``__init__``: the public names resolve on first use, so importing the
package (and every ``--help``) does not import torch / transformers through modules it does not use yet.

>>> __getattr__, __dir__ = lazy_exports(__name__, {"LayoutDataset": ".dataset"})   # in a package __init__
"""

from __future__ import annotations

import importlib
import importlib.util
import sys
from typing import Any, Callable, List, Mapping, Tuple


def lazy_exports(package: str, exports: Mapping[str, str]) -> Tuple[Callable[[str], Any], Callable[[], List[str]]]:
    """``(__getattr__, __dir__)`` for ``package``: ``exports`` maps a public name to the relative module that
    defines it; the first access imports that module and caches the value in the package's namespace. A name
    that is a submodule of the package (``package.dataset``) imports that submodule, as an eager ``__init__``
    that imported it would have made it reachable."""
    table = dict(exports)

    def __getattr__(name: str) -> Any:
        module = table.get(name)
        if module is None and not name.startswith("_") and importlib.util.find_spec(f"{package}.{name}") is not None:
            return importlib.import_module(f"{package}.{name}")
        if module is None:
            raise AttributeError(f"module {package!r} has no attribute {name!r}")
        value = getattr(importlib.import_module(module, package), name)
        setattr(sys.modules[package], name, value)
        return value

    def __dir__() -> List[str]:
        return sorted(set(vars(sys.modules[package])) | set(table))

    return __getattr__, __dir__
