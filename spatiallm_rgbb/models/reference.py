"""Builders of the project's reference host (Qwen2 decoder + Sonata-like encoder) from configs, no download.

Sizes:
- ``"tiny"``: runs on 2 CPU cores in seconds (hidden 64, 2 layers; Sonata-like widths 16/32/64).
- ``"spatiallm1.1"``: SpatialLM1.1 widths with random weights (a Qwen2-0.5B-shaped decoder, Sonata widths
  48-96-192-384-512, token width 512), for benchmarks where the LLM's share of the cost is realistic.
"""

from __future__ import annotations

from typing import Any, Dict, Optional, Tuple

import torch
from transformers import PreTrainedTokenizerFast

from .host import SpatialLMLikeConfig, SpatialLMLikeForCausalLM
from .tokenizer import build_layout_tokenizer, point_token_ids

POINT_CONFIGS: Dict[str, Dict[str, Any]] = {
    "tiny": dict(
        in_channels=6,
        enc_channels=(16, 32, 64),
        enc_depths=(1, 1, 1),
        enc_num_head=(1, 2, 4),
        enc_patch_size=(64, 64, 64),
        stride=(2, 2),
        mlp_ratio=2,
        num_bins=1280,
    ),
    "spatiallm1.1": dict(
        in_channels=6,
        enc_channels=(48, 96, 192, 384, 512),
        enc_depths=(3, 3, 3, 12, 3),
        enc_num_head=(3, 6, 12, 24, 32),
        enc_patch_size=(1024, 1024, 1024, 1024, 1024),
        stride=(2, 2, 2, 2),
        mlp_ratio=4,
        num_bins=1280,
    ),
}

LLM_CONFIGS: Dict[str, Dict[str, Any]] = {
    "tiny": dict(
        hidden_size=64,
        intermediate_size=128,
        num_hidden_layers=2,
        num_attention_heads=4,
        num_key_value_heads=2,
        max_position_embeddings=4096,
    ),
    "spatiallm1.1": dict(
        hidden_size=896,
        intermediate_size=4864,
        num_hidden_layers=24,
        num_attention_heads=14,
        num_key_value_heads=2,
        max_position_embeddings=32768,
        rope_theta=1000000.0,
        tie_word_embeddings=True,
    ),
}


def reference_config(
    tokenizer: PreTrainedTokenizerFast,
    size: str = "tiny",
    point_overrides: Optional[Dict[str, Any]] = None,
    llm_overrides: Optional[Dict[str, Any]] = None,
    projector: str = "linear",
) -> SpatialLMLikeConfig:
    """The reference host config for ``size`` with the tokenizer's vocabulary and point-token ids."""
    if size not in POINT_CONFIGS:
        raise ValueError(f"size must be one of {sorted(POINT_CONFIGS)}, got {size!r}")
    point_config = {**POINT_CONFIGS[size], **(point_overrides or {})}
    fields = {
        "vocab_size": len(tokenizer),
        "bos_token_id": None,
        "eos_token_id": tokenizer.eos_token_id,
        "pad_token_id": tokenizer.pad_token_id,
        **point_token_ids(tokenizer),
        **LLM_CONFIGS[size],
        **(llm_overrides or {}),
    }
    return SpatialLMLikeConfig(point_backbone="sonata_like", point_config=point_config, projector=projector, **fields)


def build_reference_host(
    size: str = "tiny",
    tokenizer: Optional[PreTrainedTokenizerFast] = None,
    seed: int = 0,
    dtype: torch.dtype = torch.float32,
    point_overrides: Optional[Dict[str, Any]] = None,
    llm_overrides: Optional[Dict[str, Any]] = None,
    projector: str = "linear",
) -> Tuple[SpatialLMLikeForCausalLM, PreTrainedTokenizerFast]:
    """Build the reference host with random weights (seeded) and its offline tokenizer.

    Returns:
        ``(model, tokenizer)``; the model is in eval mode, uses SDPA attention, and keeps its point backbone in
        float32 whatever ``dtype`` the LLM is cast to (as SpatialLM does).
    """
    tokenizer = tokenizer or build_layout_tokenizer()
    config = reference_config(tokenizer, size, point_overrides, llm_overrides, projector)
    config._attn_implementation = "sdpa"
    torch.manual_seed(seed)
    model = SpatialLMLikeForCausalLM(config)
    if dtype != torch.float32:
        model.to(dtype)
        model.point_backbone.to(torch.float32)
    model.eval()
    return model, tokenizer
