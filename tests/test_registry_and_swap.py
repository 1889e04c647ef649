"""Backbone registry (detection, custom adapters) and swap_backbone."""

from __future__ import annotations

import warnings

import pytest
import torch
from torch import nn

import spatiallm_rgbb as rgbb
from spatiallm_rgbb.adapters import (
    BackboneAdapter,
    detect_adapter,
    get_adapter,
    register_adapter,
    registered_adapters,
)
from spatiallm_rgbb.adapters import registry as registry_module
from spatiallm_rgbb.codes import append_groups
from spatiallm_rgbb.models.sonata_like import sonata_like_tiny
from spatiallm_rgbb.models.utonia_like import utonia_like_tiny
from scenes import make_scene


def test_detection_by_structure():
    assert detect_adapter(sonata_like_tiny()).name == "sonata"
    assert detect_adapter(utonia_like_tiny()).name == "utonia"


def test_unknown_structure_lists_registered_adapters_and_how_to_register():
    with pytest.raises(TypeError) as err:
        detect_adapter(nn.Linear(3, 3))
    text = str(err.value)
    for name in registered_adapters():
        assert name in text
    assert "@register_adapter" in text
    with pytest.raises(KeyError, match="registered: \\['sonata', 'utonia'"):
        get_adapter("nope")


def test_a_custom_adapter_registers_with_the_decorator_and_is_detected():
    class OddEncoder(nn.Module):
        def __init__(self):
            super().__init__()
            self.inp = nn.Linear(6, 8)

        def forward(self, data):
            return self.inp(data["feat"])

    try:

        @register_adapter("odd")
        class OddAdapter(BackboneAdapter):
            stem_path = "inp"

            @classmethod
            def matches(cls, backbone):
                return isinstance(backbone, OddEncoder)

        # registered after the built-ins: detected only when they decline
        assert "odd" in registered_adapters()
        with pytest.raises(KeyError, match="already registered"):
            register_adapter("odd")(OddAdapter)

        class Host(nn.Module):
            def __init__(self):
                super().__init__()
                self.point_backbone = OddEncoder()
                self.point_proj = nn.Linear(8, 4)

        host = Host()
        rgbb.wrap(host, rgbb.RGBBConfig(backbone_adapter="odd"))
        s = make_scene(50)
        rows = append_groups(s["rows"], s["groups"])
        out = host.point_backbone({"feat": rows[:, 3:], "batch": torch.zeros(50, dtype=torch.long)})
        assert out.shape == (50, 8)
        rgbb.unwrap(host)
    finally:
        registry_module._ADAPTERS.pop("odd", None)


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
