"""Bad inputs to the core API (issue 10): every row asserts the exception type AND that the message names the
offending field / file / value. Rows: the config (constructor, assignment, from_dict), the saved adapter files
(JSON fields, tensors, unreadable files), loading into a host that does not fit, the forward inputs, and the
entry points' arguments."""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path
from typing import Callable, Dict, Tuple

import numpy as np
import pytest
import torch
from safetensors.torch import load_file, save_file
from torch import nn

import spatiallm_rgbb as rgbb
from spatiallm_rgbb.adapters import AdapterLookupError, get_adapter, register_adapter
from spatiallm_rgbb.codes import append_groups
from spatiallm_rgbb.models.sonata_like import sonata_like_tiny
from spatiallm_rgbb.models.utonia_like import utonia_like_tiny
from scenes import make_scene

CONFIG, WEIGHTS = "rgbb_config.json", "rgbb_adapter.safetensors"


class TinyHost(nn.Module):
    """The smallest host the plugin wraps: a point encoder and a projector (forward = encoder + projector)."""

    def __init__(self, encoder=None, width=64):
        super().__init__()
        self.point_backbone = encoder if encoder is not None else sonata_like_tiny()
        self.point_proj = nn.Linear(width, 8)

    def forward(self, point_clouds=None, labels=None):
        rows = point_clouds[0]
        rows = rows[~torch.isnan(rows).any(dim=1)]
        data = {"coord": rows[:, 3:6], "grid_coord": rows[:, :3].long(), "feat": rows[:, 3:],
                "batch": torch.zeros(rows.shape[0], dtype=torch.long)}
        return {"logits": self.point_proj(self.point_backbone(data))}


def raises_naming(exc: type, fn: Callable[[], object], *names: str) -> BaseException:
    with pytest.raises(exc) as info:
        fn()
    text = str(info.value)
    assert text and "Traceback" not in text
    for name in names:
        assert name in text, f"{name!r} not in {text!r}"
    return info.value


# ------------------------------------------------------------------------------------------------ the config
CONFIG_ROWS: Dict[str, Tuple[dict, type, Tuple[str, ...]]] = {
    "use_shift_str": ({"use_shift": "no"}, TypeError, ("use_shift", "True or False", "'no'")),
    "use_shift_int": ({"use_shift": 1}, TypeError, ("use_shift",)),
    "train_code_stem_str": ({"train_code_stem": "yes"}, TypeError, ("train_code_stem",)),
    "train_code_stem_none": ({"train_code_stem": None}, TypeError, ("train_code_stem",)),
    "alpha_inf": ({"alpha": math.inf}, ValueError, ("alpha", "finite")),
    "alpha_nan": ({"alpha": math.nan}, ValueError, ("alpha", "finite")),
    "alpha_negative": ({"alpha": -1.0}, ValueError, ("alpha", ">= 0")),
    "alpha_str": ({"alpha": "0.1"}, TypeError, ("alpha", "number", "'0.1'")),
    "alpha_bool": ({"alpha": True}, TypeError, ("alpha",)),
    "alpha_none": ({"alpha": None}, TypeError, ("alpha",)),
    "lambda_ratio_negative": ({"lambda_ratio": -0.1}, ValueError, ("lambda_ratio", ">= 0")),
    "lambda_budget_inf": ({"lambda_budget": math.inf}, ValueError, ("lambda_budget", "finite")),
    "lambda_entropy_inf": ({"lambda_entropy": math.inf}, ValueError, ("lambda_entropy", "finite")),
    "lambda_entropy_minus_inf": ({"lambda_entropy": -math.inf}, ValueError, ("lambda_entropy",)),
    "lambda_entropy_nan": ({"lambda_entropy": math.nan}, ValueError, ("lambda_entropy", "finite")),
    "eps_inf": ({"eps": math.inf}, ValueError, ("eps", "finite")),
    "eps_zero": ({"eps": 0.0}, ValueError, ("eps", "> 0")),
    "eps_negative": ({"eps": -1e-6}, ValueError, ("eps", "> 0")),
    "delta_hidden_zero": ({"delta_hidden": 0}, ValueError, ("delta_hidden", ">= 1")),
    "delta_hidden_float": ({"delta_hidden": 2.5}, TypeError, ("delta_hidden", "integer")),
    "router_hidden_str": ({"router_hidden": "8"}, TypeError, ("router_hidden",)),
    "aux_hidden_bool": ({"aux_hidden": True}, TypeError, ("aux_hidden",)),
    "budget_float": ({"prototype_point_budget": 2.5}, TypeError, ("prototype_point_budget", "integer")),
    "budget_zero": ({"prototype_point_budget": 0}, ValueError, ("prototype_point_budget", ">= 1")),
    "budget_negative": ({"prototype_point_budget": -3}, ValueError, ("prototype_point_budget",)),
    "budget_str": ({"prototype_point_budget": "10"}, TypeError, ("prototype_point_budget",)),
    "passes_unknown": ({"prototype_passes": "fast"}, ValueError, ("prototype_passes", "'batched'", "'fast'")),
    "passes_none": ({"prototype_passes": None}, TypeError, ("prototype_passes",)),
    "grad_unknown": ({"prototype_grad": "sometimes"}, ValueError, ("prototype_grad", "'always'")),
    "seed_negative": ({"prototype_seed": -1}, ValueError, ("prototype_seed",)),
    "seed_float": ({"prototype_seed": 1.5}, TypeError, ("prototype_seed",)),
    "backbone_adapter_empty": ({"backbone_adapter": ""}, TypeError, ("backbone_adapter", "non-empty")),
    "backbone_adapter_int": ({"backbone_adapter": 3}, TypeError, ("backbone_adapter",)),
    "backbone_attr_none": ({"backbone_attr": None}, TypeError, ("backbone_attr",)),
    "projector_attr_int": ({"projector_attr": 1}, TypeError, ("projector_attr",)),
    "stem_path_int": ({"stem_path": 5}, TypeError, ("stem_path", "or None")),
}


@pytest.mark.parametrize("kwargs,exc,names", [pytest.param(*v, id=k) for k, v in CONFIG_ROWS.items()])
def test_config_constructor_refuses(kwargs, exc, names):
    err = raises_naming(exc, lambda: rgbb.RGBBConfig(**kwargs), *names)
    assert isinstance(err, ValueError)  # type errors are ConfigTypeError: a TypeError AND a ValueError
    raises_naming(ValueError, lambda: rgbb.RGBBConfig.from_dict(kwargs), *names)  # the same check, one place


@pytest.mark.parametrize("field,value", [("alpha", math.inf), ("use_shift", "no"), ("lambda_entropy", math.nan),
                                         ("prototype_point_budget", 2.5), ("prototype_passes", "fast")])
def test_config_assignment_is_validated_like_the_constructor(field, value):
    cfg = rgbb.RGBBConfig()
    raises_naming(ValueError, lambda: setattr(cfg, field, value), field)
    assert getattr(cfg, field) == getattr(rgbb.RGBBConfig(), field)  # unchanged


def test_config_from_dict_unknown_field_and_not_a_mapping():
    raises_naming(ValueError, lambda: rgbb.RGBBConfig.from_dict({"alpha": 0.1, "nonsense": 1}), "nonsense")
    raises_naming(TypeError, lambda: rgbb.RGBBConfig.from_dict([("alpha", 0.1)]), "mapping", "list")


# ------------------------------------------------------------------------------------------------ saved files
@pytest.fixture(scope="module")
def saved(tmp_path_factory):
    """A valid saved adapter (shift on, perturbed weights) and the host it came from."""
    torch.manual_seed(0)
    host = TinyHost()
    rgbb.wrap(host, rgbb.RGBBConfig(alpha=0.2))
    with torch.no_grad():
        for p in rgbb.get_plugin(host).parameters():
            p.add_(0.05)
    folder = tmp_path_factory.mktemp("saved") / "adapter"
    rgbb.save_adapter(host, folder)
    return folder


def _edit_json(fn):
    def apply(folder: Path):
        meta = json.loads((folder / CONFIG).read_text())
        out = fn(meta)
        (folder / CONFIG).write_text(out if isinstance(out, str) else json.dumps(meta if out is None else out))
    return apply


def _set(path, value):
    def fn(meta):
        target = meta
        for key in path[:-1]:
            target = target[key]
        target[path[-1]] = value
    return _edit_json(fn)


def _drop(path):
    def fn(meta):
        target = meta
        for key in path[:-1]:
            target = target[key]
        del target[path[-1]]
    return _edit_json(fn)


def _edit_tensors(fn):
    def apply(folder: Path):
        tensors = load_file(str(folder / WEIGHTS))
        fn(tensors)
        save_file(tensors, str(folder / WEIGHTS))
    return apply


def _first_key_to(make):
    def fn(tensors):
        key = sorted(tensors)[0]
        tensors[key] = make(tensors[key])
    return _edit_tensors(fn)


def _write(name, data: bytes):
    return lambda folder: (folder / name).write_bytes(data)


def _truncate(folder: Path):
    data = (folder / WEIGHTS).read_bytes()
    (folder / WEIGHTS).write_bytes(data[: len(data) // 2])


FILE_ROWS = {
    "json_garbage": (_write(CONFIG, b"{not json"), ValueError, (CONFIG, "not valid JSON")),
    "json_binary": (_write(CONFIG, b"\xff\xfe\x00"), ValueError, (CONFIG, "not valid JSON")),
    "json_list": (_write(CONFIG, b"[1, 2]"), ValueError, (CONFIG, "JSON object", "list")),
    "json_empty": (_write(CONFIG, b""), ValueError, (CONFIG,)),
    "rgbb_config_null": (_set(["rgbb_config"], None), ValueError, (CONFIG, "'rgbb_config'", "null")),
    "rgbb_config_list": (_set(["rgbb_config"], [1]), ValueError, (CONFIG, "'rgbb_config'", "a list")),
    "rgbb_config_missing": (_drop(["rgbb_config"]), ValueError, (CONFIG, "rgbb_config")),
    "stem_width_str": (_set(["stem_width"], "abc"), ValueError, (CONFIG, "'stem_width'", "'abc'")),
    "stem_width_zero": (_set(["stem_width"], 0), ValueError, (CONFIG, "'stem_width'")),
    "token_width_bool": (_set(["token_width"], True), ValueError, (CONFIG, "'token_width'")),
    "base_channels_float": (_set(["base_in_channels"], 6.5), ValueError, (CONFIG, "'base_in_channels'")),
    "alpha_str": (_set(["rgbb_config", "alpha"], "0.1"), ValueError, (CONFIG, "alpha", "'0.1'")),
    "alpha_infinity": (_edit_json(lambda m: json.dumps(m).replace('"alpha": 0.2', '"alpha": Infinity')),
                       ValueError, (CONFIG, "alpha", "finite")),
    "alpha_nan": (_edit_json(lambda m: json.dumps(m).replace('"alpha": 0.2', '"alpha": NaN')),
                  ValueError, (CONFIG, "alpha", "finite")),
    "alpha_missing": (_drop(["rgbb_config", "alpha"]), ValueError, (CONFIG, "'alpha'", "required")),
    "eps_missing": (_drop(["rgbb_config", "eps"]), ValueError, (CONFIG, "'eps'")),
    "use_shift_str": (_set(["rgbb_config", "use_shift"], "no"), ValueError, (CONFIG, "use_shift")),
    "budget_float": (_set(["rgbb_config", "prototype_point_budget"], 2.5), ValueError,
                     (CONFIG, "prototype_point_budget")),
    "lambda_entropy_negative": (_set(["rgbb_config", "lambda_entropy"], -1), ValueError, (CONFIG, "lambda_entropy")),
    "unknown_config_field": (_set(["rgbb_config", "gamma"], 1), ValueError, (CONFIG, "gamma")),
    "unknown_top_field": (_set(["weights_sha"], "x"), ValueError, (CONFIG, "weights_sha")),
    "extra_not_object": (_set(["rgbb_config", "extra"], 3), ValueError, (CONFIG, "extra")),
    "format_version_future": (_set(["format_version"], 2), ValueError, (CONFIG, "format version 2")),
    "format_version_str": (_set(["format_version"], "1"), ValueError, (CONFIG, "format_version")),
    "format_version_missing": (_drop(["format_version"]), ValueError, (CONFIG, "format_version")),
    "includes_projector_str": (_set(["includes_projector"], "yes"), ValueError, (CONFIG, "includes_projector")),
    "includes_projector_missing": (_drop(["includes_projector"]), ValueError, (CONFIG, "includes_projector")),
    "projector_claimed_absent": (_set(["includes_projector"], True), ValueError,
                                 (CONFIG, "includes_projector: true", "projector")),
    "backbone_adapter_int": (_set(["backbone_adapter"], 5), ValueError, (CONFIG, "'backbone_adapter'")),
    "version_not_str": (_set(["spatiallm_rgbb_version"], 1), ValueError, (CONFIG, "spatiallm_rgbb_version")),
    "weights_truncated": (_truncate, ValueError, (WEIGHTS, "not a readable safetensors file")),
    "weights_garbage": (_write(WEIGHTS, b"garbage" * 10), ValueError, (WEIGHTS, "safetensors")),
    "weights_empty": (_write(WEIGHTS, b""), ValueError, (WEIGHTS,)),
    "tensor_nan": (_first_key_to(lambda t: torch.full_like(t, math.nan)), ValueError, (WEIGHTS, "NaN/inf")),
    "tensor_inf": (_first_key_to(lambda t: torch.full_like(t, math.inf)), ValueError, (WEIGHTS, "NaN/inf")),
    "tensor_one_nan": (_first_key_to(lambda t: t.flatten().index_fill(0, torch.tensor([0]), math.nan).view(t.shape)),
                       ValueError, (WEIGHTS, "1 NaN/inf")),
    "tensor_int64": (_first_key_to(lambda t: t.to(torch.int64)), ValueError, (WEIGHTS, "torch.int64", "floating")),
    "tensor_bool": (_first_key_to(lambda t: t > 0), ValueError, (WEIGHTS, "torch.bool")),
    "config_file_missing": (lambda f: (f / CONFIG).unlink(), FileNotFoundError, (CONFIG,)),
    "weights_file_missing": (lambda f: (f / WEIGHTS).unlink(), FileNotFoundError, (WEIGHTS,)),
}


@pytest.mark.parametrize("mutate,exc,names", [pytest.param(*v, id=k) for k, v in FILE_ROWS.items()])
def test_malformed_adapter_files_are_refused_naming_file_and_field(saved, tmp_path, mutate, exc, names):
    folder = tmp_path / "adapter"
    shutil.copytree(saved, folder)
    rgbb.read_adapter(folder)  # valid before the mutation
    mutate(folder)
    raises_naming(exc, lambda: rgbb.read_adapter(folder), *names)
    host = TinyHost()
    raises_naming(exc, lambda: rgbb.wrap(host, adapter=folder), *names)
    assert not rgbb.is_wrapped(host)


def test_a_format1_file_without_the_later_fields_still_loads(saved, tmp_path):
    """The first format-1 files had no prototype options or train_code_stem (they default), and carried extra."""
    folder = tmp_path / "adapter"
    shutil.copytree(saved, folder)

    def old_style(meta):
        for key in ("prototype_passes", "prototype_grad", "prototype_point_budget", "prototype_seed",
                    "train_code_stem"):
            del meta["rgbb_config"][key]
        meta["rgbb_config"]["extra"] = {}
    _edit_json(old_style)(folder)
    assert rgbb.read_adapter(folder).config == rgbb.RGBBConfig(alpha=0.2)


# ------------------------------------------------------------------------------------------------ load into a host
def _rename_key(tensors):
    key = sorted(tensors)[0]
    tensors["rgbb_extra." + key] = tensors.pop(key)


LOAD_ROWS = {
    "backbone_adapter_mismatch": (_set(["backbone_adapter"], "utonia"), ("backbone adapter 'utonia'", "'sonata'")),
    "token_width_mismatch": (_set(["token_width"], 65), ("token width 65", "64")),
    "stem_width_mismatch": (_set(["stem_width"], 17), ("stem width 17",)),
    "base_channels_mismatch": (_set(["base_in_channels"], 9), ("base in channels 9", "6")),
    "tensor_missing": (_edit_tensors(lambda t: t.pop(sorted(t)[0])), (WEIGHTS, "missing ['code_stem.weight']")),
    "tensor_unexpected": (_edit_tensors(_rename_key), (WEIGHTS, "unexpected ['rgbb_extra.code_stem.weight']")),
    "tensor_shape": (_first_key_to(lambda t: torch.zeros(t.shape[0], 2)), (WEIGHTS, "code_stem.weight", "saved shape")),
    "shift_off_config_shift_weights": (_set(["rgbb_config", "use_shift"], False), (WEIGHTS, "unexpected", "shift.")),
}


@pytest.mark.parametrize("mutate,names", [pytest.param(*v, id=k) for k, v in LOAD_ROWS.items()])
def test_an_adapter_that_does_not_fit_the_host_is_refused_and_the_host_left_unwrapped(saved, tmp_path, mutate, names):
    folder = tmp_path / "adapter"
    shutil.copytree(saved, folder)
    mutate(folder)
    host = TinyHost()
    before = {k: v.clone() for k, v in host.state_dict().items()}
    raises_naming(ValueError, lambda: rgbb.wrap(host, adapter=folder), *names)
    assert not rgbb.is_wrapped(host) and "forward" not in host.__dict__
    assert all(torch.equal(before[k], v) for k, v in host.state_dict().items())


def test_projector_weights_that_do_not_fit_are_refused(tmp_path):
    host = TinyHost()
    rgbb.wrap(host)
    rgbb.save_adapter(host, tmp_path / "a", include_projector=True)
    other = TinyHost()
    other.point_proj = nn.Linear(64, 9)
    raises_naming(ValueError, lambda: rgbb.wrap(other, adapter=tmp_path / "a"), "projector weight", "does not fit", "(9,)")


# ------------------------------------------------------------------------------------------------ forward inputs
@pytest.fixture(scope="module")
def wrapped():
    host = TinyHost()
    rgbb.wrap(host)
    s = make_scene(200)
    return host, append_groups(s["rows"], s["groups"])[None]


def _nan_code_row(rows):
    rows = rows.clone()
    rows[0, 5, -2] = math.nan
    return rows


def _code_out_of_range(rows):
    rows = rows.clone()
    rows[0, 3, -3:] = torch.tensor([2.0, 0.0, 0.0])
    return rows


INPUT_ROWS = {
    "numpy_array": (lambda r: r.numpy(), TypeError, ("torch.Tensor of shape (B, N, C)", "numpy.ndarray")),
    "list": (lambda r: r.tolist(), TypeError, ("torch.Tensor of shape (B, N, C)", "list")),
    "int64": (lambda r: r.nan_to_num().long(), TypeError, ("floating dtype", "torch.int64")),
    "int32": (lambda r: r.nan_to_num().int(), TypeError, ("floating dtype", "torch.int32")),
    "bool": (lambda r: r > 0, TypeError, ("floating dtype", "torch.bool")),
    "two_dims": (lambda r: r[0], ValueError, ("(B, N, C)", "(200, 12)")),
    "nan_code_real_point": (_nan_code_row, ValueError, ("NaN in the code columns", "sample 0, row 5", "padding")),
    "code_out_of_range": (_code_out_of_range, ValueError, ("code",)),
    "row_width": (lambda r: r[..., :-1], ValueError, ("point_clouds rows have 11 columns", "9", "12")),
}


@pytest.mark.parametrize("make,exc,names", [pytest.param(*v, id=k) for k, v in INPUT_ROWS.items()])
def test_bad_point_clouds_are_refused(wrapped, make, exc, names):
    host, rows = wrapped
    with torch.no_grad():
        host(point_clouds=rows)  # the valid input works
        raises_naming(exc, lambda: host(point_clouds=make(rows)), *names)


def test_all_nan_padding_rows_stay_allowed(wrapped):
    host, rows = wrapped
    padded = torch.cat([rows, torch.full((1, 7, rows.shape[-1]), math.nan)], dim=1)
    with torch.no_grad():
        torch.testing.assert_close(host(point_clouds=padded)["logits"], host(point_clouds=rows)["logits"])



APPEND_ROWS = {
    "xyz_only_tensor": (lambda: append_groups(torch.zeros(5, 3), torch.zeros(5, dtype=torch.long)),
                        ("point_clouds of shape (5, 3)", "not host rows", "[grid(3), feat(F)]")),
    "xyz_only_array": (lambda: append_groups(np.zeros((5, 3), np.float32), np.zeros(5, np.int64)),
                       ("point_clouds of shape (5, 3)", "not host rows")),
    "groups_too_short": (lambda: append_groups(torch.zeros(5, 9), torch.zeros(4, dtype=torch.long)),
                         ("groups of shape (4,)", "(5, 9)", "(5,)")),
    "groups_as_codes": (lambda: append_groups(torch.zeros(5, 9), torch.zeros(5, 3)),
                        ("groups of shape (5, 3)", "one group id per row")),
}


@pytest.mark.parametrize("call,names", [pytest.param(*v, id=k) for k, v in APPEND_ROWS.items()])
def test_append_groups_refuses_what_is_not_host_rows(call, names):
    raises_naming(ValueError, call, *names)

# ------------------------------------------------------------------------------------------------ entry points
def _wrapped_host():
    host = TinyHost()
    rgbb.wrap(host)
    return host


API_ROWS = {
    "wrap_not_a_module": (lambda tmp: rgbb.wrap("model"), TypeError, ("nn.Module", "str")),
    "wrap_config_dict": (lambda tmp: rgbb.wrap(TinyHost(), {"alpha": 0.1}), TypeError, ("RGBBConfig", "dict")),
    "wrap_twice": (lambda tmp: rgbb.wrap(_wrapped_host()), ValueError, ("already wrapped", "unwrap")),
    "wrap_config_and_adapter": (lambda tmp: rgbb.wrap(TinyHost(), rgbb.RGBBConfig(), adapter=tmp), ValueError,
                                ("config=", "adapter=")),
    "wrap_adapter_int": (lambda tmp: rgbb.wrap(TinyHost(), adapter=123), TypeError, ("adapter", "int")),
    "wrap_adapter_missing_folder": (lambda tmp: rgbb.wrap(TinyHost(), adapter=tmp / "nope"), FileNotFoundError,
                                    ("nope", CONFIG)),
    "wrap_no_backbone": (lambda tmp: rgbb.wrap(nn.Linear(2, 2)), AttributeError, ("point_backbone", "backbone_attr")),
    "wrap_unknown_backbone_adapter": (lambda tmp: rgbb.wrap(TinyHost(), rgbb.RGBBConfig(backbone_adapter="pointnet")),
                                      AdapterLookupError, ("'pointnet'", "registered")),
    "unwrap_unwrapped": (lambda tmp: rgbb.unwrap(TinyHost()), ValueError, ("TinyHost", "not wrapped")),
    "get_plugin_unwrapped": (lambda tmp: rgbb.get_plugin(TinyHost()), ValueError, ("TinyHost", "spatiallm_rgbb.wrap")),
    "find_host_not_module": (lambda tmp: rgbb.find_wrapped_host([1]), TypeError, ("nn.Module", "list")),
    "find_host_unwrapped": (lambda tmp: rgbb.find_wrapped_host(TinyHost()), ValueError, ("TinyHost",)),
    "save_unwrapped": (lambda tmp: rgbb.save_adapter(TinyHost(), tmp / "a"), ValueError, ("TinyHost",)),
    "save_projector_flag_str": (lambda tmp: rgbb.save_adapter(_wrapped_host(), tmp / "a", include_projector="yes"),
                                TypeError, ("include_projector",)),
    "save_over_a_file": (lambda tmp: (tmp.joinpath("f").write_text("x"), rgbb.save_adapter(_wrapped_host(), tmp / "f")),
                         NotADirectoryError, ("f",)),
    "swap_unknown_name": (lambda tmp: rgbb.swap_backbone(TinyHost(), "pointnet"), AdapterLookupError, ("'pointnet'",)),
    "swap_kwargs_and_module": (lambda tmp: rgbb.swap_backbone(TinyHost(), "utonia", module=utonia_like_tiny(), depth=2),
                               ValueError, ("depth", "module=")),
    "get_adapter_unknown": (lambda tmp: get_adapter("nope"), KeyError, ("'nope'", "registered")),
    "register_not_a_class": (lambda tmp: register_adapter("x")(len), TypeError, ("BackboneAdapter",)),
    "read_adapter_bad_hub_id": (lambda tmp: rgbb.read_adapter("no-such-org-rgbb/no-such-adapter"), FileNotFoundError,
                                ("no-such-org-rgbb/no-such-adapter", "Hub")),
}


@pytest.mark.parametrize("call,exc,names", [pytest.param(*v, id=k) for k, v in API_ROWS.items()])
def test_entry_points_refuse_bad_arguments(tmp_path, monkeypatch, call, exc, names):
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    import huggingface_hub.constants as hub_constants

    monkeypatch.setattr(hub_constants, "HF_HUB_OFFLINE", True, raising=False)
    monkeypatch.setattr(hub_constants, "HF_HUB_CACHE", str(tmp_path / "hub"), raising=False)
    raises_naming(exc, lambda: call(tmp_path), *names)


def test_lookup_errors_print_cleanly():
    err = raises_naming(AdapterLookupError, lambda: get_adapter("nope"), "nope")
    assert isinstance(err, KeyError) and isinstance(err, ValueError)
    assert not str(err).startswith(("'", '"')) and "\\n" not in str(err)


def test_numpy_scalars_are_accepted_as_numbers():
    cfg = rgbb.RGBBConfig(alpha=np.float32(0.25), delta_hidden=np.int64(8))
    assert cfg.alpha == 0.25 and type(cfg.alpha) is float and cfg.delta_hidden == 8 and type(cfg.delta_hidden) is int
