"""Per-call state shared by the hooks of one wrapped model.

A backbone call pushes a :class:`CallFrame` (its input and code) in the input pre-hook; the stem hook reads the
top frame; the shift hook pops it. Class-filtered passes re-enter the backbone and push their own frames, marked
``inner``; the shift hook leaves inner outputs unchanged (it must not recurse into itself). A top-level call clears
any frames an interrupted call left behind.
"""

from __future__ import annotations

from collections import deque
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any, Deque, Dict, Iterator, List, Mapping, Optional

import torch


@dataclass
class CallFrame:
    """One backbone call.

    Attributes:
        data: the call's original input dict (``feat`` still holding the code columns, if any).
        codes: (n, 3) float32 code of each input point, or None for an all-black call (no code columns).
        scene: (n,) long scene index of each input point.
        inner: whether this is a class-filtered pass issued by the shift hook.
        stage_batch: (n_tokens,) scene index of the final stage's tokens, captured during the call.
    """

    data: Mapping
    codes: Optional[torch.Tensor]
    scene: torch.Tensor
    inner: bool
    stage_batch: Optional[torch.Tensor] = None

    @property
    def num_points(self) -> int:
        return int(self.scene.shape[0])


@dataclass
class SceneStats:
    """What the loss hook needs from one scene of the last host forward.

    Attributes:
        counts: (3,) float point counts of (furniture, wall, opening).
        weights: (n_tokens, 3) router weights.
        ratio_logits: (3,) auxiliary head logits.
    """

    counts: torch.Tensor
    weights: torch.Tensor
    ratio_logits: torch.Tensor


@dataclass
class RGBBRuntime:
    """Mutable state of one wrapped model (never saved; see the module docstring)."""

    frames: List[CallFrame] = field(default_factory=list)
    filtered_depth: int = 0
    scene_stats: Deque[SceneStats] = field(default_factory=lambda: deque(maxlen=4096))
    last_terms: Dict[str, Any] = field(default_factory=dict)
    calls: Dict[str, int] = field(default_factory=lambda: {"backbone": 0, "filtered": 0, "host": 0})
    inner_stage_batch: Optional[torch.Tensor] = None

    @contextmanager
    def filtered_pass(self) -> Iterator[None]:
        """Mark backbone calls made inside as class-filtered passes."""
        self.filtered_depth += 1
        try:
            yield
        finally:
            self.filtered_depth -= 1

    def top(self) -> Optional[CallFrame]:
        return self.frames[-1] if self.frames else None

    def capture_stage_batch(self, batch: torch.Tensor) -> None:
        frame = self.top()
        if frame is not None:
            frame.stage_batch = batch
