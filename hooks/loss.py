"""The loss hook: ratio / budget / entropy regularizers added to the host's own loss (plumbing only).

The host's ``forward`` is wrapped (:meth:`HookRuntime.wrap_forward`, accelerate-style: an instance attribute over
the class method, restored on removal, signature kept), not hooked through ``register_forward_hook``: libraries
call ``model.forward(...)`` directly too (peft < 0.14's tuners do), which module hooks would miss.

Before the call the ``point_clouds`` argument is checked (a floating torch tensor (B, N, C); a NaN in the code
columns of a row that is not all-NaN padding is an error, never a silently dropped point) and the per-scene
statistics of the previous forward are cleared. After it, when labels are given,

    L = L_AR + l_ratio * KL(p_gt || p_hat) + l_budget * ||w_bar - p_gt||^2 - l_ent * H(w)

replaces ``outputs.loss`` (terms from :func:`spatiallm_rgbb.method.regularizer_terms`; the lambdas and ``eps`` are
read live from the config). Every term is always computed, so every shift parameter stays in the autograd graph
(no unused-parameter error under DDP), and with all lambdas 0 the loss equals the host's loss exactly. When the
Trainer passes ``num_items_in_batch``, the regularizers are weighted by this micro-batch's share of the label
tokens (:func:`spatiallm_rgbb.method.micro_batch_share`). The last step's terms are readable with
:func:`spatiallm_rgbb.last_loss_terms`.
"""

from __future__ import annotations

from typing import Any, Dict, Tuple

import torch
from torch import nn

from ..codes import GRID_COLUMNS, NUM_CODE_CHANNELS
from ..config import RGBBConfig
from ..method import IGNORE_INDEX, micro_batch_share, regularized_loss, regularizer_terms
from .runtime import ForwardWrapHook, forward_argument, forward_signature
from .state import CallState

__all__ = ["IGNORE_INDEX", "RegularizerLossHook", "check_point_clouds", "regularizer_terms"]


def check_point_clouds(point_clouds: Any, base_in_channels: int) -> None:
    """Refuse ``point_clouds`` the host would silently mis-read.

    Args:
        point_clouds: the host's argument: (B, N, 3 + F) or (B, N, 3 + F + 3) float tensor, NaN rows padding.
        base_in_channels: F, the encoder's input width without the code.

    Raises:
        TypeError: not a torch.Tensor, or an integer / bool dtype.
        ValueError: not 3-D, a row width that is neither black nor black + 3 code columns, or a row with a NaN code
            that is not an all-NaN padding row.
    """
    if point_clouds is None:
        return
    if not isinstance(point_clouds, torch.Tensor):
        raise TypeError(
            f"point_clouds must be a torch.Tensor of shape (B, N, C) (rows [grid(3), xyz, rgb, ...(, code(3))], NaN "
            f"rows padding), got {type(point_clouds).__module__}.{type(point_clouds).__name__}"
        )
    if not point_clouds.is_floating_point():
        raise TypeError(
            f"point_clouds must have a floating dtype (float32, bfloat16, ...; NaN rows are padding), got "
            f"{point_clouds.dtype}: integer or bool values would be silently rounded"
        )
    if point_clouds.dim() != 3:
        raise ValueError(f"point_clouds must have shape (B, N, C), got {tuple(point_clouds.shape)}")
    black = GRID_COLUMNS + int(base_in_channels)
    width = int(point_clouds.shape[-1])
    if width == black:
        return  # no code columns: all black
    if width != black + NUM_CODE_CHANNELS:
        raise ValueError(
            f"point_clouds rows have {width} columns; this host expects {black} ([grid(3), feat({base_in_channels})], "
            f"all black) or {black + NUM_CODE_CHANNELS} (the same + the {NUM_CODE_CHANNELS} RGBB code columns, "
            "spatiallm_rgbb.append_groups)"
        )
    nan_rows = torch.isnan(point_clouds)
    bad = nan_rows[..., -NUM_CODE_CHANNELS:].any(dim=-1) & ~nan_rows.all(dim=-1)
    if bool(bad.any()):
        b, i = (int(v) for v in bad.nonzero()[0])
        raise ValueError(
            f"point_clouds: {int(bad.sum())} rows have NaN in the code columns (the last {NUM_CODE_CHANNELS}) but "
            f"are not padding (padding rows are NaN in every column), first at sample {b}, row {i}"
        )


class RegularizerLossHook(ForwardWrapHook):
    """Wraps the host's forward (see the module docstring).

    Args:
        state: the plugin's call state.
        config: the plugin's config (lambdas and eps read live).
        host: the host whose forward is wrapped (its signature finds ``labels`` / ``point_clouds`` given
            positionally).
        base_in_channels: the encoder's input width without the code (for the ``point_clouds`` check).
    """

    def __init__(self, state: CallState, config: RGBBConfig, host: nn.Module, base_in_channels: int):
        self.state = state
        self.config = config
        self.base_in_channels = int(base_in_channels)
        self._signature = forward_signature(host)

    def _argument(self, name: str, args: Tuple[Any, ...], kwargs: Dict[str, Any]) -> Any:
        return forward_argument(self._signature, name, args, kwargs)

    def before(self, module: nn.Module, args: Tuple[Any, ...], kwargs: Dict[str, Any]) -> None:
        check_point_clouds(self._argument("point_clouds", args, kwargs), self.base_in_channels)
        self.state.scene_stats.clear()
        self.state.code_usage = {}
        self.state.calls["host"] += 1

    def after(self, module: nn.Module, args: Tuple[Any, ...], kwargs: Dict[str, Any], output: Any) -> Any:
        labels = self._argument("labels", args, kwargs)
        if labels is None:
            return None
        is_tuple = isinstance(output, tuple)
        loss = output[0] if is_tuple else getattr(output, "loss", None)
        if loss is None:
            return None
        terms = regularizer_terms(self.state.scene_stats, self.config.eps)
        if terms is None:
            self.state.last_terms = {"loss_ar": loss.detach(), "loss": loss.detach(), **self.state.code_usage}
            return None
        share = micro_batch_share(labels, kwargs.get("num_items_in_batch"))
        total = regularized_loss(loss, terms, self.config, share)
        self.state.last_terms = {
            "loss_ar": loss.detach(),
            "loss_ratio": terms["ratio"].detach(),
            "loss_budget": terms["budget"].detach(),
            "entropy": terms["entropy"].detach(),
            "routing_mass": terms["routing_mass"].detach(),
            "scenes": terms["scenes"],
            "foreground_scenes": terms["foreground_scenes"].detach(),
            "share": share.detach() if isinstance(share, torch.Tensor) else torch.tensor(float(share)),
            "loss": total.detach(),
            **self.state.code_usage,
        }
        if is_tuple:
            return (total,) + tuple(output[1:])
        output["loss"] = total
        return output
