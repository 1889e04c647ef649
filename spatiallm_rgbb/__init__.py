"""spatiallm-rgbb: coarse semantic (RGBB) injection for SpatialLM-style point-LLM pipelines.

>>> import spatiallm_rgbb
>>> model = spatiallm_rgbb.wrap(model)                  # in place, returns the same object
>>> spatiallm_rgbb.save_adapter(model, "out/adapter")   # rgbb_config.json + rgbb_adapter.safetensors
>>> spatiallm_rgbb.unwrap(model)                        # back to the original model
"""

__version__ = "0.1.0"

from .adapter_io import read_adapter, save_adapter
from .backbone import swap_backbone
from .codes import (
    FOREGROUND_NAMES,
    FURNITURE,
    GROUP_NAMES,
    OPENING,
    OTHER,
    WALL,
    append_codes,
    append_groups,
    codes_to_groups,
    groups_to_codes,
    validate_codes,
)
from .config import RGBBConfig
from .containers import find_wrapped_host, is_wrapped
from .parameters import count_plugin_parameters, parameter_breakdown, print_trainable_parameters
from .wrap import get_plugin, last_loss_terms, unwrap, wrap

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
