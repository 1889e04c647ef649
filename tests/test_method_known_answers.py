"""Known answers for every term of the method (method.md sections 1-4), each computed independently in the test.

The expected values come from hand-written numbers or a few lines of numpy (float64) below, never from the code
under test: the code table, the stem's code term, mean pooling, the point budget, each delta's channel block, the
router, the residual with its sign and ``alpha``, the ratio head's summary, the ratio KL with its direction, the
budget on the scene-MEAN routing, the entropy, the loss assembly and the micro-batch share. The router's weights
are set by hand so that it routes non-uniformly (an untrained router is uniform, where the per-token and the
scene-mean budget agree); each such test first checks that the wrong forms it guards against give other numbers.
"""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from torch import nn

from spatiallm_rgbb.codes import (
    append_codes,
    append_groups,
    code_violations,
    codes_to_groups,
    group_counts,
    groups_to_codes,
)
from spatiallm_rgbb.method import (
    SceneStats,
    SemanticShift,
    budget_mask,
    channel_blocks,
    code_stem_term,
    mean_pool,
    micro_batch_share,
    regularized_loss,
    regularizer_terms,
)

# ------------------------------------------------------------------------------------- numpy reference math
_erf = np.vectorize(math.erf)


def np_gelu(x):
    return 0.5 * x * (1.0 + _erf(x / math.sqrt(2.0)))


def np_softplus(x):
    return np.log1p(np.exp(x))


def np_softmax(x):
    e = np.exp(x - x.max(axis=-1, keepdims=True))
    return e / e.sum(axis=-1, keepdims=True)


def np_mlp(seq: nn.Sequential, x):
    """Linear-GELU-Linear in float64 from the module's (hand-set) weights."""
    w1, b1 = seq[0].weight.detach().double().numpy(), seq[0].bias.detach().double().numpy()
    w2, b2 = seq[2].weight.detach().double().numpy(), seq[2].bias.detach().double().numpy()
    return np_gelu(x @ w1.T + b1) @ w2.T + b2


def set_mlp(seq: nn.Sequential, seed: int, scale: float = 1.0) -> None:
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for layer in (seq[0], seq[2]):
            layer.weight.copy_(torch.randn(layer.weight.shape, generator=g) * scale)
            layer.bias.copy_(torch.randn(layer.bias.shape, generator=g) * scale)


def hand_set_shift(width: int = 7, seed: int = 0) -> SemanticShift:
    """A shift whose every MLP (deltas, router, ratio head) has seeded non-zero weights; the router routes
    non-uniformly (its last layer is not the zero initialisation)."""
    shift = SemanticShift(width, delta_hidden=5, router_hidden=6, aux_hidden=4)
    for k, mlp in enumerate(shift.deltas):
        set_mlp(mlp, seed + 10 + k)
    set_mlp(shift.router, seed + 20, scale=1.5)
    set_mlp(shift.ratio_head, seed + 30)
    return shift


def np_deltas(shift: SemanticShift, prototypes, present, blocks):
    """(3, C) deltas: row k = softplus(phi_k(p_k)) on block k, zeros elsewhere and for absent groups."""
    width = prototypes.shape[1]
    out = np.zeros((3, width))
    for k, (start, stop) in enumerate(blocks):
        if present[k]:
            out[k, start:stop] = np_softplus(np_mlp(shift.deltas[k], prototypes[k]))
    return out


# ------------------------------------------------------------------------------------------------ code table
TABLE = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], dtype=np.float32)  # other, furniture, wall, opening


@pytest.mark.parametrize("intensity", [1.0, 0.5, 0.25])
def test_each_group_gets_its_exact_colour_through_numpy_and_torch(intensity):
    groups = [3, 0, 2, 1, 1, 0, 3]
    expected = TABLE[groups] * intensity
    got_np = groups_to_codes(np.array(groups), intensity=intensity)
    assert got_np.dtype == np.float32 and np.array_equal(got_np, expected)
    got_t = groups_to_codes(torch.tensor(groups), intensity=intensity)
    assert got_t.dtype == torch.float32 and torch.equal(got_t, torch.from_numpy(expected))
    # integral float ids (e.g. read from a PLY float column) take the same table
    assert np.array_equal(groups_to_codes(np.array(groups, dtype=np.float64), intensity=intensity), expected)
    # and back: active channel + 1, black -> 0, any intensity
    assert np.array_equal(codes_to_groups(expected), np.array(groups))
    assert torch.equal(codes_to_groups(torch.from_numpy(expected)), torch.tensor(groups))


def test_float_group_ids_must_be_integral_everywhere():
    with pytest.raises(ValueError, match="group ids must be integers"):
        groups_to_codes(np.array([1.0, 1.5, 2.0]))  # one non-integral id among integral ones
    with pytest.raises(ValueError, match="group ids must be integers"):
        groups_to_codes(np.array([0.5]))
    assert groups_to_codes(np.array([], dtype=np.float64)).shape == (0, 3)


def test_group_counts_and_code_violations_count_by_hand():
    codes = np.array([[1, 0, 0], [0, 0.5, 0], [0, 0, 1], [0, 0, 0.25], [0, 0, 0]], dtype=np.float32)
    assert np.array_equal(group_counts(codes), [1, 1, 2])
    assert torch.equal(group_counts(torch.from_numpy(codes)), torch.tensor([1, 1, 2]))
    bad = np.array([[1, 1, 0], [-0.5, 0, 0], [0, 1.5, 0], [np.nan, 0, 0], [0, 0, 1], [2, 3, 0]], dtype=np.float32)
    expected = {"nan": 1, "negative": 1, "above_one": 2, "multi_channel": 2}
    assert code_violations(bad) == expected
    assert code_violations(torch.from_numpy(bad)) == expected


def test_append_groups_puts_the_code_in_the_last_three_columns():
    rows = np.arange(2 * 3 * 9, dtype=np.float32).reshape(2, 3, 9)
    rows[1, 2] = np.nan  # a padding row
    groups = np.array([[1, 2, 3], [0, 3, 1]])
    out = append_groups(rows, groups, intensity=0.5)
    assert out.shape == (2, 3, 12) and np.array_equal(out[..., :9][~np.isnan(rows)], rows[~np.isnan(rows)])
    assert np.array_equal(out[0, :, 9:], 0.5 * TABLE[[1, 2, 3]])
    assert np.array_equal(out[1, :2, 9:], 0.5 * TABLE[[0, 3]])
    assert np.isnan(out[1, 2]).all()
    t = append_codes(torch.from_numpy(rows), torch.from_numpy(0.5 * TABLE[groups]))
    assert torch.equal(torch.nan_to_num(t, nan=-1.0), torch.from_numpy(np.nan_to_num(out, nan=-1.0)))


# ------------------------------------------------------------------------------------------------ code term
def test_code_stem_term_is_code_times_w_code_transposed():
    codes = torch.tensor([[1.0, 0, 0], [0, 0.5, 0], [0, 0, 0.25], [0, 0, 0]])
    weight = torch.tensor([[1.0, 2.0, 3.0], [-1.0, 4.0, 8.0]])  # (stem width 2, 3)
    expected = torch.tensor([[1.0, -1.0], [1.0, 2.0], [0.75, 2.0], [0.0, 0.0]])
    like = torch.zeros(1, dtype=torch.float64)
    got = code_stem_term(codes, weight, like)
    assert got.dtype == torch.float64
    torch.testing.assert_close(got, expected.double(), atol=0, rtol=0)


def test_code_term_share_is_the_rms_ratio_over_the_coloured_points():
    from spatiallm_rgbb.method import code_term_share

    term = torch.tensor([[3.0, 4.0], [100.0, 100.0], [0.0, 1.0]])
    base = torch.tensor([[1.0, 1.0], [7.0, 7.0], [2.0, 2.0]])
    codes = torch.tensor([[1.0, 0, 0], [0, 0, 0], [0, 0, 0.5]])  # the black middle row does not count
    # sqrt((9 + 16 + 0 + 1) / (1 + 1 + 4 + 4)) = sqrt(2.6)
    assert float(code_term_share(term, base, codes)) == pytest.approx(math.sqrt(2.6), rel=1e-6)
    assert float(code_term_share(term, base, torch.zeros(3, 3))) == 0.0
    assert float(code_term_share(term, torch.zeros(3, 2), codes)) == pytest.approx(math.sqrt(26 / 1e-24), rel=1e-5)


# ------------------------------------------------------------------------------------------------ prototypes
def test_mean_pool_averages_each_subset_and_leaves_empty_ones_zero():
    feats = torch.tensor([[1.0, 2.0], [3.0, 4.0], [5.0, 6.0], [10.0, -10.0], [0.0, 1.0], [7.0, 8.0]])
    which = torch.tensor([0, 0, 2, 2, 2, 3])  # sizes 2, 0, 3, 1
    got = mean_pool(feats, which, 5)
    expected = torch.tensor([[2.0, 3.0], [0.0, 0.0], [5.0, -1.0], [7.0, 8.0], [0.0, 0.0]])
    torch.testing.assert_close(got, expected, atol=1e-6, rtol=0)


def test_budget_mask_keeps_exactly_budget_points_of_the_subset():
    mask = torch.zeros(20, dtype=torch.bool)
    mask[[1, 4, 5, 9, 11, 12, 17]] = True
    assert budget_mask(mask, None, 0) is mask
    assert torch.equal(budget_mask(mask, 7, 0), mask)  # at the budget: unchanged
    kept = budget_mask(mask, 3, seed=5)
    assert int(kept.sum()) == 3 and not bool((kept & ~mask).any())
    assert torch.equal(kept, budget_mask(mask, 3, seed=5))  # seeded
    # the documented choice: a permutation of the subset's points seeded by seed + the subset's size
    index = torch.tensor([1, 4, 5, 9, 11, 12, 17])
    chosen = index[torch.randperm(7, generator=torch.Generator().manual_seed(5 + 7))[:3]]
    assert kept.nonzero(as_tuple=True)[0].tolist() == sorted(chosen.tolist())
    assert any(not torch.equal(kept, budget_mask(mask, 3, seed=s)) for s in range(6, 12))


@pytest.mark.parametrize("width, expected", [(7, [(0, 3), (3, 5), (5, 7)]), (8, [(0, 3), (3, 6), (6, 8)]),
                                             (9, [(0, 3), (3, 6), (6, 9)]), (3, [(0, 1), (1, 2), (2, 3)])])
def test_channel_blocks_known_splits(width, expected):
    assert [(b.start, b.stop) for b in channel_blocks(width)] == expected


# ------------------------------------------------------------------------------------------------ the shift
def _scene(width=7, n=6, seed=1):
    g = torch.Generator().manual_seed(seed)
    tokens = torch.randn(n, width, generator=g)
    prototypes = torch.randn(3, width, generator=g)
    return tokens, prototypes


@pytest.mark.parametrize("present", [(True, True, True), (True, False, True), (False, True, False)])
def test_each_delta_lives_on_its_own_channel_block_with_its_own_mlp(present):
    width = 7
    shift = hand_set_shift(width)
    tokens, prototypes = _scene(width)
    result = shift(tokens, prototypes, torch.tensor(present), alpha=0.25)
    blocks = [(0, 3), (3, 5), (5, 7)]  # by hand: 7 = 3 + 2 + 2
    expected = np_deltas(shift, prototypes.double().numpy(), present, blocks)
    np.testing.assert_allclose(result.deltas.detach().double().numpy(), expected, atol=1e-6, rtol=1e-5)


def test_router_residual_sign_and_alpha():
    width = 7
    shift = hand_set_shift(width)
    tokens, prototypes = _scene(width, n=9)
    present = (True, True, True)
    h = tokens.double().numpy()
    w = np_softmax(np_mlp(shift.router, h))
    assert w.std(axis=0).max() > 0.1  # the hand-set router routes non-uniformly, token by token
    deltas = np_deltas(shift, prototypes.double().numpy(), present, [(0, 3), (3, 5), (5, 7)])
    for alpha in (0.25, 0.0, 0.7):
        result = shift(tokens, prototypes, torch.tensor(present), alpha=alpha)
        scale = alpha
        np.testing.assert_allclose(result.weights.detach().double().numpy(), w, atol=1e-6, rtol=1e-5)
        expected = h + scale * (w @ deltas)
        np.testing.assert_allclose(result.tokens.detach().double().numpy(), expected, atol=1e-5, rtol=1e-5)
    # the shift moves tokens up (softplus deltas > 0, weights > 0): the sign is +
    moved = shift(tokens, prototypes, torch.tensor(present), alpha=1.0).tokens.detach() - tokens
    assert bool((moved >= 0).all()) and float(moved.sum()) > 1.0


def test_ratio_head_reads_block_means_then_block_norms():
    width = 7
    shift = hand_set_shift(width)
    tokens, prototypes = _scene(width)
    present = (True, False, True)
    deltas = np_deltas(shift, prototypes.double().numpy(), present, [(0, 3), (3, 5), (5, 7)])
    own = [deltas[0, 0:3], deltas[1, 3:5], deltas[2, 5:7]]
    summary = np.array([d.mean() for d in own] + [np.linalg.norm(d) for d in own])
    assert summary[1] == 0.0 and summary[4] == 0.0  # the absent wall group
    expected = np_mlp(shift.ratio_head, summary)
    result = shift(tokens, prototypes, torch.tensor(present), alpha=0.25)
    np.testing.assert_allclose(result.ratio_logits.detach().double().numpy(), expected, atol=1e-6, rtol=1e-5)


# ------------------------------------------------------------------------------------------------ regularizers
EPS = 1e-6


def _np_terms(scenes, eps=EPS):
    """The regularizers by hand: KL(p_gt || p_hat), ||mean_tokens(w) - p_gt||^2 over foreground scenes; entropy
    mean over tokens and scenes."""
    ratios, budgets, ents = [], [], []
    for counts, w, logits in scenes:
        w = np.asarray(w, dtype=np.float64)
        ents.append(np.mean(-(w * np.log(w + eps)).sum(axis=1)))
        total = sum(counts)
        if total == 0:
            continue
        p = np.asarray(counts, dtype=np.float64) / total
        q = np_softmax(np.asarray(logits, dtype=np.float64))
        ratios.append(sum(pk * math.log(pk / qk) for pk, qk in zip(p, q) if pk > 0))
        budgets.append(((w.mean(axis=0) - p) ** 2).sum())
    return np.mean(ratios), np.mean(budgets), np.mean(ents)


SCENES = [
    # counts (furniture, wall, opening), per-token router weights (rows on the simplex), ratio logits
    ([2, 1, 1], [[0.7, 0.2, 0.1], [0.1, 0.8, 0.1], [0.2, 0.2, 0.6]], [0.5, -1.0, 2.0]),
    ([0, 0, 0], [[0.5, 0.25, 0.25], [0.9, 0.05, 0.05]], [1.0, 0.0, 0.0]),  # no foreground
    ([0, 3, 1], [[0.05, 0.9, 0.05], [0.3, 0.3, 0.4]], [-0.5, 1.5, 0.0]),  # an empty furniture group
]


def _stats(scenes):
    return [SceneStats(torch.tensor(c, dtype=torch.float32), torch.tensor(w), torch.tensor(g)) for c, w, g in scenes]


def test_regularizer_terms_known_answer_with_non_uniform_routing():
    ratio, budget, ent = _np_terms(SCENES)
    # the forms this guards against give other numbers here (uniform routing would not tell them apart)
    per_token_budget = np.mean([np.mean(((np.array(w) - np.array(c) / sum(c)) ** 2).sum(axis=1))
                                for c, w, _ in SCENES if sum(c)])
    reversed_kl = np.mean([sum(qk * math.log(qk / max(pk, 1e-12)) for pk, qk in zip(np.array(c) / sum(c), np_softmax(np.array(g))))
                           for c, _, g in SCENES if sum(c)])
    assert abs(per_token_budget - budget) > 0.05 and abs(reversed_kl - ratio) > 0.05
    terms = regularizer_terms(_stats(SCENES), EPS)
    assert float(terms["ratio"]) == pytest.approx(ratio, rel=1e-5)
    assert float(terms["budget"]) == pytest.approx(budget, rel=1e-5)
    assert float(terms["entropy"]) == pytest.approx(ent, rel=1e-5)
    mass = np.mean([np.mean(np.array(w), axis=0) for _, w, _ in SCENES], axis=0)
    np.testing.assert_allclose(terms["routing_mass"].numpy(), mass, rtol=1e-5)
    assert float(terms["scenes"]) == 3 and float(terms["foreground_scenes"]) == 2


def test_ratio_kl_by_hand_on_one_scene():
    # p_gt = (1/2, 1/4, 1/4), p_hat = softmax(0, ln 2, ln 4) = (1/7, 2/7, 4/7):
    # KL(p_gt || p_hat) = 1/2 ln(7/2) + 1/4 ln(7/8) + 1/4 ln(7/16) = 0.3863; KL(p_hat || p_gt) = 0.3316
    stats = _stats([([2, 1, 1], [[1 / 3, 1 / 3, 1 / 3]], [0.0, math.log(2), math.log(4)])])
    expected = 0.5 * math.log(3.5) + 0.25 * math.log(7 / 8) + 0.25 * math.log(7 / 16)
    reverse = (1 / 7) * math.log((1 / 7) / 0.5) + (2 / 7) * math.log((2 / 7) / 0.25) + (4 / 7) * math.log((4 / 7) / 0.25)
    assert abs(expected - reverse) > 0.05
    terms = regularizer_terms(stats, EPS)
    assert float(terms["ratio"]) == pytest.approx(expected, rel=1e-6)
    # uniform routing against p_gt (1/2, 1/4, 1/4): (1/6)^2 + 2 (1/12)^2 = 1/24; entropy ln 3 (eps aside)
    assert float(terms["budget"]) == pytest.approx(1 / 24, rel=1e-6)
    assert float(terms["entropy"]) == pytest.approx(math.log(3), rel=1e-5)


def test_no_scene_gives_no_terms_and_background_only_gives_zero_ratio_and_budget():
    assert regularizer_terms([], EPS) is None
    terms = regularizer_terms(_stats([SCENES[1]]), EPS)
    assert float(terms["ratio"]) == 0.0 and float(terms["budget"]) == 0.0
    assert float(terms["foreground_scenes"]) == 0
    w = np.array(SCENES[1][1])
    assert float(terms["entropy"]) == pytest.approx(np.mean(-(w * np.log(w + EPS)).sum(axis=1)), rel=1e-6)


def test_eps_enters_the_entropy_log():
    stats = _stats([([1, 0, 0], [[1.0, 0.0, 0.0]], [0.0, 0.0, 0.0])])
    # H = -(1 * ln(1 + eps) + 0 + 0)
    assert float(regularizer_terms(stats, 0.5)["entropy"]) == pytest.approx(-math.log(1.5), rel=1e-6)


def test_regularized_loss_adds_ratio_and_budget_and_subtracts_entropy():
    terms = {"ratio": torch.tensor(2.0), "budget": torch.tensor(3.0), "entropy": torch.tensor(5.0)}
    config = SimpleNamespace(lambda_ratio=0.1, lambda_budget=0.01, lambda_entropy=0.001)
    loss = torch.tensor(1.0, dtype=torch.float64)
    extra = 0.1 * 2.0 + 0.01 * 3.0 - 0.001 * 5.0  # 0.225
    got = regularized_loss(loss, terms, config)
    assert got.dtype == torch.float64 and float(got) == pytest.approx(1.0 + extra, rel=1e-7)
    assert float(regularized_loss(loss, terms, config, share=0.25)) == pytest.approx(1.0 + 0.25 * extra, rel=1e-7)
    assert float(regularized_loss(loss, terms, config, share=torch.tensor(0.5))) == pytest.approx(1.0 + 0.5 * extra, rel=1e-7)


def test_micro_batch_share_counts_shifted_label_tokens():
    labels = torch.tensor([[5, -100, 7, 8], [-100, -100, 9, -100]])  # after the shift: [-100,7,8] and [-100,9,-100]
    assert micro_batch_share(labels, None) == 1.0
    assert float(micro_batch_share(labels, 12)) == pytest.approx(3 / 12)
    assert float(micro_batch_share(labels, torch.tensor(6))) == pytest.approx(3 / 6)
