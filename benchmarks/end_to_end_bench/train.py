"""The training step in SpatialLM's three recipes through the stock ``transformers.Trainer``, wrapped against
unwrapped, with the plugin's defaults.

Per measured step: the host object is put into the variant (:class:`~overhead_bench.variants.VariantSwitcher`:
unwrapped, or wrapped with identical plugin weights), the recipe is applied (:func:`spatiallm_rgbb.train.apply_freezing`),
the optimizer is built the way a user builds it (wrapped: :func:`spatiallm_rgbb.train.optim.create_rgbb_optimizer`,
the plugin's optimizer group with its default learning rate, where that module exists; unwrapped and otherwise:
the Trainer's own ``create_optimizer``), its AdamW state is allocated beforehand by one zero-gradient step at
learning rate 0 (so the measured step holds the state a step of a running training holds, and changes no weight),
and ``Trainer.train()`` runs one optimizer step. A callback times that step from ``on_step_begin`` to
``on_step_end``: forward, the loss with the plugin's regularizers, backward, gradient clipping, ``optimizer.step``,
the scheduler and ``zero_grad`` -- the Trainer's own inner loop, nothing re-implemented. Trainer set-up (dataloader,
accelerator) is outside the interval.

Peak memory: model weights and buffers + optimizer state + the peak above the live level at ``on_step_begin``
(gradients and activations; CPU: live heap bytes through the malloc counter, CUDA: ``max_memory_allocated``).
The encoder's share ``e`` of the unwrapped step = the encoder's forward + backward time (see
:class:`~.clock.EncoderClock`) / the step's time; floor = ``1 + f * e``.
"""

from __future__ import annotations

import gc
import tempfile
from typing import Any, Callable, Dict, List, Optional, Sequence

import torch
from transformers import Trainer, TrainerCallback, TrainingArguments

import spatiallm_rgbb as rgbb
from overhead_bench import PeakMemory, spread, state_bytes
from overhead_bench.variants import VariantSwitcher
from spatiallm_rgbb.train import MinimalSceneCollator, apply_freezing, optimizer_state_bytes

from .clock import Clock, EncoderClock

try:  # the plugin's optimizer groups (the evidence issue's default plugin learning rate), where they exist
    from spatiallm_rgbb.train.optim import create_rgbb_optimizer
except ImportError:  # pragma: no cover - older plugin versions: the Trainer's optimizer for every parameter
    create_rgbb_optimizer = None


class _OneSample(torch.utils.data.Dataset):
    def __init__(self, sample: Dict[str, torch.Tensor], n: int = 1) -> None:
        self.sample, self.n = sample, n

    def __len__(self) -> int:
        return self.n

    def __getitem__(self, i: int) -> Dict[str, torch.Tensor]:
        return self.sample


class StepTimer(TrainerCallback):
    """Times Trainer steps (``on_step_begin`` -> ``on_step_end``) with the clock, the encoder clock and memory."""

    def __init__(self, clock: Clock, enc: EncoderClock, memory: PeakMemory) -> None:
        self.clock, self.enc, self.memory = clock, enc, memory
        self.steps: List[Dict[str, Any]] = []
        self._start = None

    def on_step_begin(self, args, state, control, **kwargs):
        gc.collect()
        self.enc.reset()
        self.clock.sync()
        self.memory.start()
        self._start = self.clock.mark()

    def on_step_end(self, args, state, control, **kwargs):
        end = self.clock.mark()
        self.clock.sync()
        peaks = self.memory.stop()
        self.steps.append({**self.clock.seconds(self._start, end), **self.enc.summary(),
                           "peak_delta_bytes": peaks["delta"], "rss_peak_delta_bytes": peaks["rss_delta"]})


def training_arguments(out_dir: str, device: torch.device, learning_rate: float, max_steps: int = 1) -> TrainingArguments:
    """The stock Trainer's arguments for one optimizer step on one scene (bf16 autocast on CUDA)."""
    return TrainingArguments(
        output_dir=out_dir, per_device_train_batch_size=1, max_steps=max_steps, learning_rate=learning_rate,
        save_strategy="no", logging_strategy="no", report_to=[], disable_tqdm=True, remove_unused_columns=False,
        dataloader_pin_memory=False, dataloader_num_workers=0, use_cpu=device.type != "cuda",
        bf16=device.type == "cuda", seed=0,
    )


def _prime(optimizer: torch.optim.Optimizer) -> None:
    """Allocate the optimizer's state as a running training holds it: one step on zero gradients at lr 0."""
    lrs = [g["lr"] for g in optimizer.param_groups]
    params = [p for g in optimizer.param_groups for p in g["params"] if p.requires_grad]
    for g in optimizer.param_groups:
        g["lr"] = 0.0
    for p in params:
        p.grad = torch.zeros_like(p)
    optimizer.step()
    for g, lr in zip(optimizer.param_groups, lrs):
        g["lr"] = lr
    for p in params:
        p.grad = None


def plugin_trainable(model) -> Dict[str, Any]:
    """Trainable plugin parameters: count and count per top-level plugin module."""
    if not rgbb.is_wrapped(model):
        return {"plugin_trainable": 0, "plugin_total": 0, "by_module": {}}
    plugin = rgbb.get_plugin(model)
    by: Dict[str, int] = {}
    total = trainable = 0
    for name, p in plugin.named_parameters():
        total += p.numel()
        if p.requires_grad:
            trainable += p.numel()
            key = name.split(".")[0]
            by[key] = by.get(key, 0) + p.numel()
    return {"plugin_trainable": trainable, "plugin_total": total, "by_module": by}


def train_step(model, tokenizer, sample: Dict[str, torch.Tensor], variant: str, recipe: str,
               switcher: VariantSwitcher, clock: Clock, enc: EncoderClock, memory: PeakMemory,
               device: torch.device, learning_rate: float) -> Dict[str, Any]:
    """One measured Trainer step of ``recipe`` in ``variant``; returns timing, memory and what trained."""
    switcher.set(variant)
    counts = apply_freezing(model, recipe)
    trainable = {**plugin_trainable(model), "host_trainable": counts["trainable"] - counts["plugin_trainable"],
                 "frozen": counts["frozen"]}
    watch = [p for p in model.point_backbone.parameters() if p.requires_grad]
    if rgbb.is_wrapped(model):
        code = rgbb.get_plugin(model).code_stem.weight
        watch += [code] if code.requires_grad else []
    enc.watch_params(watch)
    cols = 9 if variant == "unwrapped" else 12
    feat = {**sample, "point_clouds": sample["point_clouds"][:, :cols]}
    timer = StepTimer(clock, enc, memory)
    with tempfile.TemporaryDirectory(prefix="rgbb_e2e_") as tmp:
        args = training_arguments(tmp, device, learning_rate)
        optimizer = None
        if rgbb.is_wrapped(model) and create_rgbb_optimizer is not None:
            optimizer = create_rgbb_optimizer(model, args)
        trainer = Trainer(model=model, args=args, train_dataset=_OneSample(feat),
                          data_collator=MinimalSceneCollator(tokenizer.pad_token_id),
                          optimizers=(optimizer, None), callbacks=[timer])
        opt = trainer.optimizer if optimizer is not None else trainer.create_optimizer()
        _prime(opt)
        opt_bytes = optimizer_state_bytes(opt)
        optimizer_kind = "create_rgbb_optimizer" if optimizer is not None else "Trainer.create_optimizer"
        groups = [{"params": sum(p.numel() for p in g["params"] if p.requires_grad), "lr": g["lr"],
                   "weight_decay": g.get("weight_decay")} for g in opt.param_groups]
        trainer.train()
        del trainer, opt, optimizer
    enc.watch_params([])
    gc.collect()
    model.zero_grad(set_to_none=True)
    model.eval()
    step = timer.steps[-1]
    sb = state_bytes(model)
    step.update(state_bytes=sb, optimizer_state_bytes=opt_bytes,
                peak_bytes=None if step["peak_delta_bytes"] is None else sb + opt_bytes + step["peak_delta_bytes"],
                trainable=trainable, optimizer=optimizer_kind, optimizer_groups=groups)
    return step


def summarize_train(repeats: List[Dict[str, Dict[str, Any]]], variants: Sequence[str], f: float) -> Dict[str, Any]:
    """Per wrapped variant: paired step ratio (time basis, wall), peak ratio, trainable; floor from unwrapped."""
    shares = [r["unwrapped"]["encoder_s"] / r["unwrapped"]["time"] for r in repeats]
    floor = spread([1.0 + f * s for s in shares])
    out: Dict[str, Any] = {"floor": floor["median"], "encoder_share": spread(shares)["median"],
                           "unwrapped_step_s": spread([r["unwrapped"]["time"] for r in repeats])["median"],
                           "unwrapped_step_wall_s": spread([r["unwrapped"]["wall"] for r in repeats])["median"],
                           "unwrapped_peak_bytes": spread([r["unwrapped"]["peak_bytes"] for r in repeats])["median"],
                           "host_trainable": repeats[0]["unwrapped"]["trainable"]["host_trainable"] if repeats else None,
                           "variants": {}}
    for v in variants:
        if v == "unwrapped":
            continue
        step = spread([r[v]["time"] / r["unwrapped"]["time"] for r in repeats])
        wall = spread([r[v]["wall"] / r["unwrapped"]["wall"] for r in repeats])
        peak = spread([r[v]["peak_bytes"] / r["unwrapped"]["peak_bytes"] for r in repeats
                       if r[v]["peak_bytes"] and r["unwrapped"]["peak_bytes"]])
        out["variants"][v] = {
            "step_ratio": step["median"], "iqr": [step["q1"], step["q3"]], "range": [step["min"], step["max"]],
            "n": step["n"], "ratio_to_floor": None if step["median"] is None else step["median"] / floor["median"],
            "wall_ratio": wall["median"], "peak_ratio": peak["median"], "peak_iqr": [peak["q1"], peak["q3"]],
            "step_s": spread([r[v]["time"] for r in repeats])["median"],
            "encoder_backward_s": spread([r[v]["encoder_backward_s"] for r in repeats])["median"],
            "trainable": repeats[0][v]["trainable"] if repeats else None,
            "optimizer": repeats[0][v]["optimizer"] if repeats else None,
            "optimizer_groups": repeats[0][v]["optimizer_groups"] if repeats else None,
        }
    return out


def make_sample(inp) -> Dict[str, torch.Tensor]:
    """One training sample of the benchmark input: prompt + answer ids, labels on the answer, 12-column rows."""
    ids = torch.cat([inp.prompt_ids, inp.answer_ids])
    labels = ids.clone()
    labels[: inp.prompt_ids.numel()] = -100
    return {"input_ids": ids, "labels": labels, "point_clouds": inp.rows}


def run_train(model, tokenizer, inp, recipe: str, variants: Sequence[str], repeats: int, clock: Clock,
              memory: PeakMemory, device: torch.device, learning_rate: float = 5e-5,
              log: Callable[[str], None] = print, label: str = "", on_repeat=None) -> Dict[str, Any]:
    """Interleaved (ABBA) repeats of the Trainer step of ``recipe`` in every variant; summary + raw repeats."""
    variants = ["unwrapped"] + [v for v in variants if v != "unwrapped"]
    enc = EncoderClock(model.point_backbone, clock)
    switcher = VariantSwitcher(model)
    sample = make_sample(inp)
    kept = []
    try:
        for r in range(repeats):
            order = variants if r % 2 == 0 else variants[::-1]
            rep = {}
            for v in order:
                rep[v] = train_step(model, tokenizer, sample, v, recipe, switcher, clock, enc, memory, device,
                                    learning_rate)
                log(f"{label} repeat {r} {v}: step {rep[v]['time']:.1f} s (wall {rep[v]['wall']:.1f} s, encoder "
                    f"fwd {rep[v]['encoder_forward_s']:.1f} s bwd {rep[v]['encoder_backward_s']:.1f} s), peak "
                    f"{(rep[v]['peak_bytes'] or 0) / 2**20:.0f} MiB")
            kept.append(rep)
            if on_repeat is not None:
                on_repeat(_result(kept, variants, inp.foreground_fraction))
    finally:
        enc.remove()
        switcher.set("unwrapped")
        apply_freezing(model, "full")
    return _result(kept, variants, inp.foreground_fraction)


def _result(kept, variants, f) -> Dict[str, Any]:
    return {"summary": {**summarize_train(kept, variants, f), "n_repeats": len(kept)}, "repeats": list(kept)}
