"""The core invariants over every supported combination, like PEFT's ``test_custom_models``.

Axes: backbone {Sonata-like, Utonia-like, Sonata host swapped to Utonia with ``swap_backbone`` after wrapping} x
``use_shift`` {on, off} x ``prototype_passes`` {batched, separate} x ``train_code_stem`` {on, off}.

Invariants (each a test below, run for every combination):

- black input (all-zero code columns, or no code columns) gives the unwrapped host's logits;
- ``unwrap`` restores the host exactly: state dict, hooks, ``forward``, logits;
- ``save_adapter`` then ``wrap(adapter=...)`` on a fresh host gives identical logits, loss, loss terms and every
  plugin tensor;
- gradients reach the code stem when it trains (none when ``train_code_stem=False``), and every phi_k, the router
  and the ratio head when the shift is on (that test runs on the shift-on combinations only);
- ``generate`` with black input gives the unwrapped host's tokens;
- a bf16 host works: the plugin stays float32, black input still gives the unwrapped (bf16) logits.

The plugin weights are perturbed (seeded) before every check, as after training, so the code columns and the
shift are not zero and the identities are not trivially met. One tiny host per backbone is built per module and
deep-copied per test.
"""

from __future__ import annotations

import copy
import itertools
from typing import Dict

import pytest
import torch
from torch import nn

import spatiallm_rgbb as rgbb
from spatiallm_rgbb.models.reference import build_reference_host
from spatiallm_rgbb.models.tokenizer import build_prompt
from spatiallm_rgbb.models.utonia_like import utonia_like_tiny
from scenes import make_scene

BACKBONES = ("sonata", "utonia", "swapped")
COMBOS = [
    pytest.param(b, s, p, t, id=f"{b}-{'shift' if s else 'noshift'}-{p}-{'stem' if t else 'frozenstem'}")
    for b, s, p, t in itertools.product(BACKBONES, (True, False), ("batched", "separate"), (True, False))
]
SHIFT_COMBOS = [c for c in COMBOS if c.values[1]]  # use_shift=False builds no phi_k, router or ratio head
SHIFT_PARTS = ("shift.deltas.0.", "shift.deltas.1.", "shift.deltas.2.", "shift.router.", "shift.ratio_head.")
HOOK_DICTS = (
    "_forward_hooks",
    "_forward_pre_hooks",
    "_forward_hooks_with_kwargs",
    "_forward_pre_hooks_with_kwargs",
    "_forward_hooks_always_called",
    "_backward_hooks",
    "_backward_pre_hooks",
)


@pytest.fixture(scope="module")
def bases(tokenizer) -> Dict[str, nn.Module]:
    """Unwrapped hosts: ``sonata`` (the reference host) and ``utonia`` (it, with a Utonia-like encoder swapped in
    unwrapped); ``utonia_encoder`` is the encoder the swapped combination installs on a wrapped host."""
    sonata, _ = build_reference_host("tiny", tokenizer=tokenizer, seed=0)
    torch.manual_seed(1)
    encoder = utonia_like_tiny().eval()
    utonia = copy.deepcopy(sonata)
    rgbb.swap_backbone(utonia, "utonia", module=copy.deepcopy(encoder))
    return {"sonata": sonata, "utonia": utonia.eval(), "utonia_encoder": encoder}


@pytest.fixture(scope="module")
def inputs(tokenizer) -> Dict[str, torch.Tensor]:
    prompt = dict(tokenizer(build_prompt(tokenizer, system_prompt=False), return_tensors="pt"))
    scene = make_scene(200, seed=3)
    return {
        "prompt": prompt,
        "rows": scene["rows"],
        "coloured": rgbb.append_groups(scene["rows"], scene["groups"]),
        "black": rgbb.append_groups(scene["rows"], torch.zeros_like(scene["groups"])),
    }


@pytest.fixture(scope="module")
def reference(bases, inputs):
    """What the unwrapped host gives for the plain rows: ``reference(backbone, what)`` with ``what`` in
    ``logits``, ``bf16_logits``, ``tokens`` (greedy generate); computed once per backbone."""
    cache: Dict[tuple, torch.Tensor] = {}

    def get(backbone: str, what: str) -> torch.Tensor:
        base = "sonata" if backbone == "sonata" else "utonia"
        if (base, what) not in cache:
            host = bases[base]
            if what == "logits":
                cache[base, what] = _logits(host, inputs, inputs["rows"])
            elif what == "bf16_logits":
                cache[base, what] = _logits(copy.deepcopy(host).to(torch.bfloat16), inputs, inputs["rows"])
            else:
                cache[base, what] = host.generate(point_clouds=inputs["rows"][None], **_generate_kwargs(inputs))
        return cache[base, what]

    return get


def _generate_kwargs(inputs) -> dict:
    return dict(**inputs["prompt"], max_new_tokens=4, do_sample=False)


def _base(bases, backbone: str) -> nn.Module:
    """The unwrapped host a combination must agree with (the swapped one ends on the Utonia-like encoder)."""
    return bases["sonata" if backbone == "sonata" else "utonia"]


def _wrapped(bases, backbone: str, use_shift: bool, passes: str, train_stem: bool) -> nn.Module:
    config = rgbb.RGBBConfig(use_shift=use_shift, prototype_passes=passes, train_code_stem=train_stem)
    if backbone == "swapped":
        model = rgbb.wrap(copy.deepcopy(bases["sonata"]), config)
        rgbb.swap_backbone(model, "utonia", module=copy.deepcopy(bases["utonia_encoder"]))
        kept = rgbb.get_plugin(model).config
        assert (kept.use_shift, kept.prototype_passes, kept.train_code_stem) == (use_shift, passes, train_stem)
    else:
        model = rgbb.wrap(copy.deepcopy(bases[backbone]), config)
    g = torch.Generator().manual_seed(7)
    with torch.no_grad():  # as after training: non-zero code columns and deltas
        for _, p in sorted(rgbb.get_plugin(model).named_parameters()):
            p.add_(torch.randn(p.shape, generator=g) * 0.2)
    return model.eval()


def _logits(model, inputs, rows, **kwargs) -> torch.Tensor:
    with torch.no_grad():
        return model(**inputs["prompt"], point_clouds=rows[None], **kwargs).logits


def _hooks(model: nn.Module) -> Dict[str, tuple]:
    return {name: tuple(len(getattr(m, d, {})) for d in HOOK_DICTS) for name, m in model.named_modules()}


@pytest.mark.parametrize("backbone,use_shift,passes,train_stem", COMBOS)
def test_black_input_gives_the_unwrapped_logits(bases, inputs, reference, backbone, use_shift, passes, train_stem):
    model = _wrapped(bases, backbone, use_shift, passes, train_stem)
    expected = reference(backbone, "logits")
    torch.testing.assert_close(_logits(model, inputs, inputs["black"]), expected, atol=1e-5, rtol=0)
    torch.testing.assert_close(_logits(model, inputs, inputs["rows"]), expected, atol=1e-5, rtol=0)
    assert (_logits(model, inputs, inputs["coloured"]) - expected).abs().max() > 1e-4  # the code is not inert


@pytest.mark.parametrize("backbone,use_shift,passes,train_stem", COMBOS)
def test_unwrap_restores_state_dict_hooks_and_logits_exactly(
    bases, inputs, reference, backbone, use_shift, passes, train_stem
):
    base = _base(bases, backbone)
    model = _wrapped(bases, backbone, use_shift, passes, train_stem)
    assert _hooks(model) != _hooks(base)
    _logits(model, inputs, inputs["coloured"], labels=inputs["prompt"]["input_ids"].clone())
    rgbb.unwrap(model)
    assert not rgbb.is_wrapped(model) and "forward" not in model.__dict__
    assert _hooks(model) == _hooks(base)
    state, expected = model.state_dict(), base.state_dict()
    assert list(state) == list(expected)
    for key, value in expected.items():
        assert state[key].dtype == value.dtype and torch.equal(state[key], value), key
    torch.testing.assert_close(_logits(model, inputs, inputs["rows"]), reference(backbone, "logits"), atol=0, rtol=0)


@pytest.mark.parametrize("backbone,use_shift,passes,train_stem", COMBOS)
def test_save_and_load_round_trip_gives_identical_logits(
    tmp_path, bases, inputs, backbone, use_shift, passes, train_stem
):
    model = _wrapped(bases, backbone, use_shift, passes, train_stem)
    labels = inputs["prompt"]["input_ids"].clone()
    with torch.no_grad():
        out = model(**inputs["prompt"], point_clouds=inputs["coloured"][None], labels=labels)
    rgbb.save_adapter(model, tmp_path / "adapter")
    fresh = rgbb.wrap(copy.deepcopy(_base(bases, backbone)), adapter=tmp_path / "adapter")
    assert rgbb.get_plugin(fresh).config == rgbb.get_plugin(model).config
    with torch.no_grad():
        got = fresh(**inputs["prompt"], point_clouds=inputs["coloured"][None], labels=labels)
    torch.testing.assert_close(got.logits, out.logits, atol=0, rtol=0)
    torch.testing.assert_close(got.loss, out.loss, atol=0, rtol=0)
    # every plugin tensor, not only those the logits see (the ratio head acts on the loss alone)
    saved, loaded = rgbb.get_plugin(model).state_dict(), rgbb.get_plugin(fresh).state_dict()
    assert sorted(loaded) == sorted(saved) and any(k.startswith("code_stem.") for k in saved)
    assert use_shift == any(k.startswith("shift.ratio_head.") for k in saved)
    for key, value in saved.items():
        assert loaded[key].dtype == value.dtype and torch.equal(loaded[key], value), key
    for name in ("loss_ratio", "loss_budget", "entropy"):
        if use_shift:
            assert torch.equal(rgbb.last_loss_terms(fresh)[name], rgbb.last_loss_terms(model)[name]), name


def _backward(model, inputs) -> Dict[str, torch.Tensor]:
    model.train()
    out = model(**inputs["prompt"], point_clouds=inputs["coloured"][None], labels=inputs["prompt"]["input_ids"].clone())
    out.loss.backward()
    return {name: p.grad for name, p in rgbb.get_plugin(model).named_parameters()}


@pytest.mark.parametrize("backbone,use_shift,passes,train_stem", COMBOS)
def test_code_stem_gets_gradients_only_when_it_trains(bases, inputs, backbone, use_shift, passes, train_stem):
    model = _wrapped(bases, backbone, use_shift, passes, train_stem)
    grads = _backward(model, inputs)
    stem = [g for name, g in grads.items() if name.startswith("code_stem.")]
    assert stem, f"no code stem parameter among {sorted(grads)}"
    if train_stem:
        assert all(g is not None and g.abs().sum() > 0 for g in stem)
    else:
        assert all(g is None for g in stem)


@pytest.mark.parametrize("backbone,use_shift,passes,train_stem", SHIFT_COMBOS)
def test_every_phi_k_the_router_and_the_ratio_head_get_gradients(bases, inputs, backbone, use_shift, passes, train_stem):
    model = _wrapped(bases, backbone, use_shift, passes, train_stem)
    grads = _backward(model, inputs)
    for part in SHIFT_PARTS:
        got = [g for name, g in grads.items() if name.startswith(part)]
        assert got, f"no parameter under {part} among {sorted(grads)}"
        assert any(g is not None and g.abs().sum() > 0 for g in got), part


@pytest.mark.parametrize("backbone,use_shift,passes,train_stem", COMBOS)
def test_generate_with_black_input_gives_the_unwrapped_tokens(
    bases, inputs, reference, backbone, use_shift, passes, train_stem
):
    model = _wrapped(bases, backbone, use_shift, passes, train_stem)
    kwargs = _generate_kwargs(inputs)
    expected = reference(backbone, "tokens")
    assert torch.equal(model.generate(point_clouds=inputs["black"][None], **kwargs), expected)
    coloured = model.generate(point_clouds=inputs["coloured"][None], **kwargs)
    assert coloured.shape == expected.shape


@pytest.mark.parametrize("backbone,use_shift,passes,train_stem", COMBOS)
def test_a_bf16_host_keeps_the_plugin_in_float32_and_black_identity(
    bases, inputs, reference, backbone, use_shift, passes, train_stem
):
    model = _wrapped(bases, backbone, use_shift, passes, train_stem).to(torch.bfloat16)
    plugin_params = list(rgbb.get_plugin(model).parameters())
    assert plugin_params and all(p.dtype == torch.float32 for p in plugin_params)
    expected = reference(backbone, "bf16_logits")
    black = _logits(model, inputs, inputs["black"])
    coloured = _logits(model, inputs, inputs["coloured"])
    assert black.dtype == coloured.dtype == torch.bfloat16
    torch.testing.assert_close(black, expected, atol=1e-5, rtol=0)
    assert torch.isfinite(coloured.float()).all() and (coloured.float() - expected.float()).abs().max() > 0
