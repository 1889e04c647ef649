"""What the plugin needs to know about a point encoder, in one object.

An adapter knows where a backbone's input stem is, how to run it on a subset of points, how to read its tokens
(and which scene each token belongs to) and how to write shifted tokens back. The default implementation covers
the Sonata / Utonia (PTv3) family: input dict ``{coord, grid_coord, feat, batch[, offset]}``, stem Linear at
``embedding.stem.linear``, output either a token tensor (Sonata) or a point structure with ``feat`` and ``batch``
(Utonia with ``enc_mode=True``).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, List, Optional, Tuple

import torch
from torch import nn

from ..hooks.runtime import ModelHook


def resolve_path(root: nn.Module, path: str) -> nn.Module:
    """``root.get_submodule(path)`` with an error that says which part of the path is missing."""
    module = root
    for i, part in enumerate(path.split(".")):
        if not hasattr(module, part):
            have = [n for n, _ in module.named_children()]
            raise AttributeError(
                f"{type(root).__name__} has no submodule {'.'.join(path.split('.')[: i + 1])!r} "
                f"(looking for {path!r}; {type(module).__name__} has children {have})"
            )
        module = getattr(module, part)
    return module


class BackboneAdapter:
    """Structural knowledge about one family of point encoders (see the module docstring)."""

    name: str = "base"
    stem_path: str = "embedding.stem.linear"

    # ------------------------------------------------------------------------------------------ detection
    @classmethod
    def matches(cls, backbone: nn.Module) -> bool:
        """Whether this adapter recognises ``backbone`` (structure only; nothing is run)."""
        return False

    @classmethod
    def has_stem(cls, backbone: nn.Module) -> bool:
        try:
            return isinstance(resolve_path(backbone, cls.stem_path), nn.Linear)
        except AttributeError:
            return False

    # ------------------------------------------------------------------------------------------ the stem
    def stem(self, backbone: nn.Module, path: Optional[str] = None) -> nn.Linear:
        """The encoder's input Linear (n, in_channels) -> (n, stem width)."""
        stem = resolve_path(backbone, path or self.stem_path)
        if not isinstance(stem, nn.Linear):
            raise TypeError(f"{path or self.stem_path} of {type(backbone).__name__} is a {type(stem).__name__}, not nn.Linear")
        return stem

    def final_stage(self, backbone: nn.Module) -> Optional[nn.Module]:
        """The last encoder stage (its output holds the pooled tokens' ``batch``), if the backbone has ``enc``."""
        enc = getattr(backbone, "enc", None)
        if enc is None:
            return None
        children = list(enc.children())
        return children[-1] if children else None

    # ------------------------------------------------------------------------------------------ inputs
    @staticmethod
    def num_points(data: Mapping) -> int:
        return int(data["feat"].shape[0])

    def with_feat(self, data: Mapping, feat: torch.Tensor) -> dict:
        """A new input dict (never the caller's, which some encoders copy) with ``feat`` replaced."""
        new = dict(data)
        new["feat"] = feat
        return new

    def scene_index(self, data: Mapping) -> torch.Tensor:
        """(n,) long scene index of each input point (``batch``, else from ``offset``, else zeros)."""
        n = self.num_points(data)
        device = data["feat"].device
        if data.get("batch") is not None:
            return data["batch"].long()
        if data.get("offset") is not None:
            offset = data["offset"].long()
            counts = torch.diff(offset, prepend=offset.new_zeros(1))
            return torch.repeat_interleave(torch.arange(len(counts), device=device), counts)
        return torch.zeros(n, dtype=torch.long, device=device)

    def subset_input(self, data: Mapping, mask: torch.Tensor) -> dict:
        """The input restricted to ``mask`` (n,) bool, as a one-scene call.

        Every per-point tensor (first dim n) is indexed, ``offset`` is dropped (the encoder rebuilds it from
        ``batch``), ``batch`` is reset to zeros and ``coord`` is kept (rotary embeddings use metric coordinates).
        """
        return self.batched_subsets(data, [mask])

    def batched_subsets(self, data: Mapping, masks: List[torch.Tensor]) -> dict:
        """Several subsets of ``data`` as one call: subset i becomes scene i (``batch`` = i), ``offset`` dropped."""
        n = self.num_points(data)
        out = {}
        for key, value in data.items():
            if key == "offset":
                continue
            if isinstance(value, torch.Tensor) and value.dim() > 0 and value.shape[0] == n:
                out[key] = torch.cat([value[m] for m in masks])
            else:
                out[key] = value
        device = data["feat"].device
        sizes = torch.stack([m.sum() for m in masks]).to(device)
        out["batch"] = torch.repeat_interleave(torch.arange(len(masks), device=device), sizes)
        return out

    def batch_invariant(self, backbone: nn.Module) -> bool:
        """Whether one call over several scenes gives each scene the tokens a call of its own would.

        True for the project's reference encoders (``patch_size_from_smallest_cloud=False``) and for upstream
        encoders whose attention runs on the flash path (patch size independent of the batch); False otherwise
        (upstream without flash sets the patch size from the smallest cloud in the call).
        """
        order = getattr(backbone, "order", ())
        if any("hilbert" in str(o) for o in ([order] if isinstance(order, str) else order)):
            # upstream picks the serialization depth per call from the largest grid coordinate; a Hilbert curve
            # (unlike z-order) changes with that depth, so a subset batched with larger ones is ordered differently
            return False
        flag = getattr(backbone, "patch_size_from_smallest_cloud", None)
        if flag is not None:
            return not bool(flag)
        flash = [bool(m.enable_flash) for m in backbone.modules() if hasattr(m, "enable_flash")]
        return bool(flash) and all(flash)

    # ------------------------------------------------------------------------------------------ outputs
    def token_features(self, output: Any) -> torch.Tensor:
        """(n_tokens, C) token features of a backbone output."""
        if isinstance(output, torch.Tensor):
            return output
        if isinstance(output, Mapping) and "feat" in output:
            return output["feat"]
        raise TypeError(
            f"{type(self).__name__} cannot read tokens from a backbone output of type {type(output).__name__}: "
            "expected a tensor (n_tokens, C) or a point structure with 'feat'"
        )

    def token_batch(self, output: Any, captured: Optional[torch.Tensor]) -> Optional[torch.Tensor]:
        """(n_tokens,) scene index of each token, or None when the output cannot tell.

        Args:
            output: the backbone output.
            captured: the ``batch`` of the final stage's output, captured during the call by the :class:`StageBatchCapture` hook of
                :meth:`capture_hooks`.
        """
        if isinstance(output, Mapping) and output.get("batch") is not None:
            return output["batch"].long()
        feats = self.token_features(output)
        if captured is not None and captured.shape[0] == feats.shape[0]:
            return captured.long()
        return None

    def replace_features(self, output: Any, feats: torch.Tensor) -> Any:
        """The backbone output with its token features replaced by ``feats`` (same shape)."""
        if isinstance(output, torch.Tensor):
            return feats
        new = type(output)(output) if isinstance(output, dict) else dict(output)
        new["feat"] = feats
        sparse = new.get("sparse_conv_feat") if isinstance(new, Mapping) else None
        if sparse is not None and hasattr(sparse, "replace_feature"):
            new["sparse_conv_feat"] = sparse.replace_feature(feats)
        return new

    # ------------------------------------------------------------------------------------------ hooks
    def capture_hooks(self, backbone: nn.Module, state: Any) -> List[Tuple[nn.Module, ModelHook]]:
        """The read-only hooks this adapter needs, as ``(module, hook)`` pairs for the plugin's
        :class:`~spatiallm_rgbb.hooks.runtime.HookRuntime` to attach.

        The default captures the ``batch`` of the final encoder stage's output into the current call frame, so
        tensor-returning encoders (Sonata) still tell which scene each token belongs to.
        """
        stage = self.final_stage(backbone)
        if stage is None:
            return []
        return [(stage, StageBatchCapture(state))]


class StageBatchCapture(ModelHook):
    """Post hook on the final encoder stage: record its output's ``batch`` into the current call frame."""

    def __init__(self, state: Any):
        self.state = state

    def post_forward(self, module: nn.Module, args: Any, output: Any) -> None:
        if isinstance(output, Mapping) and output.get("batch") is not None:
            self.state.capture_stage_batch(output["batch"])
        return None
