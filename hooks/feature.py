"""The feature hook: the RGBB code enters the encoder's stem as 3 extra input columns (``RGBBConfig.code_init``).

Two small hook objects (attached by :class:`~spatiallm_rgbb.hooks.runtime.HookRuntime`):

- :class:`BackboneCallHook` on the point backbone. ``pre_forward`` takes the 3 trailing code columns off
  ``feat`` (``feat`` of the base width means all black; base + 3 carries the code; any other width raises),
  validates the code and pushes the call frame; ``post_forward`` pops it and, for a top-level call with the shift
  on, hands the output to the :class:`~spatiallm_rgbb.hooks.shift.SemanticShiftStage`. The frame is pushed and
  popped here only.
- :class:`StemCodeHook` on the stem Linear adds ``code @ W_code^T`` to the stem's output
  (:func:`spatiallm_rgbb.method.code_stem_term`). ``W_code`` (stem width x 3) is the plugin's own parameter
  (``rgbb.code_stem.weight``), so the host's weights keep their keys and shapes. Under
  ``RGBBConfig.train_code_stem="auto"`` a training call with a frozen encoder adds the term with ``W_code``
  detached, so no backward runs through the frozen encoder for it (``BackboneCallHook._code_grad``).
"""

from __future__ import annotations

import warnings
from typing import Any, Optional, Tuple

import torch
from torch import nn

from ..codes import NUM_CODE_CHANNELS, codes_are_valid, validate_codes
from ..method import code_stem_term, code_term_share
from .runtime import ModelHook
from .state import CallFrame, CallState

__all__ = ["BackboneCallHook", "StemCodeHook", "encoder_trains"]


def encoder_trains(encoder: nn.Module) -> bool:
    """Whether any parameter of the point encoder requires grad (the plugin's parameters are not the encoder's)."""
    return any(p.requires_grad for p in encoder.parameters())


class BackboneCallHook(ModelHook):
    """Pre and post hook on the point backbone (see the module docstring).

    Args:
        backbone_adapter: the :class:`~spatiallm_rgbb.adapters.BackboneAdapter` of the encoder.
        state: the plugin's call state.
        base_in_channels: the stem's input width without the code.
        plugin: the plugin module (brought back to float32 before each call).
        shift_stage: the semantic shift stage, or None with ``use_shift=False``.
    """

    prepend = True  # post_forward sees the encoder's own output type

    def __init__(self, backbone_adapter: Any, state: CallState, base_in_channels: int, plugin: nn.Module,
                 shift_stage: Optional[Any] = None):
        self.backbone_adapter = backbone_adapter
        self.state = state
        self.base_in_channels = int(base_in_channels)
        self.plugin = plugin
        self.shift_stage = shift_stage

    def pre_forward(self, module: nn.Module, args: Tuple[Any, ...]) -> Optional[Tuple[Any, ...]]:
        if not args or not hasattr(args[0], "keys") or "feat" not in args[0]:
            raise TypeError(
                "the RGBB feature hook expects the backbone to be called with an input dict holding 'feat' "
                f"(SpatialLM's {{coord, grid_coord, feat, batch}}), got {type(args[0]).__name__ if args else 'no argument'}"
            )
        state = self.state
        inner = state.filtered_depth > 0
        if not inner:
            state.frames.clear()  # a top-level call: drop frames an interrupted call left behind
        state.calls["filtered" if inner else "backbone"] += 1
        data = args[0]
        feat = data["feat"]
        base = self.base_in_channels
        width = feat.shape[-1]
        if width == base:
            codes, new_args = None, None
        elif width == base + NUM_CODE_CHANNELS:
            codes = feat[:, base:].float()
            if not inner and not codes_are_valid(codes):  # filtered passes re-use the validated code
                validate_codes(codes, where="point_clouds code columns (the last 3 feat columns)")
            new_args = (self.backbone_adapter.with_feat(data, feat[:, :base]),) + tuple(args[1:])
        else:
            raise ValueError(
                f"point backbone feat has {width} channels; expected {base} (raw attributes, all black) or "
                f"{base + NUM_CODE_CHANNELS} (raw attributes + RGBB code)"
            )
        self.plugin.ensure_float32()
        parent = state.top()
        code_grad = parent.code_grad if inner and parent is not None else self._code_grad(module)
        state.push(CallFrame(data=data, codes=codes, scene=self.backbone_adapter.scene_index(data), inner=inner,
                             code_grad=code_grad))
        return new_args

    def _code_grad(self, module: nn.Module) -> bool:
        """``train_code_stem="auto"`` at a top-level call: ``W_code`` takes a gradient only while the encoder
        trains. ``wrap`` / ``apply_freezing`` / ``apply_lora`` already set its ``requires_grad`` so; an encoder
        frozen by hand afterwards is caught here (``W_code`` enters detached, with one warning)."""
        plugin = self.plugin
        weight = plugin.code_stem.weight
        if plugin.config.train_code_stem != "auto" or not weight.requires_grad or not torch.is_grad_enabled():
            return True
        if encoder_trains(module):
            return True
        if not plugin._warned_code_detached:
            plugin._warned_code_detached = True
            warnings.warn(
                "RGBBConfig.train_code_stem='auto': the point encoder has no trainable parameter, so the stem's code "
                "columns get no gradient (it would run back through the whole frozen encoder) and keep their values; "
                "their requires_grad is still True because the encoder was frozen after wrap. Call "
                "spatiallm_rgbb.train.apply_freezing(model, recipe), or get_plugin(model).set_trainable(True, "
                "host=model) after freezing, so requires_grad says so (DDP with find_unused_parameters=False needs "
                "it); set train_code_stem=True to train them through the frozen encoder anyway",
                UserWarning, stacklevel=2)
        return False

    def post_forward(self, module: nn.Module, args: Tuple[Any, ...], output: Any) -> Any:
        frame = self.state.pop()
        if frame is None:
            return None
        if frame.inner:
            self.state.inner_stage_batch = frame.stage_batch  # read by the shift stage after the call returns
            return None  # a class-filtered pass: tokens stay as the encoder made them
        if self.shift_stage is None:
            return None
        return self.shift_stage(module, frame, output)


class StemCodeHook(ModelHook):
    """Post hook on the stem Linear: ``out + code @ W_code^T`` (see the module docstring)."""

    def __init__(self, state: CallState, plugin: nn.Module):
        self.state = state
        self.plugin = plugin

    def post_forward(self, module: nn.Module, args: Tuple[Any, ...], output: torch.Tensor) -> Optional[torch.Tensor]:
        frame = self.state.top()
        if frame is None:
            return None  # the stem was called outside a backbone call: nothing to add
        if output.shape[0] != frame.num_points:
            raise RuntimeError(
                f"the stem received {output.shape[0]} rows but the backbone call has {frame.num_points} points; "
                "the RGBB feature hook needs the stem to see every input point once"
            )
        codes = frame.codes if frame.codes is not None else output.new_zeros(output.shape[0], NUM_CODE_CHANNELS)
        weight = self.plugin.code_stem.weight
        term = code_stem_term(codes, weight if frame.code_grad else weight.detach(), output)
        if frame.codes is not None and not frame.inner:
            self.state.code_usage = {"code_stem_norm": self.plugin.code_stem_norm(),
                                     "code_stem_share": code_term_share(term, output, frame.codes)}
        return output + term
