"""``RGBBAdapterModule``: the plugin's parameters, registered on the host as ``rgbb``.

Parameter names (``rgbb.code_stem.weight``, ``rgbb.shift.deltas.*``, ``rgbb.shift.router.*``,
``rgbb.shift.ratio_head.*``) contain none of the substrings SpatialLM's freezing recipes match on
(``model``, ``point_backbone``, ``lm_head``), so freezing the host's towers never freezes the plugin.
"""

from __future__ import annotations

import weakref
from typing import List, Optional, Sequence

import torch
from torch import nn

from .codes import NUM_CODE_CHANNELS
from .config import RGBBConfig
from .hooks.feature import encoder_trains
from .hooks.runtime import HookRuntime
from .hooks.state import CallState
from .method import SemanticShift

PLUGIN_ATTR = "rgbb"
FORBIDDEN_SUBSTRINGS = ("model", "point_backbone", "lm_head")


class RGBBAdapterModule(nn.Module):
    """The stem's 3 code columns and the routed semantic shift.

    The code columns are created at zero; :func:`spatiallm_rgbb.wrap` then starts them as ``config.code_init``
    says (:meth:`init_code_columns`) unless it loads a saved adapter.

    Args:
        config: the adapter configuration.
        stem_width: output width of the backbone's stem Linear (Sonata: ``enc_channels[0]``).
        token_width: width C of the encoder tokens the projector takes.
        base_in_channels: the stem's input width without the code (SpatialLM: 6 = xyz + rgb).
        adapter_name: the registered backbone adapter in use.

    Attributes:
        state: the per-call :class:`~spatiallm_rgbb.hooks.state.CallState` (frames, statistics, counters).
        hooks: the :class:`~spatiallm_rgbb.hooks.runtime.HookRuntime` that owns every hook ``wrap`` attached.
    """

    def __init__(self, config: RGBBConfig, stem_width: int, token_width: int, base_in_channels: int, adapter_name: str):
        super().__init__()
        self.config = config
        self.stem_width = int(stem_width)
        self.token_width = int(token_width)
        self.base_in_channels = int(base_in_channels)
        self.adapter_name = adapter_name
        self.code_stem = nn.Linear(NUM_CODE_CHANNELS, self.stem_width, bias=False)
        nn.init.zeros_(self.code_stem.weight)
        self.shift: Optional[SemanticShift] = (
            SemanticShift(
                self.token_width,
                delta_hidden=config.delta_hidden,
                router_hidden=config.router_hidden,
                aux_hidden=config.aux_hidden,
            )
            if config.use_shift
            else None
        )
        self.state = CallState()
        self.hooks = HookRuntime()
        self._host_weights: List[tuple] = []  # (name, weakref to the parameter, its version counter at wrap)
        self._warned_host_changed = False
        self._warned_code_detached = False  # train_code_stem="auto" with an encoder frozen after wrap (feature hook)

    def remember_host_weights(self, host: nn.Module) -> None:
        """Note the in-place version counter of every host parameter (``wrap`` calls it once the adapter is loaded).

        Optimizer steps, ``copy_`` and ``load_state_dict`` bump a parameter's counter; dtype and device moves do not
        (their values stay the host's). Weak references: a swapped-out encoder is freed as before.
        """
        prefix = PLUGIN_ATTR + "."
        self._host_weights = [(n, weakref.ref(p), p._version) for n, p in host.named_parameters()
                              if not n.startswith(prefix)]

    def changed_host_weights(self, skip_prefixes: Sequence[str] = ()) -> List[str]:
        """Names (as at wrap time) of the host parameters changed in place since :meth:`remember_host_weights`."""
        changed = []
        for name, ref, version in self._host_weights:
            p = ref()
            if p is not None and p._version != version and not name.startswith(tuple(skip_prefixes)):
                changed.append(name)
        return changed

    @torch.no_grad()
    def init_code_columns(self, stem_weight: torch.Tensor) -> None:
        """Start the code columns as ``config.code_init`` says (a new adapter; a loaded one overwrites them).

        ``"matched"``: uniform in ``[-b, b]`` with ``b = sqrt(3) * RMS(stem_weight)``, so the (stem width x 3) code
        columns have the RMS of the host stem's own (stem width x base) input columns, whether the stem is
        freshly initialised or pretrained; ``"linear"``: ``b = 1 / sqrt(base + 3)``, the bound ``torch.nn.Linear``
        gives a stem with ``base + 3`` inputs; ``"zero"``: zeros. Draws from torch's global RNG (as any module init).
        """
        w = self.code_stem.weight
        if self.config.code_init == "zero":
            w.zero_()
            return
        if self.config.code_init == "linear":
            bound = 1.0 / float(self.base_in_channels + NUM_CODE_CHANNELS) ** 0.5
        else:
            bound = float(stem_weight.detach().float().pow(2).mean().sqrt()) * 3.0 ** 0.5
        if not bound > 0.0:  # an all-zero stem has no scale to match
            raise ValueError("code_init='matched' needs a stem Linear with non-zero weights to match; got an all-zero "
                             "stem weight (use RGBBConfig(code_init='zero'))")
        w.copy_(torch.empty(w.shape, dtype=torch.float32).uniform_(-bound, bound).to(w.device))

    def code_stem_norm(self) -> torch.Tensor:
        """Frobenius norm of ``W_code`` (stem width x 3), detached: how far the code columns are from zero."""
        return self.code_stem.weight.detach().norm()

    def code_columns_train(self, encoder: Optional[nn.Module]) -> bool:
        """Whether the stem's code columns should train beside ``encoder`` (``RGBBConfig.train_code_stem``).

        ``True`` / ``False`` as set; ``"auto"``: exactly when some parameter of ``encoder`` requires grad (with a
        frozen encoder their gradient would run back through all of it). ``encoder=None`` (unknown) under
        ``"auto"`` counts as training: the forward then checks the encoder itself (see the feature hook).
        """
        setting = self.config.train_code_stem
        if setting != "auto":
            return bool(setting)
        return encoder is None or encoder_trains(encoder)

    def set_trainable(self, enabled: bool = True, host: Optional[nn.Module] = None) -> None:
        """``requires_grad = enabled`` on every plugin parameter; the stem's code columns as
        :meth:`code_columns_train` decides for the point encoder of ``host`` (the wrapped model: ``wrap``,
        ``apply_freezing`` and ``apply_lora`` pass it after setting the host's own flags)."""
        for p in self.parameters():
            p.requires_grad_(bool(enabled))
        encoder = getattr(host, self.config.backbone_attr, None) if host is not None else None
        self.code_stem.weight.requires_grad_(bool(enabled) and self.code_columns_train(encoder))

    def _apply(self, fn, *args, **kwargs):
        """Follow every conversion except a change of floating dtype: the plugin stays float32.

        ``model.to(torch.bfloat16)`` / ``model.half()`` would otherwise round the plugin's weights, as they would the
        host's point backbone (which SpatialLM re-casts to float32 on every call). The conversion is probed on a
        1-element float32 tensor; if it changes the dtype, only its device move is applied.
        """
        ref = self.code_stem.weight if hasattr(self, "code_stem") else None
        if ref is None:
            return super()._apply(fn, *args, **kwargs)
        probe = fn(torch.zeros(1, dtype=torch.float32, device=ref.device))
        if probe.dtype == torch.float32:
            return super()._apply(fn, *args, **kwargs)
        device = probe.device
        return super()._apply(lambda t: t.to(device=device), *args, **kwargs)

    def ensure_float32(self) -> None:
        """Bring the plugin back to float32 if something cast its parameters in place (e.g. ``param.data = ...``)."""
        if self.code_stem.weight.dtype != torch.float32:
            super()._apply(lambda t: t.float() if t.is_floating_point() else t)

    def extra_repr(self) -> str:
        return (
            f"adapter={self.adapter_name!r}, base_in_channels={self.base_in_channels}, stem_width={self.stem_width}, "
            f"token_width={self.token_width}, shift={'on' if self.shift is not None else 'off'}"
        )
