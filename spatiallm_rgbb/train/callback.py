"""``RGBBLoggingCallback``: the plugin's loss terms and routing statistics in the Trainer's logs.

The wrapped host's loss hook adds the regularizers to ``outputs.loss`` itself, so the stock ``transformers.Trainer``
trains a wrapped model unchanged. This callback only *reads*: after every training forward of the host it takes
:func:`spatiallm_rgbb.last_loss_terms` and the micro-batch's weight, and at each log it adds, averaged over the
optimizer steps since the previous log:

============================ ===================================================================================
``loss_ar``                  the host's own next-token loss L_AR
``loss_ratio``               KL(p_gt || p_hat) of the auxiliary ratio head (mean over scenes with foreground)
``loss_budget``              ||w_bar - p_gt||^2 (mean over scenes with foreground)
``entropy``                  the routing entropy H(w) (mean over scenes), the term subtracted with lambda_entropy
``routing_furniture`` etc.   mean router weight per group (furniture, wall, opening)
``loss_total``               L_AR + l_ratio * ratio + l_budget * budget - l_entropy * entropy, what was optimised
``code_stem_norm``           Frobenius norm of the stem's code columns ``W_code`` at the log (is the code used?)
``code_stem_share``          the code term's share of the stem pre-activation (RMS ratio over coloured points),
                             mean over the micro-batches with a code since the previous log
============================ ===================================================================================

Averaging follows what the optimiser sees. When the Trainer passes ``num_items_in_batch`` (token-sum
normalisation; transformers >= 4.46 does for a host whose ``forward`` takes ``**loss_kwargs``), the host's L_AR of a
micro-batch is already its share of the window's mean and the loss hook weights the regularizers by the same share
(``labels[..., 1:] != -100`` tokens of the micro-batch / ``num_items_in_batch``); every term here is weighted by that
share. Without it every micro-batch weighs 1. So ``loss_total = loss_ar + l_r * loss_ratio + l_b * loss_budget -
l_e * entropy`` holds for every logged row, and ``loss_total`` equals the Trainer's own ``loss``. Under
``torch.distributed`` the sums are all-reduced across ranks before dividing, so every rank logs the global values.

Ordering matters for TensorBoard / W&B: the Trainer puts ``callbacks=[...]`` *after* its reporting callbacks, which
would write their logs before this callback has added its keys. So the callback moves itself to the front of the
Trainer's callback list when the Trainer announces it (``on_init_end`` at the end of ``Trainer.__init__``, and again
at ``on_train_begin`` for one added later with ``trainer.add_callback``): the standard
``Trainer(callbacks=[RGBBLoggingCallback()], report_to=["tensorboard"])`` logs every RGBB term to TensorBoard.
:func:`add_rgbb_callbacks` inserts it first directly. The values always reach ``trainer.state.log_history``.

The values are read by a forward hook on the host. Where the host's module hooks do not run (a PEFT tuner calling
``model.forward`` directly, as peft 0.13 does unless :func:`~spatiallm_rgbb.train.route_tuner_through_call` was
applied), the callback notices from the host's call counter, warns once and logs the last micro-batch of each step.
"""

from __future__ import annotations

import sys
from typing import Any, Dict, List, Optional

import torch
from torch import nn
from transformers import TrainerCallback
from transformers.trainer_callback import CallbackHandler

from ..containers import find_wrapped_host  # noqa: F401 - re-exported: the one public lookup
from ..hooks.runtime import HookRuntime, ModelHook, forward_argument, forward_signature
from ..method import micro_batch_share
from ..wrap import get_plugin, last_loss_terms

TERM_KEYS = ("loss_ratio", "loss_budget", "entropy")
ROUTING_KEYS = ("routing_furniture", "routing_wall", "routing_opening")
# order of the packed accumulator: weight, total, ar, ratio, budget, entropy, mass x3, micro-batches, with-terms weight
_SLOTS = 11


class _CaptureHook(ModelHook):
    """Post hook on the host (after the plugin's loss hook has run): hands each forward to the callback."""

    with_kwargs = True

    def __init__(self, callback: "RGBBLoggingCallback"):
        self.callback = callback

    def post_forward(self, module: nn.Module, args: tuple, kwargs: dict, output: Any) -> None:
        self.callback._capture(module, args, kwargs)
        return None


class RGBBLoggingCallback(TrainerCallback):
    """Log the RGBB loss terms and routing statistics (see the module docstring).

    Args:
        prefix: prepended to every key (e.g. ``"rgbb/"`` groups them in TensorBoard / W&B).
        sync_across_ranks: all-reduce the sums across ``torch.distributed`` ranks at each log.
    """

    def __init__(self, prefix: str = "", sync_across_ranks: bool = True):
        self.prefix = prefix
        self.sync_across_ranks = sync_across_ranks
        self._hooks = HookRuntime()
        self._host: Optional[nn.Module] = None
        self._signature = None
        self._pending: List[torch.Tensor] = []
        self._acc: Optional[torch.Tensor] = None
        self._host_calls = 0
        self._last_recorded: Any = None
        self._warned = False
        self._shares: List[torch.Tensor] = []

    # ------------------------------------------------------------------------------------------ capture
    def _capture(self, module: nn.Module, args: tuple, kwargs: dict) -> None:
        """After a host forward (the plugin's loss hook has run): record one training micro-batch."""
        if not module.training or not torch.is_grad_enabled():
            return
        labels = forward_argument(self._signature, "labels", args, kwargs)
        if labels is None:
            return
        terms = last_loss_terms(module)
        if "loss_ar" not in terms:
            return
        share = terms.get("share", None)
        if share is None:
            share = micro_batch_share(labels, kwargs.get("num_items_in_batch"))
        self._record(terms, share)
        if "code_stem_share" in terms:
            self._shares.append(terms["code_stem_share"].detach().float().reshape(()))
        self._last_recorded = get_plugin(module).state.last_terms

    def _record(self, terms: Dict[str, Any], share: Any) -> None:
        ar = terms["loss_ar"].detach().float().reshape(())
        device = ar.device
        w = torch.as_tensor(share, dtype=torch.float32, device=device).detach().reshape(())
        row = torch.zeros(_SLOTS, dtype=torch.float64, device=device)
        row[0] = w
        row[1] = terms["loss"].detach().float().reshape(()).to(device)
        row[2] = ar
        if "loss_ratio" in terms:
            row[3] = w * terms["loss_ratio"].float().to(device)
            row[4] = w * terms["loss_budget"].float().to(device)
            row[5] = w * terms["entropy"].float().to(device)
            row[6:9] = w * terms["routing_mass"].float().to(device)
            row[10] = w
        row[9] = 1.0
        self._pending.append(row)

    def _check_bypass(self) -> None:
        """Host forwards that skipped module hooks (a PEFT tuner calling ``model.forward`` directly, peft < 0.14):
        fall back to the last terms, weighted by the share the loss hook reports (1 when it reports none)."""
        state = get_plugin(self._host).state
        calls = int(state.calls.get("host", 0))
        ran, self._host_calls = calls - self._host_calls, calls
        if ran <= 0 or self._pending or not self._host.training:
            return
        terms = dict(state.last_terms)
        if "loss_ar" not in terms or self._last_recorded is state.last_terms:
            return
        if not self._warned:
            import warnings

            warnings.warn(
                "RGBBLoggingCallback: the host's forward hooks did not run (a PEFT tuner calling model.forward "
                "directly, peft < 0.14?); logging the last micro-batch of each step only. "
                "spatiallm_rgbb.train.route_tuner_through_call(model) restores per-micro-batch logging.",
                stacklevel=2,
            )
            self._warned = True
        self._record(terms, terms.get("share", 1.0))
        self._last_recorded = state.last_terms

    def _flush(self) -> None:
        if not self._pending:
            return
        rows = torch.stack([r.to(self._pending[0].device) for r in self._pending]).sum(dim=0)
        self._pending.clear()
        self._acc = rows if self._acc is None else self._acc + rows.to(self._acc.device)

    # ------------------------------------------------------------------------------------------ ordering
    def _move_to_front(self) -> bool:
        """Put this callback first in the calling Trainer's ``CallbackHandler`` (found on the call stack: the
        handler's ``call_event`` is what calls every callback); returns whether it was found.

        Safe while the handler iterates over its list: the entries after this one keep their positions, so no
        callback is skipped or called twice for the event in progress.
        """
        frame = sys._getframe(1)
        while frame is not None:
            handler = frame.f_locals.get("self")
            if isinstance(handler, CallbackHandler):
                cbs = handler.callbacks
                for i, cb in enumerate(cbs):
                    if cb is self:
                        if i:
                            cbs.insert(0, cbs.pop(i))
                        return True
                return False
            frame = frame.f_back
        return False

    # ------------------------------------------------------------------------------------------ events
    def on_init_end(self, args, state, control, **kwargs):
        self._move_to_front()
        return control

    def on_train_begin(self, args, state, control, model=None, **kwargs):
        self._move_to_front()
        if model is None:
            raise ValueError("RGBBLoggingCallback needs the model in on_train_begin (the Trainer passes it)")
        self._remove_hook()
        self._host = find_wrapped_host(model)
        self._host_calls = int(get_plugin(self._host).state.calls.get("host", 0))
        self._signature = forward_signature(self._host)
        self._hooks.add(self._host, _CaptureHook(self))
        self._pending.clear()
        self._acc = None
        return control

    def on_substep_end(self, args, state, control, **kwargs):
        self._step_done()
        return control

    def on_step_end(self, args, state, control, **kwargs):
        self._step_done()
        return control

    def _step_done(self) -> None:
        if self._host is None:
            return
        self._check_bypass()
        self._host_calls = int(get_plugin(self._host).state.calls.get("host", 0))
        self._flush()

    def on_log(self, args, state, control, logs=None, **kwargs):
        if logs is None or "loss" not in logs or not len(self._hooks):
            return control  # not a training-loss log (evaluation, end-of-train summary)
        self._flush()
        acc = self._acc if self._acc is not None else torch.zeros(_SLOTS, dtype=torch.float64)
        self._acc = None
        acc = self._all_reduce(acc, args)
        values = self.summarize(acc)
        if values:
            values.update(self._code_usage())
        logs.update(values)
        if state.log_history and state.log_history[-1].get("step") == state.global_step:
            entry = state.log_history[-1]
            if entry.get("loss") == logs.get("loss"):
                entry.update(values)
        return control

    def on_train_end(self, args, state, control, **kwargs):
        self._remove_hook()
        return control

    # ------------------------------------------------------------------------------------------ helpers
    def summarize(self, acc: torch.Tensor) -> Dict[str, float]:
        """Packed sums -> the logged values (empty when nothing was recorded)."""
        acc = acc.double().cpu()
        weight, count, w_terms = float(acc[0]), float(acc[9]), float(acc[10])
        if count == 0 or weight <= 0:
            return {}
        p = self.prefix
        out = {p + "loss_total": float(acc[1]) / weight, p + "loss_ar": float(acc[2]) / weight}
        if w_terms > 0:
            for i, key in enumerate(TERM_KEYS):
                out[p + key] = float(acc[3 + i]) / weight
            for i, key in enumerate(ROUTING_KEYS):
                out[p + key] = float(acc[6 + i]) / w_terms
        return out

    def _code_usage(self) -> Dict[str, float]:
        """``code_stem_norm`` now and the mean ``code_stem_share`` since the previous log (module docstring)."""
        p = self.prefix
        out = {p + "code_stem_norm": float(get_plugin(self._host).code_stem_norm())}
        if self._shares:
            out[p + "code_stem_share"] = float(torch.stack([s.cpu() for s in self._shares]).mean())
        self._shares.clear()
        return out

    def _all_reduce(self, acc: torch.Tensor, args) -> torch.Tensor:
        if not self.sync_across_ranks:
            return acc
        import torch.distributed as dist

        if not (dist.is_available() and dist.is_initialized()) or dist.get_world_size() == 1:
            return acc
        device = getattr(args, "device", acc.device)
        if dist.get_backend() == "gloo":
            device = torch.device("cpu")
        buf = acc.to(device=device, dtype=torch.float64).contiguous()
        dist.all_reduce(buf, op=dist.ReduceOp.SUM)
        return buf

    def _remove_hook(self) -> None:
        self._hooks.remove_all()


def add_rgbb_callbacks(trainer, logging: bool = True, checkpoints: bool = True, prefix: str = "") -> list:
    """Insert the package's callbacks at the front of ``trainer``'s callbacks; returns them.

    Put first so that reporting callbacks (TensorBoard, W&B, ...) see the logged RGBB keys. ``checkpoints`` adds
    :class:`~spatiallm_rgbb.train.checkpoint.RGBBCheckpointCallback` (adapter saved into every checkpoint).
    """
    from .checkpoint import RGBBCheckpointCallback

    added = []
    if logging:
        added.append(RGBBLoggingCallback(prefix=prefix))
    if checkpoints:
        added.append(RGBBCheckpointCallback())
    handler = trainer.callback_handler
    for cb in reversed(added):
        handler.callbacks.insert(0, cb)
    return added
