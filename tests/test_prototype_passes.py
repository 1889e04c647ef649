"""Batched, separate, gradient-free and approximate class-filtered passes (issue 6)."""

from __future__ import annotations

import pytest
import torch
from torch import nn

import spatiallm_rgbb as rgbb
from spatiallm_rgbb.codes import append_groups
from spatiallm_rgbb.models.sonata_like import sonata_like_tiny
from spatiallm_rgbb.models.utonia_like import utonia_like_tiny
from scenes import make_scene


class Host(nn.Module):
    def __init__(self, backbone):
        super().__init__()
        self.point_backbone = backbone
        self.point_proj = nn.Linear(64, 8)


def _input(rows):
    return {
        "coord": rows[:, 3:6],
        "grid_coord": rows[:, :3].int(),
        "feat": rows[:, 3:],
        "batch": torch.zeros(rows.shape[0], dtype=torch.long),
    }


def _prototypes(host, rows, **cfg):
    torch.manual_seed(0)  # the same plugin weights for every wrap (code_init draws the code columns)
    rgbb.wrap(host, rgbb.RGBBConfig(**cfg))
    plugin = rgbb.get_plugin(host)
    captured = {}
    original = plugin.shift.forward

    def spy(tokens, prototypes, present, **kwargs):
        captured["p"] = prototypes.detach().clone()
        return original(tokens, prototypes, present, **kwargs)

    plugin.shift.forward = spy
    plugin.state.calls.update(filtered=0)
    with torch.no_grad():
        out = host.point_backbone(_input(rows))
    calls = plugin.state.calls["filtered"]
    rgbb.unwrap(host)
    return captured["p"], calls, out


@pytest.mark.parametrize("build", [sonata_like_tiny, utonia_like_tiny])
def test_batched_filtered_passes_equal_separate_ones_on_batch_invariant_encoders(build):
    torch.manual_seed(0)
    host = Host(build()).eval()
    s = make_scene(900, seed=21)
    rows = append_groups(s["rows"], s["groups"])
    sep, sep_calls, _ = _prototypes(host, rows, prototype_passes="separate")
    bat, bat_calls, _ = _prototypes(host, rows, prototype_passes="batched")
    auto, auto_calls, _ = _prototypes(host, rows)
    assert (sep_calls, bat_calls, auto_calls) == (3, 1, 1)
    torch.testing.assert_close(bat, sep, atol=1e-5, rtol=0)
    torch.testing.assert_close(auto, bat, atol=0, rtol=0)


def test_auto_falls_back_to_separate_passes_where_patching_depends_on_the_batch():
    torch.manual_seed(0)
    host = Host(sonata_like_tiny(patch_size_from_smallest_cloud=True)).eval()
    s = make_scene(900, seed=22)
    rows = append_groups(s["rows"], s["groups"])
    auto, auto_calls, _ = _prototypes(host, rows)
    sep, _, _ = _prototypes(host, rows, prototype_passes="separate")
    assert auto_calls == 3
    torch.testing.assert_close(auto, sep, atol=0, rtol=0)


def test_frozen_encoder_runs_the_filtered_passes_without_autograd():
    torch.manual_seed(0)
    host = Host(sonata_like_tiny())
    host.point_backbone.requires_grad_(False)
    rgbb.wrap(host)
    plugin = rgbb.get_plugin(host)
    grad_modes = []
    host.point_backbone.register_forward_pre_hook(lambda m, a: grad_modes.append(torch.is_grad_enabled()))
    s = make_scene(600, seed=23)
    out = host.point_backbone(_input(append_groups(s["rows"], s["groups"])))
    assert grad_modes == [True, False]  # main pass with autograd, the batched filtered pass without
    out.sum().backward()
    assert plugin.code_stem.weight.grad is not None  # still learns through the main pass
    assert all(p.grad is None for p in host.point_backbone.parameters())


def test_approximate_mode_caps_points_and_stays_close_to_exact():
    torch.manual_seed(0)
    host = Host(sonata_like_tiny()).eval()
    s = make_scene(3000, seed=24)
    rows = append_groups(s["rows"], s["groups"])
    exact, _, _ = _prototypes(host, rows)
    approx, _, _ = _prototypes(host, rows, prototype_point_budget=400)
    again, _, _ = _prototypes(host, rows, prototype_point_budget=400)
    torch.testing.assert_close(approx, again, atol=0, rtol=0)  # seeded: reproducible
    assert not torch.equal(approx, exact)
    cosine = torch.nn.functional.cosine_similarity(approx[0], exact[0], dim=-1)
    assert (cosine > 0.9).all(), cosine
    with pytest.raises(ValueError, match="prototype_point_budget"):
        rgbb.RGBBConfig(prototype_point_budget=0)


def test_frozen_code_stem_with_frozen_encoder_keeps_the_backward_out_of_the_encoder():
    """train_code_stem=False: the code acts through the shift only; with a frozen encoder no gradient reaches
    the encoder's stem (no backward through the point tower), while the shift still learns."""
    from spatiallm_rgbb.train import apply_freezing

    s = make_scene(600, seed=25)
    rows = append_groups(s["rows"], s["groups"])
    reached = {}
    for train_code_stem in (True, False):
        torch.manual_seed(0)
        host = Host(sonata_like_tiny())
        rgbb.wrap(host, rgbb.RGBBConfig(train_code_stem=train_code_stem))
        plugin = rgbb.get_plugin(host)
        host.point_backbone.requires_grad_(False)
        assert plugin.code_stem.weight.requires_grad is train_code_stem
        calls = []
        host.point_backbone.embedding.stem.linear.register_full_backward_hook(lambda m, gi, go: calls.append(1))
        out = host.point_backbone(_input(rows))
        host.point_proj(out).square().sum().backward()
        reached[train_code_stem] = len(calls)
        assert (plugin.code_stem.weight.grad is not None) is train_code_stem
        assert all(p.grad is not None for p in plugin.shift.deltas.parameters())
        # the recipes and the LoRA helper honour the flag
        apply_freezing(host, "freeze_point_tower")
        assert plugin.code_stem.weight.requires_grad is train_code_stem
        assert all(p.requires_grad for p in plugin.shift.parameters())
        rgbb.unwrap(host)
    assert reached[True] >= 1 and reached[False] == 0
    with pytest.raises(ValueError, match="train_code_stem"):
        rgbb.RGBBConfig(train_code_stem="yes")
