"""Timestamps on CPU (wall + process CPU time) and on CUDA (CUDA events), and the encoder's share of a run.

A :class:`Clock` hands out marks; ``clock.seconds(a, b)`` is the time between two marks on the run's basis:
CUDA: the events' elapsed time (no synchronisation while the run goes on; one at the end); CPU: process CPU time
(with one torch thread, the work done, robust to other jobs on a shared machine) and wall time beside it.
:class:`EncoderClock` times the point backbone's outermost forward call and its backward (from the gradient's
arrival at the encoder's output to the last gradient accumulated into the encoder or the plugin's code stem).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any, Dict, List, Optional

import torch


@dataclass
class Mark:
    wall: float
    cpu: float
    event: Any = None


class Clock:
    """Marks on ``device``: CUDA events there, ``perf_counter`` / ``process_time`` always."""

    def __init__(self, device: torch.device) -> None:
        self.device = torch.device(device)
        self.cuda = self.device.type == "cuda"

    def mark(self) -> Mark:
        event = None
        if self.cuda:
            event = torch.cuda.Event(enable_timing=True)
            event.record()
        return Mark(time.perf_counter(), time.process_time(), event)

    def sync(self) -> None:
        if self.cuda:
            torch.cuda.synchronize(self.device)

    def seconds(self, a: Mark, b: Mark) -> Dict[str, Optional[float]]:
        """``{"time": basis seconds, "wall": host wall seconds, "cpu": process CPU seconds or None}``.

        The basis is the CUDA event time on CUDA (call :meth:`sync` first) and process CPU time on CPU.
        """
        wall = b.wall - a.wall
        if self.cuda:
            return {"time": a.event.elapsed_time(b.event) / 1000.0, "wall": wall, "cpu": None}
        cpu = b.cpu - a.cpu
        return {"time": cpu, "wall": wall, "cpu": cpu}

    @property
    def basis(self) -> str:
        return "cuda_events" if self.cuda else "process_cpu_time"


class EncoderClock:
    """Forward and backward time of the point backbone (outermost call; the plugin's filtered passes included).

    Forward: a pre-hook registered first and a hook registered last around the backbone. Backward: a hook on the
    backbone's output tensor marks the gradient's arrival; post-accumulate-grad hooks on every backbone parameter
    and the plugin's code stem (:meth:`watch_params`, called after every wrap) mark each gradient's accumulation;
    the backward interval is the arrival to the last accumulation (autograd runs the encoder's backward last:
    nothing upstream of it needs a gradient). Accumulated over a run; :meth:`reset` before each run.
    """

    def __init__(self, backbone: torch.nn.Module, clock: Clock) -> None:
        self.backbone = backbone
        self.clock = clock
        self.depth = 0
        self.forward: List[tuple] = []
        self.grad_arrival: List[Mark] = []
        self.last_accumulate: Optional[Mark] = None
        self._start: Optional[Mark] = None
        self.handles = [backbone.register_forward_pre_hook(self._pre, prepend=True),
                        backbone.register_forward_hook(self._post)]
        self._param_handles: List[Any] = []

    def reset(self) -> None:
        self.depth, self.forward, self.grad_arrival, self.last_accumulate = 0, [], [], None

    def watch_params(self, params) -> None:
        """Post-accumulate-grad hooks on ``params`` (replacing the previous ones)."""
        for h in self._param_handles:
            h.remove()
        self._param_handles = [p.register_post_accumulate_grad_hook(self._accumulated) for p in params]

    def _accumulated(self, param) -> None:
        self.last_accumulate = self.clock.mark()

    def _pre(self, module, args):
        if self.depth == 0:
            self._start = self.clock.mark()
        self.depth += 1

    def _post(self, module, args, output):
        self.depth -= 1
        if self.depth == 0:
            self.forward.append((self._start, self.clock.mark()))
            if isinstance(output, torch.Tensor) and output.requires_grad:
                output.register_hook(self._arrived)

    def _arrived(self, grad):
        self.grad_arrival.append(self.clock.mark())
        return None

    def summary(self) -> Dict[str, Optional[float]]:
        """Seconds (run basis) of the forward calls and of the backward; call after the run's :meth:`Clock.sync`."""
        fwd = sum(self.clock.seconds(a, b)["time"] for a, b in self.forward)
        bwd = 0.0
        if self.grad_arrival and self.last_accumulate is not None:
            bwd = max(0.0, self.clock.seconds(min(self.grad_arrival, key=lambda m: m.wall), self.last_accumulate)["time"])
        return {"encoder_forward_s": fwd, "encoder_backward_s": bwd, "encoder_s": fwd + bwd,
                "encoder_calls": len(self.forward)}

    def remove(self) -> None:
        for h in self.handles + self._param_handles:
            h.remove()
        self.handles, self._param_handles = [], []
