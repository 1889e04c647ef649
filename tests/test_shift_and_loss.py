"""The routed semantic shift and the loss hook (method.md sections 2-4)."""

from __future__ import annotations

import math

import pytest
import torch

import spatiallm_rgbb as rgbb
from spatiallm_rgbb.codes import append_groups
from spatiallm_rgbb.method import SemanticShift, channel_blocks
from scenes import make_scene


def test_channel_blocks_are_disjoint_and_cover_the_width():
    blocks = channel_blocks(512)
    sizes = [b.stop - b.start for b in blocks]
    assert sizes == [171, 171, 170] and blocks[0].stop == blocks[1].start and blocks[2].stop == 512
    with pytest.raises(ValueError, match="smaller than the 3"):
        channel_blocks(2)


def test_empty_group_contributes_exactly_zero_and_deltas_stay_in_their_block():
    torch.manual_seed(0)
    shift = SemanticShift(30)
    tokens = torch.randn(11, 30)
    prototypes = torch.randn(3, 30)
    present = torch.tensor([True, False, True])
    result = shift(tokens, prototypes, present, alpha=0.5)
    assert torch.equal(result.deltas[1], torch.zeros(30))
    for k, block in enumerate(channel_blocks(30)):
        outside = torch.ones(30, dtype=torch.bool)
        outside[block] = False
        assert torch.equal(result.deltas[k, outside], torch.zeros(int(outside.sum())))
        if present[k]:
            assert (result.deltas[k, block] > 0).all()  # softplus: strictly positive
    torch.testing.assert_close(result.weights.sum(dim=1), torch.ones(11))
    expected = tokens + 0.5 * result.weights @ result.deltas
    torch.testing.assert_close(result.tokens, expected)
    # nothing present: the tokens pass through bit for bit
    none = shift(tokens, prototypes, torch.zeros(3, dtype=torch.bool), alpha=0.5)
    assert torch.equal(none.tokens, tokens)


def test_default_shift_size_is_about_0_2m_parameters_at_spatiallm11_width():
    cfg = rgbb.RGBBConfig()
    shift = SemanticShift(512, cfg.delta_hidden, cfg.router_hidden, cfg.aux_hidden)
    n = sum(p.numel() for p in shift.parameters())
    assert 180_000 <= n <= 220_000, n


def _train_forward(host, prompt, rows_list):
    batch = {k: v.repeat(len(rows_list), 1) for k, v in prompt.items()}
    longest = max(r.shape[0] for r in rows_list)
    padded = torch.stack(
        [torch.cat([r, torch.full((longest - r.shape[0], r.shape[1]), float("nan"))]) for r in rows_list]
    )
    host.train()
    return host(**batch, point_clouds=padded, labels=batch["input_ids"].clone())


def test_with_all_lambdas_zero_the_loss_is_exactly_the_hosts(host, prompt):
    s = make_scene(700, seed=4)
    rows = append_groups(s["rows"], s["groups"])
    torch.manual_seed(0)
    expected = _train_forward(host, prompt, [s["rows"]]).loss  # the unwrapped host, no code columns
    # zero-started code columns: the coloured input then gives the host's features, so the loss must be the host's
    rgbb.wrap(host, rgbb.RGBBConfig(lambda_ratio=0.0, lambda_budget=0.0, lambda_entropy=0.0, use_shift=False,
                                    code_init="zero"))
    torch.manual_seed(0)
    got = _train_forward(host, prompt, [rows]).loss
    assert torch.equal(got, expected)
    rgbb.unwrap(host)
    rgbb.wrap(host, rgbb.RGBBConfig(lambda_ratio=0.0, lambda_budget=0.0, lambda_entropy=0.0, code_init="zero"))
    torch.manual_seed(0)
    terms_loss = _train_forward(host, prompt, [rows]).loss
    assert torch.equal(terms_loss.detach(), rgbb.last_loss_terms(host)["loss_ar"])


def test_loss_adds_the_weighted_regularizers_averaged_over_foreground_scenes(host, prompt):
    cfg = rgbb.RGBBConfig(lambda_ratio=0.3, lambda_budget=0.2, lambda_entropy=0.1)
    rgbb.wrap(host, cfg)
    fg = make_scene(600, seed=6)
    bg = make_scene(500, seed=7, groups=torch.zeros(500, dtype=torch.long))
    # scene 1: furniture and walls only (an empty opening group)
    no_openings = make_scene(400, seed=8)
    no_openings["groups"] = no_openings["groups"].clamp(max=2)
    rows = [append_groups(s["rows"], s["groups"]) for s in (fg, bg, no_openings)]
    out = _train_forward(host, prompt, rows)
    terms = rgbb.last_loss_terms(host)
    assert terms["scenes"] == 3 and terms["foreground_scenes"] == 2
    stats = list(rgbb.get_plugin(host).state.scene_stats)
    # recompute by hand from the recorded per-scene statistics
    ratios, budgets, ents = [], [], []
    for st in stats:
        w = st.weights.detach()
        ents.append(float((-(w * torch.log(w + cfg.eps)).sum(1)).mean()))
        if st.counts.sum() > 0:
            p = st.counts / st.counts.sum()
            log_q = torch.log_softmax(st.ratio_logits.detach(), dim=-1)
            ratios.append(float(sum(pk * (math.log(pk) - lq) for pk, lq in zip(p.tolist(), log_q.tolist()) if pk > 0)))
            budgets.append(float(((w.mean(0) - p) ** 2).sum()))
    assert float(terms["loss_ratio"]) == pytest.approx(sum(ratios) / 2, rel=1e-5)
    assert float(terms["loss_budget"]) == pytest.approx(sum(budgets) / 2, rel=1e-5)
    assert float(terms["entropy"]) == pytest.approx(sum(ents) / 3, rel=1e-5)
    expected = terms["loss_ar"] + 0.3 * terms["loss_ratio"] + 0.2 * terms["loss_budget"] - 0.1 * terms["entropy"]
    assert float(out.loss.detach()) == pytest.approx(float(expected), rel=1e-6)
    assert stats[2].counts[2] == 0  # the empty opening group was seen as empty
    out.loss.backward()
    for name, p in rgbb.get_plugin(host).named_parameters():
        assert p.grad is not None, f"{name} is outside the autograd graph (DDP would call it unused)"


def test_multi_scene_backbone_call_gives_per_scene_prototypes():
    """A Utonia-like encoder called with two scenes (``batch`` 0/1) shifts each as if called alone."""
    from spatiallm_rgbb.models.utonia_like import utonia_like_tiny

    class Host(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.point_backbone = utonia_like_tiny()
            self.point_proj = torch.nn.Linear(self.point_backbone.enc_channels[-1], 8)

    torch.manual_seed(0)
    host = Host().eval()
    rgbb.wrap(host)
    a, b = make_scene(500, seed=10), make_scene(300, seed=11)

    def inp(rows, scene_id):
        return {
            "coord": rows[:, 3:6],
            "grid_coord": rows[:, :3].int(),
            "feat": rows[:, 3:],
            "batch": torch.full((rows.shape[0],), scene_id, dtype=torch.long),
        }

    ra, rb = append_groups(a["rows"], a["groups"]), append_groups(b["rows"], b["groups"])
    with torch.no_grad():
        alone_a = host.point_backbone(inp(ra, 0))["feat"]
        alone_b = host.point_backbone(inp(rb, 0))["feat"]
        both = host.point_backbone({k: torch.cat([inp(ra, 0)[k], inp(rb, 1)[k]]) for k in ("coord", "grid_coord", "feat", "batch")})
    feats, batch = both["feat"], both["batch"]
    torch.testing.assert_close(feats[batch == 0], alone_a, atol=1e-5, rtol=0)
    torch.testing.assert_close(feats[batch == 1], alone_b, atol=1e-5, rtol=0)


def test_alpha_is_read_live_and_frozen_fields_are_documented(host, prompt, scene):
    cfg = rgbb.RGBBConfig(alpha=0.1)
    rgbb.wrap(host, cfg)
    seen = []
    host.point_proj.register_forward_hook(lambda m, a, o: seen.append(a[0].detach().clone()))
    rows = append_groups(scene["rows"], scene["groups"])[None]
    for alpha in (0.0, 0.1, 0.3):
        cfg.alpha = alpha  # the config the plugin holds: changed after wrap
        with torch.no_grad():
            host(**prompt, point_clouds=rows)
    base, small, large = seen
    assert (small - base).abs().max() > 1e-5
    torch.testing.assert_close(large - base, 3.0 * (small - base), atol=1e-5, rtol=1e-4)
    with pytest.raises(ValueError, match="alpha must be finite"):
        cfg.alpha = float("inf")  # assignments are validated like the constructor
    reads = {name: read for name, (_, read) in rgbb.config.field_help().items()}
    assert reads["alpha"] == "live" and reads["use_shift"] == "wrap" and reads["code_init"] == "wrap"
    assert reads["plugin_lr"] == reads["plugin_lr_ratio"] == "optimizer"
    assert set(reads.values()) <= {"live", "wrap", "set_trainable", "optimizer"}
