"""save_adapter / wrap(adapter=...): PEFT-style artefacts that restore the same logits."""

from __future__ import annotations

import json

import pytest
import torch
from torch import nn
from safetensors.torch import load_file

import spatiallm_rgbb as rgbb
from spatiallm_rgbb.codes import append_groups
from spatiallm_rgbb.models.reference import build_reference_host
from spatiallm_rgbb.models.sonata_like import sonata_like_tiny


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
    labels = prompt["input_ids"].clone()
    with torch.no_grad():
        expected = model(**prompt, point_clouds=rows).logits
        expected_loss = model(**prompt, point_clouds=rows, labels=labels).loss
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
        got_loss = fresh(**prompt, point_clouds=rows, labels=labels).loss
    torch.testing.assert_close(got, expected, atol=0, rtol=0)
    torch.testing.assert_close(got_loss, expected_loss, atol=0, rtol=0)  # the ratio head acts on the loss only
    saved, loaded = rgbb.get_plugin(model).state_dict(), rgbb.get_plugin(fresh).state_dict()
    assert sorted(loaded) == sorted(saved) == sorted(tensors)
    for key, value in saved.items():
        assert torch.equal(loaded[key], value) and torch.equal(tensors[key], value), key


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


# ------------------------------------------------------------------------------------------------ crash safety
_SAVE_LOOP = r"""
import sys, torch
from torch import nn
import spatiallm_rgbb as rgbb
from spatiallm_rgbb.models.sonata_like import sonata_like_tiny

torch.set_num_threads(1)
host = nn.Module()
host.point_backbone = sonata_like_tiny()
host.point_proj = nn.Linear(64, 8)
rgbb.wrap(host)
plugin = rgbb.get_plugin(host)
i = 0
while True:
    i += 1
    with torch.no_grad():
        for p in plugin.parameters():
            p.fill_(float(i))
    plugin.config.alpha = i * 1e-3  # the config and the weights of one save agree
    rgbb.save_adapter(host, sys.argv[1])
    if i == 1:
        print("ready", flush=True)
"""


@pytest.mark.slow
def test_a_killed_save_leaves_exactly_the_old_or_the_new_adapter(tmp_path):
    import random
    import signal
    import subprocess
    import sys
    import time

    folder = tmp_path / "adapter"
    rng = random.Random(0)
    seen = set()
    for attempt in range(3):
        proc = subprocess.Popen([sys.executable, "-c", _SAVE_LOOP, str(folder)], stdout=subprocess.PIPE, text=True)
        try:
            assert proc.stdout.readline().strip() == "ready"
            time.sleep(rng.uniform(0.02, 0.6))
        finally:
            proc.send_signal(signal.SIGKILL)
            proc.wait()
        saved = rgbb.read_adapter(folder)  # loads: a complete adapter
        values = {float(v.unique()[0]) for v in saved.tensors.values()}
        assert all(v.unique().numel() == 1 for v in saved.tensors.values()) and len(values) == 1  # one save's weights
        version = values.pop()
        assert saved.config.alpha == pytest.approx(version * 1e-3, abs=1e-12)  # ... with that save's config
        seen.add(version)
    assert seen  # every attempt loaded a complete adapter


# ------------------------------------------------------------------------------------------------ model card, Hub
def test_model_card_names_widths_config_and_how_to_load(tmp_path, host):
    rgbb.wrap(host, rgbb.RGBBConfig(alpha=0.25))
    out = rgbb.save_adapter(host, tmp_path / "a")
    card = (out / "README.md").read_text()
    assert "token width 64" in card and "`alpha` | `0.25`" in card and 'adapter="path/to/this/folder"' in card
    (out / "README.md").write_text("my own notes\n")  # a card the user wrote is kept on the next save
    rgbb.save_adapter(host, out)
    assert (out / "README.md").read_text() == "my own notes\n"


_HUB_LOAD = r"""
import sys, torch
from torch import nn
import spatiallm_rgbb as rgbb
from spatiallm_rgbb.models.sonata_like import sonata_like_tiny

host = nn.Module()
host.point_backbone = sonata_like_tiny()
host.point_proj = nn.Linear(64, 8)
rgbb.wrap(host, adapter=sys.argv[1])
print(float(rgbb.get_plugin(host).code_stem.weight.sum()), rgbb.get_plugin(host).config.alpha)
rgbb.unwrap(host)
try:
    rgbb.wrap(host, adapter=sys.argv[2])
except FileNotFoundError as err:
    print("missing:", err)
"""


@pytest.mark.slow
def test_wrap_resolves_a_hub_id_from_the_local_cache_offline(tmp_path):
    import os
    import subprocess
    import sys

    host = nn.Module()
    host.point_backbone = sonata_like_tiny()
    host.point_proj = nn.Linear(64, 8)
    rgbb.wrap(host, rgbb.RGBBConfig(alpha=0.375))
    with torch.no_grad():
        rgbb.get_plugin(host).code_stem.weight.fill_(0.5)
    commit = "0123456789abcdef0123456789abcdef01234567"
    repo = tmp_path / "hub" / "models--my-org--rgbb-demo"
    rgbb.save_adapter(host, repo / "snapshots" / commit)
    (repo / "refs").mkdir()
    (repo / "refs" / "main").write_text(commit)
    env = dict(os.environ, HF_HUB_CACHE=str(tmp_path / "hub"), HF_HUB_OFFLINE="1", OMP_NUM_THREADS="1")
    done = subprocess.run([sys.executable, "-c", _HUB_LOAD, "my-org/rgbb-demo", "my-org/not-cached"], env=env,
                          capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr
    first, second = done.stdout.splitlines()
    total, alpha = first.split()
    assert float(total) == pytest.approx(0.5 * 3 * rgbb.get_plugin(host).stem_width) and float(alpha) == 0.375
    assert second.startswith("missing:") and "my-org/not-cached" in second and "HF cache" in second


# ------------------------------------------------------------------------------------------------ property test
def test_the_adapter_json_reader_raises_only_documented_errors(tmp_path):
    from hypothesis import HealthCheck, given, settings
    from hypothesis import strategies as st

    host = nn.Module()
    host.point_backbone = sonata_like_tiny()
    host.point_proj = nn.Linear(64, 8)
    rgbb.wrap(host)
    folder = rgbb.save_adapter(host, tmp_path / "a")
    valid = json.loads((folder / "rgbb_config.json").read_text())
    scalars = st.none() | st.booleans() | st.integers(-10, 10**6) | st.floats(allow_nan=True, allow_infinity=True) | st.text(max_size=8)
    values = st.recursive(scalars, lambda kids: st.lists(kids, max_size=3) | st.dictionaries(st.text(max_size=6), kids, max_size=3), max_leaves=6)
    keys = sorted(valid) + sorted("rgbb_config." + k for k in valid["rgbb_config"])

    def mutate(meta, key, value, drop):
        meta = json.loads(json.dumps(meta))
        target, name = (meta["rgbb_config"], key.split(".", 1)[1]) if key.startswith("rgbb_config.") else (meta, key)
        if drop:
            target.pop(name, None)
        else:
            target[name] = value
        return json.dumps(meta).encode()

    documents = (
        st.tuples(st.sampled_from(keys), values, st.booleans()).map(lambda t: mutate(valid, *t))
        | values.map(lambda v: json.dumps(v).encode())
        | st.binary(max_size=64)
    )

    @settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
    @given(documents)
    def check(document):
        (folder / "rgbb_config.json").write_bytes(document)
        try:
            saved = rgbb.read_adapter(folder)
        except ValueError as err:
            assert "rgbb_config.json" in str(err)
            return
        assert isinstance(saved.config, rgbb.RGBBConfig)  # whatever loads is a valid, checked config
        rgbb.RGBBConfig(**saved.config.to_dict())

    check()


def test_save_adapter_warns_once_when_host_weights_changed_since_wrap(tmp_path):
    """A full fine-tune changes the host: the adapter alone no longer reproduces the model, and save_adapter says so
    (once per wrapped model); dtype moves and training the plugin alone stay silent."""
    import warnings

    import spatiallm_rgbb as rgbb
    from spatiallm_rgbb.models.reference import build_reference_host

    model, _ = build_reference_host("tiny", seed=0)
    rgbb.wrap(model)
    with torch.no_grad():
        rgbb.get_plugin(model).code_stem.weight.add_(0.1)  # the plugin's own weights: no warning
    model.to(torch.bfloat16).float()
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        rgbb.save_adapter(model, tmp_path / "a")
    opt = torch.optim.SGD([p for n, p in model.named_parameters() if n.startswith("model.")], lr=0.1)
    for p in opt.param_groups[0]["params"]:
        p.grad = torch.ones_like(p)
    opt.step()
    with pytest.warns(UserWarning, match="host weight tensors changed since wrap.*Save the host too"):
        rgbb.save_adapter(model, tmp_path / "b")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        rgbb.save_adapter(model, tmp_path / "c")  # once per wrapped model


def test_the_smallest_positive_width_is_a_valid_field(tmp_path, host):
    """Widths are positive integers: 1 passes the reader's field check (0 is refused, see test_bad_inputs_api)."""
    from spatiallm_rgbb.adapter_io import read_adapter

    rgbb.wrap(host)
    folder = rgbb.save_adapter(host, tmp_path / "a")
    meta = json.loads((folder / "rgbb_config.json").read_text())
    meta["base_in_channels"] = 1
    (folder / "rgbb_config.json").write_text(json.dumps(meta))
    assert read_adapter(folder).meta["base_in_channels"] == 1
    with pytest.raises(ValueError, match="saved for base in channels 1, but this host has 6"):
        rgbb.wrap(build_reference_host("tiny", seed=0)[0], adapter=folder)


def test_rgbb_keys_in_finds_top_level_and_nested_plugin_tensors(tmp_path):
    from spatiallm_rgbb.adapter_io import rgbb_keys_in

    weight_map = {"rgbb.code_stem.weight": "a", "base_model.model.rgbb.shift.router.0.bias": "a",
                  "model.embed_tokens.weight": "a", "xrgbb.other": "a"}
    (tmp_path / "model.safetensors.index.json").write_text(json.dumps({"weight_map": weight_map}))
    assert rgbb_keys_in(tmp_path) == ["base_model.model.rgbb.shift.router.0.bias", "rgbb.code_stem.weight"]


def test_load_plugin_state_is_strict_by_default(host):
    from spatiallm_rgbb.plugin_state import load_plugin_state

    rgbb.wrap(host)
    plugin = rgbb.get_plugin(host)
    state = {k: v.clone() for k, v in plugin.state_dict().items()}
    del state["shift.router.0.bias"]
    with pytest.raises(ValueError, match=r"missing \['shift.router.0.bias'\]"):
        load_plugin_state(host, plugin, state, source="here")
    assert load_plugin_state(host, plugin, state, source="here", strict=False) == ["shift.router.0.bias"]
