#!/usr/bin/env python
"""Check spatiallm_rgbb on the REAL SpatialLM classes (not the project's look-alikes).

Run it in your own SpatialLM environment (spatiallm importable, or its source tree given with --spatiallm-src;
spconv, torch_scatter, timm, addict installed; spatiallm_rgbb installed)::

    python benchmarks/check_real_spatiallm.py [--spatiallm-src PATH] [--device auto|cpu|cuda] [--json out.json]

It builds SpatialLM's own ``SpatialLMQwenForCausalLM`` (spatiallm/model/spatiallm_qwen.py) with its own Sonata
encoder from a TINY config (Qwen2 hidden 64, 2 layers, vocab 1000; Sonata with 3 stages), random weights, nothing
downloaded, and prints PASS / FAIL per check:

  1  wrap() auto-detects the adapter (sonata) and finds the stem / token widths
  2  all-black input (no code columns, zero code columns, a NaN-padded batch of two) gives the unwrapped logits,
     and leaves the RNG stream where the unwrapped host leaves it (shuffle_orders=True consumes randperm)
  3  a coloured input changes the projector input; the code columns equal a Sonata whose stem Linear is widened
     to in_channels + 3 (known answer, real Sonata class)
  4  a training forward with labels gives a finite loss = L_AR + regularizers; backward reaches every rgbb
     parameter; the code-stem gradient agrees with a central finite difference
  5  generate() with coloured point_clouds (SDPA) runs, calls the encoder once (prefill) and its first token is the
     argmax of the same forward
  6  unwrap() restores the state dict exactly, removes every hook and gives the unwrapped logits again
  7  SpatialLM's own freezing recipes (spatiallm.tuner.framework.adapter.init_adapter, substring match) leave
     every rgbb.* parameter trainable
  8  prototype_passes="auto" picks "separate" for Sonata without flash attention ("batched" with flash); the max
     abs prototype difference batched vs separate is measured (shuffle_orders on, and off with each serialization
     order first, also on scenes with a small opening group); FAIL if auto picked batched and batched is not exact
  9  save_adapter / wrap(adapter=...) round trip on the real host
  10 a bfloat16 host (inference.py's torch_dtype): plugin stays float32, all-black logits unchanged (runs last:
     it casts the host)

Facts this script works around, each printed when it applies (see --no-cpu-workarounds):

- SpatialLM builds Sonata without passing ``enable_flash``; Sonata's default is True and asserts
  "Make sure flash_attn is installed." when flash_attn is missing, so without flash_attn the host cannot be built.
  The script then builds it with ``enable_flash=False`` (by wrapping the Sonata class only while the host is
  constructed; the encoder is still SpatialLM's Sonata).
- spconv's CPU build (2.3.x) asserts "cpu don't support act and bias" for a biased SubMConv3d in eval mode: on
  CPU the spconv modules are kept in training mode (they have no dropout or norm: same maths, unfused bias).
- spconv's CPU backward asks for a CUDA stream it does not use on the CPU path: on CPU that lookup returns 0.
- spconv's CPU forward is wrong with more than one torch thread: the script sets torch.set_num_threads(1).

It contains no SpatialLM code: everything SpatialLM is imported from your installation.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import json
import os
import platform
import sys
import tempfile
import time
import traceback
import types
from typing import Any, Dict, List, Optional

import numpy as np
import torch

VOCAB = 1000
POINT_START, POINT_END, POINT_TOKEN = 997, 998, 999
PROMPT = [5, 6, 7, POINT_START, POINT_TOKEN, POINT_END, 20, 21, 22, 23]
TARGET = [30, 31, 32, 33, 34, 35, 36, 37]
TOL = 1e-5


class CheckFailed(AssertionError):
    """A check ran and its result was wrong."""


def expect(cond: bool, msg: str) -> None:
    if not cond:
        raise CheckFailed(msg)


# ---------------------------------------------------------------------------------------------- environment
def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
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
    p.add_argument("--no-cpu-workarounds", action="store_true",
                   help="do not patch spconv's CPU eval/backward problems (the affected checks then fail)")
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
                 "timm", "addict", "flash-attn", "huggingface-hub", "scipy", "spatiallm", "spatiallm-rgbb"):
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


# ---------------------------------------------------------------------------------------------- workarounds
def _is_spconv_module(m) -> bool:
    try:
        import spconv.pytorch as spconv

        return bool(spconv.modules.is_spconv_module(m))
    except Exception:  # noqa: BLE001
        return type(m).__module__.startswith("spconv")


def patch_spconv_cpu_backward() -> bool:
    """spconv 2.3.x's indice_conv_backward reads torch.cuda.current_stream() before its CPU branch, which never uses
    it; on a CPU-only torch that raises. Return 0 instead (only when CUDA is unavailable)."""
    if torch.cuda.is_available():
        return False
    import spconv.pytorch.ops as ops

    if getattr(ops.get_current_stream, "_rgbb_check_patch", False):
        return True

    def _no_stream():
        return 0

    _no_stream._rgbb_check_patch = True
    ops.get_current_stream = _no_stream
    return True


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


# ---------------------------------------------------------------------------------------------- host and data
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


def build_host(spl, pc: Dict[str, Any], flash: bool, device: torch.device, seed: int, projector: str = "linear"):
    torch.manual_seed(seed)
    cfg = spl.qwen.SpatialLMQwenConfig(
        vocab_size=VOCAB, hidden_size=64, intermediate_size=128, num_hidden_layers=2, num_attention_heads=4,
        num_key_value_heads=2, max_position_embeddings=4096, tie_word_embeddings=False, pad_token_id=0,
        bos_token_id=1, eos_token_id=None, point_backbone="sonata", projector=projector, point_config=pc,
        point_start_token_id=POINT_START, point_end_token_id=POINT_END, point_token_id=POINT_TOKEN,
        attn_implementation="sdpa",
    )
    with sonata_flash_default(spl.sonata, None if flash else False):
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


class Ctx:
    """Everything the checks share: the host, its untouched state, the inputs."""

    def __init__(self, args, spl, host, pc, flash, device, workarounds):
        import spatiallm_rgbb

        self.args, self.spl, self.host, self.pc, self.flash, self.device = args, spl, host, pc, flash, device
        self.workarounds = workarounds
        self.rgbb = spatiallm_rgbb
        self.seed = args.seed
        self.numbers: Dict[str, Any] = {}
        rng = np.random.default_rng(args.seed)
        rows_a, groups_a = make_scene(rng, args.points, pc["num_bins"])
        rows_b, groups_b = make_scene(rng, max(args.points * 2 // 3, 60), pc["num_bins"])
        self.groups_a = groups_a
        self.rows_a = rows_a
        self.numbers["scene_points"] = [int(len(rows_a)), int(len(rows_b))]
        self.numbers["scene_a_group_counts"] = {n: int((groups_a == g).sum()) for g, n in
                                                enumerate(("other", "furniture", "wall", "opening"))}
        t = lambda a: torch.as_tensor(a, dtype=torch.float32, device=device)  # noqa: E731
        self.pc_base = t(rows_a)[None]                                      # (1, N, 9)
        self.pc_black = t(spatiallm_rgbb.append_codes(rows_a, np.zeros((len(rows_a), 3), np.float32)))[None]
        self.pc_col = t(spatiallm_rgbb.append_groups(rows_a, groups_a))[None]  # (1, N, 12)
        # the same scene with only a few opening points (door first, the rest black)
        self.small_scenes = {}
        opening = np.flatnonzero(groups_a == 3)
        for k in (int(x) for x in args.small_groups.split(",") if x.strip()):
            small = groups_a.copy()
            small[opening[k:]] = 0
            name = f"opening{int((small == 3).sum())}"
            self.small_scenes[name] = t(spatiallm_rgbb.append_groups(rows_a, small))[None]
        n = max(len(rows_a), len(rows_b))
        pad = lambda r: np.concatenate([r, np.full((n - len(r), r.shape[1]), np.nan, np.float32)])  # noqa: E731
        self.pc2_base = t(np.stack([pad(rows_a), pad(rows_b)]))
        self.pc2_col = t(np.stack([pad(spatiallm_rgbb.append_groups(r, g)) for r, g in
                                   ((rows_a, groups_a), (rows_b, groups_b))]))
        self.pc2_black = t(np.stack([pad(spatiallm_rgbb.append_codes(r, np.zeros((len(r), 3), np.float32)))
                                     for r in (rows_a, rows_b)]))
        ids = PROMPT + TARGET
        self.ids = torch.tensor([ids], device=device)
        self.mask = torch.ones_like(self.ids)
        self.labels = torch.tensor([[-100] * len(PROMPT) + TARGET], device=device)
        self.ids2 = self.ids.repeat(2, 1)
        self.mask2 = self.mask.repeat(2, 1)
        self.set_eval()
        self.snapshot = {k: v.detach().clone() for k, v in host.state_dict().items()}
        self.hooks0 = hook_counts(host)
        self.ref_logits = self.logits(self.pc_base)
        self.ref_rng = torch.get_rng_state()

    # ---- modes
    def _spconv_train(self, module):
        if self.workarounds and self.device.type == "cpu":
            for m in module.modules():
                if _is_spconv_module(m):
                    m.train()

    def set_eval(self, module=None):
        module = module or self.host
        module.eval()
        self._spconv_train(module)

    def set_train(self):
        self.host.train()

    # ---- forwards
    def forward(self, pc, ids=None, mask=None, labels=None, grad=False, seed=None):
        torch.manual_seed(self.seed if seed is None else seed)
        ids = self.ids if ids is None else ids
        mask = self.mask if mask is None else mask
        ctx = contextlib.nullcontext() if grad else torch.no_grad()
        with ctx:
            return self.host(input_ids=ids, attention_mask=mask, labels=labels, point_clouds=pc)

    def logits(self, pc, **kw):
        return self.forward(pc, **kw).logits.detach().float()

    def projector_input(self, pc, seed=None):
        seen = []
        h = self.host.point_proj.register_forward_pre_hook(lambda m, a: seen.append(a[0].detach().clone()))
        try:
            self.forward(pc, seed=seed)
        finally:
            h.remove()
        return torch.cat([s.reshape(-1, s.shape[-1]) for s in seen]).float()

    # ---- plugin
    def wrap(self, **config):
        torch.manual_seed(self.seed + 17)  # the plugin's own initialisation draws from the global RNG
        self.rgbb.wrap(self.host, self.rgbb.RGBBConfig(**config) if config else None)
        return self.rgbb.get_plugin(self.host)

    def unwrap_if_wrapped(self):
        if self.rgbb.is_wrapped(self.host):
            self.rgbb.unwrap(self.host)
        for p in self.host.parameters():
            p.requires_grad_(True)
            p.grad = None
        self.set_eval()

    def randomize_plugin(self, seed: int = 1234, scale: float = 0.3):
        g = torch.Generator().manual_seed(seed)
        with torch.no_grad():
            for p in self.rgbb.get_plugin(self.host).parameters():
                p.copy_((torch.randn(p.shape, generator=g) * scale).to(p))


def hook_counts(model) -> Dict[str, tuple]:
    return {name: (len(m._forward_hooks), len(m._forward_pre_hooks), len(m._backward_hooks))
            for name, m in model.named_modules()}


def maxdiff(a: torch.Tensor, b: torch.Tensor) -> float:
    return float((a.float() - b.float()).abs().max()) if a.numel() else 0.0


# ---------------------------------------------------------------------------------------------- the checks
def check_1_detect(c: Ctx) -> str:
    from spatiallm_rgbb.adapters import detect_adapter

    det = detect_adapter(c.host.point_backbone)
    plugin = c.wrap()
    stem = c.host.point_backbone.embedding.stem.linear
    expect(type(c.host.point_backbone).__module__ == c.spl.sonata.__name__,
           f"the backbone is {type(c.host.point_backbone)!r}, not SpatialLM's Sonata")
    expect(det.name == "sonata", f"detect_adapter picked {det.name!r}, expected 'sonata'")
    expect(plugin.adapter_name == "sonata", f"wrap() used adapter {plugin.adapter_name!r}, expected 'sonata'")
    expect(plugin.base_in_channels == c.pc["in_channels"] == stem.in_features,
           f"base_in_channels {plugin.base_in_channels}, stem in_features {stem.in_features}")
    expect(plugin.stem_width == c.pc["enc_channels"][0], f"stem width {plugin.stem_width}")
    linears = [m for m in c.host.point_proj.modules() if isinstance(m, torch.nn.Linear)]
    expect(plugin.token_width == c.pc["enc_channels"][-1] == linears[0].in_features,
           f"token width {plugin.token_width}, projector in_features {linears[0].in_features}")
    cls = type(c.host.point_backbone)
    return (f"adapter={plugin.adapter_name} ({cls.__module__}.{cls.__name__}), "
            f"stem {stem.in_features}->{stem.out_features}, tokens {plugin.token_width}->{linears[-1].out_features} "
            f"({type(c.host.point_proj).__name__} projector)")


def check_2_black(c: Ctx) -> str:
    ref2 = c.logits(c.pc2_base, ids=c.ids2, mask=c.mask2)
    ref2_rng = torch.get_rng_state()
    plugin = c.wrap()
    c.randomize_plugin()  # a "trained" plugin: non-zero code stem, router, deltas
    before = dict(plugin.runtime.calls)
    out = {}
    out["no_code_columns"] = maxdiff(c.logits(c.pc_base), c.ref_logits)
    rng_ok = torch.equal(torch.get_rng_state(), c.ref_rng)
    out["zero_code_columns"] = maxdiff(c.logits(c.pc_black), c.ref_logits)
    rng_ok = rng_ok and torch.equal(torch.get_rng_state(), c.ref_rng)
    out["batch2_nan_padded_zero_codes"] = maxdiff(c.logits(c.pc2_black, ids=c.ids2, mask=c.mask2), ref2)
    rng_ok = rng_ok and torch.equal(torch.get_rng_state(), ref2_rng)
    filtered = plugin.runtime.calls["filtered"] - before["filtered"]
    c.numbers["check2_max_abs_logit_diff"] = out
    for k, v in out.items():
        expect(v <= TOL, f"{k}: max |logits - unwrapped| = {v:.3g} > {TOL}")
    expect(rng_ok, "the RNG state after an all-black forward differs from the unwrapped host's")
    expect(filtered == 0, f"an all-black input ran {filtered} class-filtered passes")
    return ", ".join(f"{k} {v:.1e}" for k, v in out.items()) + "; RNG stream unchanged; 0 filtered passes"


def check_3_colour(c: Ctx) -> str:
    # (a) default (zero-initialised) plugin: the shift alone already moves the tokens
    c.wrap()
    black = c.projector_input(c.pc_black)
    col = c.projector_input(c.pc_col)
    d_init = maxdiff(col, black)
    c.randomize_plugin()
    single = c.projector_input(c.pc_col)
    d_rand = maxdiff(single, c.projector_input(c.pc_black))
    # a NaN-padded batch of two coloured scenes: scene A's projector input is the one it gets alone
    pair = c.projector_input(c.pc2_col)
    d_pair = maxdiff(pair[: single.shape[0]], single)
    c.unwrap_if_wrapped()
    # (b) known answer: code columns == a real Sonata with in_channels + 3 whose stem holds [W_base | W_code]
    c.wrap(use_shift=False)
    c.randomize_plugin(seed=99, scale=0.5)
    plugin = c.rgbb.get_plugin(c.host)
    kw = sonata_kwargs(c.pc)
    kw["in_channels"] = c.pc["in_channels"] + 3
    if not c.flash:
        kw["enable_flash"] = False
    wide = c.spl.sonata.Sonata(**kw).to(c.device)
    state = {k: v.clone() for k, v in c.host.point_backbone.state_dict().items()}
    key = "embedding.stem.linear.weight"
    state[key] = torch.cat([state[key], plugin.code_stem.weight.detach().to(state[key])], dim=1)
    wide.load_state_dict(state, strict=True)
    c.set_eval(wide)
    rows = c.pc_col[0]
    data = {"coord": rows[:, 3:6].float(), "grid_coord": rows[:, :3].int(), "feat": rows[:, 3:].float(),
            "batch": torch.zeros(rows.shape[0], dtype=torch.long, device=c.device)}
    plain = dict(data)
    plain["feat"] = data["feat"][:, : c.pc["in_channels"]]
    with torch.no_grad():
        torch.manual_seed(c.seed)
        hooked = c.host.point_backbone(dict(data))
        torch.manual_seed(c.seed)
        widened = wide(dict(data))
        torch.manual_seed(c.seed)
        no_code = c.host.point_backbone(plain)
    d_wide = maxdiff(hooked, widened)
    d_code = maxdiff(hooked, no_code)
    scale = float(widened.abs().max())
    c.numbers["check3"] = {"projector_input_change_zero_init": d_init, "projector_input_change_random_plugin": d_rand,
                           "batch2_scene_a_vs_alone": d_pair, "hooked_vs_widened_stem_max_abs": d_wide,
                           "code_effect_on_tokens": d_code, "token_abs_max": scale}
    expect(d_init > 1e-6, f"coloured input left the projector input unchanged at init (max diff {d_init:.3g})")
    expect(d_rand > 1e-6, f"coloured input left the projector input unchanged (random plugin, {d_rand:.3g})")
    expect(d_pair <= TOL, f"scene A in a coloured batch of two differs from scene A alone by {d_pair:.3g}")
    expect(tuple(hooked.shape) == tuple(widened.shape), f"token shapes {tuple(hooked.shape)} vs {tuple(widened.shape)}")
    expect(d_code > 1e-4, f"the code columns did not change the tokens (max diff {d_code:.3g}): the hook is inert")
    expect(d_wide <= TOL * max(1.0, scale), f"feature hook vs widened-stem Sonata: max diff {d_wide:.3g}")
    return (f"projector input moved by {d_init:.3g} (init plugin) / {d_rand:.3g} (random plugin); scene A in a "
            f"coloured batch of 2 == alone ({d_pair:.1e}); feature hook == "
            f"widened-stem Sonata to {d_wide:.1e} (the code moves tokens by {d_code:.3g}, tokens up to {scale:.3g})")


def _loss_with(c: Ctx, param: torch.Tensor, value: torch.Tensor) -> float:
    with torch.no_grad():
        old = param.detach().clone()
        param.copy_(value)
        try:
            return float(c.forward(c.pc_col, labels=c.labels).loss)
        finally:
            param.copy_(old)


def check_4_train(c: Ctx) -> str:
    plugin = c.wrap()
    cfg = plugin.config
    c.set_train()
    out = c.forward(c.pc_col, labels=c.labels, grad=True)
    terms = c.rgbb.last_loss_terms(c.host)
    loss = out.loss
    expect(loss is not None and bool(torch.isfinite(loss)), f"training loss is {loss}")
    for k in ("loss", "loss_ar", "loss_ratio", "loss_budget", "entropy", "routing_mass"):
        expect(k in terms, f"last_loss_terms lacks {k!r} (has {sorted(terms)})")
    recomposed = (terms["loss_ar"] + cfg.lambda_ratio * terms["loss_ratio"] + cfg.lambda_budget * terms["loss_budget"]
                  - cfg.lambda_entropy * terms["entropy"])
    expect(abs(float(recomposed) - float(loss.detach())) <= 1e-5,
           f"loss {float(loss.detach())} != L_AR + regularizers {float(recomposed)}")
    expect(float(terms["loss"]) == float(loss.detach()), "last_loss_terms()['loss'] is not the returned loss")
    try:
        loss.backward()
    except Exception as e:  # noqa: BLE001
        raise CheckFailed(f"backward failed: {type(e).__name__}: {e}\n{traceback.format_exc()}")
    missing, nonfinite, zero = [], [], []
    for name, p in plugin.named_parameters():
        if p.grad is None:
            missing.append(name)
        elif not bool(torch.isfinite(p.grad).all()):
            nonfinite.append(name)
        elif float(p.grad.abs().max()) == 0.0:
            zero.append(name)
    expect(not missing, f"no gradient reached {missing}")
    expect(not nonfinite, f"non-finite gradient in {nonfinite}")
    # the router's hidden layer sits behind a zero-initialised output layer: exactly zero gradient at init is right
    unexpected_zero = [n for n in zero if not n.startswith("shift.router.0.")]
    expect(not unexpected_zero, f"zero gradient in {unexpected_zero}")
    backbone_grads = sum(p.grad is not None for p in c.host.point_backbone.parameters())
    # finite-difference check of the code-stem gradient (through the real Sonata and spconv), in eval mode
    c.host.zero_grad(set_to_none=True)
    c.set_eval()
    c.randomize_plugin(seed=7, scale=0.3)
    w = plugin.code_stem.weight
    out = c.forward(c.pc_col, labels=c.labels, grad=True)
    out.loss.backward()
    g = w.grad.detach().clone()
    gnorm = float(g.norm())
    direction = g / max(gnorm, 1e-30)
    results = []
    for eps in (3e-2, 1e-2):
        up = _loss_with(c, w, w.detach() + eps * direction)
        down = _loss_with(c, w, w.detach() - eps * direction)
        fd = (up - down) / (2 * eps)
        results.append((eps, fd, abs(fd - gnorm) / max(gnorm, 1e-12)))
    best = min(r[2] for r in results)
    c.numbers["check4"] = {"loss": float(loss.detach()), "terms": {k: (v.tolist() if torch.is_tensor(v) else v)
                                                           for k, v in terms.items()},
                           "zero_grad_params_at_init": zero, "backbone_params_with_grad": backbone_grads,
                           "code_stem_grad_norm": gnorm,
                           "finite_difference": [{"eps": e, "fd": f, "rel_err": r} for e, f, r in results]}
    expect(best <= 5e-2,
           f"code-stem gradient {gnorm:.4g} vs finite differences {[(e, round(f, 6)) for e, f, _ in results]}")
    return (f"loss {float(loss.detach()):.4f} = L_AR {float(terms['loss_ar']):.4f} + regularizers; grads reach "
            f"{sum(1 for _ in plugin.parameters())} rgbb tensors (zero by construction: {len(zero)}); "
            f"code-stem grad |g|={gnorm:.3g} vs finite difference rel err {best:.1e}")


def check_5_generate(c: Ctx) -> str:
    plugin = c.wrap()
    c.randomize_plugin()
    c.set_eval()
    prompt = torch.tensor([PROMPT], device=c.device)
    mask = torch.ones_like(prompt)
    attn = c.host.config._attn_implementation
    torch.manual_seed(c.seed)
    with torch.no_grad():
        first = c.host(input_ids=prompt, attention_mask=mask, point_clouds=c.pc_col).logits[0, -1].argmax()
    before = dict(plugin.runtime.calls)
    torch.manual_seed(c.seed)
    with torch.no_grad():
        gen = c.host.generate(input_ids=prompt, attention_mask=mask, point_clouds=c.pc_col, max_new_tokens=4,
                              do_sample=False, pad_token_id=0)
    calls = plugin.runtime.calls["backbone"] - before["backbone"]
    c.numbers["check5"] = {"attn_implementation": attn, "generated": gen[0, len(PROMPT):].tolist(),
                           "backbone_calls": calls}
    expect(attn == "sdpa", f"the host runs attention {attn!r}, expected 'sdpa'")
    expect(tuple(gen.shape) == (1, len(PROMPT) + 4), f"generate returned shape {tuple(gen.shape)}")
    expect(calls == 1, f"generate called the point encoder {calls} times (expected 1, the prefill)")
    expect(int(gen[0, len(PROMPT)]) == int(first),
           f"first generated token {int(gen[0, len(PROMPT)])} != forward argmax {int(first)}")
    return f"generated {gen[0, len(PROMPT):].tolist()} with {attn}; encoder called once; first token == forward argmax"


def check_6_unwrap(c: Ctx) -> str:
    c.wrap()
    c.randomize_plugin()
    c.forward(c.pc_col)
    c.set_train()
    c.forward(c.pc_col, labels=c.labels)
    c.set_eval()
    c.rgbb.unwrap(c.host)
    sd = c.host.state_dict()
    expect(set(sd) == set(c.snapshot), f"state dict keys differ: extra {sorted(set(sd) - set(c.snapshot))[:5]}, "
                                       f"missing {sorted(set(c.snapshot) - set(sd))[:5]}")
    changed = [k for k in sd if not torch.equal(sd[k], c.snapshot[k])]
    expect(not changed, f"state dict values changed: {changed[:5]}")
    hooks = hook_counts(c.host)
    left = {k: (hooks.get(k), v) for k, v in c.hooks0.items() if hooks.get(k) != v}
    expect(not left and set(hooks) == set(c.hooks0), f"hooks left behind: {left}")
    expect(not hasattr(c.host, "rgbb"), "host still has an 'rgbb' attribute")
    d = maxdiff(c.logits(c.pc_base), c.ref_logits)
    c.numbers["check6_logit_diff_after_unwrap"] = d
    expect(d <= TOL, f"logits after unwrap differ by {d:.3g}")
    return f"{len(sd)} state-dict tensors identical, no hooks left, logits diff {d:.1e}"


def check_7_freezing(c: Ctx) -> str:
    adapter_mod = importlib.import_module("spatiallm.tuner.framework.adapter")
    c.wrap()
    recipes = {"train_proj_only": {"point_backbone", "model", "lm_head"},
               "freeze_point_tower": {"point_backbone"}, "freeze_language_tower": {"model", "lm_head"}}
    rows = []
    for flag, expected in recipes.items():
        for p in c.host.parameters():
            p.requires_grad_(True)
        args = types.SimpleNamespace(train_proj_only=False, freeze_point_tower=False, freeze_language_tower=False,
                                     pure_bf16=False)
        setattr(args, flag, True)
        forbidden = adapter_mod.get_forbidden_modules(args)
        expect(set(forbidden) == expected, f"{flag}: get_forbidden_modules gave {sorted(forbidden)}")
        adapter_mod.init_adapter(c.host, args, is_trainable=True)
        named = dict(c.host.named_parameters())
        rgbb = {n: p for n, p in named.items() if n.startswith("rgbb.")}
        frozen_rgbb = [n for n, p in rgbb.items() if not p.requires_grad]
        not_fp32 = [n for n, p in rgbb.items() if p.dtype != torch.float32]
        frozen = sum(not p.requires_grad for p in named.values())
        expect(rgbb, "no rgbb.* parameters in named_parameters()")
        expect(not frozen_rgbb, f"{flag} froze {frozen_rgbb}")
        expect(not not_fp32, f"{flag} left {not_fp32} outside float32")
        expect(frozen > 0, f"{flag} froze nothing (the recipe did not run?)")
        rows.append(f"{flag}: {frozen} host tensors frozen, {len(rgbb)}/{len(rgbb)} rgbb trainable")
    return "; ".join(rows)


def _prototypes(c: Ctx, passes: str, seed: int, shuffle: bool, pc: Optional[torch.Tensor] = None,
                first_order: Optional[str] = None):
    """(3, C) prototypes, (n_tokens, C) projector input and the number of filtered encoder calls of one forward.

    ``shuffle=False`` turns Sonata's ``shuffle_orders`` off for this forward (order index 0 is then always the first
    order); ``first_order`` moves that serialization order to the front of Sonata's ``order`` list meanwhile.
    """
    plugin = c.wrap(prototype_passes=passes)
    c.randomize_plugin(seed=5)
    seen = []
    h = plugin.shift.register_forward_pre_hook(lambda m, a: seen.append(a[1].detach().clone()))
    backbone = c.host.point_backbone
    saved = {name: m.shuffle_orders for name, m in backbone.named_modules() if hasattr(m, "shuffle_orders")}
    saved_order = list(backbone.order)
    for name, m in backbone.named_modules():
        if name in saved:
            m.shuffle_orders = m.shuffle_orders and shuffle
    if first_order is not None:
        backbone.order = [first_order] + [o for o in saved_order if o != first_order]
    before = plugin.runtime.calls["filtered"]
    try:
        proj = c.projector_input(c.pc_col if pc is None else pc, seed=seed)
    finally:
        h.remove()
        backbone.order = saved_order
        for name, m in backbone.named_modules():
            if name in saved:
                m.shuffle_orders = saved[name]
    calls = plugin.runtime.calls["filtered"] - before
    c.unwrap_if_wrapped()
    expect(len(seen) == 1, f"the shift ran {len(seen)} times for one scene")
    return seen[0], proj, calls


def check_8_auto(c: Ctx) -> str:
    from spatiallm_rgbb.adapters import detect_adapter

    invariant = detect_adapter(c.host.point_backbone).batch_invariant(c.host.point_backbone)
    present = int(sum((c.groups_a == g).any() for g in (1, 2, 3)))
    _, _, auto_calls = _prototypes(c, "auto", c.seed, True)
    auto_mode = "batched" if auto_calls == 1 and present > 1 else "separate"
    sep, sep_proj, sep_calls = _prototypes(c, "separate", c.seed, True)
    bat, bat_proj, bat_calls = _prototypes(c, "batched", c.seed, True)
    sep_other_seed, _, _ = _prototypes(c, "separate", c.seed + 1, True)
    scale = float(sep.abs().max())
    per_group = lambda a, b: [float(f"{float((a[k] - b[k]).abs().max()):.3g}") for k in range(3)]  # noqa: E731
    # deterministic comparison (shuffle_orders off), with each serialization order in turn at index 0, on the main
    # scene and on the scene whose opening group is small (fewer points than the patch size, smaller grid extent)
    deterministic = {}
    for scene, pc in [("main", c.pc_col)] + list(c.small_scenes.items()):
        for order in dict.fromkeys(c.pc["order"]):
            s_, s_proj, _ = _prototypes(c, "separate", c.seed, False, pc, first_order=order)
            b_, b_proj, _ = _prototypes(c, "batched", c.seed, False, pc, first_order=order)
            deterministic[f"{scene}/{order}"] = {"prototype_max_abs": maxdiff(b_, s_), "per_group": per_group(b_, s_),
                                                 "projector_input_max_abs": maxdiff(b_proj, s_proj)}
    worst_key = max(deterministic, key=lambda k: deterministic[k]["prototype_max_abs"])
    worst = deterministic[worst_key]["prototype_max_abs"]
    nums = {
        "batch_invariant": bool(invariant), "flash": bool(c.flash), "present_groups": present, "auto_mode": auto_mode,
        "filtered_calls": {"auto": auto_calls, "separate": sep_calls, "batched": bat_calls},
        "prototype_abs_max": scale,
        "batched_vs_separate_shuffle_on": maxdiff(bat, sep),
        "batched_vs_separate_shuffle_on_per_group": per_group(bat, sep),
        "projector_input_batched_vs_separate_shuffle_on": maxdiff(bat_proj, sep_proj),
        "separate_seed_vs_seed+1_shuffle_on": maxdiff(sep_other_seed, sep),
        "batched_vs_separate_shuffle_off": deterministic,
        "worst_shuffle_off": {"case": worst_key, "prototype_max_abs": worst},
        "group_points": c.numbers["scene_a_group_counts"],
        "enc_patch_size": c.pc["enc_patch_size"], "order": c.pc["order"],
    }
    c.numbers["check8"] = nums
    expect(invariant == bool(c.flash), f"batch_invariant says {invariant} for Sonata with enable_flash={c.flash}")
    want = 1 if c.flash else present
    expect(auto_calls == want, f"auto ran {auto_calls} filtered encoder calls, expected {want} "
                               f"({'batched' if c.flash else 'separate'})")
    expect(sep_calls == present and bat_calls == 1, f"separate ran {sep_calls}, batched {bat_calls} calls")
    summary = (f"auto -> {auto_mode} ({auto_calls} filtered calls); max |proto batched - separate| "
               f"{nums['batched_vs_separate_shuffle_on']:.3g} (shuffle on; seed-to-seed noise of separate "
               f"{nums['separate_seed_vs_seed+1_shuffle_on']:.3g}), shuffle off worst {worst:.3g} ({worst_key}); "
               f"prototypes up to {scale:.3g}")
    if auto_mode == "batched":
        expect(worst <= TOL * max(1.0, scale),
               f"auto chose batched, but batched prototypes deviate from separate ones by {worst:.3g} ({worst_key}; "
               "with shuffle_orders off, so not RNG): the encoder is not batch-invariant here. " + summary)
    return summary


def check_9_adapter_io(c: Ctx) -> str:
    c.wrap()
    c.randomize_plugin(seed=11)
    a = c.logits(c.pc_col)
    with tempfile.TemporaryDirectory() as tmp:
        c.rgbb.save_adapter(c.host, tmp)
        c.rgbb.unwrap(c.host)
        c.rgbb.wrap(c.host, adapter=tmp)
    b = c.logits(c.pc_col)
    d = maxdiff(a, b)
    c.numbers["check9_logit_diff"] = d
    expect(d <= TOL, f"logits after save/restore differ by {d:.3g}")
    return f"restored adapter gives the same coloured logits (diff {d:.1e})"


def check_10_bf16(c: Ctx) -> str:
    """Run last: casts the host to bfloat16 (as inference.py's torch_dtype=bfloat16 does)."""
    host = c.host.to(torch.bfloat16)
    c.set_eval()
    pc_base, pc_black, pc_col = (x.to(torch.bfloat16) for x in (c.pc_base, c.pc_black, c.pc_col))
    ref = c.logits(pc_base)
    plugin = c.wrap()
    c.randomize_plugin()
    host.to(torch.bfloat16)  # a cast after wrap() must leave the plugin in float32
    dtypes = sorted({str(p.dtype) for p in plugin.parameters()})
    d_black = maxdiff(c.logits(pc_black), ref)
    col = c.logits(pc_col)
    d_col = maxdiff(col, ref)
    c.numbers["check10"] = {"plugin_dtypes": dtypes, "black_vs_unwrapped": d_black, "coloured_vs_unwrapped": d_col}
    expect(dtypes == ["torch.float32"], f"plugin parameters are {dtypes} after host.to(bfloat16)")
    expect(d_black == 0.0, f"bf16 all-black logits differ from the unwrapped bf16 host by {d_black:.3g}")
    finite = bool(torch.isfinite(col).all())
    expect(finite and d_col > 0, f"bf16 coloured logits: finite={finite}, change {d_col:.3g}")
    return f"plugin stays float32; all-black bf16 logits identical; coloured logits finite (change {d_col:.3g})"


CHECKS: List[tuple] = [
    ("1", "wrap() auto-detects the adapter", check_1_detect),
    ("2", "all-black input == unwrapped logits", check_2_black),
    ("3", "coloured input changes the projector input", check_3_colour),
    ("4", "training forward + backward", check_4_train),
    ("5", "generate with coloured point_clouds", check_5_generate),
    ("6", "unwrap restores state dict, hooks, logits", check_6_unwrap),
    ("7", "SpatialLM freezing recipes keep rgbb trainable", check_7_freezing),
    ("8", "auto prototype mode; batched vs separate", check_8_auto),
    ("9", "save_adapter / wrap(adapter=) round trip", check_9_adapter_io),
    ("10", "bfloat16 host (plugin stays float32)", check_10_bf16),
]


def main(argv=None) -> int:
    args = parse_args(argv)
    torch.set_num_threads(max(1, args.threads))
    spl = import_spatiallm(args.spatiallm_src)
    import spatiallm_rgbb  # noqa: F401  (fail early with a clear error if the plugin is missing)

    device = torch.device("cuda" if (args.device == "cuda" or (args.device == "auto" and torch.cuda.is_available()))
                          else "cpu")
    has_flash = getattr(spl.sonata, "flash_attn", None) is not None
    flash = {"on": True, "off": False}.get(args.flash, has_flash and device.type == "cuda")
    env = environment(spl)
    print("== environment")
    for k, v in env.items():
        print(f"   {k}: {v}")
    notes = []
    if not flash:
        notes.append("SpatialLM passes no enable_flash to Sonata (default True, which asserts without flash_attn): "
                     "building the host with Sonata(enable_flash=False)")
    workarounds = not args.no_cpu_workarounds
    if device.type == "cpu" and workarounds:
        if patch_spconv_cpu_backward():
            notes.append("spconv CPU backward: get_current_stream() -> 0 (unused on its CPU path)")
        notes.append("spconv CPU eval: spconv modules kept in training mode (fused bias+act is CUDA-only)")
    if device.type == "cpu" and torch.get_num_threads() > 1:
        notes.append(f"WARNING: {torch.get_num_threads()} torch threads; spconv's CPU build is wrong with more than 1")
    for n in notes:
        print(f"   note: {n}")

    pc = point_config(args)
    t0 = time.time()
    try:
        host = build_host(spl, pc, flash, device, args.seed, args.projector)
    except Exception as e:  # noqa: BLE001
        hint = (" (SpatialLM builds Sonata with its default enable_flash=True: install flash_attn or use --flash off)"
                if "flash_attn" in str(e) else "")
        print(f"FAIL  0  build SpatialLMQwenForCausalLM: {type(e).__name__}: {e}{hint}")
        traceback.print_exc()
        print("0 passed, 1 failed")
        return 1
    print(f"== host: {type(host).__module__}.{type(host).__name__}, "
          f"{sum(p.numel() for p in host.parameters())} parameters, device {device}, flash {flash}, "
          f"attention {host.config._attn_implementation}, built in {time.time() - t0:.1f}s")
    try:
        ctx = Ctx(args, spl, host, pc, flash, device, workarounds)
    except Exception as e:  # noqa: BLE001
        hint = (" (on CPU this is spconv's CUDA-only fused bias: run without --no-cpu-workarounds)"
                if "act and bias" in str(e) else "")
        print(f"FAIL  0  reference forward of the unwrapped host: {type(e).__name__}: {e}{hint}")
        traceback.print_exc()
        print("0 passed, 1 failed")
        return 1
    print(f"== scenes: {ctx.numbers['scene_points']} points, scene A groups {ctx.numbers['scene_a_group_counts']}")

    only = set(args.only.split(",")) if args.only else None
    results = []
    for num, title, fn in CHECKS:
        if only and num not in only:
            continue
        t = time.time()
        try:
            detail = fn(ctx)
            status = "PASS"
        except CheckFailed as e:
            status, detail = "FAIL", str(e)
        except Exception as e:  # noqa: BLE001
            status, detail = "FAIL", f"{type(e).__name__}: {e}\n{traceback.format_exc()}"
        finally:
            try:
                ctx.unwrap_if_wrapped()
            except Exception as e:  # noqa: BLE001
                print(f"   (cleanup after check {num} failed: {e})")
        dt = time.time() - t
        results.append({"check": num, "title": title, "status": status, "detail": detail, "seconds": round(dt, 2)})
        print(f"{status}  {num}  {title}: {detail}  [{dt:.1f}s]", flush=True)
    passed = sum(r["status"] == "PASS" for r in results)
    failed = len(results) - passed
    print(f"{passed} passed, {failed} failed")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"environment": env, "notes": notes, "point_config": pc, "device": str(device), "flash": flash,
                       "results": results, "numbers": ctx.numbers}, f, indent=2, default=str)
    return 0 if failed == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
