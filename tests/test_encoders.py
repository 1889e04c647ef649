"""Tests of the pure-torch Sonata-like / Utonia-like encoders and their shared ops (models/point/)."""

from __future__ import annotations

import itertools

import pytest
import torch
import torch.nn as nn

from spatiallm_rgbb.models.point import (
    GridPooling,
    Point,
    SerializedAttention,
    apply_rope_3d,
    batch2offset,
    build_patch_layout,
    fourier_encode,
    kernel_offsets,
    morton_code,
    neighbor_pairs,
    offset2batch,
    serialization_code,
    serialize,
    submanifold_conv3d,
    submanifold_neighbors,
)
from spatiallm_rgbb.models.sonata_like import SonataLike, sonata_like_spatiallm11, sonata_like_tiny
from spatiallm_rgbb.models.utonia_like import UtoniaLike, utonia_like_base, utonia_like_tiny

GRID = 0.025  # metres per voxel


def room_cloud(n: int, seed: int = 0, size=(40, 30, 20), batch: int = 0) -> dict:
    """n distinct voxels on the floor and walls of a box room, shuffled; feat = xyz + rgb in [-1, 1]."""
    g = torch.Generator().manual_seed(seed)
    lx, ly, lz = size
    pts = []
    for fixed, val in ((2, 0), (0, 0), (0, lx - 1), (1, 0), (1, ly - 1)):
        ranges = [torch.arange(lx), torch.arange(ly), torch.arange(lz)]
        ranges[fixed] = torch.tensor([val])
        pts.append(torch.cartesian_prod(*ranges))
    pts = torch.unique(torch.cat(pts), dim=0)
    assert len(pts) >= n
    grid = pts[torch.randperm(len(pts), generator=g)[:n]]
    coord = grid.float() * GRID
    feat = torch.cat([coord, torch.rand(n, 3, generator=g) * 2 - 1], dim=1)
    return {
        "coord": coord,
        "grid_coord": grid.int(),
        "feat": feat,
        "batch": torch.full((n,), batch, dtype=torch.long),
    }


def concat_scenes(*scenes: dict) -> dict:
    out = {k: torch.cat([s[k] for s in scenes]) for k in ("coord", "grid_coord", "feat")}
    out["batch"] = torch.cat([torch.full((len(s["feat"]),), i, dtype=torch.long) for i, s in enumerate(scenes)])
    return out


def tokens(model: nn.Module, data: dict) -> torch.Tensor:
    out = model(data)
    return out if isinstance(out, torch.Tensor) else out.feat


MODELS = {
    "sonata": lambda **kw: sonata_like_tiny(**kw),
    "utonia": lambda **kw: utonia_like_tiny(**kw),
}


def expected_tokens(grid: torch.Tensor, batch: torch.Tensor, total_stride: int) -> int:
    keys = torch.cat([batch[:, None].long(), grid.long() // total_stride], dim=1)
    return len(torch.unique(keys, dim=0))


# ---------------------------------------------------------------------------------------------
# Point structure and serialization
# ---------------------------------------------------------------------------------------------


def test_point_copies_and_completes_batch_offset():
    d = {"feat": torch.zeros(5, 2), "batch": torch.tensor([0, 0, 1, 1, 1])}
    p = Point(d)
    assert p.offset.tolist() == [2, 5] and "offset" not in d  # shallow copy, caller dict untouched
    p.feat = torch.ones(5, 2)
    assert d["feat"].sum() == 0 and p["feat"].sum() == 10
    q = Point({"feat": torch.zeros(4, 2), "offset": torch.tensor([1, 4])})
    assert q.batch.tolist() == [0, 1, 1, 1]
    r = Point({"coord": torch.zeros(3, 3)})
    assert r.batch.tolist() == [0, 0, 0] and r.offset.tolist() == [3]
    assert offset2batch(batch2offset(torch.tensor([0, 1, 1, 2]))).tolist() == [0, 1, 1, 2]
    with pytest.raises(AttributeError, match="no key"):
        _ = r.missing


def test_morton_known_answers_and_z_trans():
    g = torch.tensor([[1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 1], [2, 0, 0], [3, 5, 6]])
    code = morton_code(g)
    # brute-force bit interleave: x -> bit 3i+2, y -> 3i+1, z -> 3i
    ref = [sum(((int(x) >> i) & 1) << (3 * i + 2) | ((int(y) >> i) & 1) << (3 * i + 1) | ((int(z) >> i) & 1) << (3 * i)
               for i in range(21)) for x, y, z in g.tolist()]
    assert code.tolist() == ref
    assert code[:5].tolist() == [4, 2, 1, 7, 32]
    big = torch.tensor([[2**20 + 3, 2**19, 12345]])
    x, y, z = big[0].tolist()
    assert morton_code(big).item() == sum(((x >> i) & 1) << (3 * i + 2) | ((y >> i) & 1) << (3 * i + 1) | ((z >> i) & 1) << (3 * i) for i in range(21))
    assert torch.equal(serialization_code(g, None, 3, "z-trans"), morton_code(g[:, [1, 0, 2]]))
    b = torch.tensor([0, 0, 1, 1, 2, 2])
    assert torch.equal(serialization_code(g, b, 3, "z") >> 9, b)
    with pytest.raises(ValueError, match="hilbert"):
        serialization_code(g, None, 3, "hilbert")


def test_serialize_groups_scenes_and_inverts():
    d = concat_scenes(room_cloud(50, seed=1), room_cloud(30, seed=2))
    p = serialize(Point(d), ("z", "z-trans"))
    assert p.serialized_order.shape == (2, 80)
    for order, inverse in zip(p.serialized_order, p.serialized_inverse):
        assert torch.equal(order[inverse], torch.arange(80))
        assert torch.equal(p.batch[order], torch.sort(p.batch).values)  # scenes contiguous, scene 0 first


# ---------------------------------------------------------------------------------------------
# Shared ops: sparse conv, pooling, patches, rotary
# ---------------------------------------------------------------------------------------------


def test_submanifold_conv_matches_brute_force():
    g = torch.Generator().manual_seed(3)
    n, cin, cout = 60, 4, 5
    grid = torch.randint(0, 4, (n, 3), generator=g)  # dense enough for neighbours and duplicate voxels
    batch = (torch.arange(n) >= 35).long()
    feat = torch.randn(n, cin, generator=g, dtype=torch.float64)
    weight = torch.randn(27, cin, cout, generator=g, dtype=torch.float64)
    bias = torch.randn(cout, generator=g, dtype=torch.float64)
    voxel_of_point, nbr = submanifold_neighbors(grid, batch, 3)
    out = submanifold_conv3d(feat, voxel_of_point, neighbor_pairs(nbr), weight, bias)
    offsets = kernel_offsets(3).tolist()
    ref = bias.expand(n, cout).clone()
    for i, j in itertools.product(range(n), range(n)):
        if batch[i] != batch[j]:
            continue
        diff = (grid[j] - grid[i]).tolist()
        if max(abs(v) for v in diff) <= 1:
            ref[i] += feat[j] @ weight[offsets.index(diff)]
    assert len(torch.unique(voxel_of_point)) < n  # duplicates were exercised
    torch.testing.assert_close(out, ref, rtol=1e-10, atol=1e-10)


def test_grid_pooling_4x4x4_block_to_2x2x2():
    torch.manual_seed(0)
    block = torch.cartesian_prod(torch.arange(4), torch.arange(4), torch.arange(4))
    grid = torch.cat([block, block + 10])  # scene 0 and scene 1 (offset block)
    batch = torch.cat([torch.zeros(64), torch.ones(64)]).long()
    perm = torch.randperm(128)
    grid, batch = grid[perm], batch[perm]
    order = torch.argsort(batch, stable=True)
    grid, batch = grid[order], batch[order]
    coord = grid.double() * GRID
    feat = torch.randn(128, 3, dtype=torch.float64)
    pool = GridPooling(3, 8, stride=2).double()
    point = serialize(Point(feat=feat, coord=coord, grid_coord=grid, batch=batch), ("z",))
    out = pool(point)
    assert out.feat.shape == (16, 8) and out.batch.tolist() == [0] * 8 + [1] * 8
    assert out.offset.tolist() == [8, 16]
    cells = torch.cartesian_prod(torch.arange(2), torch.arange(2), torch.arange(2))
    assert torch.equal(out.grid_coord, torch.cat([cells, cells + 5]))
    assert torch.equal(torch.bincount(out.pooling_inverse), torch.full((16,), 8))
    proj = pool.proj(feat)
    for v in range(16):
        members = out.pooling_inverse == v
        assert torch.equal(out.grid_coord[v], grid[members][0] // 2)
        torch.testing.assert_close(out.coord[v], coord[members].mean(0))
        expected = pool.act(pool.norm(proj[members].max(0).values))
        torch.testing.assert_close(out.feat[v], expected)
    assert out.serialized_order.shape == (1, 16)


def test_patch_layout_stays_in_scene_and_covers_every_token_once():
    counts = torch.tensor([130, 20, 64])
    starts = torch.cumsum(counts, 0) - counts
    for from_smallest in (False, True):
        groups = build_patch_layout(counts, 64, from_smallest)
        owned = torch.cat([g[2] for g in groups])
        assert torch.equal(torch.sort(owned).values, torch.arange(214))
        for k, idx, tok, row, slot in groups:
            assert idx.shape[1] == k
            scene = torch.bucketize(idx, torch.cumsum(counts, 0), right=True)
            assert torch.all(scene == scene[:, :1])  # a patch never spans two scenes
            assert torch.equal(idx[row, slot], tok)  # each token reads its own slot
        if not from_smallest:
            assert sorted(g[0] for g in groups) == [20, 64]
            k64 = next(g for g in groups if g[0] == 64)[1]
            assert k64[:, 0].tolist() == [0, 64, 130 - 64, 150]  # last patch = last K tokens of scene 0
        else:
            assert [g[0] for g in groups] == [20]
    assert starts.tolist() == [0, 130, 150]


def test_serialized_attention_matches_explicit_patch_softmax():
    torch.manual_seed(1)
    n, c, heads, k = 100, 8, 2, 32
    d = room_cloud(n, seed=4)
    point = serialize(Point(d), ("z",))
    attn = SerializedAttention(c, heads, k).double().eval()
    feat = torch.randn(n, c, dtype=torch.float64)
    out = attn(point, feat)
    order = point.serialized_order[0]
    qkv = attn.qkv(feat)[order].view(n, 3, heads, c // heads)
    ref_s = torch.zeros(n, c, dtype=torch.float64)
    n_patch = -(-n // k)
    for t in range(n):
        j = min(t // k, n_patch - 1)
        lo = min(j * k, n - k)
        q = qkv[t, 0]  # (H, d)
        keys, vals = qkv[lo : lo + k, 1], qkv[lo : lo + k, 2]  # (K, H, d)
        w = torch.softmax(torch.einsum("hd,khd->hk", q, keys) / (c // heads) ** 0.5, dim=-1)
        ref_s[t] = torch.einsum("hk,khd->hd", w, vals).reshape(c)
    ref = attn.proj(ref_s[point.serialized_inverse[0]])
    torch.testing.assert_close(out, ref)


def test_rope_translation_invariance_and_known_rotation():
    g = torch.Generator().manual_seed(5)
    q = torch.randn(7, 16, generator=g, dtype=torch.float64)
    k = torch.randn(7, 16, generator=g, dtype=torch.float64)
    pos = torch.rand(7, 3, generator=g, dtype=torch.float64) * 4
    shift = torch.tensor([1.3, -2.7, 0.4], dtype=torch.float64)
    s0 = apply_rope_3d(q, pos) @ apply_rope_3d(k, pos).T
    s1 = apply_rope_3d(q, pos + shift) @ apply_rope_3d(k, pos + shift).T
    torch.testing.assert_close(s0, s1, rtol=1e-5, atol=1e-5)
    assert not torch.allclose(s0, q @ k.T)  # the positions do matter
    torch.testing.assert_close(apply_rope_3d(q, torch.zeros_like(pos)), q)
    # head dim 16 -> 4 channels per axis, pairs (0, 2), (1, 3) for x; y block starts at 4
    e = torch.zeros(1, 16, dtype=torch.float64)
    e[0, 4] = 1.0
    unit = 0.025
    p = torch.tensor([[0.0, unit * torch.pi / 2, 0.0]], dtype=torch.float64)
    r = apply_rope_3d(e, p, unit=unit)
    expected = torch.zeros(1, 16, dtype=torch.float64)
    expected[0, 6] = 1.0  # highest-frequency pair of the y block rotated by 90 degrees
    torch.testing.assert_close(r, expected, rtol=0, atol=1e-12)


def test_fourier_encode_layout():
    v = torch.tensor([[0.5, 0.25, 0.0]])
    enc = fourier_encode(v, num_bands=10, sample_rate=60)
    assert enc.shape == (1, 63)
    torch.testing.assert_close(enc[0, :3], v[0])
    torch.testing.assert_close(enc[0, 3:6], torch.sin(torch.pi * v[0]))  # band 0: f = pi
    torch.testing.assert_close(enc[0, 6:9], torch.cos(torch.pi * v[0]))
    torch.testing.assert_close(enc[0, -3:], torch.cos(30 * torch.pi * v[0]))  # last band: f = 30 pi


# ---------------------------------------------------------------------------------------------
# Encoders
# ---------------------------------------------------------------------------------------------


def test_sonata_output_shape_and_structure():
    model = sonata_like_tiny().eval()
    d = room_cloud(300, seed=6)
    out = model(d)
    assert isinstance(out, torch.Tensor) and out.dtype == torch.float32
    assert out.shape == (expected_tokens(d["grid_coord"], d["batch"], 4), 64)
    assert isinstance(model.embedding.stem.linear, nn.Linear)
    assert (model.embedding.stem.linear.in_features, model.embedding.stem.linear.out_features) == (6, 16)
    assert isinstance(model.embedding.stem.norm, nn.LayerNorm) and isinstance(model.embedding.stem.act, nn.GELU)
    assert [n for n, _ in model.enc.named_children()] == ["enc0", "enc1", "enc2"]
    assert model.input_proj.in_features == 64 + 63 and model.reduced_grid_size == 320
    assert "grid_coord" in d and set(d) == {"coord", "grid_coord", "feat", "batch"}  # input not mutated


def test_utonia_returns_point_with_pooled_fields():
    model = utonia_like_tiny().eval()
    d = concat_scenes(room_cloud(200, seed=7), room_cloud(90, seed=8))
    out = model(d)
    assert isinstance(out, Point)
    n_tok = expected_tokens(d["grid_coord"], d["batch"], 4)
    assert out.feat.shape == (n_tok, 64) and out.coord.shape == (n_tok, 3) and out.grid_coord.shape == (n_tok, 3)
    assert torch.equal(out.batch, torch.sort(out.batch).values) and out.batch.unique().tolist() == [0, 1]
    assert torch.equal(out.offset, torch.cumsum(torch.bincount(out.batch), 0))
    assert out.sparse_conv_feat.features is out.feat
    assert isinstance(model.embedding.stem.linear, nn.Linear) and model.embedding.stem.linear.in_features == 6
    assert not hasattr(model, "input_proj")


@pytest.mark.parametrize("name", ["sonata", "utonia"])
def test_stem_hook_fires_once_per_forward(name):
    model = MODELS[name]().eval()
    calls = []
    handle = model.embedding.stem.linear.register_forward_hook(
        lambda mod, inp, out: calls.append((tuple(inp[0].shape), tuple(out.shape)))
    )
    d = room_cloud(150, seed=9)
    model(d)
    model(d)
    handle.remove()
    assert calls == [((150, 6), (150, 16))] * 2


@pytest.mark.parametrize("name", ["sonata", "utonia"])
def test_batching_invariance_default_rule(name):
    torch.manual_seed(0)
    model = MODELS[name]().eval()
    a, b = room_cloud(400, seed=10), room_cloud(40, seed=11)
    with torch.no_grad():
        ta, tb = tokens(model, a), tokens(model, b)
        both = tokens(model, concat_scenes(a, b))
    assert both.shape[0] == ta.shape[0] + tb.shape[0]
    torch.testing.assert_close(both[: ta.shape[0]], ta, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(both[ta.shape[0] :], tb, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("name", ["sonata", "utonia"])
def test_upstream_patch_rule_changes_larger_scene(name):
    torch.manual_seed(0)
    model = MODELS[name](patch_size_from_smallest_cloud=True).eval()
    a, b = room_cloud(400, seed=10), room_cloud(40, seed=11)  # 40 < patch 64 < 400
    with torch.no_grad():
        ta, tb = tokens(model, a), tokens(model, b)
        both = tokens(model, concat_scenes(a, b))
    assert (both[: ta.shape[0]] - ta).abs().max() > 1e-3  # the larger scene used patch 40, not 64
    torch.testing.assert_close(both[ta.shape[0] :], tb, rtol=1e-5, atol=1e-5)  # the smallest is unchanged


@pytest.mark.parametrize("name", ["sonata", "utonia"])
def test_one_and_two_point_clouds(name):
    model = MODELS[name]().eval()
    for n in (1, 2):
        d = room_cloud(n, seed=12)
        d["grid_coord"] = torch.tensor([[5, 5, 5], [4, 4, 5]][:n], dtype=torch.int32)  # same stride-4 cell
        d["coord"] = d["grid_coord"].float() * GRID
        out = tokens(model, d)
        assert out.shape == (1, 64) and torch.isfinite(out).all()


@pytest.mark.parametrize("name", ["sonata", "utonia"])
def test_empty_cloud_raises(name):
    model = MODELS[name]()
    d = {
        "coord": torch.zeros(0, 3),
        "grid_coord": torch.zeros(0, 3, dtype=torch.int32),
        "feat": torch.zeros(0, 6),
        "batch": torch.zeros(0, dtype=torch.long),
    }
    with pytest.raises(ValueError, match="0 points"):
        model(d)


def test_bad_inputs_raise_clear_errors():
    model = sonata_like_tiny()
    d = room_cloud(20, seed=13)
    with pytest.raises(ValueError, match="non-decreasing"):
        model({**d, "batch": torch.tensor([1] * 10 + [0] * 10)})
    with pytest.raises(ValueError, match="offset"):
        model({**d, "offset": torch.tensor([7])})
    with pytest.raises(ValueError, match=">= 0"):
        model({**d, "grid_coord": d["grid_coord"] - 3})
    with pytest.raises(ValueError, match="0 points"):
        model({**d, "batch": torch.tensor([0] * 10 + [2] * 10)})
    with pytest.raises(ValueError, match="coord"):
        model({k: v for k, v in d.items() if k != "coord"})
    with pytest.raises(ValueError, match="encoder only"):
        SonataLike(enc_mode=False)
    with pytest.raises(ValueError, match="head dim"):
        UtoniaLike(enc_channels=(8, 16, 32), enc_num_head=(2, 4, 8))


@pytest.mark.parametrize("name", ["sonata", "utonia"])
def test_gradient_reaches_every_parameter(name):
    torch.manual_seed(0)
    model = MODELS[name]().train()
    d = concat_scenes(room_cloud(250, seed=14), room_cloud(120, seed=15))
    out = tokens(model, d)
    (out * torch.randn_like(out)).sum().backward()
    missing = [n for n, p in model.named_parameters() if p.grad is None or not torch.any(p.grad != 0)]
    assert missing == []
    assert all(torch.isfinite(p.grad).all() for p in model.parameters())


@pytest.mark.parametrize("name", ["sonata", "utonia"])
def test_eval_is_deterministic_and_rng_untouched(name):
    model = MODELS[name]().eval()
    d = room_cloud(200, seed=16)
    state = torch.get_rng_state()
    with torch.no_grad():
        o1, o2 = tokens(model, d), tokens(model, d)
    assert torch.equal(o1, o2)
    assert torch.equal(torch.get_rng_state(), state)


@pytest.mark.parametrize("name", ["sonata", "utonia"])
def test_shuffle_orders_consumes_rng(name):
    model = MODELS[name](shuffle_orders=True).eval()
    d = room_cloud(200, seed=16)
    state = torch.get_rng_state()
    with torch.no_grad():
        tokens(model, d)
    assert not torch.equal(torch.get_rng_state(), state)
    # same RNG state -> same shuffled orders -> same output
    torch.set_rng_state(state)
    with torch.no_grad():
        o1 = tokens(model, d)
    torch.set_rng_state(state)
    with torch.no_grad():
        o2 = tokens(model, d)
    assert torch.equal(o1, o2)


def test_drop_path_is_stochastic_only_in_train():
    model = sonata_like_tiny(drop_path=0.5)
    d = room_cloud(200, seed=17)
    with torch.no_grad():
        model.train()
        assert not torch.equal(model(d), model(d))
        model.eval()
        assert torch.equal(model(d), model(d))


def test_utonia_translation_invariance_of_coord():
    model = utonia_like_tiny().eval()
    d = room_cloud(300, seed=18)
    moved = {**d, "coord": d["coord"] + torch.tensor([3.0, -2.0, 1.5])}
    with torch.no_grad():
        a, b = model(d), model(moved)
    torch.testing.assert_close(a.feat, b.feat, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(b.coord - a.coord, torch.tensor([3.0, -2.0, 1.5]).expand_as(a.coord), rtol=0, atol=1e-5)
    rotated = {**d, "coord": d["coord"][:, [1, 0, 2]]}  # rope does see the metric coordinates
    with torch.no_grad():
        c = model(rotated)
    assert (c.feat - a.feat).abs().max() > 1e-3


@pytest.mark.parametrize("factory", [sonata_like_spatiallm11, utonia_like_base])
def test_big_presets_run_small_forward(factory):
    torch.manual_seed(0)
    model = factory().eval()
    assert model.embedding.stem.linear.in_features == 6
    assert model.enc_channels == (48, 96, 192, 384, 512) and len(model.enc) == 5
    assert len(model.enc.enc3) == 13  # down + 12 blocks
    d = room_cloud(120, seed=19)
    with torch.no_grad():
        out = tokens(model, d)
    assert out.shape == (expected_tokens(d["grid_coord"], d["batch"], 16), 512)
    assert torch.isfinite(out).all()
