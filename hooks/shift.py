"""The shift hook: the routed semantic shift between the encoder and the projector.

A forward hook on the backbone (registered first, so it sees the encoder's own output type). For each scene of
the call it runs the class-filtered passes through the same backbone on the same raw+RGBB input restricted to
the group's points (never on zero points), mean-pools their tokens into prototypes, and replaces the scene's
tokens by ``h + alpha * sum_k w_k delta_k``. The filtered passes re-enter the backbone: the input and stem hooks
run for them as usual, this hook leaves their outputs untouched.
"""

from __future__ import annotations

from typing import Any, Tuple

import torch
from torch import nn

from ..shift import NUM_GROUPS, SemanticShift
from .state import RGBBRuntime, SceneStats


class SemanticShiftHook:
    """Forward hook on the point backbone (see the module docstring)."""

    def __init__(self, adapter, runtime: RGBBRuntime, shift: SemanticShift):
        self.adapter = adapter
        self.runtime = runtime
        self.shift = shift

    def __call__(self, module: nn.Module, args: Tuple[Any, ...], output: Any):
        runtime = self.runtime
        frame = runtime.frames.pop() if runtime.frames else None
        if frame is None or frame.inner:
            return None  # a class-filtered pass (or an unhooked call): tokens stay as the encoder made them
        adapter = self.adapter
        tokens = adapter.token_features(output)
        scenes = torch.unique(frame.scene)
        token_scene = adapter.token_batch(output, frame.stage_batch)
        if token_scene is None:
            if scenes.numel() > 1:
                raise ValueError(
                    f"the backbone call holds {scenes.numel()} scenes but its output does not say which scene each "
                    "token belongs to; call the encoder one scene at a time (as SpatialLM does)"
                )
            token_scene = torch.zeros(tokens.shape[0], dtype=torch.long, device=tokens.device)

        shifted = tokens
        for scene in scenes.tolist():
            point_mask = frame.scene == scene
            token_mask = token_scene == scene
            prototypes, counts = self._prototypes(module, frame, point_mask, tokens)
            result = self.shift(tokens[token_mask], prototypes, counts > 0)
            runtime.scene_stats.append(
                SceneStats(counts=counts.to(torch.float32), weights=result.weights, ratio_logits=result.ratio_logits)
            )
            if scenes.numel() == 1:
                shifted = result.tokens
            else:
                index = token_mask.nonzero(as_tuple=True)
                shifted = shifted.index_put(index, result.tokens)
        return adapter.replace_features(output, shifted)

    def _prototypes(
        self, module: nn.Module, frame, point_mask: torch.Tensor, tokens: torch.Tensor
    ) -> Tuple[torch.Tensor, torch.Tensor]:
        """(3, C) prototypes and (3,) long point counts of one scene; empty groups give zero rows and no pass."""
        width = tokens.shape[-1]
        prototypes = tokens.new_zeros(NUM_GROUPS, width)
        if frame.codes is None:
            return prototypes, torch.zeros(NUM_GROUPS, dtype=torch.long, device=tokens.device)
        active = (frame.codes > 0) & point_mask[:, None]
        counts = active.sum(dim=0)
        rows = []
        for k, count in enumerate(counts.tolist()):
            if count == 0:
                rows.append(prototypes[k])
                continue
            subset = self.adapter.subset_input(frame.data, active[:, k])
            with self.runtime.filtered_pass():
                out = module(subset)
            rows.append(self.adapter.token_features(out).to(tokens.dtype).mean(dim=0))
        return torch.stack(rows), counts
