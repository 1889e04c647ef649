"""The feature hook: width rules, code validation, the zero-initialised stem columns, the code helpers."""

from __future__ import annotations

import numpy as np
import pytest
import torch

import spatiallm_rgbb as rgbb
from spatiallm_rgbb.codes import append_groups, codes_to_groups, groups_to_codes, validate_codes
from scenes import make_scene


def _backbone_input(rows: torch.Tensor) -> dict:
    return {
        "coord": rows[:, 3:6].float(),
        "grid_coord": rows[:, :3].int(),
        "feat": rows[:, 3:].float(),
        "batch": torch.zeros(rows.shape[0], dtype=torch.long),
    }


def test_feat_of_another_width_names_both_counts(host):
    rgbb.wrap(host)
    s = make_scene(200)
    rows = torch.cat([s["rows"], torch.zeros(200, 1)], dim=1)  # base 6 + 1
    with pytest.raises(ValueError, match=r"7 channels; expected 6 .* or 9"):
        host.point_backbone(_backbone_input(rows))


@pytest.mark.parametrize(
    "bad, message",
    [
        ((1.0, 1.0, 0.0), "more than one non-zero code channel"),
        ((-0.5, 0.0, 0.0), "negative code value"),
        ((0.0, 1.5, 0.0), "code value above 1"),
        ((float("nan"), 0.0, 0.0), "NaN in the code"),
    ],
)
def test_invalid_codes_raise_with_the_number_of_points(host, bad, message):
    rgbb.wrap(host)
    s = make_scene(300)
    rows = append_groups(s["rows"], s["groups"])
    rows[:7, -3:] = torch.tensor(bad)
    with pytest.raises(ValueError, match=f"7 points have .*{message.split()[-1]}"):
        host.point_backbone(_backbone_input(rows))


def test_intensity_scaled_codes_are_valid_and_reach_the_tokens(host, prompt):
    rgbb.wrap(host)
    # at initialisation the code columns are zero (intensity cannot matter yet); give them trained-like weights
    torch.nn.init.normal_(rgbb.get_plugin(host).code_stem.weight)
    s = make_scene(600, seed=3)
    seen = []
    host.point_proj.register_forward_hook(lambda m, a, o: seen.append(a[0].detach().clone()))
    with torch.no_grad():
        for intensity in (1.0, 0.25):
            rows = append_groups(s["rows"], s["groups"], intensity=intensity)
            host(**prompt, point_clouds=rows[None])
    assert (seen[0] - seen[1]).abs().max() > 1e-5


def test_code_columns_act_exactly_like_a_wider_stem_linear(host):
    """out = stem([raw; code]) with the 3 extra columns equal to rgbb.code_stem.weight."""
    rgbb.wrap(host)
    plugin = rgbb.get_plugin(host)
    torch.nn.init.normal_(plugin.code_stem.weight)
    stem = host.point_backbone.embedding.stem.linear
    s = make_scene(256, seed=5)
    rows = append_groups(s["rows"], s["groups"], intensity=0.75)
    seen = []
    handle = stem.register_forward_hook(lambda m, a, o: seen.append(o.detach().clone()))
    with torch.no_grad():
        host.point_backbone(_backbone_input(rows))
    handle.remove()
    wide = torch.nn.Linear(9, stem.out_features)
    with torch.no_grad():
        wide.weight.copy_(torch.cat([stem.weight, plugin.code_stem.weight], dim=1))
        wide.bias.copy_(stem.bias)
        expected = wide(rows[:, 3:])
    # the probe hook was registered after the plugin's stem hook, so it sees the plugin's output
    torch.testing.assert_close(seen[0], expected, atol=1e-5, rtol=1e-5)


def test_groups_codes_round_trip_and_reject_bad_ids():
    groups = np.array([0, 1, 2, 3, 3, 0])
    codes = groups_to_codes(groups)
    assert codes.shape == (6, 3) and codes.dtype == np.float32
    assert np.array_equal(codes_to_groups(codes), groups)
    t = groups_to_codes(torch.tensor(groups), intensity=0.5)
    assert torch.equal(codes_to_groups(t), torch.tensor(groups))
    assert float(t.max()) == 0.5
    with pytest.raises(ValueError, match="1 of 3 points"):
        groups_to_codes(np.array([0, 4, 1]))
    with pytest.raises(ValueError, match=r"intensity must be in \(0, 1\]"):
        groups_to_codes(groups, intensity=0.0)
    with pytest.raises(ValueError, match=r"expected shape \(N, 3\)"):
        validate_codes(np.zeros((4, 2)))


def test_append_codes_keeps_nan_padding_rows_whole():
    rows = torch.randn(5, 9)
    rows[3:] = float("nan")
    out = append_groups(rows, torch.tensor([1, 2, 3, 0, 0]))
    assert out.shape == (5, 12)
    assert torch.isnan(out[3:]).all()
    assert torch.equal(out[:3, -3:], torch.eye(3))
    with pytest.raises(ValueError, match="do not match point_clouds"):
        rgbb.append_codes(rows, torch.zeros(4, 3))


def test_fused_code_check_agrees_with_the_detailed_validation():
    from hypothesis import given, settings
    from hypothesis import strategies as st

    from spatiallm_rgbb.codes import codes_are_valid

    values = st.sampled_from([0.0, 0.25, 1.0, -0.5, 1.5, float("nan")])

    @settings(max_examples=200, deadline=None)
    @given(st.lists(st.tuples(values, values, values), min_size=1, max_size=6))
    def check(rows):
        codes = torch.tensor(rows, dtype=torch.float32)
        try:
            validate_codes(codes)
            detailed = True
        except ValueError:
            detailed = False
        assert codes_are_valid(codes) == detailed

    check()
