"""spatiallm-rgbb: coarse semantic (RGBB) injection for SpatialLM-style point-LLM pipelines.

>>> import spatiallm_rgbb
>>> model = spatiallm_rgbb.wrap(model)                  # in place, returns the same object
>>> spatiallm_rgbb.save_adapter(model, "out/adapter")   # rgbb_config.json + rgbb_adapter.safetensors
>>> spatiallm_rgbb.unwrap(model)                        # back to the original model
"""

import importlib
import sys
import types
from typing import TYPE_CHECKING, Any, List

__version__ = "0.1.0"

# The public names resolve lazily (PEP 562), so that ``import spatiallm_rgbb`` and ``spatiallm-rgbb --help``
# import no torch; the first use of a name imports its module. {name -> submodule}
_EXPORTS = {
    "read_adapter": ".adapter_io", "save_adapter": ".adapter_io",
    "swap_backbone": ".backbone",
    **{n: ".codes" for n in ("FOREGROUND_NAMES", "FURNITURE", "GROUP_NAMES", "OPENING", "OTHER", "WALL",
                             "append_codes", "append_groups", "codes_to_groups", "groups_to_codes", "validate_codes")},
    "RGBBConfig": ".config",
    "find_wrapped_host": ".containers", "is_wrapped": ".containers",
    "count_plugin_parameters": ".parameters", "parameter_breakdown": ".parameters",
    "print_trainable_parameters": ".parameters",
    "get_plugin": ".wrap", "last_loss_terms": ".wrap", "unwrap": ".wrap", "wrap": ".wrap",
}

if TYPE_CHECKING:  # pragma: no cover - for type checkers and IDEs only
    from .adapter_io import read_adapter, save_adapter
    from .backbone import swap_backbone
    from .codes import (FOREGROUND_NAMES, FURNITURE, GROUP_NAMES, OPENING, OTHER, WALL, append_codes, append_groups,
                        codes_to_groups, groups_to_codes, validate_codes)
    from .config import RGBBConfig
    from .containers import find_wrapped_host, is_wrapped
    from .parameters import count_plugin_parameters, parameter_breakdown, print_trainable_parameters
    from .wrap import get_plugin, last_loss_terms, unwrap, wrap


def __getattr__(name: str) -> Any:
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(module, __name__), name)
    globals()[name] = value
    return value


def __dir__() -> List[str]:
    return sorted(set(globals()) | set(_EXPORTS))


class _Package(types.ModuleType):
    """Keeps a public function whose name is also a submodule (``wrap``) from being replaced by that submodule
    when the submodule is first imported (the import system sets it as an attribute of the package)."""

    def __setattr__(self, name: str, value: Any) -> None:
        if isinstance(value, types.ModuleType) and _EXPORTS.get(name) == "." + name:
            return  # reachable as sys.modules["spatiallm_rgbb.<name>"]; the attribute stays the function
        super().__setattr__(name, value)


sys.modules[__name__].__class__ = _Package

__all__ = [
    "FOREGROUND_NAMES",
    "FURNITURE",
    "GROUP_NAMES",
    "OPENING",
    "OTHER",
    "RGBBConfig",
    "WALL",
    "__version__",
    "append_codes",
    "append_groups",
    "codes_to_groups",
    "count_plugin_parameters",
    "find_wrapped_host",
    "get_plugin",
    "groups_to_codes",
    "is_wrapped",
    "last_loss_terms",
    "parameter_breakdown",
    "print_trainable_parameters",
    "read_adapter",
    "save_adapter",
    "swap_backbone",
    "unwrap",
    "validate_codes",
    "wrap",
]
