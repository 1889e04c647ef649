"""The feature hook: the RGBB code enters the encoder's stem as 3 extra zero-initialised input columns.

Two small hook objects work together:

- :class:`CodeInputHook`, a forward pre-hook on the backbone, takes the 3 trailing code columns off ``feat``
  (``feat`` of the base width means all black; base + 3 carries the code; any other width raises), validates the
  code and pushes a call frame;
- :class:`StemCodeHook`, a forward hook on the stem Linear, adds ``code @ W_code^T`` to the stem's output,
  exactly what a stem Linear with 3 more input columns would compute. ``W_code`` (stem width x 3) is the
  plugin's own parameter (``rgbb.code_stem.weight``), so the host's weights keep their keys and shapes.
"""

from __future__ import annotations

from typing import Any, Tuple

import torch
import torch.nn.functional as F
from torch import nn

from ..codes import NUM_CODE_CHANNELS, codes_are_valid, validate_codes
from .state import CallFrame, RGBBRuntime


class CodeInputHook:
    """Forward pre-hook on the point backbone (see the module docstring)."""

    def __init__(self, adapter, runtime: RGBBRuntime, base_in_channels: int, plugin: nn.Module):
        self.adapter = adapter
        self.runtime = runtime
        self.base_in_channels = int(base_in_channels)
        self.plugin = plugin

    def __call__(self, module: nn.Module, args: Tuple[Any, ...]):
        if not args or not hasattr(args[0], "keys") or "feat" not in args[0]:
            raise TypeError(
                "the RGBB feature hook expects the backbone to be called with an input dict holding 'feat' "
                f"(SpatialLM's {{coord, grid_coord, feat, batch}}), got {type(args[0]).__name__ if args else 'no argument'}"
            )
        runtime = self.runtime
        inner = runtime.filtered_depth > 0
        if not inner:
            runtime.frames.clear()  # a top-level call: drop frames an interrupted call left behind
        runtime.calls["filtered" if inner else "backbone"] += 1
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
            new_args = (self.adapter.with_feat(data, feat[:, :base]),) + tuple(args[1:])
        else:
            raise ValueError(
                f"point backbone feat has {width} channels; expected {base} (raw attributes, all black) or "
                f"{base + NUM_CODE_CHANNELS} (raw attributes + RGBB code)"
            )
        self.plugin.ensure_float32()
        runtime.frames.append(CallFrame(data=data, codes=codes, scene=self.adapter.scene_index(data), inner=inner))
        return new_args


class StemCodeHook:
    """Forward hook on the stem Linear: ``out + code @ W_code^T`` (see the module docstring)."""

    def __init__(self, runtime: RGBBRuntime, plugin: nn.Module):
        self.runtime = runtime
        self.plugin = plugin

    def __call__(self, module: nn.Module, args: Tuple[Any, ...], output: torch.Tensor):
        frame = self.runtime.top()
        if frame is None:
            return None  # the stem was called outside a backbone call: nothing to add
        if output.shape[0] != frame.num_points:
            raise RuntimeError(
                f"the stem received {output.shape[0]} rows but the backbone call has {frame.num_points} points; "
                "the RGBB feature hook needs the stem to see every input point once"
            )
        weight = self.plugin.code_stem.weight
        codes = frame.codes if frame.codes is not None else output.new_zeros(output.shape[0], NUM_CODE_CHANNELS)
        return output + F.linear(codes.to(device=output.device, dtype=output.dtype), weight.to(output.dtype))
