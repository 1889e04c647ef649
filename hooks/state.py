"""Per-call state shared by the hooks of one wrapped model (never saved).

A backbone call pushes a :class:`CallFrame` (its input and code) in
:meth:`~spatiallm_rgbb.hooks.feature.BackboneCallHook.pre_forward`; the stem hook reads the top frame; the same
hook object's ``post_forward`` pops it: push and pop live in one place. Class-filtered passes re-enter the
backbone and push their own frames, marked ``inner``; their outputs are left untouched (the shift must not recurse
into itself). A top-level call clears any frames an interrupted call left behind.
"""

from __future__ import annotations

from collections import deque
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any, Deque, Dict, Iterator, List, Mapping, Optional

import torch

from ..method import SceneStats

__all__ = ["CallFrame", "CallState", "SceneStats"]


@dataclass
class CallFrame:
    """One backbone call.

    Attributes:
        data: the call's original input dict (``feat`` still holding the code columns, if any).
        codes: (n, 3) float32 code of each input point, or None for an all-black call (no code columns).
        scene: (n,) long scene index of each input point.
        inner: whether this is a class-filtered pass issued by the shift stage.
        stage_batch: (n_tokens,) scene index of the final stage's tokens, captured during the call.
        code_grad: whether the code term may carry a gradient to ``W_code`` in this call (False: ``W_code`` enters
            detached, ``RGBBConfig.train_code_stem="auto"`` with a frozen encoder).
    """

    data: Mapping
    codes: Optional[torch.Tensor]
    scene: torch.Tensor
    inner: bool
    stage_batch: Optional[torch.Tensor] = None
    code_grad: bool = True

    @property
    def num_points(self) -> int:
        return int(self.scene.shape[0])


@dataclass
class CallState:
    """Mutable state of one wrapped model (``plugin.state``; see the module docstring).

    Attributes:
        frames: the stack of open backbone calls.
        filtered_depth: > 0 while the shift stage runs class-filtered passes.
        scene_stats: per-scene statistics of the current host forward (read by the loss hook).
        last_terms: the loss terms of the last training forward (``spatiallm_rgbb.last_loss_terms``).
        calls: counters of host forwards, top-level backbone calls and filtered passes.
        inner_stage_batch: the final stage's ``batch`` of the last filtered pass.
        code_usage: how much the code entered the stem at the last top-level backbone call with a code:
            ``code_stem_norm`` (Frobenius norm of ``W_code``) and ``code_stem_share`` (RMS of the code term over
            the RMS of the stem's own pre-activation, over the coloured points), both detached 0-dim tensors.
    """

    frames: List[CallFrame] = field(default_factory=list)
    filtered_depth: int = 0
    scene_stats: Deque[SceneStats] = field(default_factory=lambda: deque(maxlen=4096))
    last_terms: Dict[str, Any] = field(default_factory=dict)
    calls: Dict[str, int] = field(default_factory=lambda: {"backbone": 0, "filtered": 0, "host": 0})
    inner_stage_batch: Optional[torch.Tensor] = None
    code_usage: Dict[str, torch.Tensor] = field(default_factory=dict)

    @contextmanager
    def filtered_pass(self) -> Iterator[None]:
        """Mark backbone calls made inside as class-filtered passes."""
        self.filtered_depth += 1
        try:
            yield
        finally:
            self.filtered_depth -= 1

    def push(self, frame: CallFrame) -> None:
        self.frames.append(frame)

    def pop(self) -> Optional[CallFrame]:
        return self.frames.pop() if self.frames else None

    def top(self) -> Optional[CallFrame]:
        return self.frames[-1] if self.frames else None

    def capture_stage_batch(self, batch: torch.Tensor) -> None:
        frame = self.top()
        if frame is not None:
            frame.stage_batch = batch

    def reset(self) -> None:
        """Forget every open frame and per-scene statistic (``unwrap`` calls it)."""
        self.frames.clear()
        self.scene_stats.clear()
        self.inner_stage_batch = None
        self.code_usage = {}

