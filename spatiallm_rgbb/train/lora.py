"""LoRA (through ``peft``) on the LLM beside the trainable RGBB adapter and projector; bundle save / load.

:func:`apply_lora` puts LoRA on the language model's attention and MLP projections only: the target is a regular
expression over module names that excludes the point encoder, the projector and the plugin (the Sonata-like
encoder has Linear layers too). PEFT then freezes everything that is not LoRA; the plugin (``rgbb.*``: code
columns, shift module) and, by default, the projector are made trainable again *deliberately* with
``requires_grad_``, not through PEFT's ``modules_to_save``: that option replaces a module by a wrapper holding a
copy, and the plugin's hooks keep pointing at the original ``rgbb`` module, so the copy would train unused.

Consequence for saving: ``PeftModel.save_pretrained`` (and so the Trainer's PEFT checkpoints) stores only the LoRA
tensors. :func:`save_lora_bundle` writes both halves::

    bundle/
      lora/          adapter_config.json + adapter_model.safetensors   (PeftModel.save_pretrained)
      rgbb/          rgbb_config.json + rgbb_adapter.safetensors        (save_adapter, projector included)
      bundle.json    what the bundle holds

and :func:`load_lora_bundle` restores them onto a fresh host (wrap with the saved adapter, then the LoRA weights).
For Trainer checkpoints use :class:`~spatiallm_rgbb.train.checkpoint.RGBBCheckpointCallback`.

peft 0.13's tuner ``forward`` calls ``self.model.forward(...)`` directly, which skips the host's module hooks (peft
0.22 calls ``self.model(...)``). The plugin's loss hook wraps the host's ``forward`` itself and runs either way, but
forward hooks registered on the host (:class:`~spatiallm_rgbb.train.RGBBLoggingCallback`'s, for one) would not:
:func:`route_tuner_through_call` makes the older tuner do what the newer one does; both entry points here apply it.
"""

from __future__ import annotations

import inspect
import json
import os
import re
from pathlib import Path
from typing import Any, Dict, Sequence, Tuple, Union

import torch
from torch import nn

from ..adapter_io import save_adapter
from ..atomic_io import atomic_directory, recover_directory
from ..containers import find_wrapped_host, is_wrapped
from ..hooks.runtime import ForwardWrapHook
from ..module import PLUGIN_ATTR
from ..wrap import get_plugin, wrap

PathLike = Union[str, os.PathLike]

# peft >= 0.15 reads ``torch.distributed.tensor.DTensor`` as an attribute while injecting LoRA layers. The submodule
# is an attribute of ``torch.distributed`` only once something imported it: newer transformers does, transformers
# 4.46 (SpatialLM's pin) does not, so there ``get_peft_model`` fails with "module 'torch.distributed' has no
# attribute 'tensor'". Importing it here makes peft work beside either; torch builds without distributed lack it.
try:
    import torch.distributed.tensor  # noqa: F401
except ImportError:  # pragma: no cover - torch built without distributed support
    pass

DEFAULT_TARGET_MODULES = ("q_proj", "k_proj", "v_proj", "o_proj", "gate_proj", "up_proj", "down_proj")
BUNDLE_FILE = "bundle.json"
LORA_SUBDIR = "lora"
RGBB_SUBDIR = "rgbb"
BUNDLE_FORMAT = 1


def lora_target_regex(target_modules: Sequence[str], exclude: Sequence[str]) -> str:
    """A PEFT ``target_modules`` regex (``re.fullmatch`` on module names): names ending in one of
    ``target_modules`` and not under one of the ``exclude`` top-level attributes."""
    if not target_modules:
        raise ValueError("target_modules is empty: name the LLM projections to adapt, e.g. ('q_proj', 'v_proj')")
    ends = "|".join(re.escape(t) for t in target_modules)
    skip = "|".join(re.escape(e) for e in exclude)
    return rf"^(?!(?:{skip})\.)(?:.*\.)?(?:{ends})$"


class _RouteThroughCall(ForwardWrapHook):
    """Wraps a peft 0.13 tuner's ``forward``: ``self.model(...)`` instead of ``self.model.forward(...)``, so the
    host's module hooks run."""

    def call(self, module: nn.Module, previous: Any, args: Tuple[Any, ...], kwargs: Dict[str, Any]) -> Any:
        return module.model(*args, **kwargs)


def route_tuner_through_call(peft_model: nn.Module) -> None:
    """Make a PEFT tuner whose ``forward`` calls ``self.model.forward`` go through ``self.model(...)`` instead.

    Only patches tuners whose class ``forward`` bypasses ``__call__`` (peft 0.13); later peft is left as it is.
    The patch is a hook of the wrapped host's :class:`~spatiallm_rgbb.hooks.runtime.HookRuntime` (``plugin.hooks``):
    ``unwrap`` removes it with the plugin's other hooks. Applying it twice changes nothing.
    """
    tuner = getattr(peft_model, "base_model", None)
    if tuner is None or not hasattr(tuner, "model"):
        return
    try:
        source = inspect.getsource(type(tuner).forward)
    except (OSError, TypeError):
        source = "self.model.forward("
    if "self.model.forward(" not in source:
        return
    hooks = get_plugin(peft_model).hooks
    if not hooks.attached(tuner, _RouteThroughCall):
        hooks.wrap_forward(tuner, _RouteThroughCall())


def _set_plugin_and_projector_trainable(host: nn.Module, train_adapter: bool, train_projector: bool) -> None:
    plugin = get_plugin(host)
    projector_attr = plugin.config.projector_attr
    plugin.set_trainable(bool(train_adapter), host=host)  # the code columns as RGBBConfig.train_code_stem says
    for name, p in host.named_parameters():
        if name.startswith(projector_attr + "."):
            p.requires_grad_(bool(train_projector))


def apply_lora(
    model: nn.Module,
    r: int = 8,
    alpha: int = 16,
    dropout: float = 0.0,
    target_modules: Sequence[str] = DEFAULT_TARGET_MODULES,
    train_projector: bool = True,
    train_adapter: bool = True,
):
    """LoRA on the LLM's projections of a wrapped host; the RGBB adapter and the projector stay trainable.

    Args:
        model: a host wrapped with :func:`spatiallm_rgbb.wrap` (not yet a PEFT model).
        r, alpha, dropout: LoRA rank, scaling numerator (``lora_alpha``) and dropout.
        target_modules: last name components of the LLM Linear layers to adapt.
        train_projector: keep the projector trainable (saved with the adapter by :func:`save_lora_bundle`).
        train_adapter: keep the ``rgbb.*`` parameters trainable.

    Returns:
        The ``peft.PeftModelForCausalLM`` around ``model`` (LoRA layers injected in place).

    Raises:
        ValueError: the model is not wrapped, is already a PEFT model, or no module matches ``target_modules``.
    """
    from peft import LoraConfig, PeftModel, get_peft_model

    if isinstance(model, PeftModel):
        raise ValueError("the model is already a PEFT model; apply_lora expects the wrapped host itself")
    if not is_wrapped(model):
        raise ValueError(f"{type(model).__name__} is not wrapped: call spatiallm_rgbb.wrap(model) before apply_lora")
    plugin = get_plugin(model)
    exclude = (plugin.config.backbone_attr, plugin.config.projector_attr, PLUGIN_ATTR)
    pattern = lora_target_regex(target_modules, exclude)
    matched = [n for n, m in model.named_modules() if isinstance(m, nn.Linear) and re.fullmatch(pattern, n)]
    if not matched:
        raise ValueError(
            f"no Linear layer of {type(model).__name__} outside {list(exclude)} ends in {list(target_modules)}"
        )
    config = LoraConfig(
        r=int(r), lora_alpha=alpha, lora_dropout=float(dropout), target_modules=pattern, bias="none",
        task_type="CAUSAL_LM",
    )
    peft_model = get_peft_model(model, config)
    route_tuner_through_call(peft_model)
    _set_plugin_and_projector_trainable(model, train_adapter, train_projector)
    return peft_model


def save_lora_bundle(model: nn.Module, directory: PathLike) -> Path:
    """Save the LoRA weights and the RGBB adapter (with the projector) of a model from :func:`apply_lora`.

    Returns:
        The bundle directory (layout in the module docstring).
    """
    from peft import PeftModel

    if not isinstance(model, PeftModel):
        raise ValueError(f"expected the PEFT model returned by apply_lora, got {type(model).__name__}")
    out = Path(directory)
    out.parent.mkdir(parents=True, exist_ok=True)
    host = find_wrapped_host(model)
    projector_attr = get_plugin(host).config.projector_attr
    meta: Dict[str, Any] = {
        "format": "spatiallm_rgbb.lora_bundle",
        "format_version": BUNDLE_FORMAT,
        "lora": LORA_SUBDIR,
        "rgbb": RGBB_SUBDIR,
        "includes_projector": True,
        "projector_trained": any(p.requires_grad for p in getattr(host, projector_attr).parameters()),
        "base_model": getattr(getattr(host, "config", None), "_name_or_path", "") or "",
    }
    # the three parts are swapped in together: after a kill the folder is the complete old or new bundle
    with atomic_directory(out) as tmp:
        model.save_pretrained(str(tmp / LORA_SUBDIR))
        save_adapter(model, tmp / RGBB_SUBDIR, include_projector=True)
        (tmp / BUNDLE_FILE).write_text(json.dumps(meta, indent=2, sort_keys=True) + "\n")
    return out


def is_lora_bundle(directory: PathLike) -> bool:
    """Whether ``directory`` was written by :func:`save_lora_bundle`."""
    return (Path(directory) / BUNDLE_FILE).is_file()


def load_lora_bundle(host: nn.Module, directory: PathLike, is_trainable: bool = False):
    """Restore a bundle onto a fresh (unwrapped) host of the same architecture; returns the PEFT model.

    The host is wrapped with the saved adapter (plugin weights and projector), then the LoRA weights are loaded with
    ``PeftModel.from_pretrained``. With ``is_trainable`` the LoRA, plugin and projector parameters are trainable
    (training continues as after :func:`apply_lora`), otherwise everything is frozen and the model is in eval mode.
    """
    from peft import PeftModel

    root = Path(directory)
    recover_directory(root)
    if not is_lora_bundle(root):
        raise FileNotFoundError(f"{root / BUNDLE_FILE} not found: {root} is not a bundle written by save_lora_bundle")
    try:
        meta = json.loads((root / BUNDLE_FILE).read_text(encoding="utf-8"))
    except (ValueError, UnicodeDecodeError) as exc:
        raise ValueError(f"{root / BUNDLE_FILE}: not valid JSON ({exc})") from None
    if not isinstance(meta, dict) or not isinstance(meta.get("format_version", 0), int):
        raise ValueError(f"{root / BUNDLE_FILE}: expected a JSON object with an integer format_version")
    if int(meta.get("format_version", -1)) > BUNDLE_FORMAT:
        raise ValueError(f"{root} has bundle format {meta.get('format_version')}; this version reads up to {BUNDLE_FORMAT}")
    if is_wrapped(host):
        raise ValueError("load_lora_bundle expects an unwrapped host: the bundle carries its own RGBB adapter")
    wrap(host, adapter=root / meta.get("rgbb", RGBB_SUBDIR))
    peft_model = PeftModel.from_pretrained(host, str(root / meta.get("lora", LORA_SUBDIR)), is_trainable=is_trainable)
    route_tuner_through_call(peft_model)
    if is_trainable:
        _set_plugin_and_projector_trainable(host, True, bool(meta.get("projector_trained", True)))
        peft_model.train()
    else:
        for p in peft_model.parameters():
            p.requires_grad_(False)
        peft_model.eval()
    return peft_model
