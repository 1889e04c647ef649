"""LoRA through peft beside the RGBB adapter, bundles, PEFT resume, memory accounting, freezing recipes."""

from __future__ import annotations

import json

import pytest
import torch
from safetensors.torch import load_file

import spatiallm_rgbb as rgbb
from spatiallm_rgbb.train import (
    ADAPTER_SUBDIR,
    FREEZING_RECIPES,
    MinimalSceneCollator,
    RGBBCheckpointCallback,
    RGBBLoggingCallback,
    apply_freezing,
    apply_lora,
    load_lora_bundle,
    optimizer_state_bytes,
    save_lora_bundle,
    saving,
    training_footprint,
)

from ddp_worker import build_host, make_dataset, make_samples, make_trainer, tokenizer, train_logs

PROJ = ("self_attn.q_proj", "self_attn.k_proj", "self_attn.v_proj", "self_attn.o_proj", "mlp.gate_proj",
        "mlp.up_proj", "mlp.down_proj")


def _batch(n=2):
    ds = make_dataset(make_samples(n, lengths=(1, 2)))
    return MinimalSceneCollator(tokenizer().pad_token_id)([ds[i] for i in range(n)])


def _strip(name):
    return name.replace("base_model.model.", "", 1)


def test_apply_lora_adapts_only_llm_projections_and_keeps_the_adapter_in_the_loss(tmp_path):
    host = build_host()
    model = apply_lora(host, r=4, alpha=8)
    adapted = {_strip(n).split(".lora_")[0] for n, _ in model.named_parameters() if "lora_" in n}
    assert adapted == {f"model.layers.{i}.{p}" for i in range(2) for p in PROJ}
    # known answer: r * (in + out) per adapted Linear; tiny host hidden 64, kv width 32, intermediate 128
    per_layer = 4 * ((64 + 64) + (64 + 32) + (64 + 32) + (64 + 64) + 3 * (64 + 128))
    assert sum(p.numel() for n, p in model.named_parameters() if "lora_" in n) == 2 * per_layer
    for name, p in model.named_parameters():
        n = _strip(name)
        # the code columns stay fixed: the point encoder is frozen under LoRA (train_code_stem="auto")
        trains = "lora_" in n or (n.startswith("rgbb.") and n != "rgbb.code_stem.weight") or n.startswith("point_proj.")
        assert p.requires_grad == trains, n

    model.train()
    state = rgbb.get_plugin(model).state
    calls = state.calls["host"]
    out = model(**_batch())
    terms = rgbb.last_loss_terms(model)
    assert state.calls["host"] == calls + 1  # the loss hook ran once through the PEFT tuner
    assert "loss_ratio" in terms and torch.equal(out.loss.detach(), terms["loss"])
    assert abs(float(terms["loss"] - terms["loss_ar"])) > 1e-4
    out.loss.backward()
    grads = {_strip(n): p.grad for n, p in model.named_parameters()}
    assert grads["rgbb.code_stem.weight"] is None  # fixed beside the frozen encoder: no backward through it
    assert grads["rgbb.shift.router.2.weight"].abs().sum() > 0
    assert grads["point_proj.weight"].abs().sum() > 0
    assert grads["model.layers.0.self_attn.q_proj.lora_B.default.weight"].abs().sum() > 0
    assert grads["model.layers.0.self_attn.q_proj.base_layer.weight"] is None

    with pytest.raises(ValueError, match="already a PEFT model"):
        apply_lora(model)
    with pytest.raises(ValueError, match="not wrapped"):
        apply_lora(build_host(wrap=False))
    with pytest.raises(ValueError, match="ends in"):
        apply_lora(build_host(), target_modules=("no_such_proj",))


def test_lora_bundle_round_trip_gives_identical_logits_and_tokens(tmp_path):
    model = apply_lora(build_host())
    g = torch.Generator().manual_seed(0)
    with torch.no_grad():
        for p in model.parameters():
            if p.requires_grad:  # LoRA B starts at zero: move everything saved
                p.add_(torch.randn(p.shape, generator=g) * 0.05)
    bundle = save_lora_bundle(model, tmp_path / "bundle")
    meta = json.loads((bundle / "bundle.json").read_text())
    assert meta["includes_projector"] and meta["projector_trained"]
    peft_saved = load_file(str(bundle / "lora" / "adapter_model.safetensors"))
    # what PEFT itself saves: the LoRA tensors only, hence the rgbb/ half of the bundle
    assert peft_saved and all("lora_" in k for k in peft_saved)
    assert (bundle / "rgbb" / "rgbb_adapter.safetensors").is_file()

    loaded = load_lora_bundle(build_host(wrap=False), bundle)
    assert not any(p.requires_grad for p in loaded.parameters())
    batch = _batch(1)
    inputs = {k: v for k, v in batch.items() if k != "labels"}
    model.eval()
    with torch.no_grad():
        expected = model(**inputs).logits
        got = loaded(**inputs).logits
        base = build_host()(**inputs).logits
    torch.testing.assert_close(got, expected, atol=0, rtol=0)
    assert (base - expected).abs().max() > 1e-3  # the bundle carries what changed
    prompt = {"input_ids": inputs["input_ids"][:, :48], "attention_mask": inputs["attention_mask"][:, :48],
              "point_clouds": inputs["point_clouds"]}
    a = model.generate(**prompt, max_new_tokens=6, do_sample=False)
    b = loaded.generate(**prompt, max_new_tokens=6, do_sample=False)
    assert torch.equal(a, b)

    trainable = load_lora_bundle(build_host(wrap=False), bundle, is_trainable=True)
    assert {n for n, p in trainable.named_parameters() if p.requires_grad} == {
        n for n, p in model.named_parameters() if p.requires_grad
    }
    with pytest.raises(ValueError, match="unwrapped host"):
        load_lora_bundle(build_host(), bundle)
    with pytest.raises(FileNotFoundError, match="bundle.json"):
        load_lora_bundle(build_host(wrap=False), tmp_path)


def test_lora_training_resumes_with_the_adapter_restored(tmp_path):
    samples = make_samples(4, lengths=(1, 2))
    kwargs = dict(max_steps=4, save_strategy="steps", save_steps=2, per_device_train_batch_size=1, learning_rate=1e-2)
    straight_model = apply_lora(build_host())
    straight = make_trainer(straight_model, make_dataset(samples), str(tmp_path / "straight"),
                            callbacks=[RGBBLoggingCallback(), RGBBCheckpointCallback()], **kwargs)
    straight.train()
    ckpt2 = tmp_path / "straight" / "checkpoint-2"
    assert all("lora_" in k for k in load_file(str(ckpt2 / "adapter_model.safetensors")))
    assert (ckpt2 / ADAPTER_SUBDIR / "rgbb_adapter.safetensors").is_file()

    lost = make_trainer(apply_lora(build_host()), make_dataset(samples), str(tmp_path / "elsewhere"),
                        callbacks=[RGBBCheckpointCallback()], **kwargs)
    with pytest.raises(FileNotFoundError, match="resume_from"):
        lost.train(resume_from_checkpoint=str(ckpt2))

    resumed_model = apply_lora(build_host())
    resumed = make_trainer(resumed_model, make_dataset(samples), str(tmp_path / "resumed"),
                           callbacks=[RGBBLoggingCallback(), RGBBCheckpointCallback(resume_from=ckpt2)], **kwargs)
    resumed.train(resume_from_checkpoint=str(ckpt2))
    a = {r["step"]: r for r in train_logs(straight)}
    b = {r["step"]: r for r in train_logs(resumed)}
    for step in (3, 4):
        assert b[step]["loss_total"] == a[step]["loss_total"] and b[step]["loss_ar"] == a[step]["loss_ar"]
    pa, pb = dict(straight_model.named_parameters()), dict(resumed_model.named_parameters())
    assert all(torch.equal(pa[k], pb[k]) for k in pa)


def _one_adamw_step(model):
    opt = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=1e-3)
    model.train()
    model(**_batch(1)).loss.backward()
    opt.step()
    return optimizer_state_bytes(opt)


def test_lora_trainable_parameters_and_optimizer_state_against_full_fine_tuning():
    full = build_host()
    lora = apply_lora(build_host())
    fp_full, fp_lora = training_footprint(full), training_footprint(lora)
    # measured AdamW state equals the accounting: two float32 moments per trainable parameter
    assert _one_adamw_step(full) == fp_full.adam_state_bytes == 8 * fp_full.trainable_params
    assert _one_adamw_step(lora) == fp_lora.adam_state_bytes == 8 * fp_lora.trainable_params
    n_lora = sum(p.numel() for n, p in lora.named_parameters() if "lora_" in n)
    host = build_host()
    code_columns = rgbb.get_plugin(lora).code_stem.weight.numel()  # fixed: the encoder is frozen under LoRA
    assert fp_lora.trainable_params == n_lora + rgbb.count_plugin_parameters(host) - code_columns + \
        host.point_proj.weight.numel() + host.point_proj.bias.numel()
    assert fp_full.trainable_params == fp_full.total_params
    s = saving(fp_full, fp_lora)
    assert 0 < s["trainable_fraction_lora"] < 0.25 and s["train_state_saved_bytes"] > 0


@pytest.mark.parametrize("recipe", sorted(FREEZING_RECIPES))
def test_freezing_recipes_freeze_by_name_and_keep_the_plugin_trainable(recipe):
    host = build_host()
    counts = apply_freezing(host, recipe)
    forbidden = FREEZING_RECIPES[recipe]
    frozen = 0
    encoder_trains = "point_backbone" not in forbidden
    for name, p in host.named_parameters():
        if name == "rgbb.code_stem.weight":  # train_code_stem="auto": only beside a training encoder
            assert p.requires_grad is encoder_trains, name
        elif name.startswith("rgbb."):
            assert p.requires_grad, name
        else:
            assert p.requires_grad == (not any(s in name for s in forbidden)), name
            frozen += 0 if p.requires_grad else p.numel()
    # known answer on the reference host: the recipes freeze exactly these top-level parts
    parts = {"train_proj_only": ("point_backbone.", "model.", "lm_head."), "freeze_point_tower": ("point_backbone.",),
             "freeze_language_tower": ("model.", "lm_head."), "full": ()}[recipe]
    assert frozen == sum(p.numel() for n, p in host.named_parameters() if n.startswith(parts))
    code_columns = rgbb.get_plugin(host).code_stem.weight.numel()
    assert counts["frozen"] == frozen + (0 if encoder_trains else code_columns)
    assert counts["plugin_trainable"] == rgbb.count_plugin_parameters(host) - (0 if encoder_trains else code_columns)
    assert all(p.requires_grad for p in host.point_proj.parameters())


def test_freezing_rejects_unknown_recipes_and_lora_models():
    with pytest.raises(ValueError, match="unknown freezing recipe"):
        apply_freezing(build_host(), "freeze_everything")
    with pytest.raises(ValueError, match="LoRA"):
        apply_freezing(apply_lora(build_host()), "train_proj_only")


def test_spatiallm11_shapes_parameter_counts_and_saving():
    """Counted on the meta device (nothing allocated, nothing trained)."""
    from spatiallm_rgbb.train import spatiallm11_parameter_report

    rep = spatiallm11_parameter_report(r=8, alpha=16)
    parts = rep["parts"]
    assert parts["language_model"] == 494_032_768  # Qwen2-0.5B with tied embeddings
    # r * (in + out) per layer: q, k, v, o (896 <-> 896 / 128) and gate, up, down (896 <-> 4864), 24 layers
    per_layer = 8 * ((896 + 896) + 2 * (896 + 128) + (896 + 896) + 3 * (896 + 4864))
    assert parts["lora"] == 24 * per_layer == 4_399_104
    assert parts["projector"] == 512 * 896 + 896
    assert 150_000 < parts["rgbb_plugin"] < 250_000  # "about 0.2M" at SpatialLM1.1 widths
    # the 48 x 3 code columns stay fixed beside the frozen encoder (train_code_stem="auto")
    assert rep["lora"]["trainable_params"] == parts["lora"] + parts["projector"] + parts["rgbb_plugin"] - 48 * 3
    assert rep["full"]["trainable_params"] == sum(v for k, v in parts.items() if k != "lora")
    assert rep["saving"]["train_state_saved_fraction"] > 0.99


def test_route_tuner_through_call_is_a_plugin_hook_that_unwrap_removes():
    """A peft-0.13-style tuner (``forward`` calls ``self.model.forward``) is routed through ``self.model(...)`` by a
    hook of the plugin's HookRuntime: the host's module hooks then run, a second call adds nothing, unwrap undoes it."""
    from torch import nn

    from spatiallm_rgbb.train import route_tuner_through_call

    class Tuner(nn.Module):
        def __init__(self, model):
            super().__init__()
            self.model = model

        def forward(self, *args, **kwargs):
            return self.model.forward(*args, **kwargs)

    class Peft(nn.Module):
        def __init__(self, model):
            super().__init__()
            self.base_model = Tuner(model)

    host = build_host()
    peft = Peft(host)
    seen = []
    handle = host.register_forward_hook(lambda *a: seen.append(1))
    batch = _batch(1)
    peft.base_model(**batch)
    assert seen == []  # the bypass: module hooks of the host do not run
    hooks = rgbb.get_plugin(host).hooks
    n = len(hooks)
    route_tuner_through_call(peft)
    route_tuner_through_call(peft)
    assert len(hooks) == n + 1
    peft.base_model(**batch)
    assert seen == [1]
    rgbb.unwrap(host)
    assert "forward" not in peft.base_model.__dict__
    handle.remove()
