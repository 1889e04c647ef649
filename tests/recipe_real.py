"""The real-SpatialLM side of the ``spatiallm-rgbb train`` tests and cost line: a tiny random-weight SpatialLM
folder, a dataset written by SpatialLM's own create_dataset, and SpatialLM's sft yaml with CPU-sized overrides.

Needs ``SPATIALLM_SRC`` (a SpatialLM checkout; nothing of it is copied here), SpatialLM's pins + training extras and
spconv (its CPU wheel); torch_scatter / timm fall back to ``tests/fixtures/spatiallm_standins`` when missing.
"""

from __future__ import annotations

import importlib.util
import os
import sys
from pathlib import Path
from typing import Dict, List, Optional

import yaml

from recipe_data import CODE_TEMPLATE, run_create_dataset, write_scenes

HERE = Path(__file__).resolve().parent
STANDINS = HERE / "fixtures" / "spatiallm_standins"
SRC = os.environ.get("SPATIALLM_SRC")


def missing_reason() -> Optional[str]:
    """Why the real-tuner tests cannot run here (None when they can)."""
    if not SRC:
        return "SPATIALLM_SRC is not set (point it at a SpatialLM checkout to run the real-tuner tests)"
    if not (Path(SRC) / "spatiallm" / "tuner" / "trainer.py").is_file():
        return f"SPATIALLM_SRC={SRC} has no spatiallm/tuner/trainer.py"
    for mod in ("omegaconf", "datasets", "spconv"):
        if importlib.util.find_spec(mod) is None:
            return f"{mod} is not installed (SpatialLM's training extras / its Sonata encoder need it)"
    return None


# decided once, before any test puts the stand-ins on sys.path
NEED_STANDINS = importlib.util.find_spec("torch_scatter") is None or importlib.util.find_spec("timm") is None


def env_paths() -> List[str]:
    """What goes first on sys.path / PYTHONPATH: the SpatialLM source, then the stand-ins for missing packages."""
    return [str(SRC)] + ([str(STANDINS)] if NEED_STANDINS else [])


def subprocess_env(extra: Optional[Dict[str, str]] = None) -> Dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(env_paths() + [p for p in env.get("PYTHONPATH", "").split(os.pathsep) if p])
    env.setdefault("OMP_NUM_THREADS", "1")
    env["TOKENIZERS_PARALLELISM"] = "false"
    env["WANDB_MODE"] = "offline"
    env.update(extra or {})
    return env


def point_config() -> dict:
    return {"in_channels": 6, "order": ["z", "z-trans", "hilbert", "hilbert-trans"], "stride": [2, 2],
            "enc_depths": [1, 1, 1], "enc_channels": [16, 32, 64], "enc_num_head": [1, 2, 4],
            "enc_patch_size": [48, 48, 48], "mlp_ratio": 2, "mask_token": False, "enc_mode": True, "num_bins": 1280}


def build_model_folder(out: Path, layouts: List[str], seed: int = 0) -> Path:
    """``save_pretrained`` of SpatialLM's own SpatialLMQwenForCausalLM (Qwen2 hidden 64, 2 layers; Sonata 3 stages),
    random weights, with the project's offline layout tokenizer (SpatialLM's point tokens, ChatML)."""
    import torch

    for p in reversed(env_paths()):
        if p not in sys.path:
            sys.path.insert(0, p)
    from spatiallm_rgbb import compat
    from spatiallm_rgbb.models.tokenizer import build_layout_tokenizer, point_token_ids

    qwen = __import__("spatiallm.model.spatiallm_qwen", fromlist=["x"])
    tok = build_layout_tokenizer(extra_texts=list(layouts) + [CODE_TEMPLATE], vocab_size=700)
    torch.manual_seed(seed)
    cfg = qwen.SpatialLMQwenConfig(
        vocab_size=len(tok), hidden_size=64, intermediate_size=128, num_hidden_layers=2, num_attention_heads=4,
        num_key_value_heads=2, max_position_embeddings=8192, tie_word_embeddings=False, pad_token_id=tok.pad_token_id,
        bos_token_id=None, eos_token_id=tok.eos_token_id, point_backbone="sonata", projector="linear",
        point_config=point_config(), **point_token_ids(tok))
    with compat.enabled("cpu"):
        host = qwen.SpatialLMQwenForCausalLM(cfg)
    host.save_pretrained(out)
    tok.save_pretrained(out)
    return out


def build_dataset(root: Path, n: int = 3, seed: int = 5) -> List[str]:
    """Synthetic scenes + SpatialLM's create_dataset (``tiny_train`` / ``tiny_val``); returns the layout texts."""
    ids = write_scenes(root, n=n, seed=seed)
    run_create_dataset(root, str(SRC), name="tiny")
    return [(root / "layout" / f"{sid}.txt").read_text() for sid in ids]


def write_sft_yaml(path: Path, model: Path, data: Path, output: Path, rgbb: Optional[dict] = None,
                   **overrides) -> Path:
    """SpatialLM's ``configs/spatiallm_sft.yaml`` as shipped, with the CPU-sized keys the host-interface note uses
    (``tf32: false``, ``report_to: none``, ``dataloader_num_workers: 0``, a few steps) and an optional rgbb block."""
    cfg = yaml.safe_load((Path(SRC) / "configs" / "spatiallm_sft.yaml").read_text())
    cfg.update(model_name_or_path=str(model), dataset="tiny_train", dataset_dir=str(data), output_dir=str(output),
               tf32=False, report_to="none", dataloader_num_workers=0, preprocessing_num_workers=1, max_steps=4,
               save_steps=2, logging_steps=1, do_eval=False, eval_strategy="no", val_size=0.0, save_dir=None,
               cutoff_len=4096, overwrite_cache=True)
    cfg.pop("save_dir")
    cfg.update(overrides)
    if rgbb is not None:
        cfg["rgbb"] = rgbb
    path.write_text(yaml.safe_dump(cfg))
    return path
