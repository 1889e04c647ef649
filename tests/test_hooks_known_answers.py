"""Known answers through the hooks: the shifted tokens and the training loss of a wrapped host, recomputed
independently.

The reference is an unwrapped copy of the encoder whose stem Linear is widened by hand to take the 3 code columns
(weights ``[W_stem | W_code]``): it gives the tokens ``h`` of the full cloud and, run on each group's points alone,
the class-filtered passes whose token means are the prototypes. The deltas, the router, the ratio head and the
regularizers are then evaluated in float64 numpy from the plugin's hand-set weights (the router routes
non-uniformly). Nothing of the plugin's code computes an expected value.

Also here: every plugin parameter gets a gradient in a single process when the only scene lacks a group (an
absent group multiplied by 0, not skipped: DDP would otherwise see an unused parameter).
"""

from __future__ import annotations

import copy

import numpy as np
import pytest
import torch
from torch import nn

import spatiallm_rgbb as rgbb
from spatiallm_rgbb.codes import append_groups
from spatiallm_rgbb.models.sonata_like import sonata_like_tiny
from scenes import make_scene
from test_method_known_answers import np_deltas, np_mlp, np_softmax, set_mlp


def _inp(rows: torch.Tensor) -> dict:
    """SpatialLM's backbone input for one scene of rows [grid(3), xyz(3), rgb(3), code(3)]."""
    return {
        "coord": rows[:, 3:6].float(),
        "grid_coord": rows[:, :3].int(),
        "feat": rows[:, 3:].float(),
        "batch": torch.zeros(rows.shape[0], dtype=torch.long),
    }


def _hand_set_plugin(model: nn.Module, seed: int = 0) -> None:
    """Seeded non-zero values for the code columns (set explicitly: no reliance on how they start) and every MLP."""
    plugin = rgbb.get_plugin(model)
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        plugin.code_stem.weight.copy_(torch.randn(plugin.code_stem.weight.shape, generator=g))
    for k, mlp in enumerate(plugin.shift.deltas):
        set_mlp(mlp, seed + 10 + k, scale=0.5)
    set_mlp(plugin.shift.router, seed + 20, scale=1.0)
    set_mlp(plugin.shift.ratio_head, seed + 30)


def _widened(backbone: nn.Module, w_code: torch.Tensor) -> nn.Module:
    """A copy of the (unwrapped) ``backbone`` whose stem Linear takes 3 more input columns with weights ``w_code``."""
    wide = copy.deepcopy(backbone)
    stem = wide.embedding.stem.linear
    linear = nn.Linear(stem.in_features + 3, stem.out_features)
    with torch.no_grad():
        linear.weight.copy_(torch.cat([stem.weight, w_code.detach()], dim=1))
        linear.bias.copy_(stem.bias)
    wide.embedding.stem.linear = linear
    return wide.eval()


def _blocks(width: int):
    base, extra = divmod(width, 3)  # the split, by hand
    sizes = [base + (1 if k < extra else 0) for k in range(3)]
    starts = np.cumsum([0] + sizes)
    return [(int(starts[k]), int(starts[k + 1])) for k in range(3)]


def _expected_scene(wide: nn.Module, plugin, rows: torch.Tensor, groups: torch.Tensor, alpha: float):
    """(h, shifted tokens, w, ratio logits, counts) of one scene from the widened reference and numpy."""
    with torch.no_grad():
        h = wide(_inp(rows)).double().numpy()
        width = h.shape[1]
        prototypes = np.zeros((3, width))
        present = []
        for k in range(3):
            mask = groups == k + 1
            present.append(bool(mask.any()))
            if mask.any():
                prototypes[k] = wide(_inp(rows[mask])).double().numpy().mean(axis=0)
    deltas = np_deltas(plugin.shift, prototypes, present, _blocks(width))
    w = np_softmax(np_mlp(plugin.shift.router, h))
    own = [deltas[k, a:b] for k, (a, b) in enumerate(_blocks(width))]
    summary = np.array([d.mean() for d in own] + [np.linalg.norm(d) for d in own])
    logits = np_mlp(plugin.shift.ratio_head, summary)
    counts = np.array([int((groups == k + 1).sum()) for k in range(3)], dtype=np.float64)
    return h, h + alpha * (w @ deltas), w, logits, counts


def _bare_host() -> nn.Module:
    torch.manual_seed(0)
    host = nn.Module()
    host.point_backbone = sonata_like_tiny().eval()
    host.point_proj = nn.Linear(64, 8)
    return host


@pytest.mark.parametrize("passes", ["batched", "separate"])
@pytest.mark.parametrize("which", ["all_groups", "no_openings"])
def test_shifted_tokens_of_a_wrapped_encoder_match_the_independent_recomputation(passes, which):
    host = _bare_host()
    unwrapped = copy.deepcopy(host.point_backbone)
    rgbb.wrap(host, rgbb.RGBBConfig(alpha=0.3, prototype_passes=passes))
    _hand_set_plugin(host)
    plugin = rgbb.get_plugin(host)
    s = make_scene(400, seed=21)
    groups = s["groups"].clamp(max=2) if which == "no_openings" else s["groups"]
    rows = append_groups(s["rows"], groups, intensity=0.75)
    wide = _widened(unwrapped, plugin.code_stem.weight)
    h, expected, w, _, _ = _expected_scene(wide, plugin, rows, groups, alpha=0.3)
    assert w.std(axis=0).max() > 0.05  # non-uniform routing
    with torch.no_grad():
        got = host.point_backbone(_inp(rows)).double().numpy()
    assert np.abs(expected - h).max() > 1e-3  # the shift is not negligible here
    np.testing.assert_allclose(got, expected, atol=2e-5, rtol=1e-4)


def test_training_loss_of_a_wrapped_host_matches_the_independent_recomputation(host, prompt):
    cfg = rgbb.RGBBConfig(alpha=0.2, lambda_ratio=0.3, lambda_budget=2.0, lambda_entropy=0.1)
    unwrapped = copy.deepcopy(host.point_backbone)
    rgbb.wrap(host, cfg)
    _hand_set_plugin(host, seed=3)
    plugin = rgbb.get_plugin(host)
    wide = _widened(unwrapped, plugin.code_stem.weight)
    a = make_scene(300, seed=30)
    b = make_scene(250, seed=31)
    b["groups"] = torch.where(b["groups"] == 2, torch.ones_like(b["groups"]), b["groups"])  # no walls
    c = make_scene(200, seed=32, groups=torch.zeros(200, dtype=torch.long))  # background only
    scenes = [(append_groups(s["rows"], s["groups"]), s["groups"]) for s in (a, b, c)]
    longest = max(r.shape[0] for r, _ in scenes)
    padded = torch.stack([torch.cat([r, torch.full((longest - r.shape[0], r.shape[1]), float("nan"))]) for r, _ in scenes])
    batch = {k: v.repeat(3, 1) for k, v in prompt.items()}
    host.eval()
    with torch.no_grad():
        out = host(**batch, point_clouds=padded, labels=batch["input_ids"].clone())
    terms = rgbb.last_loss_terms(host)

    ratios, budgets, ents, masses = [], [], [], []
    for rows, groups in scenes:
        _, _, w, logits, counts = _expected_scene(wide, plugin, rows, groups, alpha=0.2)
        ents.append(np.mean(-(w * np.log(w + cfg.eps)).sum(axis=1)))
        masses.append(w.mean(axis=0))
        if counts.sum() == 0:
            continue
        p = counts / counts.sum()
        q = np_softmax(logits)
        ratios.append(sum(pk * np.log(pk / qk) for pk, qk in zip(p, q) if pk > 0))
        budgets.append(((w.mean(axis=0) - p) ** 2).sum())
        per_token = np.mean(((w - p) ** 2).sum(axis=1))
        assert abs(per_token - budgets[-1]) > 1e-3  # the per-token form would give another number
    ratio, budget, entropy = np.mean(ratios), np.mean(budgets), np.mean(ents)
    assert float(terms["loss_ratio"]) == pytest.approx(ratio, rel=1e-4)
    assert float(terms["loss_budget"]) == pytest.approx(budget, rel=1e-4)
    assert float(terms["entropy"]) == pytest.approx(entropy, rel=1e-4)
    np.testing.assert_allclose(terms["routing_mass"].numpy(), np.mean(masses, axis=0), rtol=1e-4)
    assert (float(terms["scenes"]), float(terms["foreground_scenes"])) == (3.0, 2.0)
    expected = float(terms["loss_ar"]) + 0.3 * ratio + 2.0 * budget - 0.1 * entropy
    assert float(out.loss) == pytest.approx(expected, rel=1e-5)
    assert float(terms["loss"]) == pytest.approx(expected, rel=1e-5)


# ------------------------------------------------------------------------------------ gradients, absent group
def test_semantic_shift_alone_keeps_an_absent_groups_mlp_in_the_graph():
    from spatiallm_rgbb.method import SemanticShift

    torch.manual_seed(0)
    shift = SemanticShift(9, delta_hidden=4, router_hidden=4, aux_hidden=4)
    tokens, prototypes = torch.randn(5, 9), torch.randn(3, 9)
    result = shift(tokens, prototypes, torch.tensor([True, False, True]), alpha=0.5)
    (result.tokens.sum() + result.ratio_logits.sum()).backward()
    for name, p in shift.named_parameters():
        assert p.grad is not None, f"{name} left the autograd graph (absent group skipped?)"
    assert all(float(p.grad.abs().sum()) == 0 for p in shift.deltas[1].parameters())  # multiplied by 0


@pytest.mark.parametrize("missing", [1, 2, 3])
def test_every_plugin_parameter_gets_a_gradient_when_the_only_scene_lacks_a_group(host, prompt, missing):
    rgbb.wrap(host, rgbb.RGBBConfig())
    s = make_scene(300, seed=40)
    groups = torch.where(s["groups"] == missing, torch.zeros_like(s["groups"]), s["groups"])
    assert set(groups.unique().tolist()) == {0, 1, 2, 3} - {missing}
    host.train()
    out = host(**prompt, point_clouds=append_groups(s["rows"], groups)[None], labels=prompt["input_ids"].clone())
    out.loss.backward()
    params = dict(rgbb.get_plugin(host).named_parameters())
    assert {n.split(".")[0] for n in params} == {"code_stem", "shift"} and len(params) > 10
    for name, p in params.items():
        assert p.grad is not None, f"{name} is outside the autograd graph (DDP would call it unused)"


def test_a_call_interrupted_inside_the_encoder_leaves_no_frame_behind_the_next_call():
    """An exception inside the backbone skips its post hook (the frame stays pushed); the next top-level call drops
    such frames, runs normally and leaves the stack empty."""
    host = _bare_host()
    rgbb.wrap(host)
    state = rgbb.get_plugin(host).state
    s = make_scene(200, seed=50)
    rows = append_groups(s["rows"], s["groups"])

    def boom(module, args):
        raise RuntimeError("boom")

    handle = host.point_backbone.embedding.stem.linear.register_forward_pre_hook(boom)
    with pytest.raises(RuntimeError, match="boom"), torch.no_grad():
        host.point_backbone(_inp(rows))
    handle.remove()
    assert len(state.frames) == 1  # left behind by the interrupted call
    with torch.no_grad():
        host.point_backbone(_inp(s["rows"]))  # black: no filtered pass, the top-level call alone drops it
    assert state.frames == []
    with torch.no_grad():
        host.point_backbone(_inp(rows))
    assert state.frames == []


def test_black_input_with_trained_code_columns_gives_the_unwrapped_tokens():
    """No code columns, or all-zero ones, add nothing through the stem (``0 @ W_code^T``) and shift nothing, whatever
    ``W_code`` and the shift's weights are."""
    host = _bare_host()
    unwrapped = copy.deepcopy(host.point_backbone)
    rgbb.wrap(host)
    _hand_set_plugin(host, seed=5)
    s = make_scene(300, seed=51)
    with torch.no_grad():
        expected = unwrapped(_inp(s["rows"]))
        no_columns = host.point_backbone(_inp(s["rows"]))
        black = host.point_backbone(_inp(append_groups(s["rows"], torch.zeros_like(s["groups"]))))
    torch.testing.assert_close(no_columns, expected, atol=1e-6, rtol=0)
    torch.testing.assert_close(black, expected, atol=1e-6, rtol=0)


class _LinearEncoder(nn.Module):
    """A stage-less encoder (one token per point, no scene index in its output): the generic ``stem_path``
    adapter's case, where the shift must treat the call as one scene."""

    def __init__(self):
        super().__init__()
        self.embedding = nn.Module()
        self.embedding.stem = nn.Module()
        self.embedding.stem.linear = nn.Linear(6, 9)

    def forward(self, data):
        return self.embedding.stem.linear(data["feat"])


def test_a_stage_less_encoders_single_scene_is_shifted_by_the_known_answer():
    torch.manual_seed(0)
    host = nn.Module()
    host.point_backbone = _LinearEncoder()
    host.point_proj = nn.Linear(9, 4)
    rgbb.wrap(host, rgbb.RGBBConfig(alpha=0.4))
    plugin = rgbb.get_plugin(host)
    assert plugin.adapter_name == "stem_path"
    _hand_set_plugin(host, seed=7)
    s = make_scene(60, seed=52)
    rows = append_groups(s["rows"], s["groups"])
    stem = host.point_backbone.embedding.stem.linear
    w_stem = torch.cat([stem.weight, plugin.code_stem.weight], dim=1).detach().double().numpy()
    feat = rows[:, 3:].double().numpy()
    h = feat @ w_stem.T + stem.bias.detach().double().numpy()  # one token per point: the widened stem by hand
    groups = s["groups"].numpy()
    prototypes = np.stack([h[groups == k + 1].mean(axis=0) for k in range(3)])
    deltas = np_deltas(plugin.shift, prototypes, [True, True, True], _blocks(9))
    w = np_softmax(np_mlp(plugin.shift.router, h))
    with torch.no_grad():
        got = host.point_backbone({"feat": rows[:, 3:], "batch": torch.zeros(60, dtype=torch.long)})
    np.testing.assert_allclose(got.double().numpy(), h + 0.4 * (w @ deltas), atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("call, what", [
    (lambda bb, rows: bb(rows[:, 3:]), "got Tensor"),
    (lambda bb, rows: bb({"coord": rows[:, 3:6]}), "got dict"),
])
def test_the_backbone_hook_refuses_a_call_without_an_input_dict_holding_feat(call, what):
    host = _bare_host()
    rgbb.wrap(host)
    s = make_scene(50, seed=53)
    with pytest.raises(TypeError, match=f"input dict holding 'feat'.*{what}"):
        call(host.point_backbone, append_groups(s["rows"], s["groups"]))


def test_a_nan_outside_the_code_columns_is_the_hosts_matter_not_a_code_error(host, prompt):
    """Only a NaN in the 3 code columns of a non-padding row is refused; a NaN in the host's own columns (here xyz)
    passes the check and the host drops that row as it always does."""
    rgbb.wrap(host)
    s = make_scene(120, seed=54)
    rows = append_groups(s["rows"], s["groups"])
    broken = rows.clone()
    broken[7, 4] = float("nan")  # y of one point, its code intact
    with torch.no_grad():
        got = host(**prompt, point_clouds=broken[None], labels=prompt["input_ids"].clone())
        expected = host(**prompt, point_clouds=torch.cat([rows[:7], rows[8:]])[None], labels=prompt["input_ids"].clone())
    torch.testing.assert_close(got.logits, expected.logits, atol=0, rtol=0)
    bad_code = rows.clone()
    bad_code[7, -1] = float("nan")
    with pytest.raises(ValueError, match="1 rows have NaN in the code columns"):
        host(**prompt, point_clouds=bad_code[None])


def test_code_usage_reads_the_top_level_call_over_its_coloured_points():
    """``code_stem_share`` = RMS(code @ W_code^T) / RMS(stem(raw)) over the coloured points of the whole cloud (not
    of a class-filtered pass: with separate passes the last one holds a single group), ``code_stem_norm`` =
    ||W_code||_F; both recomputed here in numpy."""
    host = _bare_host()
    rgbb.wrap(host, rgbb.RGBBConfig(prototype_passes="separate"))
    _hand_set_plugin(host, seed=9)
    plugin = rgbb.get_plugin(host)
    s = make_scene(300, seed=55)
    rows = append_groups(s["rows"], s["groups"])
    with torch.no_grad():
        host.point_backbone(_inp(rows))
    stem = host.point_backbone.embedding.stem.linear
    w_code = plugin.code_stem.weight.detach().double().numpy()
    raw, codes = rows[:, 3:9].double().numpy(), rows[:, 9:].double().numpy()
    base = raw @ stem.weight.detach().double().numpy().T + stem.bias.detach().double().numpy()
    term = codes @ w_code.T
    coloured = (codes != 0).any(axis=1)
    expected = np.sqrt((term[coloured] ** 2).sum() / (base[coloured] ** 2).sum())
    usage = plugin.state.code_usage
    assert float(usage["code_stem_share"]) == pytest.approx(expected, rel=1e-5)
    assert float(usage["code_stem_norm"]) == pytest.approx(np.linalg.norm(w_code), rel=1e-6)
