"""spatiallm_rgbb.compat on stand-in module trees shaped like SpatialLM's and spconv's (built here, no spconv).

The stand-ins reproduce the upstream failure modes that docs/real_spatiallm_check.md records (Sonata's
``enable_flash=True`` default asserting without flash_attn, spconv's CPU eval-bias assert, the CUDA stream asked for
in the CPU backward, thread-count dependent CPU kernels) with the same module paths, class names and signatures,
so the layer's detection and patches run exactly as on the real packages.
"""

from __future__ import annotations

import enum
import logging
import sys
import types

import pytest
import torch
from torch import nn

from spatiallm_rgbb import compat


# ---------------------------------------------------------------------------------------------- stand-in trees
def _module(name: str, **attrs) -> types.ModuleType:
    mod = types.ModuleType(name)
    for k, v in attrs.items():
        setattr(mod, k, v)
    return mod


def _sonata_module(flash_attn=None) -> types.ModuleType:
    """``spatiallm.model.sonata_encoder``: Sonata -> Block -> SerializedAttention, enable_flash=True by default."""
    mod = _module("spatiallm.model.sonata_encoder", flash_attn=flash_attn)

    class SerializedAttention(nn.Module):
        def __init__(self, channels, enable_flash=True):
            super().__init__()
            self.enable_flash = enable_flash
            if enable_flash:
                assert mod.flash_attn is not None, "Make sure flash_attn is installed."
            self.qkv = nn.Linear(channels, 3 * channels)

    class Sonata(nn.Module):
        def __init__(self, in_channels=6, enc_channels=8, enable_flash=True, enable_fourier_encode=False):
            super().__init__()
            self.stem = nn.Linear(in_channels, enc_channels)
            self.attn = SerializedAttention(enc_channels, enable_flash=enable_flash)

    class Host(nn.Module):
        """Builds Sonata like SpatialLMQwenForCausalLM: explicit keywords, no enable_flash."""

        def __init__(self):
            super().__init__()
            self.point_backbone = mod.Sonata(in_channels=6, enc_channels=8, enable_fourier_encode=True)

    mod.SerializedAttention, mod.Sonata, mod.Host = SerializedAttention, Sonata, Host
    return mod


class Activation(enum.Enum):
    None_ = 0
    ReLU = 1


def _spconv_modules(version: str = "2.3.8", cpu_only: bool = True):
    """``spconv`` / ``spconv.pytorch`` / ``spconv.pytorch.ops`` / ``spconv.cppconstants`` with the CPU failures."""
    ops = _module("spconv.pytorch.ops")

    def get_current_stream():
        return torch.cuda.current_stream().cuda_stream

    def indice_conv(features, filters, indice_pairs=None, indice_pair_num=None, num_activate_out=0, inverse=False,
                    subm=False, algo=None, timer=None, bias=None, act_alpha=0.0, act_beta=0.0,
                    act_type=Activation.None_):
        if bias is not None or act_type != Activation.None_:
            assert features.is_cuda, "cpu don't support act and bias"
        out = features @ filters
        if torch.get_num_threads() > 1:  # the CPU kernel's thread race, made deterministic
            out = out + 1000.0
        return out

    def indice_conv_backward(features, filters, out_bp):
        stream = ops.get_current_stream()  # read before the CPU branch, as spconv 2.3.x does
        del stream
        return out_bp @ filters.t(), features.t() @ out_bp

    def get_conv_output_size(input_size, kernel_size, stride, padding, dilation):
        return [(i + 2 * p - k) // s + 1 for i, k, s, p in zip(input_size, kernel_size, stride, padding)]

    # spconv.pytorch.ops imports get_current_stream from cppcore: its __module__ is not ops'
    get_current_stream.__module__ = "spconv.pytorch.cppcore"
    for fn in (indice_conv, indice_conv_backward, get_conv_output_size):
        fn.__module__ = ops.__name__
        setattr(ops, fn.__name__, fn)
    ops.get_current_stream = get_current_stream
    pytorch = _module("spconv.pytorch", ops=ops)
    root = _module("spconv", __version__=version, pytorch=pytorch)
    consts = _module("spconv.cppconstants", CPU_ONLY_BUILD=cpu_only)
    return {"spconv": root, "spconv.pytorch": pytorch, "spconv.pytorch.ops": ops, "spconv.cppconstants": consts}


@pytest.fixture
def trees(monkeypatch):
    """Install the stand-in trees in sys.modules (removed again by monkeypatch); no compat fix stays active."""
    sonata = _sonata_module()
    spl = _module("spatiallm", model=_module("spatiallm.model", sonata_encoder=sonata))
    mods = {"spatiallm": spl, "spatiallm.model": spl.model, "spatiallm.model.sonata_encoder": sonata}
    mods.update(_spconv_modules())
    for name, mod in mods.items():
        monkeypatch.setitem(sys.modules, name, mod)
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    compat.disable()
    yield types.SimpleNamespace(sonata=sonata, ops=mods["spconv.pytorch.ops"], mods=mods)
    compat.disable()


def _vars(obj) -> dict:
    return dict(vars(obj))


def _same(a: dict, b: dict) -> bool:
    return a.keys() == b.keys() and all(a[k] is b[k] for k in a)


# ---------------------------------------------------------------------------------------------- detection
def test_needed_on_cpu_without_flash_lists_each_fix_with_its_evidence(trees):
    torch.set_num_threads(1)
    reasons = compat.needed("cpu")
    assert reasons["sonata_no_flash"] == "flash_attn is not importable"
    assert "2.3.8" in reasons["spconv_cpu_bias"] and "CPU build" in reasons["spconv_cpu_bias"]
    assert "CUDA stream" in reasons["spconv_cpu_backward"]
    assert reasons["spconv_cpu_threads"] is None  # one thread: not needed
    assert compat.active() == []  # needed() changes nothing


def test_nothing_applies_where_nothing_is_needed(trees, monkeypatch, caplog):
    trees.sonata.flash_attn = object()           # flash_attn importable
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    with caplog.at_level(logging.WARNING, logger="spatiallm_rgbb.compat"):
        session = compat.enable("cuda")
    assert session.applied == [] and compat.active() == [] and caplog.records == []
    trees.sonata.Host()  # flash path builds as upstream


def test_no_upstream_packages_means_no_fix(monkeypatch):
    for name in ("spatiallm", "spatiallm.model", "spatiallm.model.sonata_encoder", "spconv", "spconv.pytorch",
                 "spconv.pytorch.ops"):
        monkeypatch.setitem(sys.modules, name, None)  # import of these names raises ImportError
    assert compat.needed("cpu") == {f.name: None for f in compat.FIXES}
    assert compat.enable("cpu").applied == []


def test_other_spconv_series_is_left_alone(trees, monkeypatch):
    monkeypatch.setitem(sys.modules, "spconv", _spconv_modules(version="1.2.1")["spconv"])
    reasons = compat.needed("cpu")
    assert reasons["spconv_cpu_bias"] is None and reasons["spconv_cpu_backward"] is None
    assert reasons["sonata_no_flash"] is not None


def test_bad_device_and_unknown_fix_are_clear_errors(trees):
    with pytest.raises(ValueError, match="device must be"):
        compat.enable("tpu0")
    with pytest.raises(ValueError, match="unknown fix name.*'nope'.*known"):
        compat.enable("cpu", fixes=["nope"])


# ---------------------------------------------------------------------------------------------- the fixes
def test_sonata_fix_builds_the_host_without_flash_and_keeps_an_explicit_choice(trees, caplog):
    with pytest.raises(AssertionError, match="flash_attn is installed"):
        trees.sonata.Host()  # the upstream failure
    with caplog.at_level(logging.WARNING, logger="spatiallm_rgbb.compat"):
        with compat.enabled("cpu", fixes=["sonata_no_flash"]) as session:
            host = trees.sonata.Host()
            assert isinstance(host.point_backbone, trees.sonata.Sonata)  # still the upstream class
            assert host.point_backbone.attn.enable_flash is False
            with pytest.raises(AssertionError, match="flash_attn is installed"):
                trees.sonata.Sonata(enable_flash=True)  # an explicit True is passed through
    assert session.applied == ["sonata_no_flash"]
    lines = [r.getMessage() for r in caplog.records]
    assert len(lines) == 1 and "enable_flash=False" in lines[0] and "\n" not in lines[0]
    with pytest.raises(AssertionError):
        trees.sonata.Host()  # undone


def test_bias_fix_adds_the_bias_after_the_conv_on_cpu(trees):
    ops = trees.ops
    x, w, b = torch.randn(5, 3), torch.randn(3, 4), torch.randn(4)
    with pytest.raises(AssertionError, match="act and bias"):
        ops.indice_conv(x, w, bias=b)
    with compat.enabled("cpu", fixes=["spconv_cpu_bias"]):
        got = ops.indice_conv(x, w, None, None, 5, False, True, None, None, b)  # bias positional, as bound
        assert torch.allclose(got, x @ w + b)
        assert torch.allclose(ops.indice_conv(x, w, bias=b), x @ w + b)
        assert torch.equal(ops.indice_conv(x, w), x @ w)
        with pytest.raises(AssertionError, match="act and bias"):  # a fused activation stays unsupported
            ops.indice_conv(x, w, bias=b, act_type=Activation.ReLU)
    with pytest.raises(AssertionError, match="act and bias"):
        ops.indice_conv(x, w, bias=b)


def test_backward_fix_returns_stream_zero_without_cuda(trees):
    ops = trees.ops
    x, w, g = torch.randn(5, 3), torch.randn(3, 4), torch.randn(5, 4)
    with pytest.raises((AssertionError, RuntimeError)):
        ops.indice_conv_backward(x, w, g)
    with compat.enabled("cpu", fixes=["spconv_cpu_backward"]):
        gx, gw = ops.indice_conv_backward(x, w, g)
        assert torch.allclose(gx, g @ w.t()) and torch.allclose(gw, x.t() @ g)
    with pytest.raises((AssertionError, RuntimeError)):
        ops.indice_conv_backward(x, w, g)


def test_thread_fix_runs_spconv_ops_on_one_thread_and_restores_the_count(trees):
    ops = trees.ops
    x, w = torch.randn(5, 3), torch.randn(3, 4)
    old = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        assert not torch.equal(ops.indice_conv(x, w), x @ w)  # the stand-in's multi-thread error
        with compat.enabled("cpu", fixes=["spconv_cpu_threads"]) as session:
            assert torch.equal(ops.indice_conv(x, w), x @ w)
            assert torch.get_num_threads() == 2  # the rest of the model keeps its threads
            assert ops.get_conv_output_size([8], [3], [1], [0], [1]) == [6]
            assert getattr(ops.get_conv_output_size, "_spatiallm_rgbb_compat", False) is False
        assert "2 set" in session.messages[0]
        assert not torch.equal(ops.indice_conv(x, w), x @ w)
    finally:
        torch.set_num_threads(old)


# ---------------------------------------------------------------------------------------------- reversibility
def test_all_fixes_restore_every_attribute_exactly(trees, caplog):
    sonata_cls, ops = trees.sonata.Sonata, trees.ops
    before = {"Sonata": _vars(sonata_cls), "ops": _vars(ops), "sonata_mod": _vars(trees.sonata)}
    threads = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        with caplog.at_level(logging.WARNING, logger="spatiallm_rgbb.compat"):
            session = compat.enable("cpu")
        assert session.applied == [f.name for f in compat.FIXES]
        assert len(caplog.records) == len(compat.FIXES)  # one line per fix
        assert all("\n" not in r.getMessage() for r in caplog.records)
        assert "__init__" in vars(sonata_cls) and vars(sonata_cls)["__init__"] is not before["Sonata"]["__init__"]
        assert compat.enable("cpu").applied == []  # already active: nothing applied twice
        assert compat.disable() == list(reversed(session.applied))
    finally:
        torch.set_num_threads(threads)
    assert _same(_vars(sonata_cls), before["Sonata"])
    assert _same(_vars(ops), before["ops"])
    assert _same(_vars(trees.sonata), before["sonata_mod"])
    assert compat.active() == [] and compat.disable() == []


def test_inherited_init_is_deleted_again_not_copied(trees):
    class Base(nn.Module):
        def __init__(self, enable_flash=True):
            super().__init__()
            assert not enable_flash or trees.sonata.flash_attn is not None, "Make sure flash_attn is installed."

    class Sonata(Base):  # no __init__ of its own
        pass

    trees.sonata.Sonata = Sonata
    with compat.enabled("cpu", fixes=["sonata_no_flash"]):
        assert "__init__" in vars(Sonata)
        Sonata()
    assert "__init__" not in vars(Sonata) and Sonata.__init__ is Base.__init__


def test_context_manager_undoes_on_error_and_only_its_own_fixes(trees):
    outer = compat.enable("cpu", fixes=["spconv_cpu_backward"])
    with pytest.raises(KeyError):
        with compat.enabled("cpu") as inner:
            assert "spconv_cpu_backward" not in inner.applied
            raise KeyError("boom")
    assert compat.active() == ["spconv_cpu_backward"]
    outer.close()
    assert compat.active() == []


def test_restore_refuses_to_drop_a_later_replacement(trees):
    ops = trees.ops
    original = ops.get_current_stream
    compat.enable("cpu", fixes=["spconv_cpu_backward"])

    def someone_elses():
        return 7

    ops.get_current_stream = someone_elses
    with pytest.raises(RuntimeError, match="replaced after the patch"):
        compat.disable()
    assert ops.get_current_stream is someone_elses and compat.active() == []
    ops.get_current_stream = original


# ---------------------------------------------------------------------------------------------- infer --compat
def test_infer_compat_flag_applies_the_fixes_for_the_run_only(trees, tmp_path, caplog):
    """``infer --compat`` on a real saved host: the needed fixes are logged once each and undone after the run."""
    from ddp_worker import build_host, tokenizer

    from spatiallm_rgbb.data.ply import write_point_cloud
    from spatiallm_rgbb.data.tiny_scene import tiny_room
    from spatiallm_rgbb.infer import main as infer_main

    build_host(wrap=False).save_pretrained(str(tmp_path / "model"))
    tokenizer().save_pretrained(str(tmp_path / "model"))
    room = tiny_room(step=0.5)
    write_point_cloud(str(tmp_path / "scene.ply"), room.points, colors=room.colors)
    before = _vars(trees.ops)
    argv = ["-p", str(tmp_path / "scene.ply"), "-o", str(tmp_path / "out.txt"), "-m", str(tmp_path / "model"),
            "--greedy", "--max_new_tokens", "4", "--device", "cpu", "--inference_dtype", "float32",
            "-t", str(tmp_path / "none.txt")]
    (tmp_path / "none.txt").write_text("")
    with caplog.at_level(logging.WARNING, logger="spatiallm_rgbb.compat"):
        assert infer_main(argv) == 0
    assert [r for r in caplog.records if r.name == "spatiallm_rgbb.compat"] == []  # opt-in: nothing without --compat
    with caplog.at_level(logging.WARNING, logger="spatiallm_rgbb.compat"):
        assert infer_main(argv + ["--compat"]) == 0
    applied = [r.getMessage().split(":")[0] for r in caplog.records if r.name == "spatiallm_rgbb.compat"]
    expected = [f"compat fix {n}" for n, why in compat.needed("cpu").items() if why is not None]
    assert applied == expected and len(applied) >= 3
    assert (tmp_path / "out.txt").is_file()
    assert compat.active() == [] and _same(_vars(trees.ops), before)
