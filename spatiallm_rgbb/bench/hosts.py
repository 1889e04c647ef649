"""Step 2 of the benchmark's data flow: the hosts. A seeded reference host per encoder, the pretrained host
(the stand-in for a released SpatialLM checkpoint) loaded into it, then the variant's plugin or fusion attached."""

from __future__ import annotations

import inspect
import json
import warnings
from pathlib import Path
from typing import Any, Dict, List, Optional

import torch
from safetensors.torch import load_file

from .. import RGBBConfig, count_plugin_parameters, is_wrapped, swap_backbone, wrap
from ..models.reference import build_reference_host
from ..models.utonia_like import UtoniaLike, utonia_like_tiny
from .config import BenchConfig
from .naive_fusion import attach_naive_fusion
from .variants import Variant, get_variants

PRETRAIN_WEIGHTS = "model.safetensors"
PRETRAIN_RESULT = "pretrain.json"


def _utonia_kwargs(point_config: Dict[str, Any]) -> Dict[str, Any]:
    allowed = set(inspect.signature(UtoniaLike).parameters)
    return {k: v for k, v in point_config.items() if k in allowed}


def build_host(backbone: str, tokenizer, cfg: BenchConfig, seed: int):
    """The reference host with seeded random weights (identical host weights for one seed across variants) and
    the Utonia-like encoder installed when ``backbone == "utonia"``."""
    point_overrides = {"num_bins": int(cfg.num_bins), **cfg.point_overrides}
    model, _ = build_reference_host("tiny", tokenizer=tokenizer, seed=seed, point_overrides=point_overrides,
                                    llm_overrides=cfg.llm_overrides)
    if backbone == "utonia":
        torch.manual_seed(seed + 100_003)
        encoder = utonia_like_tiny(**_utonia_kwargs(dict(model.config.point_config)))
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            swap_backbone(model, "utonia", module=encoder)
    return model


def build_variant_model(variant: Variant, tokenizer, cfg: BenchConfig, seed: int):
    """The host of ``variant``: seeded random weights, or the pretrained host of its encoder when
    ``cfg.pretrain_steps > 0`` (:func:`~spatiallm_rgbb.bench.train.pretrain_host` must have run); then wrapped /
    naive fusion attached (seeded). Returns the model in train mode."""
    model = build_host(variant.backbone, tokenizer, cfg, seed)
    if cfg.pretrain_steps > 0:
        load_pretrained(model, cfg, variant.backbone)
    torch.manual_seed(seed + 200_003)
    if variant.fusion == "point":
        base = RGBBConfig.from_dict({**RGBBConfig().to_dict(), **cfg.base_rgbb})
        wrap(model, variant.rgbb_config(base))
    elif variant.fusion == "naive":
        attach_naive_fusion(model, width_factor=cfg.naive_width_factor)
    model.train()
    return model


def parameter_counts(model) -> Dict[str, int]:
    """``{"trainable", "total", "plugin"}`` parameter counts (plugin: RGBB plugin or naive-fusion encoder)."""
    params = {"trainable": trainable_parameters(model), "total": int(sum(p.numel() for p in model.parameters()))}
    if is_wrapped(model):
        params["plugin"] = int(count_plugin_parameters(model))
    elif hasattr(model, "naive_fusion"):
        params["plugin"] = int(sum(p.numel() for p in model.naive_fusion.parameters()))
    else:
        params["plugin"] = 0
    return params


def trainable_parameters(model) -> int:
    return int(sum(p.numel() for p in model.parameters() if p.requires_grad))


# ============================================================================================== pretrained hosts
def pretrain_dir(cfg: BenchConfig, backbone: str) -> Path:
    return Path(cfg.out_dir) / "pretrained" / backbone


def needed_backbones(cfg: BenchConfig) -> List[str]:
    """The encoders the planned variants use (each gets one pretrained host); always the Sonata-like one, whose
    pretrained host the reading gate checks."""
    return sorted({v.backbone for v in get_variants(cfg.variants)} | {"sonata"})


def load_pretrain_result(cfg: BenchConfig, backbone: str) -> Optional[Dict[str, Any]]:
    """The finished pretraining of ``backbone`` for this config (fingerprint match and weights present), or None."""
    d = pretrain_dir(cfg, backbone)
    if not (d / PRETRAIN_RESULT).is_file() or not (d / PRETRAIN_WEIGHTS).is_file():
        return None
    data = json.loads((d / PRETRAIN_RESULT).read_text())
    return data if data.get("pretrain_fingerprint") == cfg.pretrain_fingerprint() else None


def load_pretrained(model, cfg: BenchConfig, backbone: str) -> None:
    """Load the pretrained host weights of ``backbone`` into ``model`` (every key, strictly).

    Raises:
        FileNotFoundError: no finished pretraining for this config.
    """
    if load_pretrain_result(cfg, backbone) is None:
        raise FileNotFoundError(
            f"no pretrained {backbone} host for this config under {pretrain_dir(cfg, backbone)} (pretrain fingerprint "
            f"{cfg.pretrain_fingerprint()}); run_bench pretrains it first"
        )
    state = load_file(str(pretrain_dir(cfg, backbone) / PRETRAIN_WEIGHTS))
    model.load_state_dict(state, strict=True)
