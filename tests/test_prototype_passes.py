"""Batched, separate, gradient-free and approximate class-filtered passes (issue 6)."""

from __future__ import annotations

import warnings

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
    rgbb.wrap(host, rgbb.RGBBConfig(train_code_stem=True))  # "auto" would keep W_code out of the frozen encoder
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


def _stem_backward_calls(host, rows) -> int:
    calls = []
    handle = host.point_backbone.embedding.stem.linear.register_full_backward_hook(lambda m, gi, go: calls.append(1))
    host.point_proj(host.point_backbone(_input(rows))).square().sum().backward()
    handle.remove()
    return len(calls)


def test_auto_code_stem_trains_exactly_when_the_encoder_trains():
    """train_code_stem="auto" (the default): wrap / apply_freezing / apply_lora set W_code's requires_grad to
    whether the point encoder trains; an encoder frozen by hand after wrap is caught at the forward (W_code enters
    detached, one warning), so no backward runs through the frozen encoder in any of them."""
    from spatiallm_rgbb.train import apply_freezing

    assert rgbb.RGBBConfig().train_code_stem == "auto"
    s = make_scene(600, seed=26)
    rows = append_groups(s["rows"], s["groups"])
    torch.manual_seed(0)
    host = Host(sonata_like_tiny())
    rgbb.wrap(host)
    plugin = rgbb.get_plugin(host)
    start = plugin.code_stem.weight.detach().clone()
    assert start.abs().sum() > 0  # the linear start: a fixed code still enters the stem
    assert plugin.code_stem.weight.requires_grad  # the encoder trains at wrap
    for recipe, trains in (("train_proj_only", False), ("freeze_point_tower", False), ("full", True),
                           ("freeze_language_tower", True)):
        apply_freezing(host, recipe)
        assert plugin.code_stem.weight.requires_grad is trains, recipe
        plugin.zero_grad(set_to_none=True)
        assert (_stem_backward_calls(host, rows) >= 1) is trains, recipe
        assert (plugin.code_stem.weight.grad is not None) is trains, recipe
        assert all(p.grad is not None for p in plugin.shift.deltas.parameters()), recipe
    # frozen by hand after wrap: requires_grad still True, the forward detaches W_code and warns once
    apply_freezing(host, "full")
    host.point_backbone.requires_grad_(False)
    plugin.zero_grad(set_to_none=True)
    with pytest.warns(UserWarning, match="train_code_stem='auto'.*set_trainable"):
        assert _stem_backward_calls(host, rows) == 0
    assert plugin.code_stem.weight.requires_grad and plugin.code_stem.weight.grad is None
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # once only
        _stem_backward_calls(host, rows)
    plugin.set_trainable(True, host=host)
    assert not plugin.code_stem.weight.requires_grad
    torch.testing.assert_close(plugin.code_stem.weight.detach(), start, atol=0, rtol=0)
    # the same output as True / False would give: detaching changes no value
    out_auto = host.point_proj(host.point_backbone(_input(rows)))  # grad enabled: the detached path
    plugin.config.train_code_stem = True
    plugin.set_trainable(True, host=host)
    out_true = host.point_proj(host.point_backbone(_input(rows)))
    assert out_true.requires_grad
    torch.testing.assert_close(out_auto, out_true, atol=0, rtol=0)
    for bad in ("yes", None, 1, "Auto"):
        with pytest.raises(TypeError, match="train_code_stem"):
            rgbb.RGBBConfig(train_code_stem=bad)
    rgbb.unwrap(host)
