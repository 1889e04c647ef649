"""The routed semantic shift (method.md sections 2-3) as plain modules; the hooks decide when it runs.

Shapes: C is the encoder's token width, n the number of tokens of one scene, K = 3 foreground groups in the order
(furniture, wall, opening).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import List

import torch
import torch.nn.functional as F
from torch import nn

NUM_GROUPS = 3


def channel_blocks(width: int, groups: int = NUM_GROUPS) -> List[slice]:
    """Split ``width`` channels into ``groups`` disjoint contiguous blocks of near-equal size (first blocks larger)."""
    if width < groups:
        raise ValueError(f"token width {width} is smaller than the {groups} channel blocks the shift needs")
    base, extra = divmod(width, groups)
    blocks, start = [], 0
    for k in range(groups):
        size = base + (1 if k < extra else 0)
        blocks.append(slice(start, start + size))
        start += size
    return blocks


@dataclass
class ShiftResult:
    """Output of :class:`SemanticShift` for one scene.

    Attributes:
        tokens: (n, C) shifted tokens ``h + alpha * w @ delta``.
        weights: (n, 3) router weights ``w`` (rows on the simplex).
        deltas: (3, C) class deltas, each non-zero only on its own channel block; rows of empty groups are 0.
        ratio_logits: (3,) auxiliary head logits ``g(s)``; ``softmax`` gives ``p_hat``.
    """

    tokens: torch.Tensor
    weights: torch.Tensor
    deltas: torch.Tensor
    ratio_logits: torch.Tensor


class SemanticShift(nn.Module):
    """Per-group delta MLPs ``phi_k``, the token router ``r`` and the auxiliary ratio head ``g``.

    Args:
        width: token width C.
        alpha: residual scale.
        delta_hidden, router_hidden, aux_hidden: hidden widths.
    """

    def __init__(self, width: int, alpha: float, delta_hidden: int = 64, router_hidden: int = 128, aux_hidden: int = 32):
        super().__init__()
        self.width = int(width)
        self.alpha = float(alpha)
        self.blocks = channel_blocks(self.width)
        self.deltas = nn.ModuleList(
            nn.Sequential(nn.Linear(width, delta_hidden), nn.GELU(), nn.Linear(delta_hidden, b.stop - b.start))
            for b in self.blocks
        )
        self.router = nn.Sequential(nn.Linear(width, router_hidden), nn.GELU(), nn.Linear(router_hidden, NUM_GROUPS))
        self.ratio_head = nn.Sequential(nn.Linear(2 * NUM_GROUPS, aux_hidden), nn.GELU(), nn.Linear(aux_hidden, NUM_GROUPS))
        # uniform routing at initialisation: the router starts at maximum entropy
        nn.init.zeros_(self.router[-1].weight)
        nn.init.zeros_(self.router[-1].bias)

    def class_deltas(self, prototypes: torch.Tensor, present: torch.Tensor) -> torch.Tensor:
        """(3, C) prototypes, (3,) bool presence -> (3, C) block-disjoint deltas; an absent group's row is exactly 0.

        The absent groups still pass through ``phi_k`` (multiplied by 0) so every parameter stays in the autograd
        graph: distributed training sees no unused parameter when a scene lacks a group.
        """
        rows = []
        for k, (mlp, block) in enumerate(zip(self.deltas, self.blocks)):
            d = F.softplus(mlp(prototypes[k])) * present[k].to(prototypes.dtype)
            rows.append(F.pad(d, (block.start, self.width - block.stop)))
        return torch.stack(rows)

    def summary(self, deltas: torch.Tensor) -> torch.Tensor:
        """(3, C) deltas -> (6,) ``s = [mu_furn, mu_wall, mu_op, nu_furn, nu_wall, nu_op]`` over each own block."""
        own = [deltas[k, b] for k, b in enumerate(self.blocks)]
        means = torch.stack([d.mean() for d in own])
        norms = torch.stack([d.norm() for d in own])
        return torch.cat([means, norms])

    def forward(self, tokens: torch.Tensor, prototypes: torch.Tensor, present: torch.Tensor) -> ShiftResult:
        """Shift one scene's tokens.

        Args:
            tokens: (n, C) encoder tokens of the full raw+RGBB cloud.
            prototypes: (3, C) mean-pooled tokens of the class-filtered passes (zeros for empty groups).
            present: (3,) bool, whether each group had any point.
        """
        if tokens.shape[-1] != self.width or prototypes.shape != (NUM_GROUPS, self.width):
            raise ValueError(
                f"semantic shift built for token width {self.width} got tokens {tuple(tokens.shape)} and prototypes "
                f"{tuple(prototypes.shape)}"
            )
        deltas = self.class_deltas(prototypes, present)
        weights = torch.softmax(self.router(tokens), dim=-1)
        shifted = tokens + self.alpha * (weights @ deltas)
        ratio_logits = self.ratio_head(self.summary(deltas))
        return ShiftResult(tokens=shifted, weights=weights, deltas=deltas, ratio_logits=ratio_logits)
