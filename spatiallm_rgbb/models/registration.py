"""Making a host's ``model_type`` known to transformers before ``from_pretrained``.

``AutoModelForCausalLM.from_pretrained(path)`` only builds a model whose ``config.json`` ``model_type`` is
registered with ``AutoConfig`` / ``AutoModelForCausalLM``. Point-LLMs such as SpatialLM register theirs when their
package is imported (``spatiallm``'s model modules call ``AutoConfig.register("spatiallm_qwen", ...)``); without
that import transformers answers with its generic "upgrade transformers" advice, which is wrong here.

:func:`ensure_host_registered` reads the model's config (local folder or Hub id, resolved like ``from_pretrained``:
offline the local Hugging Face cache serves), and when its ``model_type`` is unknown imports the package that
registers it: ``host_module`` when given, else the package known for that type (:data:`KNOWN_HOST_PACKAGES`).
Every failure is a :class:`HostRegistrationError` naming the model type, the package to install and the flag.

:func:`register_reference_host` registers the project's own reference host (``spatiallm_rgbb_reference``).
"""

from __future__ import annotations

import importlib
import os
from pathlib import Path
from typing import Any, Dict, Optional, Union

from transformers import AutoConfig, AutoModelForCausalLM, PretrainedConfig

from .errors import HostRegistrationError
from .host import SpatialLMLikeConfig, SpatialLMLikeForCausalLM

PathLike = Union[str, os.PathLike]

#: ``model_type`` -> the package whose import registers it with transformers.
KNOWN_HOST_PACKAGES: Dict[str, str] = {
    "spatiallm_qwen": "spatiallm",
    "spatiallm_llama": "spatiallm",
}
#: How to get each known package (shown in the error when its import fails).
_INSTALL_HINTS: Dict[str, str] = {
    "spatiallm": "install SpatialLM (git clone https://github.com/manycore-research/SpatialLM && pip install -e SpatialLM)",
}



def register_reference_host() -> None:
    """Register the reference host (``spatiallm_rgbb_reference``) with ``AutoConfig`` / ``AutoModelForCausalLM``.

    Idempotent (``exist_ok``): safe to call before every load.
    """
    AutoConfig.register(SpatialLMLikeConfig.model_type, SpatialLMLikeConfig, exist_ok=True)
    AutoModelForCausalLM.register(SpatialLMLikeConfig, SpatialLMLikeForCausalLM, exist_ok=True)


def is_registered(model_type: str) -> bool:
    """Whether transformers' ``AutoConfig`` knows ``model_type`` (built in, or registered by a package)."""
    from transformers.models.auto.configuration_auto import CONFIG_MAPPING

    return model_type in CONFIG_MAPPING


def read_model_type(model_path: PathLike, **hub_kwargs: Any) -> str:
    """The ``model_type`` in the config of a local folder or a Hub id, without building the config class.

    Args:
        model_path: a ``save_pretrained`` folder, or a Hub id resolved like ``from_pretrained`` (offline with
            ``HF_HUB_OFFLINE=1`` the local cache serves).
        hub_kwargs: ``revision``, ``cache_dir``, ``local_files_only``, ... passed to transformers' config lookup.

    Raises:
        FileNotFoundError: no such folder and no such Hub id (or not in the cache when offline), or no config.json.
        ValueError: the config has no ``model_type``.
    """
    path = str(model_path)
    local = Path(path)
    if local.is_dir() and not (local / "config.json").is_file():
        raise FileNotFoundError(f"{local / 'config.json'} not found: --model_path must be a save_pretrained folder")
    try:
        config_dict, _ = PretrainedConfig.get_config_dict(path, **hub_kwargs)
    except (OSError, ValueError) as exc:
        if local.exists():
            raise FileNotFoundError(f"model {path!r}: no config.json could be read ({exc})") from None
        raise FileNotFoundError(
            f"model {path!r} is neither a local folder nor a Hub id whose config.json could be read (offline, only "
            f"the local Hugging Face cache serves): {_first_line(exc)}"
        ) from None
    model_type = config_dict.get("model_type")
    if not isinstance(model_type, str) or not model_type:
        raise ValueError(f"model {path!r}: its config.json has no 'model_type' (got {model_type!r})")
    return model_type


def import_host_module(name: str, model_type: Optional[str] = None) -> None:
    """Import the package that registers a host with transformers; raise :class:`HostRegistrationError` if it fails."""
    try:
        importlib.import_module(name)
    except ImportError as exc:
        what = f"model type {model_type!r}" if model_type else "the host"
        hint = _INSTALL_HINTS.get(name.split(".")[0], f"install the package that provides {name!r}")
        raise HostRegistrationError(
            f"{what} needs the package {name!r} (it registers the model with transformers), but importing it failed: "
            f"{_first_line(exc)}; {hint}, or pass --host_module NAME (load_model(host_module=...)) for another package"
        ) from None


def ensure_host_registered(
    model_path: PathLike, host_module: Optional[str] = None, **hub_kwargs: Any
) -> str:
    """Make the ``model_type`` of ``model_path`` known to transformers; returns it (see the module docstring).

    Args:
        model_path: local folder or Hub id.
        host_module: a package to import first (``--host_module``); it must register the model type.

    Raises:
        HostRegistrationError: the type is unknown and no package registered it.
        FileNotFoundError / ValueError: from :func:`read_model_type`.
    """
    register_reference_host()
    model_type = read_model_type(model_path, **hub_kwargs)
    if host_module:
        import_host_module(host_module, model_type)
    if is_registered(model_type):
        return model_type
    package = KNOWN_HOST_PACKAGES.get(model_type)
    if package is None:
        known = ", ".join(f"{t} ({p})" for t, p in sorted(KNOWN_HOST_PACKAGES.items()))
        raise HostRegistrationError(
            f"model type {model_type!r} of {model_path} is not registered with transformers"
            + (f", and importing --host_module {host_module!r} did not register it" if host_module else "")
            + "; install the package that defines this model and pass --host_module NAME (load_model(host_module="
            f"...)) so that it is imported first (known without the flag: {known})"
        )
    import_host_module(package, model_type)
    if not is_registered(model_type):
        raise HostRegistrationError(
            f"model type {model_type!r}: importing {package!r} did not register it with transformers; pass "
            "--host_module NAME naming the module that calls AutoConfig.register"
        )
    return model_type


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return text[0] if text else type(exc).__name__


__all__ = [
    "HostRegistrationError",
    "KNOWN_HOST_PACKAGES",
    "ensure_host_registered",
    "import_host_module",
    "is_registered",
    "read_model_type",
    "register_reference_host",
]
