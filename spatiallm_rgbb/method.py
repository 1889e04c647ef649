"""The method's math in one place (method.md sections 1-4); the hooks in ``spatiallm_rgbb.hooks`` only do plumbing.

- the code term of the widened stem: ``code @ W_code^T`` (:func:`code_stem_term`);
- prototype pooling: mean of the filtered passes' tokens per subset (:func:`mean_pool`), the opt-in point budget
  (:func:`budget_mask`);
- the routed semantic shift: block-disjoint class deltas ``phi_k``, the token router ``r``, the auxiliary ratio
  head ``g`` (:class:`SemanticShift`);
- the regularizers: ratio KL, routing budget, routing entropy (:func:`regularizer_terms`) and the micro-batch
  share under gradient accumulation (:func:`micro_batch_share`).

Shapes: C is the encoder's token width, n the number of tokens of one scene, K = 3 foreground groups in the order
(furniture, wall, opening).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Dict, List, Optional, Sequence, Union

import torch
import torch.nn.functional as F
from torch import nn

NUM_GROUPS = 3
IGNORE_INDEX = -100


# ------------------------------------------------------------------------------------------------ the code term
def code_stem_term(codes: torch.Tensor, weight: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
    """(n, 3) codes, (stem width, 3) ``W_code`` -> (n, stem width) ``code @ W_code^T`` in ``like``'s dtype/device.

    Added to the stem Linear's output, this is exactly what a stem with 3 more input columns would compute.
    """
    return F.linear(codes.to(device=like.device, dtype=like.dtype), weight.to(like.dtype))


def code_term_share(term: torch.Tensor, base: torch.Tensor, codes: torch.Tensor) -> torch.Tensor:
    """The code term's share of the stem pre-activation: ``RMS(term) / RMS(base)`` over the coloured points.

    Args:
        term: (n, stem width) ``code @ W_code^T``; base: (n, stem width) the stem's own output (x @ W^T + b);
        codes: (n, 3) the code (a point is coloured when any channel is non-zero).
    Returns:
        a detached 0-dim float32 tensor; 0 when no point is coloured.
    """
    with torch.no_grad():  # masked sums, no boolean indexing: no host sync on an accelerator
        coloured = codes.ne(0).any(dim=-1).to(device=term.device, dtype=torch.float32)[:, None]
        t = (term.float().pow(2) * coloured).sum()
        b = (base.float().pow(2) * coloured).sum()
        return (t / b.clamp_min(1e-24)).sqrt()


# ------------------------------------------------------------------------------------------------ prototypes
def mean_pool(feats: torch.Tensor, which: torch.Tensor, n: int) -> torch.Tensor:
    """(m, C) token features, (m,) subset index in [0, n) -> (n, C) mean token per subset (0 for an empty one)."""
    sums = feats.new_zeros(n, feats.shape[-1]).index_add(0, which, feats)
    sizes = torch.bincount(which, minlength=n).clamp_min(1).to(feats.dtype)
    return sums / sizes[:, None]


def budget_mask(mask: torch.Tensor, budget: Optional[int], seed: int) -> torch.Tensor:
    """(n,) bool subset -> the same subset, or at most ``budget`` of its points (seeded by ``seed`` + its size)."""
    if budget is None:
        return mask
    index = mask.nonzero(as_tuple=True)[0]
    if index.numel() <= budget:
        return mask
    g = torch.Generator().manual_seed(int(seed) + int(index.numel()))
    keep = index[torch.randperm(index.numel(), generator=g)[:budget].to(index.device)]
    out = torch.zeros_like(mask)
    out[keep] = True
    return out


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
        delta_hidden, router_hidden, aux_hidden: hidden widths.
    """

    def __init__(self, width: int, delta_hidden: int = 64, router_hidden: int = 128, aux_hidden: int = 32):
        super().__init__()
        self.width = int(width)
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

    def forward(
        self, tokens: torch.Tensor, prototypes: torch.Tensor, present: torch.Tensor, alpha: float
    ) -> ShiftResult:
        """Shift one scene's tokens.

        Args:
            tokens: (n, C) encoder tokens of the full raw+RGBB cloud.
            prototypes: (3, C) mean-pooled tokens of the class-filtered passes (zeros for empty groups).
            present: (3,) bool, whether each group had any point.
            alpha: residual scale for this call (the shift stage passes ``RGBBConfig.alpha``, read live at
                every call; the module holds no copy of it).
        """
        if tokens.shape[-1] != self.width or prototypes.shape != (NUM_GROUPS, self.width):
            raise ValueError(
                f"semantic shift built for token width {self.width} got tokens {tuple(tokens.shape)} and prototypes "
                f"{tuple(prototypes.shape)}"
            )
        deltas = self.class_deltas(prototypes, present)
        weights = torch.softmax(self.router(tokens), dim=-1)
        shifted = tokens + float(alpha) * (weights @ deltas)
        ratio_logits = self.ratio_head(self.summary(deltas))
        return ShiftResult(tokens=shifted, weights=weights, deltas=deltas, ratio_logits=ratio_logits)


# ------------------------------------------------------------------------------------------------ regularizers
@dataclass
class SceneStats:
    """What the regularizers need from one scene of a host forward.

    Attributes:
        counts: (3,) float point counts of (furniture, wall, opening).
        weights: (n_tokens, 3) router weights.
        ratio_logits: (3,) auxiliary head logits.
    """

    counts: torch.Tensor
    weights: torch.Tensor
    ratio_logits: torch.Tensor


def regularizer_terms(stats: Sequence[SceneStats], eps: float) -> Optional[Dict[str, torch.Tensor]]:
    """Ratio, budget and entropy over the scenes of one host forward; None when no scene was shifted.

    ``ratio = KL(p_gt || softmax(g(s)))`` and ``budget = ||w_bar - p_gt||^2`` are averaged over the scenes with
    foreground points (the others have no ``p_gt``); ``entropy = mean_tokens H(w)`` (with ``log(w + eps)``) over
    all scenes.

    Returns:
        dict with scalar tensors ``ratio``, ``budget``, ``entropy``, plus ``routing_mass`` (3,) (mean router weight
        per group over all scenes), ``scenes`` and ``foreground_scenes``.
    """
    stats = list(stats)
    if not stats:
        return None
    ratios, budgets, entropies, masses, fg = [], [], [], [], []
    for s in stats:
        total = s.counts.sum()
        p_gt = s.counts / total.clamp_min(1.0)
        log_p_hat = F.log_softmax(s.ratio_logits.float(), dim=-1)
        ratios.append((torch.xlogy(p_gt, p_gt) - p_gt * log_p_hat).sum())
        w = s.weights.float()
        w_bar = w.mean(dim=0)
        budgets.append(((w_bar - p_gt) ** 2).sum())
        entropies.append((-(w * torch.log(w + eps)).sum(dim=-1)).mean())
        masses.append(w_bar)
        fg.append((total > 0).to(torch.float32))
    fg_t = torch.stack(fg)
    n_fg = fg_t.sum()
    denom = n_fg.clamp_min(1.0)
    return {
        "ratio": (torch.stack(ratios) * fg_t).sum() / denom,
        "budget": (torch.stack(budgets) * fg_t).sum() / denom,
        "entropy": torch.stack(entropies).mean(),
        "routing_mass": torch.stack(masses).mean(dim=0),
        "scenes": torch.tensor(float(len(stats))),
        "foreground_scenes": n_fg,
    }


def regularized_loss(
    loss: torch.Tensor, terms: Dict[str, torch.Tensor], config: Any, share: Union[float, torch.Tensor] = 1.0
) -> torch.Tensor:
    """``L = L_AR + share * (l_ratio * ratio + l_budget * budget - l_ent * entropy)`` in ``loss``'s dtype/device."""
    device = loss.device
    extra = (
        config.lambda_ratio * terms["ratio"].to(device)
        + config.lambda_budget * terms["budget"].to(device)
        - config.lambda_entropy * terms["entropy"].to(device)
    )
    return loss + (extra * share).to(loss.dtype)


def micro_batch_share(labels: torch.Tensor, num_items_in_batch: Any) -> Union[float, torch.Tensor]:
    """This micro-batch's share of the label tokens of an accumulation window (1 without ``num_items_in_batch``).

    Weighting the regularizers by it makes them add up to one mean value over the window, like ``L_AR``.
    """
    if num_items_in_batch is None:
        return 1.0
    here = (labels[..., 1:] != IGNORE_INDEX).sum()
    total = num_items_in_batch
    if isinstance(total, torch.Tensor):
        total = total.to(here.device)
    return here.to(torch.float32) / total
