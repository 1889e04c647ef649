"""PEP 562 lazy exports for a package ``__init__``: the public names resolve on first use, so importing the
package (and every ``--help``) does not import torch / transformers through modules it does not use yet.

>>> __getattr__, __dir__ = lazy_exports(__name__, {"LayoutDataset": ".dataset"})   # in a package __init__

The one mechanism for every package of the project, the top-level ``spatiallm_rgbb`` included.
"""

from __future__ import annotations

import importlib
import importlib.util
import sys
import types
from typing import Any, Callable, Dict, List, Mapping, Tuple

_TABLE_ATTR = "_lazy_export_table"


class _LazyPackage(types.ModuleType):
    """A package whose public function shares its name with a submodule (``spatiallm_rgbb.wrap``, the function, in
    ``spatiallm_rgbb/wrap.py``): importing the submodule would set it as the package's attribute and hide the
    function; this class keeps the function (the submodule stays reachable as ``sys.modules[...]``)."""

    def __setattr__(self, name: str, value: Any) -> None:
        table: Dict[str, str] = self.__dict__.get(_TABLE_ATTR, {})
        if isinstance(value, types.ModuleType) and table.get(name) == "." + name:
            return
        super().__setattr__(name, value)


def lazy_exports(package: str, exports: Mapping[str, str]) -> Tuple[Callable[[str], Any], Callable[[], List[str]]]:
    """``(__getattr__, __dir__)`` for ``package``: ``exports`` maps a public name to the relative module that
    defines it; the first access imports that module and caches the value in the package's namespace. A name
    that is a submodule of the package (``package.dataset``) imports that submodule, as an eager ``__init__``
    that imported it would have made it reachable. A public name that is also the name of the submodule defining
    it stays the exported value after that submodule is imported."""
    table = dict(exports)
    module_obj = sys.modules[package]
    if any(module == "." + name for name, module in table.items()):
        module_obj.__dict__[_TABLE_ATTR] = table
        module_obj.__class__ = _LazyPackage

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
        return sorted((set(vars(sys.modules[package])) - {_TABLE_ATTR}) | set(table))

    return __getattr__, __dir__
