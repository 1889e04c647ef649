"""bf16 hosts, .to() moves, and the trainable-parameter breakdown."""

from __future__ import annotations

import torch
from torch import nn

import spatiallm_rgbb as rgbb
from spatiallm_rgbb.codes import append_groups
from spatiallm_rgbb.models.reference import build_reference_host
from spatiallm_rgbb.models.sonata_like import sonata_like_spatiallm11


def test_bf16_host_with_float32_backbone_and_bf16_point_clouds(tokenizer, prompt):
    from scenes import make_scene

    model, _ = build_reference_host("tiny", tokenizer=tokenizer, seed=0, dtype=torch.bfloat16)
    s = make_scene(600, seed=2)
    # SpatialLM's collator casts every float tensor to the compute dtype; grids above 256 are not exact in bf16,
    # so keep this scene's grid small (the code values 0, 0.25, ..., 1 are exact either way)
    s["rows"][:, :3] = s["rows"][:, :3] % 200
    rows_black = s["rows"].to(torch.bfloat16)[None]
    with torch.no_grad():
        before = model(**prompt, point_clouds=rows_black).logits
    rgbb.wrap(model)
    plugin = rgbb.get_plugin(model)
    assert plugin.code_stem.weight.dtype == torch.float32
    coloured = append_groups(s["rows"], s["groups"], intensity=0.75).to(torch.bfloat16)[None]
    with torch.no_grad():
        after_black = model(**prompt, point_clouds=rows_black).logits
        after = model(**prompt, point_clouds=coloured).logits
    assert after.dtype == torch.bfloat16 and torch.isfinite(after.float()).all()
    torch.testing.assert_close(after_black, before, atol=1e-5, rtol=0)

    # model.to(bf16) moves the plugin but keeps it in float32 (no rounding of its weights), like the backbone
    model.to(torch.bfloat16)
    assert plugin.code_stem.weight.dtype == torch.float32
    assert all(p.dtype == torch.float32 for p in plugin.parameters())
    with torch.no_grad():
        again = model(**prompt, point_clouds=coloured).logits
    assert plugin.code_stem.weight.dtype == torch.float32
    torch.testing.assert_close(again, after, atol=0, rtol=0)
    out = model.generate(**prompt, point_clouds=coloured, max_new_tokens=3, do_sample=False)
    assert out.shape[1] == prompt["input_ids"].shape[1] + 3


def test_default_sizes_at_spatiallm11_width_and_the_breakdown(capsys):
    class Host(nn.Module):  # the wrap needs only the structural contract
        def __init__(self):
            super().__init__()
            self.point_backbone = sonata_like_spatiallm11()
            self.point_proj = nn.Linear(512, 896)

    host = Host()
    rgbb.wrap(host)
    parts = rgbb.print_trainable_parameters(host)
    printed = capsys.readouterr().out
    assert "trainable params:" in printed and "rgbb.shift.router" in printed
    shift = sum(total for name, (_, total) in parts.items() if name.startswith("rgbb.shift"))
    assert 180_000 <= shift <= 220_000, shift
    assert parts["rgbb.code_stem"] == (3 * 48, 3 * 48)
    assert rgbb.count_plugin_parameters(host) == shift + 3 * 48
    host.point_backbone.requires_grad_(False)
    parts = rgbb.parameter_breakdown(host)
    assert parts["point_backbone (point encoder)"][0] == 0
    assert all(t == a for name, (t, a) in parts.items() if name.startswith("rgbb."))
