"""Backbone registry (detection, custom adapters) and swap_backbone."""

from __future__ import annotations

import warnings

import pytest
import torch
from torch import nn

import spatiallm_rgbb as rgbb
from spatiallm_rgbb.adapters import (
    FALLBACK_PRIORITY,
    AdapterLookupError,
    BackboneAdapter,
    detect_adapter,
    get_adapter,
    register_adapter,
    registered_adapters,
    unregister_adapter,
)
from spatiallm_rgbb.codes import append_groups
from spatiallm_rgbb.models.sonata_like import sonata_like_tiny
from spatiallm_rgbb.models.utonia_like import utonia_like_tiny
from scenes import make_scene


def test_detection_by_structure():
    assert detect_adapter(sonata_like_tiny()).name == "sonata"
    assert detect_adapter(utonia_like_tiny()).name == "utonia"


def test_unknown_structure_lists_registered_adapters_and_how_to_register():
    with pytest.raises(AdapterLookupError) as err:
        detect_adapter(nn.Linear(3, 3))
    text = str(err.value)
    for name in registered_adapters():
        assert name in text
    assert "@spatiallm_rgbb.adapters.register_adapter" in text and "\\n" not in text and not text.startswith("'")
    with pytest.raises(KeyError, match="registered: \\['sonata', 'utonia'"):
        get_adapter("nope")
    with pytest.raises(ValueError, match="no backbone adapter named 'nope'"):  # one type: a KeyError and a ValueError
        get_adapter("nope")
    assert registered_adapters()[-1] == "stem_path"  # the generic fallback is asked last


class OddEncoder(nn.Module):
    """An encoder with the default PTv3 stem path but no family name: the generic fallback would take it."""

    def __init__(self):
        super().__init__()
        self.embedding = nn.Module()
        self.embedding.stem = nn.Module()
        self.embedding.stem.linear = nn.Linear(6, 8)

    def forward(self, data):
        return self.embedding.stem.linear(data["feat"])


def test_a_custom_adapter_registers_with_the_decorator_and_is_detected_before_the_fallback():
    assert detect_adapter(OddEncoder()).name == "stem_path"  # before registration: the fallback
    try:

        @register_adapter("odd")
        class OddAdapter(BackboneAdapter):
            @classmethod
            def matches(cls, backbone):
                return isinstance(backbone, OddEncoder)

        assert registered_adapters().index("odd") < registered_adapters().index("stem_path")
        assert isinstance(detect_adapter(OddEncoder()), OddAdapter)  # detection really picks it
        with pytest.raises(ValueError, match="already registered"):
            register_adapter("odd")(OddAdapter)

        class Host(nn.Module):
            def __init__(self):
                super().__init__()
                self.point_backbone = OddEncoder()
                self.point_proj = nn.Linear(8, 4)

        host = Host()
        rgbb.wrap(host)  # "auto": detected by structure
        assert rgbb.get_plugin(host).adapter_name == "odd"
        s = make_scene(50)
        rows = append_groups(s["rows"], s["groups"])
        out = host.point_backbone({"feat": rows[:, 3:], "batch": torch.zeros(50, dtype=torch.long)})
        assert out.shape == (50, 8)
        rgbb.unwrap(host)
    finally:
        unregister_adapter("odd")
    assert "odd" not in registered_adapters()
    with pytest.raises(AdapterLookupError, match="to unregister"):
        unregister_adapter("odd")


def test_registration_checks_the_class_and_priorities_order_detection():
    with pytest.raises(TypeError, match="subclass of spatiallm_rgbb.adapters.BackboneAdapter"):
        register_adapter("not_an_adapter")(dict)
    with pytest.raises(TypeError, match="priority must be an int"):
        register_adapter("bad_priority", priority="high")(type("A", (BackboneAdapter,), {}))
    assert "not_an_adapter" not in registered_adapters() and "bad_priority" not in registered_adapters()
    try:
        @register_adapter("first", priority=10)
        class First(BackboneAdapter):
            @classmethod
            def matches(cls, backbone):
                return cls.has_stem(backbone)

        assert registered_adapters()[0] == "first"
        assert detect_adapter(sonata_like_tiny()).name == "first"  # priority 10 beats the built-ins (0)
    finally:
        unregister_adapter("first")
    assert detect_adapter(sonata_like_tiny()).name == "sonata" and FALLBACK_PRIORITY < 0


def test_host_attribute_names_are_configurable():
    class OtherHost(nn.Module):
        def __init__(self):
            super().__init__()
            self.encoder3d = sonata_like_tiny()
            self.mm_projector = nn.Sequential(nn.Linear(64, 64), nn.GELU(), nn.Linear(64, 16))

    host = OtherHost()
    with pytest.raises(AttributeError, match="backbone_attr"):
        rgbb.wrap(host)
    rgbb.wrap(host, rgbb.RGBBConfig(backbone_attr="encoder3d", projector_attr="mm_projector"))
    assert rgbb.get_plugin(host).token_width == 64


def test_swap_to_a_utonia_like_encoder_keeps_the_host_working(host, prompt, scene):
    rgbb.wrap(host)
    rows = append_groups(scene["rows"], scene["groups"])[None]
    old = host.point_backbone
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # same width: no warning expected
        previous = rgbb.swap_backbone(host, "utonia", module=utonia_like_tiny())
    assert previous is old
    assert rgbb.get_plugin(host).adapter_name == "utonia"
    seen = []
    host.point_proj.register_forward_hook(lambda m, a, o: seen.append(a[0]))
    with torch.no_grad():
        logits = host(**prompt, point_clouds=rows).logits
        host(**prompt, point_clouds=append_groups(scene["rows"], torch.zeros_like(scene["groups"]))[None])
    assert torch.isfinite(logits).all()
    assert isinstance(seen[0], torch.Tensor)  # the host still receives a token tensor
    assert (seen[0] - seen[1]).abs().max() > 1e-5  # and colour still shifts it


def test_swap_with_another_width_rebuilds_the_projector_input_and_warns(host, prompt, scene):
    rgbb.wrap(host)
    hidden = host.point_proj.out_features
    with pytest.warns(UserWarning, match="token width is 32, the projector took 64"):
        rgbb.swap_backbone(host, "utonia", enc_channels=(16, 24, 32), enc_num_head=(1, 2, 4))
    assert host.point_proj.in_features == 32 and host.point_proj.out_features == hidden
    assert rgbb.get_plugin(host).token_width == 32
    rows = append_groups(scene["rows"], scene["groups"])[None]
    with torch.no_grad():
        assert torch.isfinite(host(**prompt, point_clouds=rows).logits).all()


def test_swap_output_hook_lives_with_the_installed_encoder_and_leaves_with_it(host, prompt, scene):
    rgbb.wrap(host)
    original = host.point_backbone
    first = utonia_like_tiny()
    rgbb.swap_backbone(host, "utonia", module=first)
    assert len(first._forward_hooks) == 2  # the plugin's backbone hook and the swap's token-tensor hook
    second = utonia_like_tiny()
    returned = rgbb.swap_backbone(host, "utonia", module=second)
    assert returned is first and len(first._forward_hooks) == 0 and not hasattr(first, "_rgbb_swap_hooks")
    returned = rgbb.swap_backbone(host, "sonata", module=original)
    assert returned is second and len(second._forward_hooks) == 0
    rows = append_groups(scene["rows"], scene["groups"])[None]
    with torch.no_grad():
        assert torch.isfinite(host(**prompt, point_clouds=rows).logits).all()
    rgbb.unwrap(host)
    # installed by a swap, the original encoder carries the swap's (pass-through) hook, which unwrap leaves
    assert [type(h.__self__).__name__ for h in original._forward_hooks.values()] == ["TokenTensorOutput"]
