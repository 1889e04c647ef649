"""Checkpoints of wrapped models: save_pretrained keeps rgbb.*, resume continues identically, adapter extraction."""

from __future__ import annotations

import pytest
import torch

import spatiallm_rgbb as rgbb
from spatiallm_rgbb.codes import append_groups
from spatiallm_rgbb.models.host import SpatialLMLikeForCausalLM
from spatiallm_rgbb.train import (
    ADAPTER_SUBDIR,
    RGBBCheckpointCallback,
    RGBBLoggingCallback,
    adapter_from_checkpoint,
    load_checkpoint_tensors,
)

from ddp_worker import TEST_LAMBDAS, build_host, make_dataset, make_samples, make_trainer, tokenizer, train_logs
from scenes import make_scene


def _inputs():
    from spatiallm_rgbb.models.tokenizer import build_prompt

    tok = tokenizer()
    prompt = dict(tok(build_prompt(tok), return_tensors="pt"))
    s = make_scene(200, seed=11)
    return {**prompt, "point_clouds": append_groups(s["rows"], s["groups"])[None]}


def _logits(model, inputs):
    model.eval()
    with torch.no_grad():
        return model(**inputs).logits


def _perturb_plugin(model, seed=3):
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in rgbb.get_plugin(model).parameters():
            p.add_(torch.randn(p.shape, generator=g) * 0.05)


@pytest.mark.parametrize("tied", [False, True])
def test_save_pretrained_of_a_wrapped_host_keeps_the_plugin_tensors(tmp_path, tied):
    host = build_host(llm_overrides={"tie_word_embeddings": tied})
    assert (host.lm_head.weight is host.model.embed_tokens.weight) == tied
    _perturb_plugin(host)
    inputs = _inputs()
    expected = _logits(host, inputs)
    host.save_pretrained(str(tmp_path / "ckpt"))

    saved = load_checkpoint_tensors(tmp_path / "ckpt", prefixes=("rgbb.",))
    plugin_sd = rgbb.get_plugin(host).state_dict()
    assert set(saved) == {f"rgbb.{k}" for k in plugin_sd}
    for k, v in plugin_sd.items():
        assert torch.equal(saved[f"rgbb.{k}"], v), k

    # the host class reloads its own weights (tied lm_head included) and ignores the rgbb.* keys ...
    fresh = SpatialLMLikeForCausalLM.from_pretrained(str(tmp_path / "ckpt"))
    assert (fresh.lm_head.weight is fresh.model.embed_tokens.weight) == tied
    host_sd = {k: v for k, v in host.state_dict().items() if not k.startswith("rgbb.")}
    fresh_sd = fresh.state_dict()
    assert set(fresh_sd) == set(host_sd)
    assert all(torch.equal(fresh_sd[k], v) for k, v in host_sd.items())
    # ... and the adapter extracted from the same folder completes it: identical logits
    out = adapter_from_checkpoint(tmp_path / "ckpt", tmp_path / "adapter", host_builder=lambda: build_host(wrap=False),
                                  config=rgbb.RGBBConfig(**TEST_LAMBDAS))
    rgbb.wrap(fresh, adapter=out)
    torch.testing.assert_close(_logits(fresh, inputs), expected, atol=0, rtol=0)
    loaded = rgbb.get_plugin(fresh).state_dict()  # every plugin tensor, the loss-only ratio head included
    assert sorted(loaded) == sorted(plugin_sd) and all(torch.equal(loaded[k], v) for k, v in plugin_sd.items())


def test_resume_from_a_checkpoint_continues_with_identical_losses(tmp_path):
    samples = make_samples(4, lengths=(1, 2))
    callbacks = lambda: [RGBBLoggingCallback(), RGBBCheckpointCallback()]  # noqa: E731
    straight_host = build_host()
    straight = make_trainer(straight_host, make_dataset(samples), str(tmp_path / "straight"), callbacks=callbacks(),
                            max_steps=4, save_strategy="steps", save_steps=2, per_device_train_batch_size=1)
    straight.train()
    ckpt2 = tmp_path / "straight" / "checkpoint-2"
    assert (ckpt2 / ADAPTER_SUBDIR / "rgbb_config.json").is_file()
    # the plugin moved before the checkpoint (away from the seeded start a fresh wrap has), so a lost adapter shows
    start = rgbb.get_plugin(build_host()).code_stem.weight.detach()
    assert not torch.equal(load_checkpoint_tensors(ckpt2, ("rgbb.code_stem",))["rgbb.code_stem.weight"], start)

    resumed_host = build_host()
    resumed = make_trainer(resumed_host, make_dataset(samples), str(tmp_path / "resumed"), callbacks=callbacks(),
                           max_steps=4, save_strategy="steps", save_steps=2, per_device_train_batch_size=1)
    resumed.train(resume_from_checkpoint=str(ckpt2))
    a = {r["step"]: r for r in train_logs(straight)}
    b = {r["step"]: r for r in train_logs(resumed)}
    for step in (3, 4):
        for key in ("loss", "loss_total", "loss_ar", "loss_ratio", "loss_budget", "entropy"):
            assert b[step][key] == a[step][key], (step, key)
    pa, pb = dict(straight_host.named_parameters()), dict(resumed_host.named_parameters())
    assert all(torch.equal(pa[k], pb[k]) for k in pa)

    # save_adapter output from the last checkpoint (host built from its config.json through the Auto classes, config
    # from the rgbb_adapter/ folder the callback wrote); the checkpoint's host weights + that adapter = the trained model
    ckpt4 = tmp_path / "straight" / "checkpoint-4"
    out = adapter_from_checkpoint(ckpt4, tmp_path / "adapter")
    fresh = rgbb.wrap(SpatialLMLikeForCausalLM.from_pretrained(str(ckpt4)), adapter=out)
    inputs = _inputs()
    torch.testing.assert_close(_logits(fresh, inputs), _logits(straight_host, inputs), atol=0, rtol=0)
    trained, loaded = rgbb.get_plugin(straight_host).state_dict(), rgbb.get_plugin(fresh).state_dict()
    assert sorted(loaded) == sorted(trained) and all(torch.equal(loaded[k], v) for k, v in trained.items())


def test_adapter_from_checkpoint_rejects_unusable_folders(tmp_path):
    with pytest.raises(FileNotFoundError, match="neither full-model weights nor an rgbb_adapter"):
        adapter_from_checkpoint(tmp_path, tmp_path / "out")
    plain = build_host(wrap=False)
    plain.save_pretrained(str(tmp_path / "plain"))
    with pytest.raises(ValueError, match="no rgbb"):
        adapter_from_checkpoint(tmp_path / "plain", tmp_path / "out", config=rgbb.RGBBConfig())
    wrapped = build_host()
    wrapped.save_pretrained(str(tmp_path / "wrapped"))
    with pytest.raises(ValueError, match="pass config="):
        adapter_from_checkpoint(tmp_path / "wrapped", tmp_path / "out")
    with pytest.raises(ValueError, match="shape"):
        adapter_from_checkpoint(tmp_path / "wrapped", tmp_path / "out", host_builder=lambda: build_host(wrap=False),
                                config=rgbb.RGBBConfig(delta_hidden=8))
