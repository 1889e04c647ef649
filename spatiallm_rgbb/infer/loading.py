"""Loading the user's host for inference: device and dtype, model type registration, tokenizer, adapter.

:func:`load_model` takes what SpatialLM's ``inference.py`` takes (a local ``save_pretrained`` folder or a Hub id,
resolved by ``from_pretrained``; offline the local Hugging Face cache serves) and adds the RGBB adapter. Hosts
whose ``model_type`` transformers does not know are registered first by importing their package
(:func:`spatiallm_rgbb.models.registration.ensure_host_registered`: ``spatiallm`` for SpatialLM's types, or
``host_module``).
"""

from __future__ import annotations

import contextlib
import os
import sys
from pathlib import Path
from typing import Any, Iterator, Optional, Tuple, Union

import torch
import transformers
from packaging import version
from safetensors import SafetensorError as _SafetensorError
from torch import nn
from transformers import AutoModelForCausalLM, AutoTokenizer

from ..adapter_io import CONFIG_NAME
from ..models.registration import ensure_host_registered
from ..train.checkpoint import ADAPTER_SUBDIR as TRAINED_ADAPTER_SUBDIR
from ..train.lora import is_lora_bundle, load_lora_bundle
from ..containers import is_wrapped, wrapped_host_or_none
from ..hub_ids import check_model_path
from ..wrap import wrap

PathLike = Union[str, os.PathLike]
INFERENCE_DTYPES = ("auto", "float32", "bfloat16", "float16")
_DTYPE_KW = "dtype" if version.parse(transformers.__version__) >= version.parse("4.56") else "torch_dtype"


def _note(message: str) -> None:
    """One line on stderr that never breaks a progress bar."""
    from tqdm import tqdm

    tqdm.write(message, file=sys.stderr)


def resolve_device(device: str = "auto") -> torch.device:
    """``auto`` / ``cpu`` / ``cuda`` / ``cuda:i`` -> a usable ``torch.device``.

    Raises:
        ValueError: an unknown device string, or CUDA asked for where it is not available (names what torch has).
    """
    name = str(device).strip().lower()
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        dev = torch.device(name)
    except RuntimeError:
        raise ValueError(f"--device {device!r}: expected cpu, cuda, cuda:<index> or auto") from None
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            build = "built without CUDA" if torch.version.cuda is None else f"CUDA {torch.version.cuda}, no GPU visible"
            raise ValueError(f"--device {device}: CUDA is not available (torch {torch.__version__}, {build}); "
                             "use --device cpu")
        count = torch.cuda.device_count()
        if dev.index is not None and dev.index >= count:
            raise ValueError(f"--device {device}: only {count} CUDA device(s) are visible (cuda:0..cuda:{count - 1})")
    elif dev.type != "cpu":
        raise ValueError(f"--device {device!r}: expected cpu, cuda, cuda:<index> or auto")
    return dev


def resolve_dtype(dtype: str, device: torch.device, note: bool = True) -> torch.dtype:
    """``--inference_dtype`` -> a torch dtype; ``auto`` is bfloat16 on CUDA (SpatialLM's default), float32 on CPU."""
    name = str(dtype).strip().lower()
    if name not in INFERENCE_DTYPES:
        raise ValueError(f"--inference_dtype {dtype!r}: expected one of {', '.join(INFERENCE_DTYPES)}")
    if name == "auto":
        name = "bfloat16" if device.type == "cuda" else "float32"
        if note and device.type != "cuda":
            _note("note: inference in float32 on CPU (SpatialLM's bfloat16 default is for CUDA; "
                  "--inference_dtype bfloat16 forces it)")
    return getattr(torch, name)


def _from_pretrained(what: str, loader, model_path: str, **kwargs: Any):
    try:
        return loader(model_path, **kwargs)
    except (OSError, ValueError, TypeError, KeyError, RuntimeError) as exc:
        first = (str(exc).strip().splitlines() or [type(exc).__name__])[0]
        raise ValueError(f"model {model_path}: could not load its {what} ({type(exc).__name__}: {first})") from None


def load_model(
    model_path: PathLike,
    adapter: Optional[PathLike] = None,
    dtype: str = "auto",
    device: str = "auto",
    host_module: Optional[str] = None,
    **hub_kwargs: Any,
) -> Tuple[nn.Module, Any]:
    """Load a host and its tokenizer (``from_pretrained``), then the adapter, if any.

    Args:
        model_path: a ``save_pretrained`` folder (``config.json``, weights, tokenizer files) or a Hub id.
        adapter: a ``save_adapter`` folder (wrapped with :func:`spatiallm_rgbb.wrap`) or a LoRA bundle.
        dtype: ``float32``, ``bfloat16``, ``float16`` or ``auto`` (bfloat16 on CUDA, float32 on CPU).
        device: ``cpu``, ``cuda[:i]`` or ``auto``.
        host_module: a package to import before loading, which registers the host's ``model_type`` with
            transformers (default: ``spatiallm`` for SpatialLM's types, nothing for registered ones).
        hub_kwargs: ``revision``, ``cache_dir``, ``local_files_only``, ... for every ``from_pretrained``.

    Returns:
        ``(model, tokenizer)``; the model is in eval mode, its point encoder in float32.

    Raises:
        ValueError: bad device / dtype, CUDA unavailable, unloadable files.
        FileNotFoundError: no such folder or Hub id, no adapter.
        spatiallm_rgbb.models.registration.HostRegistrationError: the model type cannot be registered.
    """
    check_model_path(model_path)  # a local-looking path that does not exist: at once, not after Hub retries
    dev = resolve_device(device)
    torch_dtype = resolve_dtype(dtype, dev)
    if adapter is not None and not Path(adapter).is_dir():
        raise FileNotFoundError(f"--adapter {adapter}: no such folder")
    path = str(model_path)
    ensure_host_registered(path, host_module, **hub_kwargs)
    tokenizer = _from_pretrained("tokenizer", AutoTokenizer.from_pretrained, path, **hub_kwargs)
    own = trained_adapter(path)
    if adapter is None and own is not None:
        adapter = own
        _note(f"note: {path} holds its RGBB adapter ({adapter}, written by spatiallm-rgbb train or quickstart "
              "--save_model): applied")
    # the host's from_pretrained skips the rgbb.* tensors of a trained folder (the adapter restores them): no warning
    with _quiet_unused_weights(own is not None and adapter is not None):
        model = _from_pretrained("weights", AutoModelForCausalLM.from_pretrained, path,
                                 **{_DTYPE_KW: torch_dtype}, **hub_kwargs)
    model.to(dev)
    if hasattr(model, "set_point_backbone_dtype"):
        model.set_point_backbone_dtype(torch.float32)
    elif hasattr(model, "point_backbone"):
        model.point_backbone.to(torch.float32)
    if adapter is not None:
        model = _apply_adapter(model, Path(adapter))
        model.to(dev)
    else:
        _refuse_dropped_rgbb(model, path)
    model.eval()
    return model, tokenizer


@contextlib.contextmanager
def _quiet_unused_weights(active: bool) -> Iterator[None]:
    """While active, transformers' "Some weights of the model checkpoint ... were not used" warning is silenced."""
    if not active:
        yield
        return
    logger = transformers.utils.logging.get_logger("transformers.modeling_utils")
    level = logger.level
    logger.setLevel(40)  # ERROR
    try:
        yield
    finally:
        logger.setLevel(level)


def trained_adapter(model_path: PathLike) -> Optional[Path]:
    """``MODEL/rgbb_adapter`` of a local folder written by ``spatiallm-rgbb train`` (output_dir or checkpoint)."""
    candidate = Path(str(model_path)) / TRAINED_ADAPTER_SUBDIR
    return candidate if (candidate / CONFIG_NAME).is_file() else None


def _refuse_dropped_rgbb(model: nn.Module, path: str) -> None:
    """A local folder whose weights hold ``rgbb.*`` tensors loaded without its adapter: say so, do not go on."""
    if not Path(path).is_dir() or is_wrapped(model):
        return
    from ..adapter_io import rgbb_keys_in

    keys = rgbb_keys_in(path)
    if keys:
        raise ValueError(
            f"model {path}: its weights hold {len(keys)} rgbb.* tensors (trained with the RGBB plugin) but it has no "
            f"{TRAINED_ADAPTER_SUBDIR}/ folder, and from_pretrained dropped them; pass --adapter (a save_adapter "
            "folder of this run, e.g. from adapter_from_checkpoint)"
        )


def _apply_adapter(model: nn.Module, adapter: Path) -> nn.Module:
    try:
        if is_lora_bundle(adapter):
            return load_lora_bundle(model, adapter)
        if (adapter / CONFIG_NAME).is_file():
            wrap(model, adapter=adapter)
            return model
    except _SafetensorError as exc:  # a truncated / garbage weights file: name the folder, not only the header
        raise ValueError(f"--adapter {adapter}: unreadable weights file ({exc})") from None
    found = sorted(p.name for p in adapter.iterdir())[:8]
    raise FileNotFoundError(
        f"--adapter {adapter}: neither a save_adapter folder ({CONFIG_NAME}) nor a LoRA bundle (bundle.json); "
        f"it holds {found}"
    )


def find_host(model: nn.Module) -> nn.Module:
    """The host inside ``model``: the wrapped module when there is one (PEFT / DDP containers), else ``model``."""
    host = wrapped_host_or_none(model)
    return model if host is None else host


def is_wrapped_model(model: nn.Module) -> bool:
    """Whether ``model`` (or the host inside a PEFT container) carries the RGBB adapter."""
    return is_wrapped(model)


def num_bins_of(model: nn.Module) -> int:
    """The host's ``config.point_config["num_bins"]``."""
    cfg = getattr(find_host(model), "config", None)
    point_config = getattr(cfg, "point_config", None) or {}
    if "num_bins" not in point_config:
        raise ValueError("the model config has no point_config['num_bins'] (is it a SpatialLM-style host?)")
    return int(point_config["num_bins"])


__all__ = [
    "INFERENCE_DTYPES",
    "find_host",
    "is_wrapped_model",
    "load_model",
    "trained_adapter",
    "num_bins_of",
    "resolve_device",
    "resolve_dtype",
]
