"""Hosts and variants: the reference host with either encoder, and one host object switched between the unwrapped
and the wrapped variants (``auto``, ``separate``, ``nograd``, ``codefrozen``, ``approx@B``) with identical weights."""

from __future__ import annotations

from typing import Dict, List, Optional, Tuple

import torch

import spatiallm_rgbb as rgbb
from spatiallm_rgbb import RGBBConfig
from spatiallm_rgbb.models.reference import build_reference_host
from spatiallm_rgbb.models.utonia_like import utonia_like_base, utonia_like_tiny

from .constants import APPROX_PREFIX, ENCODERS, EXACT_VARIANTS


def build_host(size: str, encoder: str, seed: int = 0, vocab_size: Optional[int] = None):
    """The reference host of ``size`` ("tiny" | "spatiallm1.1") with a Sonata-like or Utonia-like encoder.

    Random weights (seeded); drop path 0 and no order shuffling, so every run computes the same thing.
    ``vocab_size`` widens the embedding / LM head beyond the reference tokenizer's 600 tokens (Qwen2: 151936);
    the extra rows are never indexed. Returns ``(model, tokenizer)`` in eval mode.
    """
    if encoder not in ENCODERS:
        raise ValueError(f"encoder must be one of {ENCODERS}, got {encoder!r}")
    overrides = {"vocab_size": int(vocab_size)} if vocab_size else None
    model, tokenizer = build_reference_host(size, seed=seed, llm_overrides=overrides)
    if encoder == "utonia":
        torch.manual_seed(seed + 1)
        module = utonia_like_base() if size == "spatiallm1.1" else utonia_like_tiny()
        rgbb.swap_backbone(model, "utonia", module=module)
    model.eval()
    return model, tokenizer


def approx_variant(budget: int) -> str:
    """The variant name of the approximate mode with ``prototype_point_budget=budget``."""
    if int(budget) < 1:
        raise ValueError(f"prototype point budget must be >= 1, got {budget}")
    return f"{APPROX_PREFIX}{int(budget)}"


def check_variant(variant: str) -> str:
    """``variant`` if it is one of :data:`EXACT_VARIANTS` or "approx@<budget>"."""
    if variant in EXACT_VARIANTS:
        return variant
    if variant.startswith(APPROX_PREFIX) and variant[len(APPROX_PREFIX):].isdigit() and int(variant[len(APPROX_PREFIX):]) >= 1:
        return variant
    raise ValueError(f"variant must be one of {EXACT_VARIANTS} or '{APPROX_PREFIX}<budget>', got {variant!r}")


def variant_config(variant: str):
    """The ``RGBBConfig`` of a wrapped variant: "auto" (the default), "separate" (one encoder call per group),
    "nograd" (``prototype_grad="never"``: filtered passes without autograd, now the default), "protograd"
    (``prototype_grad="auto"``: with autograd while the encoder trains, the default before),
    "codefrozen" (``train_code_stem=False``: the stem's code columns always fixed; the default ``"auto"`` fixes them
    only beside a frozen encoder), "codetrained" (``train_code_stem=True``: trained even through a frozen encoder,
    the default before ``"auto"``),
    "approx@<budget>" (``prototype_point_budget=budget``)."""
    check_variant(variant)
    if variant == "auto":
        return RGBBConfig()
    if variant == "codefrozen":
        return RGBBConfig(train_code_stem=False)
    if variant == "codetrained":
        return RGBBConfig(train_code_stem=True)
    if variant == "separate":
        return RGBBConfig(prototype_passes="separate")
    if variant == "nograd":
        return RGBBConfig(prototype_grad="never")
    if variant == "protograd":
        return RGBBConfig(prototype_grad="auto")
    if variant.startswith(APPROX_PREFIX):
        return RGBBConfig(prototype_point_budget=int(variant[len(APPROX_PREFIX):]))
    raise ValueError(f"{variant!r} is not a wrapped variant")


class PrototypeCapture:
    """Forward pre-hook on the plugin's shift module: keeps the (3, C) prototypes and (3,) presence of each call."""

    def __init__(self) -> None:
        self.items: List[Tuple[torch.Tensor, torch.Tensor]] = []

    def __call__(self, module, args):
        self.items.append((args[1].detach().float().cpu().clone(), args[2].detach().cpu().clone()))


class VariantSwitcher:
    """Puts one host object into a variant: unwrapped, or wrapped with that variant's config.

    The plugin weights of the first wrap are saved and loaded into every later wrap, so all wrapped variants
    compute with identical weights.
    """

    def __init__(self, model, seed: int = 0) -> None:
        self.model = model
        self.seed = int(seed)
        self.state: Optional[Dict[str, torch.Tensor]] = None
        self.current = "unwrapped"
        self.capture = PrototypeCapture()

    def set(self, variant: str) -> None:
        check_variant(variant)
        if rgbb.is_wrapped(self.model):
            rgbb.unwrap(self.model)
        self.current = variant
        if variant == "unwrapped":
            return
        torch.manual_seed(self.seed)
        rgbb.wrap(self.model, variant_config(variant))
        plugin = rgbb.get_plugin(self.model)
        if self.state is None:
            self.state = {k: v.detach().clone() for k, v in plugin.state_dict().items()}
        else:
            plugin.load_state_dict(self.state)
        plugin.shift.register_forward_pre_hook(self.capture)

    def calls(self) -> Dict[str, int]:
        if not rgbb.is_wrapped(self.model):
            return {"backbone": 0, "filtered": 0}
        calls = rgbb.get_plugin(self.model).state.calls
        return {"backbone": int(calls["backbone"]), "filtered": int(calls["filtered"])}
