"""Trainer checkpoints of wrapped models: the adapter inside every checkpoint, resume, and adapter extraction.

What a ``transformers.Trainer`` checkpoint of a wrapped host holds:

* full fine-tuning (or a freezing recipe): ``model.safetensors`` is the host's ``state_dict``, which includes the
  plugin's ``rgbb.*`` tensors (a registered submodule). Resuming restores them with the rest; nothing else needed.
* LoRA through PEFT: the Trainer saves ``PeftModel.save_pretrained``, i.e. only the LoRA tensors. The ``rgbb.*``
  adapter and the projector (trained beside LoRA, see :mod:`spatiallm_rgbb.train.lora`) are *not* in it.
  :class:`RGBBCheckpointCallback` therefore writes :func:`spatiallm_rgbb.save_adapter` output (with the projector)
  into ``checkpoint-N/rgbb_adapter/`` at every save, and restores it at the start of a resumed run.

:func:`adapter_from_checkpoint` turns either kind of checkpoint into a plain ``save_adapter`` directory.

transformers 4.46 with torch >= 2.6 cannot resume at all: its ``_load_rng_state`` calls ``torch.load`` with the new
``weights_only=True`` default on a file holding numpy's RNG state. :func:`allow_numpy_rng_state` allowlists exactly
the numpy types that file holds (array reconstruction, ``ndarray``, ``dtype``, the uint32 dtype class);
:class:`RGBBCheckpointCallback` calls it.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path
from typing import Callable, Dict, Iterable, Optional, Union

import torch
from torch import nn
from transformers import AutoConfig, AutoModelForCausalLM, TrainerCallback

from ..adapter_io import CONFIG_NAME, read_adapter, save_adapter
from ..atomic_io import atomic_directory
from ..config import RGBBConfig
from ..models.registration import register_reference_host
from ..module import PLUGIN_ATTR
from ..containers import find_wrapped_host
from ..plugin_state import PROJECTOR_PREFIX, load_plugin_state
from ..wrap import get_plugin, unwrap, wrap

PathLike = Union[str, os.PathLike]
ADAPTER_SUBDIR = "rgbb_adapter"
_CONTAINER_PREFIXES = ("module.", "base_model.model.", "_orig_mod.")


def allow_numpy_rng_state() -> None:
    """Allowlist numpy's RNG-state types for ``torch.load(weights_only=True)`` (see the module docstring)."""
    import numpy as np

    add = getattr(torch.serialization, "add_safe_globals", None)
    if add is None:  # torch < 2.4 loads with weights_only=False by default
        return
    try:
        from numpy._core.multiarray import _reconstruct  # numpy 2
    except ImportError:
        from numpy.core.multiarray import _reconstruct  # numpy 1.x
    add([_reconstruct, np.ndarray, np.dtype, type(np.dtype(np.uint32))])


def _is_peft(model: nn.Module) -> bool:
    try:
        from peft import PeftModel
    except ImportError:  # pragma: no cover - peft is a dependency
        return False
    return any(isinstance(m, PeftModel) for m in (model, getattr(model, "module", None)))


def _strip(key: str) -> str:
    changed = True
    while changed:
        changed = False
        for p in _CONTAINER_PREFIXES:
            if key.startswith(p):
                key, changed = key[len(p):], True
    return key


def load_checkpoint_tensors(
    checkpoint_dir: PathLike, prefixes: Optional[Iterable[str]] = None
) -> Dict[str, torch.Tensor]:
    """Read model tensors from a checkpoint folder, optionally only keys starting with ``prefixes``.

    Reads ``model.safetensors``, sharded ``model.safetensors.index.json``, ``pytorch_model.bin`` or its sharded
    index (``torch.load(weights_only=True)``). Keys lose DDP / PEFT / compile container prefixes.

    Raises:
        FileNotFoundError: the folder holds no full-model weights (e.g. a PEFT checkpoint: only adapter weights).
    """
    from safetensors import safe_open

    root = Path(checkpoint_dir)
    want = tuple(prefixes) if prefixes is not None else None

    def keep(key: str) -> bool:
        return want is None or _strip(key).startswith(want)

    out: Dict[str, torch.Tensor] = {}
    single_st, index_st = root / "model.safetensors", root / "model.safetensors.index.json"
    single_bin, index_bin = root / "pytorch_model.bin", root / "pytorch_model.bin.index.json"
    if single_st.is_file() or index_st.is_file():
        files = [single_st] if single_st.is_file() else sorted(
            {root / f for f in json.loads(index_st.read_text())["weight_map"].values()}
        )
        for f in files:
            with safe_open(str(f), framework="pt") as handle:
                for key in handle.keys():
                    if keep(key):
                        out[_strip(key)] = handle.get_tensor(key)
        return out
    if single_bin.is_file() or index_bin.is_file():
        files = [single_bin] if single_bin.is_file() else sorted(
            {root / f for f in json.loads(index_bin.read_text())["weight_map"].values()}
        )
        for f in files:
            sd = torch.load(str(f), map_location="cpu", weights_only=True)
            out.update({_strip(k): v for k, v in sd.items() if keep(k)})
        return out
    found = sorted(p.name for p in root.iterdir()) if root.is_dir() else "no such folder"
    raise FileNotFoundError(
        f"{root}: no full-model weights (model.safetensors, its sharded index, or pytorch_model.bin); found {found}"
    )


class RGBBCheckpointCallback(TrainerCallback):
    """Save the adapter into every Trainer checkpoint; restore it when a PEFT run resumes.

    At ``on_save`` (world process zero) it writes ``checkpoint-N/rgbb_adapter/`` (``save_adapter`` output, with the
    projector when ``include_projector``). At ``on_train_begin`` of a resumed PEFT run (``global_step > 0``) it loads
    that folder back into the plugin and projector: from ``resume_from`` when given, otherwise from
    ``output_dir/checkpoint-<global_step>`` after checking that the LoRA weights the Trainer just restored are the ones
    saved in that checkpoint (so an adapter from another run is never picked up). A resumed PEFT run without a
    matching adapter raises instead of silently continuing with fresh adapter weights.

    Args:
        include_projector: save the projector with the adapter (needed whenever the projector trains).
        resume_from: the checkpoint folder being resumed, when not under ``output_dir``.
    """

    def __init__(self, include_projector: bool = True, resume_from: Optional[PathLike] = None):
        self.include_projector = include_projector
        self.resume_from = resume_from
        allow_numpy_rng_state()

    def on_save(self, args, state, control, model=None, **kwargs):
        if model is None or not state.is_world_process_zero:
            return control
        folder = Path(args.output_dir) / f"checkpoint-{state.global_step}"
        save_adapter(model, folder / ADAPTER_SUBDIR, include_projector=self.include_projector,
                     host_saved=True)  # the Trainer saved the host's weights into the same checkpoint
        return control

    def on_train_begin(self, args, state, control, model=None, **kwargs):
        if model is None or state.global_step == 0 or not _is_peft(model):
            return control  # fresh run, or the host's state dict (rgbb.* included) was restored by the Trainer
        folder = Path(self.resume_from) if self.resume_from is not None else (
            Path(args.output_dir) / f"checkpoint-{state.global_step}"
        )
        if self.resume_from is None and not _lora_matches(model, folder):
            raise FileNotFoundError(
                f"resuming a PEFT run at step {state.global_step}: {folder} is not the checkpoint whose LoRA weights "
                "were restored (or holds none); pass RGBBCheckpointCallback(resume_from=<the checkpoint folder>)"
            )
        adapter_dir = folder / ADAPTER_SUBDIR
        if not (adapter_dir / CONFIG_NAME).is_file():
            raise FileNotFoundError(
                f"resuming a PEFT run: {adapter_dir} has no saved RGBB adapter; the Trainer's PEFT checkpoint holds only "
                "the LoRA weights, and the adapter is saved there only by RGBBCheckpointCallback"
            )
        restore_adapter(model, adapter_dir)
        return control


def _lora_matches(model: nn.Module, folder: Path) -> bool:
    """Whether the LoRA tensors saved in ``folder`` equal the model's current ones."""
    from safetensors.torch import load_file

    path = folder / "adapter_model.safetensors"
    if not path.is_file():
        return False
    saved = {_strip(k): v for k, v in load_file(str(path)).items()}
    current = {}
    for name, p in model.named_parameters():
        if "lora_" in name:
            # PEFT saves "...lora_A.weight" for the adapter "default" stored as "...lora_A.default.weight"
            key = _strip(name).replace(".default.", ".")
            current[key] = p.detach().cpu()
    if not saved or set(saved) != set(current):
        return False
    return all(torch.equal(saved[k].to(current[k].dtype), current[k]) for k in saved)


def restore_adapter(model: nn.Module, adapter_dir: PathLike) -> None:
    """Load a ``save_adapter`` folder into an already wrapped model, in place (plugin weights and projector).

    The parameters keep their identity (``load_state_dict`` copies into them), so an optimizer built on them stays
    valid. Raises when the saved adapter's config or widths differ from the model's.
    """
    saved = read_adapter(adapter_dir)
    plugin = get_plugin(model)
    if saved.config.to_dict() != plugin.config.to_dict():
        raise ValueError(
            f"the adapter in {adapter_dir} was saved with another RGBBConfig: {saved.config.to_dict()} vs the "
            f"model's {plugin.config.to_dict()}"
        )
    host = find_wrapped_host(model)
    with torch.no_grad():
        saved.load_into(host, plugin)


def adapter_from_checkpoint(
    checkpoint_dir: PathLike,
    out_dir: PathLike,
    host_builder: Optional[Callable[[], nn.Module]] = None,
    config: Optional[RGBBConfig] = None,
    include_projector: bool = True,
) -> Path:
    """Write ``save_adapter`` output (``rgbb_config.json`` + ``rgbb_adapter.safetensors``) from a Trainer checkpoint.

    Full-model checkpoints: the ``rgbb.*`` (and projector) tensors of ``model.safetensors`` are loaded into a fresh
    host from ``host_builder()`` wrapped with ``config`` (default: the config saved in ``checkpoint/rgbb_adapter/``
    by :class:`RGBBCheckpointCallback`), which checks every name and shape, then saved. PEFT checkpoints hold no
    adapter tensors of their own: the ``rgbb_adapter/`` folder the callback wrote is validated and copied.

    Args:
        checkpoint_dir: a ``checkpoint-N`` folder.
        out_dir: output folder.
        host_builder: returns an unwrapped host of the trained architecture; default: built from the checkpoint's
            ``config.json`` with ``AutoModelForCausalLM.from_config`` (the reference host is registered).
        config: the adapter's ``RGBBConfig`` when the checkpoint has no ``rgbb_adapter/`` folder.
        include_projector: also save the projector weights.

    Raises:
        FileNotFoundError / ValueError: no weights, no config, missing or mismatched adapter tensors.
    """
    ckpt = Path(checkpoint_dir)
    saved_dir = ckpt / ADAPTER_SUBDIR
    has_saved = (saved_dir / CONFIG_NAME).is_file()
    try:
        tensors = load_checkpoint_tensors(ckpt)
    except FileNotFoundError:
        if not has_saved:
            raise FileNotFoundError(
                f"{ckpt}: neither full-model weights nor an {ADAPTER_SUBDIR}/ folder; a PEFT checkpoint holds only "
                "the LoRA weights, the RGBB adapter is saved beside them by RGBBCheckpointCallback"
            ) from None
        saved = read_adapter(saved_dir)
        if include_projector and not saved.meta.get("includes_projector"):
            raise ValueError(f"{saved_dir} was saved without the projector; pass include_projector=False")
        out = Path(out_dir)
        out.parent.mkdir(parents=True, exist_ok=True)
        with atomic_directory(out) as tmp:  # config and weights swapped in together
            for entry in sorted(saved_dir.iterdir()):
                if entry.is_file():
                    shutil.copyfile(entry, tmp / entry.name)
        return out

    if config is None:
        if not has_saved:
            raise ValueError(
                f"{ckpt} holds no {ADAPTER_SUBDIR}/{CONFIG_NAME}: pass config= (the RGBBConfig the model was wrapped "
                "with), or train with RGBBCheckpointCallback"
            )
        config = read_adapter(saved_dir).config
    own = {k[len(PLUGIN_ATTR) + 1:]: v for k, v in tensors.items() if k.startswith(PLUGIN_ATTR + ".")}
    if not own:
        raise ValueError(f"{ckpt}: the model weights hold no {PLUGIN_ATTR}.* tensors; was the model wrapped when saved?")
    host = host_builder() if host_builder is not None else _host_from_checkpoint(ckpt)
    wrap(host, config)
    try:
        state = dict(own)
        if include_projector:
            attr = config.projector_attr
            proj = {k[len(attr) + 1:]: v for k, v in tensors.items() if k.startswith(attr + ".")}
            if not proj:
                raise ValueError(f"{ckpt}: the model weights hold no {attr}.* (projector) tensors; pass "
                                 "include_projector=False to extract the adapter alone")
            state.update({PROJECTOR_PREFIX + k: v for k, v in proj.items()})
        with torch.no_grad():  # names, shapes, dtypes, finiteness and the projector keys are checked there
            load_plugin_state(host, get_plugin(host), state, source=str(ckpt), strict=True)
        return save_adapter(host, out_dir, include_projector=include_projector)
    finally:
        unwrap(host)


def _host_from_checkpoint(ckpt: Path) -> nn.Module:
    register_reference_host()
    if not (ckpt / "config.json").is_file():
        raise FileNotFoundError(f"{ckpt} has no config.json to build the host from; pass host_builder=")
    return AutoModelForCausalLM.from_config(AutoConfig.from_pretrained(str(ckpt)))


__all__ = [
    "ADAPTER_SUBDIR",
    "RGBBCheckpointCallback",
    "adapter_from_checkpoint",
    "allow_numpy_rng_state",
    "load_checkpoint_tensors",
    "restore_adapter",
]
