"""Training-memory accounting: trainable parameters, gradients and AdamW state, LoRA against full fine-tuning.

Per trainable parameter, AdamW keeps a gradient and two moment tensors (``exp_avg``, ``exp_avg_sq``) of the
parameter's dtype: 12 bytes in float32. The weights themselves (4 bytes per parameter in float32) are needed by both
methods; what LoRA saves is the gradient + optimizer state of every frozen weight, at the price of the (small) LoRA
matrices. Activations are not counted (they depend on the sequence length, not on the method).

:func:`spatiallm11_parameter_report` counts the same for SpatialLM1.1's shapes (Qwen2-0.5B decoder: hidden 896,
24 layers, 14 heads, 2 kv heads, intermediate 4864, vocab 151936, tied embeddings; Sonata-like encoder at
SpatialLM1.1 widths, token width 512) with every parameter on PyTorch's ``meta`` device (accelerate's
``init_empty_weights``): no weights are allocated and nothing trains.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any, Dict, Optional

import torch
from torch import nn

QWEN2_05B_VOCAB = 151936


@dataclass
class TrainingFootprint:
    """Parameter and optimizer-state sizes of a model as it is set up for training (unique tensors only).

    Attributes:
        total_params: all parameters (tied tensors counted once).
        trainable_params: parameters with ``requires_grad``.
        param_bytes: bytes of all weights.
        grad_bytes: bytes of one gradient per trainable parameter (the parameter's dtype).
        adam_state_bytes: bytes of AdamW's ``exp_avg`` + ``exp_avg_sq`` per trainable parameter.
    """

    total_params: int
    trainable_params: int
    param_bytes: int
    grad_bytes: int
    adam_state_bytes: int

    @property
    def train_state_bytes(self) -> int:
        """Gradients + AdamW state: what freezing parameters saves."""
        return self.grad_bytes + self.adam_state_bytes

    def as_dict(self) -> Dict[str, int]:
        out = asdict(self)
        out["train_state_bytes"] = self.train_state_bytes
        return out


def training_footprint(model: nn.Module) -> TrainingFootprint:
    """Count ``model``'s parameters and the gradient / AdamW bytes its trainable ones need."""
    seen = set()
    total = trainable = pbytes = tbytes = 0
    for p in model.parameters():
        if id(p) in seen:
            continue
        seen.add(id(p))
        n, size = p.numel(), p.element_size()
        total += n
        pbytes += n * size
        if p.requires_grad:
            trainable += n
            tbytes += n * size
    return TrainingFootprint(total, trainable, pbytes, tbytes, 2 * tbytes)


def optimizer_state_bytes(optimizer: torch.optim.Optimizer) -> int:
    """Bytes held by an optimizer's state tensors (measured after at least one ``step``)."""
    total = 0
    for state in optimizer.state.values():
        for v in state.values():
            if isinstance(v, torch.Tensor) and v.numel() > 1:  # skip AdamW's scalar ``step``
                total += v.numel() * v.element_size()
    return total


def saving(full: TrainingFootprint, lora: TrainingFootprint) -> Dict[str, float]:
    """What LoRA saves against full fine-tuning: trainable parameters and gradient + AdamW bytes."""
    return {
        "trainable_params_full": full.trainable_params,
        "trainable_params_lora": lora.trainable_params,
        "trainable_fraction_lora": lora.trainable_params / max(full.trainable_params, 1),
        "train_state_bytes_full": full.train_state_bytes,
        "train_state_bytes_lora": lora.train_state_bytes,
        "train_state_saved_bytes": full.train_state_bytes - lora.train_state_bytes,
        "train_state_saved_fraction": 1.0 - lora.train_state_bytes / max(full.train_state_bytes, 1),
    }


def spatiallm11_parameter_report(
    r: int = 8, alpha: int = 16, train_projector: bool = True, rgbb_config: Optional[Any] = None
) -> Dict[str, Any]:
    """Parameter counts and float32 training-state bytes at SpatialLM1.1 shapes, full FT vs LoRA (meta device).

    Returns:
        dict with ``parts`` (parameters per part: language model, point encoder, projector, plugin, LoRA),
        ``full`` and ``lora`` (:meth:`TrainingFootprint.as_dict`) and ``saving`` (:func:`saving`).
    """
    from .. import RGBBConfig, wrap
    from ..models.host import SpatialLMLikeForCausalLM
    from ..models.reference import reference_config
    from ..models.tokenizer import build_layout_tokenizer
    from .lora import apply_lora

    config = reference_config(build_layout_tokenizer(), "spatiallm1.1")
    config.vocab_size = QWEN2_05B_VOCAB
    config.tie_word_embeddings = True
    from accelerate import init_empty_weights  # parameters on "meta"; ordinary tensor ops still run

    with init_empty_weights(include_buffers=False):
        host = SpatialLMLikeForCausalLM(config)
    host.tie_weights()  # outside the context: inside it, re-registering the tied weight makes a new meta copy
    if host.lm_head.weight is not host.model.embed_tokens.weight:
        raise RuntimeError("the SpatialLM1.1-shaped host did not tie lm_head to the input embeddings")
    wrap(host, rgbb_config or RGBBConfig())
    full = training_footprint(host)

    def count(prefix: str) -> int:
        seen, n = set(), 0
        for name, p in host.named_parameters():
            if name.startswith(prefix) and id(p) not in seen:
                seen.add(id(p))
                n += p.numel()
        return n

    parts = {
        "language_model": count("model.") + count("lm_head."),
        "point_encoder": count("point_backbone."),
        "projector": count("point_proj."),
        "rgbb_plugin": count("rgbb."),
    }
    peft_model = apply_lora(host, r=r, alpha=alpha, train_projector=train_projector)
    lora = training_footprint(peft_model)
    parts["lora"] = sum(p.numel() for n, p in peft_model.named_parameters() if "lora_" in n)
    return {"parts": parts, "full": full.as_dict(), "lora": lora.as_dict(), "saving": saving(full, lora)}
