"""spatiallm-rgbb: coarse semantic (RGBB) injection for SpatialLM-style point-LLM pipelines.

>>> import spatiallm_rgbb
>>> model = spatiallm_rgbb.wrap(model)                  # in place, returns the same object
>>> spatiallm_rgbb.save_adapter(model, "out/adapter")   # rgbb_config.json + rgbb_adapter.safetensors
>>> spatiallm_rgbb.unwrap(model)                        # back to the original model
"""

from typing import TYPE_CHECKING

from ._version import __version__
from .lazy_exports import lazy_exports as _lazy_exports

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


__getattr__, __dir__ = _lazy_exports(__name__, _EXPORTS)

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
