"""The "naive post-encoder fusion" baseline (paper Table 5): raw tokens + separately encoded semantic tokens.

Instead of sharing the encoder's tokenization path (the plugin's code columns in the stem), the code is encoded by
a *second*, smaller point encoder of the same structure over the same coordinates, and its tokens are added to the
host encoder's tokens after encoding:

    h_i = E_raw(xyz, rgb)_i + W_out E_sem(code)_i          (W_out zero-initialised: training starts from raw)

Both encoders pool the same grid coordinates with the same strides and serialization, so their token sets line up
one to one (checked on every call by the token count; a mismatch raises). The fusion is a module registered on the
host (``host.naive_fusion``, so the Trainer trains it) with two removable hooks on the host's point encoder:

- a forward pre-hook takes the 3 trailing code columns off ``feat`` (``feat`` of the raw width means all black) and
  remembers the call's input;
- a forward hook runs the semantic encoder on ``{coord, grid_coord, feat=code, batch}`` and adds its projected
  tokens to the output (a token tensor, or the ``feat`` of a point structure).

:func:`attach_naive_fusion` installs it, :meth:`NaiveFusion.remove` takes everything off again.
"""

from __future__ import annotations

import inspect
import weakref
from collections.abc import Mapping
from typing import Any, Callable, Dict, List, Optional

import torch
from torch import nn

from ..codes import NUM_CODE_CHANNELS, validate_codes
from ..models.sonata_like import SonataLike
from ..wrap import projector_in_features

FUSION_ATTR = "naive_fusion"


def semantic_encoder_config(point_config: Mapping[str, Any], width_factor: float = 0.5) -> Dict[str, Any]:
    """Keyword arguments of the semantic encoder: the host encoder's structure (depths, strides, patches, heads,
    num_bins) with ``in_channels = 3`` and channel widths scaled by ``width_factor`` (at least 8 and a multiple of
    the stage's head count)."""
    defaults = {k: p.default for k, p in inspect.signature(SonataLike).parameters.items()}
    cfg = {k: v for k, v in dict(point_config).items() if k in defaults}
    channels = cfg.get("enc_channels", defaults["enc_channels"])
    heads = cfg.get("enc_num_head", defaults["enc_num_head"])
    scaled = []
    for c, h in zip(channels, heads):
        w = max(8, int(round(c * width_factor)))
        w = max(h, (w // h) * h)
        scaled.append(w)
    cfg.update(in_channels=NUM_CODE_CHANNELS, enc_channels=tuple(scaled))
    return cfg


def build_semantic_encoder(point_config: Mapping[str, Any], width_factor: float = 0.5) -> nn.Module:
    """A Sonata-like encoder over the 3 code channels (see :func:`semantic_encoder_config`)."""
    return SonataLike(**semantic_encoder_config(point_config, width_factor))


def _token_feat(output: Any) -> torch.Tensor:
    if isinstance(output, torch.Tensor):
        return output
    if isinstance(output, Mapping) and "feat" in output:
        return output["feat"]
    raise TypeError(f"the point encoder returned {type(output).__name__}, which holds no token tensor ('feat')")


class NaiveFusion(nn.Module):
    """Second encoder over the code whose tokens are added to the host encoder's tokens (module docstring).

    Args:
        encoder: the semantic encoder; called with ``{coord, grid_coord, feat (n, 3), batch}``, returns
            (n_tokens, encoder_width) or a point structure with ``feat``.
        encoder_width: its token width.
        token_width: the host encoder's token width (the projector's input).
        base_in_channels: the host encoder's raw ``feat`` width (xyz + rgb = 6).
    """

    def __init__(self, encoder: nn.Module, encoder_width: int, token_width: int, base_in_channels: int = 6) -> None:
        super().__init__()
        self.encoder = encoder
        self.out = nn.Linear(int(encoder_width), int(token_width))
        nn.init.zeros_(self.out.weight)
        nn.init.zeros_(self.out.bias)
        self.base_in_channels = int(base_in_channels)
        self._handles: List[Any] = []
        self._frames: List[Optional[Dict[str, torch.Tensor]]] = []
        self._host_ref: Optional[Callable[[], Optional[nn.Module]]] = None  # weak: the host owns this module

    # ------------------------------------------------------------------------------------------ hooks
    def _before(self, module: nn.Module, args: tuple):
        if not args or not isinstance(args[0], Mapping) or "feat" not in args[0]:
            raise TypeError("naive fusion expects the point encoder to be called with an input dict holding 'feat'")
        data = args[0]
        feat = data["feat"]
        base = self.base_in_channels
        if feat.shape[-1] == base:
            codes = feat.new_zeros(feat.shape[0], NUM_CODE_CHANNELS)
            new_args = None
        elif feat.shape[-1] == base + NUM_CODE_CHANNELS:
            codes = feat[:, base:].float()
            validate_codes(codes, where="point_clouds code columns (the last 3 feat columns)")
            new_data = dict(data)
            new_data["feat"] = feat[:, :base]
            new_args = (new_data,) + tuple(args[1:])
        else:
            raise ValueError(
                f"point encoder feat has {feat.shape[-1]} channels; expected {base} (raw attributes) or "
                f"{base + NUM_CODE_CHANNELS} (raw attributes + RGBB code)"
            )
        n = feat.shape[0]
        batch = data.get("batch")
        if batch is None:
            batch = torch.zeros(n, dtype=torch.long, device=feat.device)
        self._frames.append(
            {"coord": data["coord"].float(), "grid_coord": data["grid_coord"], "feat": codes, "batch": batch}
        )
        return new_args

    def _after(self, module: nn.Module, args: tuple, output: Any):
        if not self._frames:
            return None
        frame = self._frames.pop()
        tokens = _token_feat(output)
        sem = _token_feat(self.encoder(frame))
        if sem.shape[0] != tokens.shape[0]:
            raise RuntimeError(
                f"naive fusion: the semantic encoder produced {sem.shape[0]} tokens, the point encoder "
                f"{tokens.shape[0]}; both must pool the same coordinates with the same strides"
            )
        fused = tokens + self.out(sem.to(self.out.weight.dtype)).to(tokens.dtype)
        if isinstance(output, torch.Tensor):
            return fused
        output["feat"] = fused
        return output

    # ------------------------------------------------------------------------------------------ install
    def attach(self, host: nn.Module, backbone_attr: str = "point_backbone") -> "NaiveFusion":
        """Register on ``host`` as ``host.naive_fusion`` and hook its point encoder; returns self."""
        if self.host is not None:
            raise ValueError("this NaiveFusion is already attached; call remove() first")
        if hasattr(host, FUSION_ATTR):
            raise ValueError(f"{type(host).__name__} already has a {FUSION_ATTR!r} attribute")
        backbone = getattr(host, backbone_attr, None)
        if not isinstance(backbone, nn.Module):
            raise AttributeError(f"{type(host).__name__} has no point encoder module at {backbone_attr!r}")
        device = next(backbone.parameters()).device
        self.to(device)
        host.add_module(FUSION_ATTR, self)
        # prepend: the fused tokens are what any later hook (e.g. swap_backbone's token-tensor hook) sees
        self._handles.append(backbone.register_forward_pre_hook(self._before, prepend=True))
        self._handles.append(backbone.register_forward_hook(self._after, prepend=True))
        self._host_ref = weakref.ref(host)
        return self

    @property
    def host(self) -> Optional[nn.Module]:
        """The host this fusion is attached to (None when detached)."""
        return self._host_ref() if self._host_ref is not None else None

    def remove(self) -> None:
        """Remove both hooks and the ``host.naive_fusion`` module (the host is then exactly as before)."""
        for h in self._handles:
            h.remove()
        self._handles.clear()
        self._frames.clear()
        host = self.host
        if host is not None and getattr(host, FUSION_ATTR, None) is self:
            delattr(host, FUSION_ATTR)
        self._host_ref = None


def attach_naive_fusion(
    host: nn.Module,
    width_factor: float = 0.5,
    backbone_attr: str = "point_backbone",
    projector_attr: str = "point_proj",
    seed: Optional[int] = None,
) -> NaiveFusion:
    """Build the semantic encoder from ``host.config.point_config`` and attach the fusion to ``host``.

    Args:
        host: a reference-style host (``config.point_config``, a point encoder and a projector).
        width_factor: channel widths of the semantic encoder relative to the host encoder's.
        seed: seed of its initialisation (``torch.manual_seed``); None uses the current RNG state.

    Returns:
        The attached :class:`NaiveFusion` (``.remove()`` takes it off).
    """
    point_config = dict(getattr(getattr(host, "config", None), "point_config", None) or {})
    if seed is not None:
        torch.manual_seed(int(seed))
    encoder = build_semantic_encoder(point_config, width_factor)
    token_width = projector_in_features(getattr(host, projector_attr))
    enc_width = int(encoder.enc_channels[-1])
    base = int(point_config.get("in_channels", 6))
    return NaiveFusion(encoder, enc_width, token_width, base).attach(host, backbone_attr)


def pooled_grid_coords(encoder: nn.Module, data: Mapping[str, torch.Tensor]) -> torch.Tensor:
    """(n_tokens, 3) pooled grid coordinates of a Sonata/Utonia-like encoder (``encoder.encode``) on ``data``, without
    autograd; two encoders whose results are equal produce token sets that line up row by row."""
    with torch.no_grad():
        return encoder.encode(dict(data))["grid_coord"]
