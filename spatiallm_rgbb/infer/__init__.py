"""Inference with a SpatialLM-style host and the RGBB adapter (``spatiallm-rgbb infer``).

The steps, one module each:

* :mod:`.loading`: the host from a folder or a Hub id (model type registration through
  :mod:`spatiallm_rgbb.models.registration`), device / dtype, the adapter or LoRA bundle;
* :mod:`spatiallm_rgbb.data.sources`: the semantic-source files -> per-point groups;
* :mod:`.scene`: cleanup + preprocessing with the groups, prompt, ``generate``, decode
  (:mod:`spatiallm_rgbb.layout.decode`);
* :mod:`.command`: the command line (every scene checked first, failures reported at the end, atomic outputs).

Python: :func:`load_model`, :func:`scene_groups`, :func:`prepare_point_cloud`, :func:`generate_layout_text`,
:func:`prediction_to_layout`, :func:`predict_layout`.
"""

from typing import TYPE_CHECKING

from ..lazy_exports import lazy_exports

__getattr__, __dir__ = lazy_exports(__name__, {
    **{n: "..data.sources" for n in ("SOURCE_KINDS", "SemanticSource", "lifted_groups", "scene_groups", "target_groups")},
    "decode_layout": "..layout.decode", "prediction_to_layout": "..layout.decode",
    "HostRegistrationError": "..models.errors", "register_reference_host": "..models.registration",
    **{n: ".command" for n in ("add_arguments", "main", "register", "run")},
    **{n: ".loading" for n in ("find_host", "is_wrapped_model", "load_model", "num_bins_of", "resolve_device",
                               "resolve_dtype")},
    **{n: ".scene" for n in ("PreparedScene", "SceneResult", "generate_layout_text", "predict_layout",
                             "prepare_point_cloud")},
})

if TYPE_CHECKING:  # pragma: no cover - for type checkers and IDEs only
    from ..data.sources import SOURCE_KINDS, SemanticSource, lifted_groups, scene_groups, target_groups
    from ..layout.decode import decode_layout, prediction_to_layout
    from ..models.registration import HostRegistrationError, register_reference_host
    from .command import add_arguments, main, register, run
    from .loading import find_host, is_wrapped_model, load_model, num_bins_of, resolve_device, resolve_dtype
    from .scene import PreparedScene, SceneResult, generate_layout_text, predict_layout, prepare_point_cloud

__all__ = [
    "HostRegistrationError",
    "PreparedScene",
    "SOURCE_KINDS",
    "SceneResult",
    "SemanticSource",
    "add_arguments",
    "decode_layout",
    "find_host",
    "generate_layout_text",
    "is_wrapped_model",
    "lifted_groups",
    "load_model",
    "main",
    "num_bins_of",
    "predict_layout",
    "prediction_to_layout",
    "prepare_point_cloud",
    "register",
    "register_reference_host",
    "resolve_device",
    "resolve_dtype",
    "run",
    "scene_groups",
    "target_groups",
]
