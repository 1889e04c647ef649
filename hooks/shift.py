"""The shift stage: the routed semantic shift between the encoder and the projector (plumbing only).

Called by :meth:`~spatiallm_rgbb.hooks.feature.BackboneCallHook.post_forward` for a top-level backbone call (it
sees the encoder's own output type). For each scene of the call it runs the class-filtered passes through the
same backbone on the same raw+RGBB input restricted to the group's points (never on zero points), mean-pools
their tokens into prototypes and replaces the scene's tokens by ``h + alpha * sum_k w_k delta_k``, with the math
from :mod:`spatiallm_rgbb.method` and ``alpha`` read live from the config. The filtered passes re-enter the
backbone: the backbone and stem hooks run for them as usual, their outputs are left untouched.

How the filtered passes run (``RGBBConfig.prototype_passes``):

- ``"batched"``: every (scene, group) subset of the call in ONE encoder call, each subset a scene of its own
  (``batch`` = subset index). Exact where the encoder's patching does not depend on the batch (the project's
  reference encoders; upstream encoders on the flash-attention path).
- ``"separate"``: one encoder call per subset (always exact; K calls per scene).
- ``"auto"`` (default): batched where the adapter says the encoder is batch-invariant, else separate.

``prototype_point_budget`` (opt-in approximate mode) keeps at most that many points per subset (a seeded
random choice) for the filtered passes. ``prototype_grad``: ``"never"`` (default) runs the filtered passes without
autograd, ``"auto"`` with autograd whenever some backbone parameter requires grad, ``"always"`` always.
"""

from __future__ import annotations

from contextlib import nullcontext
from typing import Any, List, Tuple

import torch
from torch import nn

from ..method import NUM_GROUPS, SceneStats, SemanticShift, budget_mask, mean_pool
from .feature import encoder_trains
from .state import CallFrame, CallState

__all__ = ["SemanticShiftStage"]


class SemanticShiftStage:
    """The shift of one wrapped model (see the module docstring).

    Args:
        backbone_adapter: the encoder's :class:`~spatiallm_rgbb.adapters.BackboneAdapter`.
        state: the plugin's call state (the per-scene statistics go there for the loss hook).
        shift: the plugin's :class:`~spatiallm_rgbb.method.SemanticShift`.
        config: the plugin's :class:`~spatiallm_rgbb.RGBBConfig` (alpha and the prototype options read live).
    """

    def __init__(self, backbone_adapter, state: CallState, shift: SemanticShift, config):
        self.adapter = backbone_adapter
        self.state = state
        self.shift = shift
        self.config = config

    def __call__(self, module: nn.Module, frame: CallFrame, output: Any) -> Any:
        """The backbone output of a top-level call with every scene's tokens shifted."""
        state = self.state
        adapter = self.adapter
        tokens = adapter.token_features(output)
        scene_ids = torch.unique(frame.scene).tolist()
        token_scene = adapter.token_batch(output, frame.stage_batch)
        if token_scene is None:
            if len(scene_ids) > 1:
                raise ValueError(
                    f"the backbone call holds {len(scene_ids)} scenes but its output does not say which scene each "
                    "token belongs to; call the encoder one scene at a time (as SpatialLM does)"
                )
            token_scene = torch.zeros(tokens.shape[0], dtype=torch.long, device=tokens.device)

        prototypes, counts = self.prototypes(module, frame, scene_ids, tokens)
        shifted = tokens
        for i, scene in enumerate(scene_ids):
            token_mask = token_scene == scene
            result = self.shift(tokens[token_mask] if len(scene_ids) > 1 else tokens, prototypes[i], counts[i] > 0,
                                alpha=self.config.alpha)
            state.scene_stats.append(
                SceneStats(counts=counts[i].to(torch.float32), weights=result.weights, ratio_logits=result.ratio_logits)
            )
            if len(scene_ids) == 1:
                shifted = result.tokens
            else:
                shifted = shifted.index_put(token_mask.nonzero(as_tuple=True), result.tokens)
        return adapter.replace_features(output, shifted)

    # ----------------------------------------------------------------------------------------- prototypes
    def prototypes(
        self, module: nn.Module, frame: CallFrame, scene_ids: List[int], tokens: torch.Tensor
    ) -> Tuple[torch.Tensor, torch.Tensor]:
        """(S, 3, C) mean-pooled filtered-pass tokens and (S, 3) long point counts for the call's S scenes.

        Empty groups get zero prototypes and no encoder pass.
        """
        n_scenes, width = len(scene_ids), tokens.shape[-1]
        counts = torch.zeros(n_scenes, NUM_GROUPS, dtype=torch.long, device=tokens.device)
        prototypes = tokens.new_zeros(n_scenes, NUM_GROUPS, width)
        if frame.codes is None:
            return prototypes, counts
        active = frame.codes > 0  # (n, 3)
        subsets = []  # (scene row, group, point mask)
        for i, scene in enumerate(scene_ids):
            in_scene = (frame.scene == scene)[:, None] & active
            counts[i] = in_scene.sum(dim=0)
            for k, count in enumerate(counts[i].tolist()):
                if count:
                    subsets.append((i, k, self._budget(in_scene[:, k])))
        if not subsets:
            return prototypes, counts
        with self._grad_context(module):
            pooled = self._filtered_tokens(module, frame.data, [mask for _, _, mask in subsets], tokens.dtype)
        rows = torch.tensor([i * NUM_GROUPS + k for i, k, _ in subsets], device=tokens.device)
        flat = prototypes.reshape(n_scenes * NUM_GROUPS, width).index_put((rows,), pooled)
        return flat.reshape(n_scenes, NUM_GROUPS, width), counts

    def _budget(self, mask: torch.Tensor) -> torch.Tensor:
        """Approximate mode: keep at most ``prototype_point_budget`` points of the subset (seeded choice)."""
        return budget_mask(mask, self.config.prototype_point_budget, self.config.prototype_seed)

    def _grad_context(self, module: nn.Module):
        mode = self.config.prototype_grad
        if mode == "always":
            return nullcontext()
        if mode == "never" or not encoder_trains(module):
            return torch.no_grad()
        return nullcontext()

    def _batched(self, module: nn.Module) -> bool:
        mode = self.config.prototype_passes
        if mode == "auto":
            return self.adapter.batch_invariant(module)
        return mode == "batched"

    def _filtered_tokens(self, module: nn.Module, data, masks: List[torch.Tensor], dtype: torch.dtype) -> torch.Tensor:
        """(len(masks), C) mean token of the encoder run on each subset of ``data``."""
        adapter, state = self.adapter, self.state
        if len(masks) == 1 or not self._batched(module):
            rows = []
            for mask in masks:
                with state.filtered_pass():
                    out = module(adapter.subset_input(data, mask))
                rows.append(adapter.token_features(out).to(dtype).mean(dim=0))
            return torch.stack(rows)
        batched = adapter.batched_subsets(data, masks)
        state.inner_stage_batch = None
        with state.filtered_pass():
            out = module(batched)
        feats = adapter.token_features(out).to(dtype)
        which = adapter.token_batch(out, state.inner_stage_batch)
        if which is None:
            raise RuntimeError(
                "batched class-filtered passes need the encoder to tell which subset each token belongs to; "
                "set RGBBConfig(prototype_passes='separate') for this encoder"
            )
        return mean_pool(feats, which, len(masks))
