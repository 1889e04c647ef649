"""The compatibility fixes for running SpatialLM's Sonata on CPU / without flash_attn.

Each :class:`CompatFix` has a ``check(target)`` that says whether it is needed (a reason string) or not (``None``),
and an ``apply(patches, target)`` that changes attributes only through a :class:`PatchSet`, so
:meth:`PatchSet.restore` undoes it exactly. No upstream file is edited. The upstream modules are imported only
inside the checks (they are heavy, optional dependencies); a module that does not import means the fix does not
apply.

Found on SpatialLM ``e3a3777`` with spconv 2.3.8 (CPU wheel), see docs/real_spatiallm_check.md:

- ``sonata_no_flash``: ``SpatialLMQwenForCausalLM`` / ``SpatialLMLlamaForCausalLM`` build ``Sonata(...)`` without
  ``enable_flash``; its default True asserts "Make sure flash_attn is installed." at construction. While enabled,
  ``Sonata.__init__`` defaults ``enable_flash`` to False (an explicit ``enable_flash=`` is kept). Same parameters,
  so checkpoints load unchanged; attention runs on Sonata's own non-flash path.
- ``spconv_cpu_bias``: in eval mode a biased sparse conv passes its bias into spconv's fused bias/activation path,
  which asserts "cpu don't support act and bias" on CPU. While enabled, ``spconv.pytorch.ops.indice_conv`` on a CPU
  tensor with a bias and no activation runs without the bias and adds it afterwards (what spconv's training path
  does: the same maths).
- ``spconv_cpu_backward``: ``indice_conv_backward`` asks ``torch.cuda.current_stream()`` before its CPU branch,
  which never uses the stream; without CUDA that raises. While enabled, ``ops.get_current_stream`` returns 0.
- ``spconv_cpu_threads``: spconv's CPU kernels give wrong results with more than one torch thread. While enabled,
  every spconv op (forward and backward) runs with one torch thread; the rest of the model keeps its threads.
"""

from __future__ import annotations

import functools
import importlib
import inspect
from dataclasses import dataclass
from typing import Any, Callable, Dict, List, Optional

import torch

from spatiallm_rgbb.compat.patching import PatchSet

SONATA_MODULE = "spatiallm.model.sonata_encoder"
SPCONV_OPS_MODULE = "spconv.pytorch.ops"
SPCONV_MODULE = "spconv"
# spconv ops whose result does not depend on threads (pure shape arithmetic): left unguarded
_THREAD_SAFE_OPS = frozenset({"get_conv_output_size", "get_deconv_output_size"})
# a marker on every replacement this package installs (so a second enable() can tell its own patch)
PATCH_MARKER = "_spatiallm_rgbb_compat"


@dataclass(frozen=True)
class Target:
    """Where the model will run: ``device`` is the torch device type ("cpu" or "cuda")."""

    device: str

    @property
    def on_cpu(self) -> bool:
        return self.device == "cpu"


@dataclass(frozen=True)
class CompatFix:
    """One opt-in fix.

    Attributes:
        name: short identifier (``spatiallm_rgbb.compat.enable(fixes=[name])``).
        check: ``check(target) -> reason or None``; a reason means the fix is needed and names the evidence.
        apply: ``apply(patches, target) -> message``: patch through ``patches`` and return the one-line message
            that the layer logs as a warning.
    """

    name: str
    check: Callable[[Target], Optional[str]]
    apply: Callable[[PatchSet, Target], str]


def _import(name: str) -> Optional[Any]:
    """The module, or None when it (or one of its own imports) does not import."""
    try:
        return importlib.import_module(name)
    except Exception:  # noqa: BLE001  (any import failure means: this fix has nothing to patch)
        return None


def _marked(fn: Callable) -> Callable:
    setattr(fn, PATCH_MARKER, True)
    return fn


# ---------------------------------------------------------------------------------------------- Sonata / flash_attn
def _check_sonata(target: Target) -> Optional[str]:
    sonata = _import(SONATA_MODULE)
    if sonata is None or not inspect.isclass(getattr(sonata, "Sonata", None)):
        return None
    if "enable_flash" not in inspect.signature(sonata.Sonata.__init__).parameters:
        return None
    if getattr(sonata, "flash_attn", None) is None:
        return "flash_attn is not importable"
    if target.on_cpu:
        return "flash_attn kernels need CUDA and the device is cpu"
    return None


def _apply_sonata(patches: PatchSet, target: Target) -> str:
    cls = importlib.import_module(SONATA_MODULE).Sonata
    original = cls.__init__

    @functools.wraps(original)
    def __init__(self, *args, **kwargs):
        kwargs.setdefault("enable_flash", False)
        original(self, *args, **kwargs)

    patches.setattr(cls, "__init__", _marked(__init__))
    return (f"Sonata is built with enable_flash=False ({_check_sonata(target)}; SpatialLM passes no enable_flash and "
            "the default True asserts)")


# ---------------------------------------------------------------------------------------------- spconv
def _spconv_version() -> Optional[str]:
    mod = _import(SPCONV_MODULE)
    return None if mod is None else str(getattr(mod, "__version__", "unknown"))


def _spconv_ops(major: int = 2) -> Optional[Any]:
    """spconv.pytorch.ops of a spconv ``major``.x (the only series these fixes were found on), else None."""
    version = _spconv_version()
    if version is None or not version.split(".")[0] == str(major):
        return None
    return _import(SPCONV_OPS_MODULE)


def _cpu_build() -> str:
    consts = _import("spconv.cppconstants")
    return "CPU build" if bool(getattr(consts, "CPU_ONLY_BUILD", False)) else "CUDA build on CPU tensors"


def _check_spconv_bias(target: Target) -> Optional[str]:
    ops = _spconv_ops()
    if ops is None or not target.on_cpu or not callable(getattr(ops, "indice_conv", None)):
        return None
    params = inspect.signature(ops.indice_conv).parameters
    if not {"features", "bias", "act_type"} <= set(params):
        return None
    return f"spconv {_spconv_version()} ({_cpu_build()}) asserts on a biased conv in eval mode"


def _apply_spconv_bias(patches: PatchSet, target: Target) -> str:
    ops = importlib.import_module(SPCONV_OPS_MODULE)
    original = ops.indice_conv
    signature = inspect.signature(original)
    no_act = signature.parameters["act_type"].default

    @functools.wraps(original)
    def indice_conv(*args, **kwargs):
        bound = signature.bind(*args, **kwargs)
        features, bias = bound.arguments["features"], bound.arguments.get("bias")
        act = bound.arguments.get("act_type", no_act)
        if bias is None or features.is_cuda or act != no_act:
            return original(*args, **kwargs)
        bound.arguments["bias"] = None
        out = original(*bound.args, **bound.kwargs)
        out += bias  # spconv's training path adds the bias the same way
        return out

    patches.setattr(ops, "indice_conv", _marked(indice_conv))
    return f"{_check_spconv_bias(target)}: on CPU its bias is added after the conv (as spconv's training path does)"


def _check_spconv_backward(target: Target) -> Optional[str]:
    ops = _spconv_ops()
    if ops is None or torch.cuda.is_available() or not callable(getattr(ops, "get_current_stream", None)):
        return None
    return f"spconv {_spconv_version()} asks for a CUDA stream in its CPU backward and torch has no CUDA"


def _apply_spconv_backward(patches: PatchSet, target: Target) -> str:
    ops = importlib.import_module(SPCONV_OPS_MODULE)

    def get_current_stream() -> int:
        """No CUDA: stream 0 (spconv's CPU branches never use the stream)."""
        return 0

    patches.setattr(ops, "get_current_stream", _marked(get_current_stream))
    return f"{_check_spconv_backward(target)}: get_current_stream() returns 0 (unused on the CPU path)"


def _guarded_ops(ops: Any) -> Dict[str, Callable]:
    """The public functions defined in spconv.pytorch.ops whose CPU kernels may depend on the thread count."""
    return {name: fn for name, fn in vars(ops).items()
            if inspect.isfunction(fn) and not name.startswith("_") and name not in _THREAD_SAFE_OPS
            and getattr(fn, "__module__", None) == ops.__name__}


def _check_spconv_threads(target: Target) -> Optional[str]:
    ops = _spconv_ops()
    threads = torch.get_num_threads()
    if ops is None or not target.on_cpu or threads <= 1 or not _guarded_ops(ops):
        return None
    return f"spconv {_spconv_version()} CPU kernels are wrong with more than one torch thread ({threads} set)"


def _one_thread(fn: Callable) -> Callable:
    @functools.wraps(fn)
    def guarded(*args, **kwargs):
        threads = torch.get_num_threads()
        if threads == 1:
            return fn(*args, **kwargs)
        torch.set_num_threads(1)
        try:
            return fn(*args, **kwargs)
        finally:
            torch.set_num_threads(threads)

    return _marked(guarded)


def _apply_spconv_threads(patches: PatchSet, target: Target) -> str:
    ops = importlib.import_module(SPCONV_OPS_MODULE)
    reason = _check_spconv_threads(target)
    names: List[str] = sorted(_guarded_ops(ops))
    for name in names:
        patches.setattr(ops, name, _one_thread(getattr(ops, name)))
    return f"{reason}: its {len(names)} ops run on 1 thread (the rest of the model keeps {torch.get_num_threads()})"


FIXES: List[CompatFix] = [
    CompatFix("sonata_no_flash", _check_sonata, _apply_sonata),
    CompatFix("spconv_cpu_bias", _check_spconv_bias, _apply_spconv_bias),
    CompatFix("spconv_cpu_backward", _check_spconv_backward, _apply_spconv_backward),
    CompatFix("spconv_cpu_threads", _check_spconv_threads, _apply_spconv_threads),
]
