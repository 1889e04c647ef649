"""What the checks share: the pass/fail exception, the tiny scenes' inputs on the real host, small helpers."""

from __future__ import annotations

import contextlib
from typing import Any, Dict

import numpy as np
import torch

from .env import PROMPT, TARGET, make_scene

class CheckFailed(AssertionError):
    """A check ran and its result was wrong."""



def expect(cond: bool, msg: str) -> None:
    if not cond:
        raise CheckFailed(msg)



class Ctx:
    """Everything the checks share: the host, its untouched state, the inputs."""

    def __init__(self, args, spl, host, pc, flash, device):
        import spatiallm_rgbb

        self.args, self.spl, self.host, self.pc, self.flash, self.device = args, spl, host, pc, flash, device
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
    def set_eval(self, module=None):
        module = module or self.host
        module.eval()  # on CPU, spconv's eval path needs spatiallm_rgbb.compat (spconv_cpu_bias)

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
