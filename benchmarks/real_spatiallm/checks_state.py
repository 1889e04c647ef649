"""Checks 6-10 on the real host: unwrap, SpatialLM's freezing recipes, prototype passes, adapter I/O, bf16."""

from __future__ import annotations

import importlib
import tempfile
import types
from typing import Optional

import torch

from .context import Ctx, expect, hook_counts, maxdiff
from .env import TOL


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
        expect(not frozen_rgbb, f"{flag}: SpatialLM's init_adapter froze {frozen_rgbb}")
        # train_code_stem="auto": re-applying the plugin's flags after the host's freezing fixes the code columns
        # exactly where the recipe freezes the point encoder (what `spatiallm-rgbb train` does: wrap after it)
        c.rgbb.get_plugin(c.host).set_trainable(True, host=c.host)
        code_trains = c.rgbb.get_plugin(c.host).code_stem.weight.requires_grad
        expect(code_trains is ("point_backbone" not in expected),
               f"{flag}: code columns requires_grad={code_trains} beside a point encoder that "
               f"{'is frozen' if 'point_backbone' in expected else 'trains'}")
        frozen_rgbb = [n for n, p in rgbb.items() if not p.requires_grad and n != "rgbb.code_stem.weight"]
        not_fp32 = [n for n, p in rgbb.items() if p.dtype != torch.float32]
        frozen = sum(not p.requires_grad for p in named.values())
        expect(rgbb, "no rgbb.* parameters in named_parameters()")
        expect(not frozen_rgbb, f"{flag} froze {frozen_rgbb}")
        expect(not not_fp32, f"{flag} left {not_fp32} outside float32")
        expect(frozen > 0, f"{flag} froze nothing (the recipe did not run?)")
        rows.append(f"{flag}: {frozen} host tensors frozen, {len(rgbb)}/{len(rgbb)} rgbb trainable after "
                    f"init_adapter, code columns {'trained' if code_trains else 'fixed'} after set_trainable")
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
    before = plugin.state.calls["filtered"]
    try:
        proj = c.projector_input(c.pc_col if pc is None else pc, seed=seed)
    finally:
        h.remove()
        backbone.order = saved_order
        for name, m in backbone.named_modules():
            if name in saved:
                m.shuffle_orders = saved[name]
    calls = plugin.state.calls["filtered"] - before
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
