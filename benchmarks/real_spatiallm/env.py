"""The environment side of the checker: arguments, importing SpatialLM, the versions table, the tiny host, scenes."""

from __future__ import annotations

import argparse
import contextlib
import importlib
import os
import platform
import sys
import types
from typing import Any, Dict, Optional

import numpy as np
import torch

VOCAB = 1000
POINT_START, POINT_END, POINT_TOKEN = 997, 998, 999
PROMPT = [5, 6, 7, POINT_START, POINT_TOKEN, POINT_END, 20, 21, 22, 23]
TARGET = [30, 31, 32, 33, 34, 35, 36, 37]
TOL = 1e-5


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description="Check spatiallm_rgbb on the REAL SpatialLM classes (tiny random host, "
                                             "nothing downloaded); PASS / FAIL per check.")
    p.add_argument("--spatiallm-src", default=None, help="a SpatialLM source tree to import from (sys.path insertion)")
    p.add_argument("--device", default="auto", choices=["auto", "cpu", "cuda"])
    p.add_argument("--flash", default="auto", choices=["auto", "on", "off"],
                   help="Sonata's flash attention: auto = on when flash_attn imports and the device is cuda")
    p.add_argument("--threads", type=int, default=1, help="torch threads (spconv's CPU build is wrong with > 1)")
    p.add_argument("--points", type=int, default=1400, help="raw points of the main test scene (before voxel sampling)")
    p.add_argument("--patch-size", type=int, default=48, help="Sonata enc_patch_size of every stage")
    p.add_argument("--small-groups", default="20,70",
                   help="check 8 also runs the scene with only this many opening points (door first, the rest black): "
                        "fewer than the patch size, and a smaller grid extent (comma-separated)")
    p.add_argument("--projector", default="linear", choices=["linear", "mlp"], help="SpatialLM's projector type")
    p.add_argument("--order", default="z,z-trans,hilbert,hilbert-trans", help="Sonata serialization orders")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", default=None, help="write the results and numbers to this JSON file")
    p.add_argument("--no-compat", "--no-cpu-workarounds", dest="no_compat", action="store_true",
                   help="do not enable spatiallm_rgbb.compat (on CPU without flash_attn the host then cannot be built)")
    p.add_argument("--compat-skip", default="",
                   help="comma-separated spatiallm_rgbb.compat fix names to leave off (to see what each one fixes)")
    p.add_argument("--work-dir", default=None,
                   help="folder for the infer checks' checkpoint, scenes and outputs (default: a temporary folder)")
    p.add_argument("--infer-tokens", type=int, default=24, help="max_new_tokens of the infer checks")
    p.add_argument("--only", default=None, help="comma-separated check numbers to run (default: all)")
    return p.parse_args(argv)



def import_spatiallm(src: Optional[str]) -> types.SimpleNamespace:
    if src:
        src = os.path.abspath(src)
        if not os.path.isdir(os.path.join(src, "spatiallm")):
            raise SystemExit(f"--spatiallm-src {src!r} has no spatiallm/ package folder")
        sys.path.insert(0, src)
    try:
        qwen = importlib.import_module("spatiallm.model.spatiallm_qwen")
        sonata = importlib.import_module("spatiallm.model.sonata_encoder")
    except ImportError as e:
        raise SystemExit(
            f"cannot import SpatialLM's model code ({e}); install SpatialLM and its Sonata dependencies "
            "(spconv, torch_scatter, timm, addict) or pass --spatiallm-src PATH"
        )
    return types.SimpleNamespace(qwen=qwen, sonata=sonata, root=os.path.dirname(os.path.dirname(qwen.__file__)))



def _version(name: str) -> str:
    try:
        from importlib.metadata import version

        return version(name)
    except Exception:
        try:
            mod = importlib.import_module(name.replace("-", "_"))
            return f"{getattr(mod, '__version__', 'no package metadata')} (module at {getattr(mod, '__file__', '?')})"
        except Exception:
            return "not installed"



def environment(spl) -> Dict[str, str]:
    env = {"python": platform.python_version(), "platform": platform.platform()}
    for name in ("torch", "transformers", "tokenizers", "safetensors", "numpy", "spconv", "cumm", "torch-scatter",
                 "timm", "addict", "flash-attn", "huggingface-hub", "scipy", "peft", "accelerate", "open3d",
                 "spatiallm", "spatiallm-rgbb"):
        env[name] = _version(name)
    try:
        import torch_scatter

        env["torch_scatter module"] = f"{getattr(torch_scatter, '__version__', '?')} at {torch_scatter.__file__}"
    except Exception as e:  # noqa: BLE001
        env["torch_scatter module"] = f"import failed: {e}"
    env["spatiallm module"] = spl.root
    env["torch threads"] = str(torch.get_num_threads())
    env["cuda"] = torch.cuda.get_device_name(0) if torch.cuda.is_available() else "none"
    return env



@contextlib.contextmanager
def sonata_flash_default(sonata_module, enable_flash: Optional[bool]):
    """While the host is built, make ``Sonata(...)`` default to ``enable_flash`` (the host passes none)."""
    if enable_flash is None:
        yield
        return
    real = sonata_module.Sonata

    def build(*args, **kwargs):
        kwargs.setdefault("enable_flash", enable_flash)
        return real(*args, **kwargs)

    sonata_module.Sonata = build
    try:
        yield
    finally:
        sonata_module.Sonata = real



def point_config(args) -> Dict[str, Any]:
    return {
        "in_channels": 6,
        "order": [o.strip() for o in args.order.split(",") if o.strip()],
        "stride": [2, 2],
        "enc_depths": [1, 1, 1],
        "enc_channels": [16, 32, 64],
        "enc_num_head": [1, 2, 4],
        "enc_patch_size": [args.patch_size] * 3,
        "mlp_ratio": 2,
        "mask_token": False,
        "enc_mode": True,
        "num_bins": 1280,
    }



def sonata_kwargs(pc: Dict[str, Any]) -> Dict[str, Any]:
    """The keyword arguments SpatialLMQwenForCausalLM passes to Sonata for a point_config (its public call)."""
    keys = ("in_channels", "order", "stride", "enc_depths", "enc_channels", "enc_num_head", "enc_patch_size",
            "mlp_ratio", "mask_token", "enc_mode", "num_bins")
    out = {k: pc[k] for k in keys}
    out["enable_fourier_encode"] = True
    return out



def build_host(spl, pc: Dict[str, Any], device: torch.device, seed: int, projector: str = "linear",
               force_no_flash: bool = False, vocab: int = VOCAB, token_ids: Optional[Dict[str, int]] = None):
    """SpatialLM's own ``SpatialLMQwenForCausalLM`` from a tiny config, random weights (seeded), on ``device``.

    Sonata gets no ``enable_flash`` (as upstream): without flash_attn the build needs spatiallm_rgbb.compat.
    ``force_no_flash`` builds it with ``enable_flash=False`` even where flash_attn imports (``--flash off``).
    ``token_ids``: point_start/end/token ids (default 997/998/999 of the 1000-token test vocabulary).
    """
    ids = token_ids or {"point_start_token_id": POINT_START, "point_end_token_id": POINT_END,
                        "point_token_id": POINT_TOKEN}
    torch.manual_seed(seed)
    cfg = spl.qwen.SpatialLMQwenConfig(
        vocab_size=vocab, hidden_size=64, intermediate_size=128, num_hidden_layers=2, num_attention_heads=4,
        num_key_value_heads=2, max_position_embeddings=4096, tie_word_embeddings=False, pad_token_id=0,
        bos_token_id=1, eos_token_id=None, point_backbone="sonata", projector=projector, point_config=pc,
        attn_implementation="sdpa", **ids,
    )
    with sonata_flash_default(spl.sonata, False if force_no_flash else None):
        host = spl.qwen.SpatialLMQwenForCausalLM(cfg)
    return host.to(device)


def make_scene(rng: np.random.Generator, n: int, num_bins: int):
    """A box room: floor/clutter (other), 4 walls (wall), a door and a window (opening), a box (furniture).

    Returns (rows (N, 9) float32 [grid(3), xyz(3), rgb in [-1, 1](3)], groups (N,) int64), one point per voxel of
    32 m / num_bins, xyz shifted to start at 0 (SpatialLM's preprocessing).
    """
    W, D, H = 4.0, 3.5, 2.6
    parts, groups = [], []

    def add(p, g):
        parts.append(p)
        groups.append(np.full(len(p), g, dtype=np.int64))

    k = max(n // 6, 8)
    u = rng.uniform
    add(np.c_[u(0, W, k), u(0, D, k), np.zeros(k)], 0)                       # floor
    add(np.c_[u(0, W, k), np.zeros(k), u(0, H, k)], 2)                       # wall y=0
    add(np.c_[u(0, W, k), np.full(k, D), u(0, H, k)], 2)                     # wall y=D
    add(np.c_[np.zeros(k), u(0, D, k), u(0, H, k)], 2)                       # wall x=0
    add(np.c_[np.full(k, W), u(0, D, k), u(0, H, k)], 2)                     # wall x=W
    m = max(k // 3, 4)
    add(np.c_[u(1.0, 1.9, m), np.full(m, 0.02), u(0, 2.0, m)], 3)            # door
    add(np.c_[np.full(m, W - 0.02), u(1.0, 2.2, m), u(0.9, 1.8, m)], 3)      # window
    add(np.c_[u(2.4, 3.4, k), u(2.0, 3.0, k), np.full(k, 0.75)], 1)          # box top
    add(np.c_[np.full(m, 2.4), u(2.0, 3.0, m), u(0, 0.75, m)], 1)            # box side
    add(np.c_[u(0.3, W - 0.3, m), u(0.3, D - 0.3, m), u(0.0, 1.5, m)], 0)    # clutter
    xyz = np.concatenate(parts)
    grp = np.concatenate(groups)
    xyz = xyz - xyz.min(axis=0)
    grid = np.floor(xyz / (32.0 / num_bins)).astype(np.int64)
    _, first = np.unique(grid, axis=0, return_index=True)
    keep = np.sort(first)
    rgb = rng.integers(0, 256, size=(len(keep), 3)) / 127.5 - 1.0
    rows = np.concatenate([grid[keep], xyz[keep], rgb], axis=1).astype(np.float32)
    return rows, grp[keep]
