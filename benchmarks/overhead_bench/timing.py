"""Timing of one run: the whole operation (wall and CPU time), the outermost encoder call, calls and memory."""

from __future__ import annotations

import gc
import time
from dataclasses import dataclass
from typing import Callable, Optional

import torch

from .constants import OPS
from .inputs import BenchInput
from .memory import PeakMemory, state_bytes
from .variants import VariantSwitcher


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


class EncoderTimer:
    """Times the outermost call of the point backbone (nested class-filtered passes included).

    A forward pre-hook registered first and a forward hook registered last, so the interval covers the RGBB input
    hook, the encoder, the shift hook's filtered passes and the shift. Register once, before any wrap.
    """

    def __init__(self, backbone: torch.nn.Module, device: torch.device) -> None:
        self.device = device
        self.depth = 0
        self.wall = 0.0
        self.cpu = 0.0
        self.calls = 0
        self._start = (0.0, 0.0)
        self.handles = [
            backbone.register_forward_pre_hook(self._pre, prepend=True),
            backbone.register_forward_hook(self._post),
        ]

    def reset(self) -> None:
        self.depth, self.wall, self.cpu, self.calls = 0, 0.0, 0.0, 0

    def _pre(self, module, args):
        if self.depth == 0:
            _sync(self.device)
            self._start = (time.perf_counter(), time.process_time())
        self.depth += 1

    def _post(self, module, args, output):
        self.depth -= 1
        if self.depth == 0:
            _sync(self.device)
            self.wall += time.perf_counter() - self._start[0]
            self.cpu += time.process_time() - self._start[1]
            self.calls += 1

    def remove(self) -> None:
        for h in self.handles:
            h.remove()


@dataclass
class Sample:
    """One timed run (see the module docstring for the fields' meaning)."""

    wall_s: float
    cpu_s: float
    encoder_wall_s: float
    encoder_cpu_s: float
    encoder_calls: int
    filtered_calls: int
    peak_delta_bytes: Optional[int]
    peak_bytes: Optional[int]
    state_bytes: int
    rss_peak_delta_bytes: Optional[int]
    retained_bytes: Optional[int]


def measure(fn: Callable[[], None], model, timer: EncoderTimer, memory: PeakMemory, switcher: VariantSwitcher) -> Sample:
    """Run ``fn`` once and measure it."""
    device = timer.device
    gc.collect()
    calls0 = switcher.calls()
    timer.reset()
    _sync(device)
    memory.start()
    w0, c0 = time.perf_counter(), time.process_time()
    fn()
    _sync(device)
    wall, cpu = time.perf_counter() - w0, time.process_time() - c0
    peaks = memory.stop()
    gc.collect()
    retained = memory.retained()
    calls1 = switcher.calls()
    sb = state_bytes(model)
    delta = peaks["delta"]
    return Sample(
        wall_s=wall,
        cpu_s=cpu,
        encoder_wall_s=timer.wall,
        encoder_cpu_s=timer.cpu,
        encoder_calls=timer.calls,
        filtered_calls=calls1["filtered"] - calls0["filtered"],
        peak_delta_bytes=delta,
        peak_bytes=None if delta is None else sb + delta,
        state_bytes=sb,
        rss_peak_delta_bytes=peaks["rss_delta"],
        retained_bytes=retained,
    )


def operation(op: str, model, inp: BenchInput, variant: str, device: torch.device) -> Callable[[], None]:
    """The callable of ``op`` for ``variant`` (unwrapped runs get the host's 9 columns, wrapped ones all 12)."""
    cols = 9 if variant == "unwrapped" else 12
    clouds = inp.rows[None, :, :cols].to(device)
    if op == "prefill":
        ids = inp.prompt_ids[None].to(device)

        def run() -> None:
            model.eval()
            with torch.no_grad():
                model(input_ids=ids, attention_mask=torch.ones_like(ids), point_clouds=clouds, use_cache=True,
                      logits_to_keep=1)

        return run
    if op in ("train_frozen", "train_full"):
        ids = torch.cat([inp.prompt_ids, inp.answer_ids])[None].to(device)
        labels = ids.clone()
        labels[:, : inp.prompt_ids.numel()] = -100
        frozen = op == "train_frozen"

        def run() -> None:
            model.train()
            model.point_backbone.requires_grad_(not frozen)
            model.zero_grad(set_to_none=True)
            out = model(input_ids=ids, attention_mask=torch.ones_like(ids), point_clouds=clouds, labels=labels)
            out.loss.backward()
            del out
            model.zero_grad(set_to_none=True)
            model.point_backbone.requires_grad_(True)
            model.eval()

        return run
    raise ValueError(f"op must be one of {OPS}, got {op!r}")
