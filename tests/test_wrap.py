"""The plugin core's invariants (issue 2): black == unwrapped, colour changes tokens, clean unwrap, generate."""

from __future__ import annotations

import pytest
import torch

import spatiallm_rgbb as rgbb
from spatiallm_rgbb.codes import append_groups
from scenes import make_scene


def _logits(model, prompt, rows):
    with torch.no_grad():
        return model(**prompt, point_clouds=rows[None]).logits


def _hook_counts(model):
    counts = {}
    for name, m in model.named_modules():
        counts[name] = tuple(
            len(getattr(m, attr))
            for attr in (
                "_forward_hooks",
                "_forward_pre_hooks",
                "_forward_hooks_with_kwargs",
                "_forward_pre_hooks_with_kwargs",
                "_forward_hooks_always_called",
                "_backward_hooks",
            )
        )
    return counts


def test_all_black_input_gives_the_unwrapped_logits_and_tokens(host, prompt, scene):
    rows = scene["rows"]
    before = _logits(host, prompt, rows)
    gen_before = host.generate(**prompt, point_clouds=rows[None], max_new_tokens=6, do_sample=False)
    rgbb.wrap(host)
    no_columns = _logits(host, prompt, rows)
    black = append_groups(rows, torch.zeros(rows.shape[0], dtype=torch.long))
    zero_columns = _logits(host, prompt, black)
    torch.testing.assert_close(no_columns, before, atol=1e-5, rtol=0)
    torch.testing.assert_close(zero_columns, before, atol=1e-5, rtol=0)
    gen_after = host.generate(**prompt, point_clouds=black[None], max_new_tokens=6, do_sample=False)
    assert torch.equal(gen_before, gen_after)


def test_coloured_input_changes_projector_tokens_and_gradients_reach_every_plugin_part(host, prompt, scene):
    seen = []
    host.point_proj.register_forward_hook(lambda m, a, o: seen.append(a[0].detach().clone()))
    rgbb.wrap(host)
    black = append_groups(scene["rows"], torch.zeros_like(scene["groups"]))
    coloured = append_groups(scene["rows"], scene["groups"])
    _logits(host, prompt, black)
    _logits(host, prompt, coloured)
    assert seen[0].shape == seen[1].shape
    assert (seen[0] - seen[1]).abs().max() > 1e-4

    host.train()
    out = host(**prompt, point_clouds=coloured[None], labels=prompt["input_ids"].clone())
    out.loss.backward()
    plugin = rgbb.get_plugin(host)
    grads = {n: p.grad for n, p in plugin.named_parameters()}
    assert grads["code_stem.weight"] is not None and grads["code_stem.weight"].abs().sum() > 0
    for part in ("shift.deltas.0", "shift.deltas.1", "shift.deltas.2", "shift.router", "shift.ratio_head"):
        assert any(g is not None and g.abs().sum() > 0 for n, g in grads.items() if n.startswith(part)), part


def test_unwrap_removes_every_hook_and_restores_state_and_logits(host, prompt, scene):
    hooks_before = _hook_counts(host)
    state_before = {k: v.clone() for k, v in host.state_dict().items()}
    logits_before = _logits(host, prompt, scene["rows"])
    rgbb.wrap(host)
    assert _hook_counts(host) != hooks_before
    _logits(host, prompt, append_groups(scene["rows"], scene["groups"]))
    assert "forward" in host.__dict__  # the loss hook wraps forward (accelerate-style)
    rgbb.unwrap(host)
    assert not hasattr(host, "rgbb")
    assert "forward" not in host.__dict__  # the class's forward again
    assert _hook_counts(host) == hooks_before
    state_after = host.state_dict()
    assert list(state_after) == list(state_before)
    for k, v in state_before.items():
        assert state_after[k].shape == v.shape and torch.equal(state_after[k], v), k
    torch.testing.assert_close(_logits(host, prompt, scene["rows"]), logits_before, atol=0, rtol=0)
    with pytest.raises(ValueError, match="not wrapped"):
        rgbb.unwrap(host)


def test_loss_hook_fires_when_a_library_calls_forward_directly(host, prompt, scene):
    """peft < 0.14 tuners call ``model.forward(...)``, bypassing module hooks; the regularizers must still apply."""
    import inspect

    rgbb.wrap(host, rgbb.RGBBConfig(lambda_ratio=1.0))
    assert "point_clouds" in inspect.signature(host.forward).parameters  # Trainer / generate read the signature
    rows = append_groups(scene["rows"], scene["groups"])[None]
    host.train()
    out = host.forward(**prompt, point_clouds=rows, labels=prompt["input_ids"].clone())
    terms = rgbb.last_loss_terms(host)
    assert float(out.loss) != float(terms["loss_ar"]) and "loss_ratio" in terms


def test_a_deep_copy_of_a_wrapped_model_runs_its_own_plugin(host, prompt, scene):
    import copy

    rgbb.wrap(host)
    twin = copy.deepcopy(host)
    with torch.no_grad():
        rgbb.get_plugin(twin).code_stem.weight.normal_()  # (a constant would vanish in the stem LayerNorm)
    rows = append_groups(scene["rows"], scene["groups"])
    a, b = _logits(host, prompt, rows), _logits(twin, prompt, rows)
    assert (a - b).abs().max() > 1e-4  # the twin's forward used the twin's (changed) plugin
    host.train(), twin.train()
    twin(**prompt, point_clouds=rows[None], labels=prompt["input_ids"].clone())
    assert rgbb.last_loss_terms(twin) and not rgbb.last_loss_terms(host)
    rgbb.unwrap(twin)
    assert "forward" not in twin.__dict__ and rgbb.is_wrapped(host)


def test_wrap_twice_raises_and_wrap_returns_the_same_object(host):
    assert rgbb.wrap(host) is host
    with pytest.raises(ValueError, match="already wrapped"):
        rgbb.wrap(host)


def test_wrap_leaves_host_state_dict_keys_and_shapes_unchanged(host):
    before = {k: tuple(v.shape) for k, v in host.state_dict().items()}
    rgbb.wrap(host)
    after = {k: tuple(v.shape) for k, v in host.state_dict().items()}
    host_keys = {k: s for k, s in after.items() if not k.startswith("rgbb.")}
    assert host_keys == before
    assert all(k.startswith("rgbb.") for k in set(after) - set(before))


def test_generate_with_coloured_point_clouds_runs_the_semantic_path_once(host, prompt, scene):
    rgbb.wrap(host)
    coloured = append_groups(scene["rows"], scene["groups"])
    calls = rgbb.get_plugin(host).state.calls
    calls.update(backbone=0, filtered=0)
    out = host.generate(**prompt, point_clouds=coloured[None], max_new_tokens=5, do_sample=False)
    assert out.shape[1] == prompt["input_ids"].shape[1] + 5
    assert calls["backbone"] == 1  # prefill only: nothing extra on decode steps
    assert calls["filtered"] == 1  # the three class-filtered subsets batched into one encoder call


def test_batched_scenes_with_nan_padding_match_single_scene_tokens(host, prompt):
    a, b = make_scene(1200, seed=1), make_scene(800, seed=2)
    rows_a = append_groups(a["rows"], a["groups"])
    rows_b = append_groups(b["rows"], b["groups"])
    padded_b = torch.cat([rows_b, torch.full((400, rows_b.shape[1]), float("nan"))])
    seen = []
    host.point_proj.register_forward_hook(lambda m, args, o: seen.append(args[0].detach().clone()))
    rgbb.wrap(host)
    batch_prompt = {k: v.repeat(2, 1) for k, v in prompt.items()}
    with torch.no_grad():
        host(**batch_prompt, point_clouds=torch.stack([rows_a, padded_b]))
        host(**prompt, point_clouds=rows_b[None])
    torch.testing.assert_close(seen[1], seen[2], atol=1e-5, rtol=0)


def test_plugin_parameter_names_survive_spatiallm_freezing_recipes(host):
    rgbb.wrap(host)
    forbidden = {"point_backbone", "model", "lm_head"}  # SpatialLM's train_proj_only recipe
    for name, p in host.named_parameters():
        if any(f in name for f in forbidden):
            p.requires_grad_(False)
    plugin_params = [n for n, _ in host.named_parameters() if n.startswith("rgbb.")]
    assert plugin_params
    assert all(p.requires_grad for n, p in host.named_parameters() if n.startswith("rgbb."))
    assert all(not any(f in n for f in forbidden) for n in plugin_params)
