"""save_adapter / wrap(adapter=...): PEFT-style artefacts that restore the same logits."""

from __future__ import annotations

import json

import pytest
import torch
from safetensors.torch import load_file

import spatiallm_rgbb as rgbb
from spatiallm_rgbb.codes import append_groups
from spatiallm_rgbb.models.reference import build_reference_host


def _perturb(model):
    g = torch.Generator().manual_seed(123)
    with torch.no_grad():
        for p in rgbb.get_plugin(model).parameters():
            p.add_(torch.randn(p.shape, generator=g) * 0.1)


def test_saved_adapter_restores_identical_logits_on_a_fresh_host(tmp_path, tokenizer, prompt, scene):
    cfg = rgbb.RGBBConfig(alpha=0.3, lambda_ratio=0.05)
    model, _ = build_reference_host("tiny", tokenizer=tokenizer, seed=0)
    rgbb.wrap(model, cfg)
    _perturb(model)
    rows = append_groups(scene["rows"], scene["groups"])[None]
    with torch.no_grad():
        expected = model(**prompt, point_clouds=rows).logits
    out = rgbb.save_adapter(model, tmp_path / "adapter")
    files = sorted(p.name for p in out.iterdir())
    assert files == ["README.md", "rgbb_adapter.safetensors", "rgbb_config.json"]
    meta = json.loads((out / "rgbb_config.json").read_text())
    assert meta["rgbb_config"]["alpha"] == 0.3 and meta["token_width"] == 64 and meta["base_in_channels"] == 6
    tensors = load_file(str(out / "rgbb_adapter.safetensors"))
    assert set(tensors) == set(rgbb.get_plugin(model).state_dict())

    fresh, _ = build_reference_host("tiny", tokenizer=tokenizer, seed=0)
    rgbb.wrap(fresh, adapter=out)
    assert rgbb.get_plugin(fresh).config == cfg
    with torch.no_grad():
        got = fresh(**prompt, point_clouds=rows).logits
    torch.testing.assert_close(got, expected, atol=0, rtol=0)


def test_projector_travels_with_the_adapter_when_asked(tmp_path, tokenizer, prompt, scene):
    model, _ = build_reference_host("tiny", tokenizer=tokenizer, seed=0)
    rgbb.wrap(model)
    with torch.no_grad():
        model.point_proj.weight.mul_(1.5)
    rgbb.save_adapter(model, tmp_path / "a", include_projector=True)
    fresh, _ = build_reference_host("tiny", tokenizer=tokenizer, seed=0)
    rgbb.wrap(fresh, adapter=tmp_path / "a")
    assert torch.equal(fresh.point_proj.weight, model.point_proj.weight)


def test_loading_into_a_host_of_another_width_fails_clearly_and_leaves_it_unwrapped(tmp_path, tokenizer):
    model, _ = build_reference_host("tiny", tokenizer=tokenizer, seed=0)
    rgbb.wrap(model)
    rgbb.save_adapter(model, tmp_path / "a")
    wider, _ = build_reference_host(
        "tiny", tokenizer=tokenizer, point_overrides={"enc_channels": (16, 32, 96), "enc_num_head": (1, 2, 4)}
    )
    with pytest.raises(ValueError, match="token width 64, but this host has 96"):
        rgbb.wrap(wider, adapter=tmp_path / "a")
    assert not rgbb.is_wrapped(wider)


def test_missing_or_mixed_arguments_are_reported(tmp_path, host):
    with pytest.raises(FileNotFoundError, match="rgbb_config.json"):
        rgbb.wrap(host, adapter=tmp_path / "nothing")
    with pytest.raises(ValueError, match="either config= or adapter="):
        rgbb.wrap(host, rgbb.RGBBConfig(), adapter=tmp_path)
    with pytest.raises(ValueError, match="unknown RGBBConfig fields"):
        rgbb.RGBBConfig.from_dict({"alpha": 0.1, "nonsense": 1})
    with pytest.raises(ValueError, match="alpha must be >= 0"):
        rgbb.RGBBConfig(alpha=-1)
