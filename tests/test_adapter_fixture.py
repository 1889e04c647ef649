"""Adapters saved before the architecture restructuring still load to the same outputs.

``tests/fixtures/adapter_v1/`` was written by ``save_adapter(..., include_projector=True)`` of the code before the
restructuring (``tests/fixtures/make_adapter_fixture.py`` documents how); the host it belongs to is rebuilt from its
stored config and weights, so nothing here depends on how transformers initialises a model.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

import spatiallm_rgbb as rgbb
from spatiallm_rgbb.models.host import SpatialLMLikeConfig, SpatialLMLikeForCausalLM

FIXTURES = Path(__file__).resolve().parent / "fixtures"
ADAPTER = FIXTURES / "adapter_v1"


def _host() -> torch.nn.Module:
    config = SpatialLMLikeConfig(**json.loads((FIXTURES / "adapter_v1_host.json").read_text()))
    config._attn_implementation = "sdpa"
    model = SpatialLMLikeForCausalLM(config).eval()
    state = {k: v.float() for k, v in load_file(str(FIXTURES / "adapter_v1_host.safetensors")).items()}
    model.load_state_dict(state, strict=True)
    return model


@pytest.fixture(scope="module")
def expected():
    return load_file(str(FIXTURES / "adapter_v1_expected.safetensors"))


def _inputs(expected, point_clouds=None):
    names = ("input_ids", "attention_mask", "labels")
    return {**{k: expected[k] for k in names}, "point_clouds": expected["point_clouds"] if point_clouds is None else point_clouds}


def test_the_v1_adapter_loads_into_a_fresh_host_and_reproduces_its_logits_and_loss(expected):
    model = rgbb.wrap(_host(), adapter=ADAPTER)
    with torch.no_grad():
        out = model(**_inputs(expected))
    torch.testing.assert_close(out.logits, expected["logits"], atol=1e-5, rtol=0)
    torch.testing.assert_close(out.loss.reshape(1), expected["loss"], atol=1e-5, rtol=0)
    config = rgbb.get_plugin(model).config
    assert (config.alpha, config.delta_hidden, config.lambda_ratio) == (0.5, 16, 0.05)


def test_the_fixture_is_not_trivial_the_codes_the_plugin_and_the_regularizers_move_the_outputs(expected):
    """Guards the fixture itself: were the codes, the plugin weights or the regularizers inert, the test above
    could pass with an adapter that did not load."""
    bare = _host()
    with torch.no_grad():
        host_only = bare(**_inputs(expected, expected["point_clouds"][..., :9]))
    assert (host_only.logits - expected["logits"]).abs().max() > 1e-2  # plugin + saved projector change the logits

    model = rgbb.wrap(_host(), adapter=ADAPTER)
    black = expected["point_clouds"].clone()
    black[..., 9:] = torch.where(torch.isnan(black[..., 9:]), black[..., 9:], torch.zeros(()))
    with torch.no_grad():
        out_black = model(**_inputs(expected, black))
    assert (out_black.logits - expected["logits"]).abs().max() > 1e-3  # the code columns and the shift matter
    assert float(expected["loss"]) != pytest.approx(float(expected["loss_ar"]), abs=1e-4)  # regularizers matter
