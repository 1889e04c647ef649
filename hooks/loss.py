"""The loss hook: ratio / budget / entropy regularizers added to the host's own loss.

The host's ``forward`` is wrapped accelerate-style (an instance attribute over the class method, restored by
``remove()``), not hooked through ``register_forward_hook``: libraries call ``model.forward(...)`` directly too
(peft < 0.14's tuners do), which module hooks would miss. Before the call the per-scene statistics of the previous
forward are cleared; after it the hook adds

    L = L_AR + l_ratio * KL(p_gt || p_hat) + l_budget * ||w_bar - p_gt||^2 - l_ent * H(w)

to ``outputs.loss`` when labels are given. Ratio and budget are averaged over the scenes that have foreground
points (the others have no ``p_gt``); the entropy is averaged over all scenes. Every term is always computed, so
every shift parameter stays in the autograd graph (no unused-parameter error under DDP), and with all lambdas 0
the loss equals the host's loss exactly.

When the Trainer passes ``num_items_in_batch`` (gradient accumulation with token-sum normalisation), the
regularizers are weighted by this micro-batch's share of the label tokens, so that over an accumulation window
they add up to one mean value, like ``L_AR``.

The last step's terms are readable with :func:`spatiallm_rgbb.last_loss_terms` (detached tensors).
"""

from __future__ import annotations

import functools
import inspect
from typing import Any, Dict, Optional, Tuple

import torch
import torch.nn.functional as F
from torch import nn

from ..config import RGBBConfig
from .state import RGBBRuntime

IGNORE_INDEX = -100


def regularizer_terms(runtime: RGBBRuntime, eps: float) -> Optional[Dict[str, torch.Tensor]]:
    """Ratio, budget and entropy over the scenes of the last host forward; None when no scene was shifted.

    Returns:
        dict with scalar tensors ``ratio`` (mean KL over foreground scenes), ``budget``, ``entropy``, plus
        ``routing_mass`` (3,) (mean router weight per group over all scenes), ``scenes`` and ``foreground_scenes``.
    """
    stats = list(runtime.scene_stats)
    if not stats:
        return None
    ratios, budgets, entropies, masses, fg = [], [], [], [], []
    for s in stats:
        total = s.counts.sum()
        has_fg = total > 0
        p_gt = s.counts / total.clamp_min(1.0)
        log_p_hat = F.log_softmax(s.ratio_logits.float(), dim=-1)
        ratios.append((torch.xlogy(p_gt, p_gt) - p_gt * log_p_hat).sum())
        w = s.weights.float()
        w_bar = w.mean(dim=0)
        budgets.append(((w_bar - p_gt) ** 2).sum())
        entropies.append((-(w * torch.log(w + eps)).sum(dim=-1)).mean())
        masses.append(w_bar)
        fg.append(has_fg.to(torch.float32))
    fg_t = torch.stack(fg)
    n_fg = fg_t.sum()
    denom = n_fg.clamp_min(1.0)
    return {
        "ratio": (torch.stack(ratios) * fg_t).sum() / denom,
        "budget": (torch.stack(budgets) * fg_t).sum() / denom,
        "entropy": torch.stack(entropies).mean(),
        "routing_mass": torch.stack(masses).mean(dim=0),
        "scenes": torch.tensor(float(len(stats))),
        "foreground_scenes": n_fg,
    }


def _wrapped_forward(hook: "RegularizerLossHook", host: nn.Module, previous: Any, *args: Any, **kwargs: Any) -> Any:
    hook.before(host, args, kwargs)
    output = previous(*args, **kwargs)
    replaced = hook.after(host, args, kwargs, output)
    return output if replaced is None else replaced


class ForwardWrapHandle:
    """Undo :meth:`RegularizerLossHook.attach`: restore the forward that was there before."""

    def __init__(self, module: nn.Module, wrapper: Any, previous: Any, had_instance_forward: bool):
        self.module, self.wrapper, self.previous, self.had_instance_forward = module, wrapper, previous, had_instance_forward

    def remove(self) -> None:
        current = self.module.__dict__.get("forward")
        if current is not self.wrapper:
            raise RuntimeError(
                f"{type(self.module).__name__}.forward was wrapped again after spatiallm_rgbb.wrap; remove that wrapper "
                "(e.g. accelerate's remove_hook_from_module) before spatiallm_rgbb.unwrap"
            )
        if self.had_instance_forward:
            self.module.forward = self.previous
        else:
            del self.module.forward


class RegularizerLossHook:
    """Wraps the host's forward: :meth:`before` the call, :meth:`after` it (see the module docstring)."""

    def __init__(self, runtime: RGBBRuntime, config: RGBBConfig, host: nn.Module):
        self.runtime = runtime
        self.config = config
        try:
            self._signature = inspect.signature(host.forward)
        except (TypeError, ValueError):
            self._signature = None

    def attach(self, host: nn.Module) -> ForwardWrapHandle:
        """Wrap ``host.forward``; returns the handle whose ``remove()`` restores it.

        The wrapper is a ``functools.partial`` (not a closure), so ``copy.deepcopy(model)`` gives a copy whose
        forward runs the copy.
        """
        had_instance_forward = "forward" in host.__dict__
        previous = host.forward
        forward = functools.update_wrapper(functools.partial(_wrapped_forward, self, host, previous), previous)
        host.forward = forward
        return ForwardWrapHandle(host, forward, previous, had_instance_forward)

    def before(self, module: nn.Module, args: Tuple[Any, ...], kwargs: Dict[str, Any]):
        self.runtime.scene_stats.clear()
        self.runtime.calls["host"] += 1
        return None

    def _argument(self, name: str, args: Tuple[Any, ...], kwargs: Dict[str, Any]) -> Any:
        if name in kwargs:
            return kwargs[name]
        if args and self._signature is not None:
            try:
                return self._signature.bind_partial(*args).arguments.get(name)
            except TypeError:
                return None
        return None

    def after(self, module: nn.Module, args: Tuple[Any, ...], kwargs: Dict[str, Any], output: Any):
        labels = self._argument("labels", args, kwargs)
        if labels is None:
            return None
        is_tuple = isinstance(output, tuple)
        loss = output[0] if is_tuple else getattr(output, "loss", None)
        if loss is None:
            return None
        terms = regularizer_terms(self.runtime, self.config.eps)
        if terms is None:
            self.runtime.last_terms = {"loss_ar": loss.detach(), "loss": loss.detach()}
            return None
        cfg = self.config
        scale = self._micro_batch_share(labels, kwargs.get("num_items_in_batch"))
        device = loss.device
        extra = (
            cfg.lambda_ratio * terms["ratio"].to(device)
            + cfg.lambda_budget * terms["budget"].to(device)
            - cfg.lambda_entropy * terms["entropy"].to(device)
        )
        total = loss + (extra * scale).to(loss.dtype)
        self.runtime.last_terms = {
            "loss_ar": loss.detach(),
            "loss_ratio": terms["ratio"].detach(),
            "loss_budget": terms["budget"].detach(),
            "entropy": terms["entropy"].detach(),
            "routing_mass": terms["routing_mass"].detach(),
            "scenes": terms["scenes"],
            "foreground_scenes": terms["foreground_scenes"].detach(),
            "share": scale.detach() if isinstance(scale, torch.Tensor) else torch.tensor(float(scale)),
            "loss": total.detach(),
        }
        if is_tuple:
            return (total,) + tuple(output[1:])
        output["loss"] = total
        return output

    @staticmethod
    def _micro_batch_share(labels: torch.Tensor, num_items_in_batch: Any) -> Any:
        if num_items_in_batch is None:
            return 1.0
        here = (labels[..., 1:] != IGNORE_INDEX).sum()
        total = num_items_in_batch
        if isinstance(total, torch.Tensor):
            total = total.to(here.device)
        return here.to(torch.float32) / total
