"""RGBBLoggingCallback with the stock Trainer: logged terms, their sum, averaging, callback order, accumulation."""

from __future__ import annotations

import math

import pytest
import torch
from transformers import TrainerCallback

import spatiallm_rgbb as rgbb
from spatiallm_rgbb.method import micro_batch_share
from spatiallm_rgbb.train import RGBBCheckpointCallback, RGBBLoggingCallback, add_rgbb_callbacks

from ddp_worker import TEST_LAMBDAS, build_host, make_dataset, make_samples, make_trainer, train_logs

KEYS = ("loss_total", "loss_ar", "loss_ratio", "loss_budget", "entropy", "routing_furniture", "routing_wall",
        "routing_opening")


class Probe(TrainerCallback):
    """Records the keys of every training log it is shown (stands in for a TensorBoard / W&B callback)."""

    def __init__(self):
        self.seen = []

    def on_log(self, args, state, control, logs=None, **kwargs):
        if logs and "loss" in logs:
            self.seen.append(dict(logs))


def _check_sum(row, lam=TEST_LAMBDAS):
    expected = (row["loss_ar"] + lam["lambda_ratio"] * row["loss_ratio"] + lam["lambda_budget"] * row["loss_budget"]
                - lam["lambda_entropy"] * row["entropy"])
    assert row["loss_total"] == pytest.approx(expected, rel=1e-6, abs=1e-6)


def test_terms_are_logged_add_up_to_the_trainer_loss_and_reach_later_callbacks(tmp_path):
    host = build_host()
    before, after = Probe(), Probe()
    trainer = make_trainer(host, make_dataset(make_samples(4, lengths=(1, 2, 3))), str(tmp_path),
                           callbacks=[before, RGBBLoggingCallback(), after], max_steps=2)
    trainer.train()
    rows = train_logs(trainer)
    assert [r["step"] for r in rows] == [1, 2]
    for r in rows:
        assert all(k in r for k in KEYS), sorted(r)
        _check_sum(r)
        # the Trainer's own loss is the same quantity (4.46 rounds it to 4 decimals)
        assert r["loss_total"] == pytest.approx(r["loss"], abs=6e-5)
        assert r["loss_ratio"] > 0 and r["loss_budget"] > 0
        assert 0.0 < r["entropy"] <= math.log(3) + 1e-6
        assert r["routing_furniture"] + r["routing_wall"] + r["routing_opening"] == pytest.approx(1.0, abs=1e-5)
    # the regularizers moved the total away from L_AR
    assert all(abs(r["loss_total"] - r["loss_ar"]) > 1e-3 for r in rows)
    # the logging callback moves itself first: callbacks listed before and after it both see the keys
    assert trainer.callback_handler.callbacks[0].__class__ is RGBBLoggingCallback
    assert len(before.seen) == 2 and all("loss_ar" in s for s in before.seen)
    assert len(after.seen) == 2 and all("loss_ar" in s for s in after.seen)
    # the hook is removed when training ends
    assert not any(isinstance(getattr(h, "__self__", None), RGBBLoggingCallback)
                   for h in host._forward_hooks.values())


def test_add_rgbb_callbacks_puts_them_before_reporting_callbacks(tmp_path):
    reporter = Probe()  # given to the Trainer like TensorBoard / W&B: it runs before callbacks added later
    trainer = make_trainer(build_host(), make_dataset(make_samples(2)), str(tmp_path), callbacks=[reporter],
                           max_steps=1, per_device_train_batch_size=1)
    added = add_rgbb_callbacks(trainer, prefix="rgbb/")
    assert [type(c) for c in added] == [RGBBLoggingCallback, RGBBCheckpointCallback]
    assert trainer.callback_handler.callbacks[: len(added)] == added
    trainer.train()
    assert reporter.seen and all(f"rgbb/{k}" in reporter.seen[0] for k in KEYS)
    assert all(f"rgbb/{k}" in train_logs(trainer)[0] for k in KEYS)


def test_values_are_averaged_over_the_steps_since_the_last_log(tmp_path):
    samples = make_samples(4, lengths=(1, 2))
    runs = {}
    for every in (1, 2):
        trainer = make_trainer(build_host(), make_dataset(samples), str(tmp_path / f"log{every}"),
                               callbacks=[RGBBLoggingCallback()], max_steps=4, logging_steps=every,
                               per_device_train_batch_size=1)
        trainer.train()
        runs[every] = train_logs(trainer)
    one, two = runs[1], runs[2]
    assert [r["step"] for r in two] == [2, 4]
    for i, r in enumerate(two):
        pair = one[2 * i: 2 * i + 2]
        for key in KEYS:
            assert r[key] == pytest.approx((pair[0][key] + pair[1][key]) / 2, rel=1e-6, abs=1e-7), key
        _check_sum(r)


def _record_items(host):
    seen = []

    def hook(module, args, kwargs):
        seen.append((kwargs.get("num_items_in_batch"), kwargs["labels"]))

    host.register_forward_pre_hook(hook, with_kwargs=True)
    return seen


def test_gradient_accumulation_num_items_and_regularizer_shares(tmp_path):
    """What the Trainer passes as num_items_in_batch, and that the loss hook's shares add up to one per step."""
    host = build_host()
    seen = _record_items(host)
    trainer = make_trainer(host, make_dataset(make_samples(4, lengths=(1, 3))), str(tmp_path),
                           callbacks=[RGBBLoggingCallback()], per_device_train_batch_size=1,
                           gradient_accumulation_steps=2, max_steps=2)
    trainer.train()
    assert len(seen) == 4
    for window in (seen[0:2], seen[2:4]):
        items = [w[0] for w in window]
        # transformers 4.46 passes a Python int, 5.x a 0-d tensor; both count labels[..., 1:] over the window
        assert all(isinstance(n, (int, torch.Tensor)) for n in items)
        counted = sum(int((lab[..., 1:] != -100).sum()) for _, lab in window)
        assert all(int(n) == counted for n in items)
        shares = [float(micro_batch_share(lab, n)) for n, lab in window]
        assert shares[0] != pytest.approx(shares[1])  # unequal answers: unequal shares
        assert sum(shares) == pytest.approx(1.0, abs=1e-6)
    for r in train_logs(trainer):
        _check_sum(r)
        assert r["loss_total"] == pytest.approx(r["loss"], abs=6e-5)


def test_accumulating_two_micro_batches_equals_one_batch_of_two(tmp_path):
    """Equal-length answers: batch 1 x accumulation 2 trains exactly like batch 2 (regularizers included)."""
    samples = make_samples(4, lengths=(1,))
    hosts, logs = [], []
    for name, kwargs in (("ga", dict(per_device_train_batch_size=1, gradient_accumulation_steps=2)),
                         ("bs", dict(per_device_train_batch_size=2))):
        host = build_host()
        trainer = make_trainer(host, make_dataset(samples), str(tmp_path / name), callbacks=[RGBBLoggingCallback()],
                               max_steps=2, **kwargs)
        trainer.train()
        hosts.append(host)
        logs.append(train_logs(trainer))
    for a, b in zip(*logs):
        for key in KEYS:
            assert a[key] == pytest.approx(b[key], rel=1e-5, abs=1e-6), key
    pa, pb = dict(hosts[0].named_parameters()), dict(hosts[1].named_parameters())
    for k in pa:
        torch.testing.assert_close(pa[k], pb[k], atol=1e-5, rtol=0)
    # training happened: the code columns left their (seeded) start, which a fresh host of the same seed has
    start = rgbb.get_plugin(build_host()).code_stem.weight.detach()
    assert not torch.equal(rgbb.get_plugin(hosts[0]).code_stem.weight.detach(), start)


class _DirectForwardWrapper(torch.nn.Module):
    """Calls the host's ``forward`` directly, as peft 0.13's tuners do: module hooks of the host never run."""

    def __init__(self, host):
        super().__init__()
        self.inner = host

    def forward(self, input_ids=None, attention_mask=None, labels=None, point_clouds=None, **loss_kwargs):
        return self.inner.forward(input_ids=input_ids, attention_mask=attention_mask, labels=labels,
                                  point_clouds=point_clouds, **loss_kwargs)


def test_forwards_that_skip_module_hooks_are_still_logged_with_a_warning(tmp_path):
    model = _DirectForwardWrapper(build_host())
    trainer = make_trainer(model, make_dataset(make_samples(4, lengths=(1, 2))), str(tmp_path),
                           callbacks=[RGBBLoggingCallback()], max_steps=2, per_device_train_batch_size=1)
    with pytest.warns(UserWarning, match="forward hooks did not run"):
        trainer.train()
    rows = train_logs(trainer)
    assert len(rows) == 2
    for r in rows:
        assert all(k in r for k in KEYS)
        _check_sum(r)
        assert r["loss_total"] == pytest.approx(r["loss"], abs=6e-5)


def test_standard_trainer_with_tensorboard_logs_every_term(tmp_path):
    """``Trainer(callbacks=[RGBBLoggingCallback()], report_to=["tensorboard"])``: the terms are in the event file."""
    pytest.importorskip("tensorboard")
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    logdir = tmp_path / "tb"
    overrides = {"report_to": ["tensorboard"], "max_steps": 2}
    try:  # transformers 5 reads the folder from TENSORBOARD_LOGGING_DIR / output_dir; 4.46 takes logging_dir
        trainer = make_trainer(build_host(), make_dataset(make_samples(2)), str(tmp_path / "out"),
                               callbacks=[RGBBLoggingCallback(prefix="rgbb/")], logging_dir=str(logdir), **overrides)
    except TypeError:
        import os

        os.environ["TENSORBOARD_LOGGING_DIR"] = str(logdir)
        try:
            trainer = make_trainer(build_host(), make_dataset(make_samples(2)), str(tmp_path / "out"),
                                   callbacks=[RGBBLoggingCallback(prefix="rgbb/")], **overrides)
        finally:
            os.environ.pop("TENSORBOARD_LOGGING_DIR", None)
    trainer.train()
    events = sorted(tmp_path.rglob("events.out.tfevents.*"))
    assert events, sorted(str(p) for p in tmp_path.rglob("*"))
    scalars = {}
    for ev in events:
        acc = EventAccumulator(str(ev))
        acc.Reload()
        for t in acc.Tags()["scalars"]:
            scalars.setdefault(t, []).extend(e.value for e in acc.Scalars(t))
    for k in KEYS:
        assert any(t.endswith(f"rgbb/{k}") for t in scalars), (k, sorted(scalars))
    # the values written are the ones in the Trainer's log history
    row = train_logs(trainer)[-1]
    tag = next(t for t in scalars if t.endswith("rgbb/loss_ar"))
    assert len(scalars[tag]) == 2 and scalars[tag][-1] == pytest.approx(row["rgbb/loss_ar"], rel=1e-5)
