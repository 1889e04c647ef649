"""The code columns' start (``RGBBConfig.code_init``), the plugin's own learning rate (``train.optim``) and the
code-usage readings (``code_stem_norm`` / ``code_stem_share``) in ``last_loss_terms`` and the Trainer's logs."""

from __future__ import annotations

import math

import pytest
import torch

import spatiallm_rgbb as rgbb
from spatiallm_rgbb.train import create_rgbb_optimizer, plugin_learning_rate, rgbb_parameter_groups

from ddp_worker import build_host, make_dataset, make_samples, tokenizer, train_logs, training_args
from scenes import make_scene


def _trainer(host, args, callbacks=()):
    """The stock Trainer with the plugin's optimizer (its own lr group)."""
    from transformers import Trainer

    from spatiallm_rgbb.train.data import MinimalSceneCollator

    return Trainer(model=host, args=args, train_dataset=make_dataset(make_samples(4)),
                   data_collator=MinimalSceneCollator(tokenizer().pad_token_id), callbacks=list(callbacks),
                   optimizers=(create_rgbb_optimizer(host, args), None))


def _stem(host):
    return host.point_backbone.embedding.stem.linear


# ---------------------------------------------------------------------------------------------- the start
def test_matched_start_has_the_rms_of_the_hosts_stem_columns_and_is_uniform(host):
    torch.manual_seed(3)
    rgbb.wrap(host, rgbb.RGBBConfig(code_init="matched"))
    w = rgbb.get_plugin(host).code_stem.weight.detach()
    stem_rms = _stem(host).weight.detach().pow(2).mean().sqrt()
    bound = float(stem_rms) * math.sqrt(3.0)
    assert w.shape == (_stem(host).out_features, 3)
    assert float(w.abs().max()) <= bound + 1e-7
    # a uniform draw on [-b, b] has RMS b / sqrt(3) = the stem's RMS (loose: stem width x 3 draws)
    assert float(w.pow(2).mean().sqrt()) == pytest.approx(float(stem_rms), rel=0.35)
    assert float(w.abs().max()) > 0.5 * bound


def test_linear_start_is_torchs_bound_for_a_stem_with_three_more_inputs(host):
    rgbb.wrap(host, rgbb.RGBBConfig(code_init="linear"))
    w = rgbb.get_plugin(host).code_stem.weight.detach()
    bound = 1.0 / math.sqrt(_stem(host).in_features + 3)  # 6 raw columns + 3 code columns -> 1/3
    assert bound == pytest.approx(1.0 / 3.0)
    assert float(w.abs().max()) <= bound and float(w.abs().max()) > 0.5 * bound


def test_zero_start_is_zero(host):
    rgbb.wrap(host, rgbb.RGBBConfig(code_init="zero"))
    assert torch.count_nonzero(rgbb.get_plugin(host).code_stem.weight) == 0


@pytest.mark.parametrize("start", ["matched", "linear"])
def test_a_non_zero_start_keeps_black_input_at_the_unwrapped_logits(host, prompt, scene, start):
    rows = scene["rows"][None]
    host.eval()
    with torch.no_grad():
        expected = host(**prompt, point_clouds=rows).logits
        rgbb.wrap(host, rgbb.RGBBConfig(code_init=start))
        assert torch.count_nonzero(rgbb.get_plugin(host).code_stem.weight) > 0
        black = host(**prompt, point_clouds=rgbb.append_groups(rows, torch.zeros(1, rows.shape[1], dtype=torch.long))).logits
        plain = host(**prompt, point_clouds=rows).logits
        coloured = host(**prompt, point_clouds=rgbb.append_groups(rows, scene["groups"][None])).logits
    assert torch.allclose(black, expected, atol=1e-5) and torch.allclose(plain, expected, atol=1e-5)
    # the point of a non-zero start: a coloured input changes the output before any training
    assert float((coloured - expected).abs().max()) > 1e-4


def test_a_loaded_adapter_keeps_its_saved_code_columns_whatever_the_start(tmp_path, tokenizer):
    from spatiallm_rgbb.models.reference import build_reference_host

    a, _ = build_reference_host("tiny", tokenizer=tokenizer, seed=0)
    rgbb.wrap(a, rgbb.RGBBConfig(code_init="zero"))
    with torch.no_grad():
        rgbb.get_plugin(a).code_stem.weight.copy_(torch.arange(rgbb.get_plugin(a).code_stem.weight.numel(),
                                                               dtype=torch.float32).view_as(rgbb.get_plugin(a).code_stem.weight) / 100)
    rgbb.save_adapter(a, tmp_path / "ad")
    b, _ = build_reference_host("tiny", tokenizer=tokenizer, seed=0)
    rgbb.wrap(b, adapter=tmp_path / "ad")
    assert torch.equal(rgbb.get_plugin(b).code_stem.weight, rgbb.get_plugin(a).code_stem.weight)
    assert rgbb.get_plugin(b).config.code_init == "zero"


@pytest.mark.parametrize("value", ["uniform", "", 0, None])
def test_code_init_rejects_anything_but_its_choices(value):
    with pytest.raises(ValueError, match="code_init"):
        rgbb.RGBBConfig(code_init=value)


# ---------------------------------------------------------------------------------------------- the lr
def test_plugin_learning_rate_rule():
    assert plugin_learning_rate(rgbb.RGBBConfig(plugin_lr=2e-3), 1e-5) == pytest.approx(2e-3)
    assert plugin_learning_rate(rgbb.RGBBConfig(plugin_lr=2e-3, plugin_lr_ratio=10.0), 1e-5) == pytest.approx(1e-4)
    assert plugin_learning_rate(rgbb.RGBBConfig(plugin_lr=None), 3e-4) == pytest.approx(3e-4)
    assert plugin_learning_rate(rgbb.RGBBConfig(plugin_lr=None, plugin_lr_ratio=4.0), 3e-4) == pytest.approx(1.2e-3)


@pytest.mark.parametrize("field,value", [("plugin_lr", 0.0), ("plugin_lr", -1e-3), ("plugin_lr", float("nan")),
                                         ("plugin_lr_ratio", 0), ("plugin_lr", "1e-3")])
def test_plugin_lr_fields_reject_bad_values(field, value):
    with pytest.raises(ValueError, match=field):
        rgbb.RGBBConfig(**{field: value})


def test_parameter_groups_put_every_trainable_parameter_in_exactly_one_group_at_its_rate():
    host = build_host(config=rgbb.RGBBConfig(plugin_lr=5e-3))
    host.point_backbone.requires_grad_(False)  # a frozen tower: its parameters are in no group
    groups = rgbb_parameter_groups(host, lr=1e-5, weight_decay=0.1)
    plugin_ids = {id(p) for p in rgbb.get_plugin(host).parameters()}
    seen = [id(p) for g in groups for p in g["params"]]
    trainable = [id(p) for p in host.parameters() if p.requires_grad]
    assert sorted(seen) == sorted(trainable) and len(seen) == len(set(seen))
    for g in groups:
        ids = {id(p) for p in g["params"]}
        if g["name"].startswith("rgbb"):
            assert ids <= plugin_ids and g["lr"] == pytest.approx(5e-3)
        else:
            assert not ids & plugin_ids and g["lr"] == pytest.approx(1e-5)
        assert g["weight_decay"] == (0.0 if g["name"].endswith("no_decay") else pytest.approx(0.1))
    names = {g["name"] for g in groups}
    assert {"rgbb_decay", "rgbb_no_decay", "host_decay", "host_no_decay"} <= names
    # the code columns are a weight (decay group); LayerNorm / bias parameters of the host are not decayed
    code = rgbb.get_plugin(host).code_stem.weight
    assert any(p is code for g in groups if g["name"] == "rgbb_decay" for p in g["params"])


def test_parameter_groups_need_a_wrapped_model_and_a_positive_lr():
    host = build_host(wrap=False)
    with pytest.raises(Exception, match="not wrapped|rgbb"):
        rgbb_parameter_groups(host, lr=1e-4)
    wrapped = build_host()
    with pytest.raises(ValueError, match="lr must be a positive finite number, got -1"):
        rgbb_parameter_groups(wrapped, lr=-1)


def test_the_stock_trainer_with_the_plugin_optimizer_trains_each_group_at_its_rate(tmp_path):
    host = build_host(config=rgbb.RGBBConfig(plugin_lr=1e-2, code_init="zero"))
    args = training_args(str(tmp_path), max_steps=3, learning_rate=1e-6, lr_scheduler_type="constant",
                         warmup_steps=0)
    assert type(create_rgbb_optimizer(host, args)).__name__ == "AdamW"
    code = rgbb.get_plugin(host).code_stem.weight
    host_param = next(host.point_proj.parameters())
    before_code, before_host = code.detach().clone(), host_param.detach().clone()
    trainer = _trainer(host, args)
    trainer.train()
    rates = {g["name"]: g["lr"] for g in trainer.optimizer.param_groups}
    assert rates["rgbb_decay"] == pytest.approx(1e-2) and rates["host_decay"] == pytest.approx(1e-6)
    # Adam moves each weight by about lr per step: the zero-started code columns by ~1e-2, the host by ~1e-6
    moved_code = float((code.detach() - before_code).abs().max())
    moved_host = float((host_param.detach() - before_host).abs().max())
    assert 3e-3 < moved_code < 5e-2
    assert moved_host < 1e-5


# ---------------------------------------------------------------------------------------------- usage
def test_code_usage_is_the_code_terms_rms_over_the_stem_pre_activations_over_coloured_points(host, prompt):
    s = make_scene(600, seed=2)
    groups = s["groups"].clone()
    groups[:300] = 0  # half black
    seen = {}
    stem = _stem(host)
    def keep_first(module, args, out):  # returns None: leaves the output alone
        seen.setdefault("base", out.detach().clone())

    handle = stem.register_forward_hook(keep_first)
    rgbb.wrap(host)  # the plugin's stem hook runs after this one: `o` is the stem's own output
    with torch.no_grad():
        host(**prompt, point_clouds=rgbb.append_groups(s["rows"], groups)[None])
    handle.remove()
    usage = rgbb.get_plugin(host).state.code_usage
    w = rgbb.get_plugin(host).code_stem.weight.detach()
    base = seen["base"]
    codes = rgbb.groups_to_codes(groups).float()
    term = codes @ w.T
    on = groups != 0
    expected = term[on].pow(2).mean().sqrt() / base[on].pow(2).mean().sqrt()
    assert float(usage["code_stem_share"]) == pytest.approx(float(expected), rel=1e-5)
    assert float(usage["code_stem_norm"]) == pytest.approx(float(w.norm()), rel=1e-6)


def test_code_usage_reaches_last_loss_terms_and_the_trainer_logs(tmp_path):
    from spatiallm_rgbb.train import RGBBLoggingCallback

    host = build_host(config=rgbb.RGBBConfig(code_init="zero"))
    args = training_args(str(tmp_path), max_steps=2, learning_rate=1e-3)
    trainer = _trainer(host, args, callbacks=[RGBBLoggingCallback()])
    trainer.train()
    rows = train_logs(trainer)
    assert rows and all("code_stem_norm" in r and "code_stem_share" in r for r in rows)
    # zero start: step 1's forward saw W_code = 0 (share 0); after the first update the columns are non-zero
    assert rows[0]["code_stem_share"] == 0.0
    assert rows[-1]["code_stem_norm"] > 0.0
    assert float(rgbb.get_plugin(host).code_stem_norm()) == pytest.approx(rows[-1]["code_stem_norm"], rel=1e-6)
    terms = rgbb.last_loss_terms(host)
    assert "code_stem_share" in terms and "code_stem_norm" in terms
