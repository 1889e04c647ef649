"""The tier-1 read-out head: learned queries, attention pooling over the point tokens, set matching.

The head reads a scene's point tokens (the projector's input, ``(N, C)``) and the tokens' positions (the mean
``xyz`` of the input rows pooled into each token, metres, shifted frame ``(N, 3)``) and predicts two sets:

* walls (``wall_queries`` slots): existence logit, the two bottom corners ``(ax, ay, bx, by)``, the bottom ``z``
  and the height (what :class:`~spatiallm_rgbb.layout.Wall` needs; the thickness is not read: the evaluation's
  thin-plane IoU ignores it, so the decoder writes the training mean);
* openings (``opening_queries`` slots): class logits (none / door / window), the centre ``(x, y, z)``, the width
  along the wall and the height. The wall id is not a separate output: the decoder snaps the centre to the nearest
  decoded wall (point-to-segment distance in xy), which gives the wall id, and projects it onto that wall's line,
  which gives the along-wall position.

Architecture (DETR-like, small enough for one CPU core): token features ``LayerNorm -> Linear(C, d)`` plus a
Fourier encoding of the token positions form the memory; ``layers`` rounds of (query self-attention, cross-attention
over the memory, MLP) update the queries; each query's last cross-attention weights pool the token positions into a
reference point, and the query's outputs are offsets from it (so a query that attends to a door's tokens places the
door there). The token positions are given to the head for every variant alike: with invisible openings they
locate the walls but cannot tell a door from the wall around it; only what the encoder writes into the token
features can.

Openings get one more path, since a door is a few tokens among hundreds: a per-token classifier on the memory
(does the token hold points of a door / of a window, supervised with the annotation, the probe's targets) whose
log-probability of "opening" is added to the opening queries' cross-attention logits, so the opening queries pool
the tokens the classifier marks. The classifier sees only what the token features and positions carry, the same
for every variant: on raw tokens of invisible openings it has nothing to go on.

Training targets are matched to the slots by the Hungarian algorithm (``scipy.optimize.linear_sum_assignment``):
walls by the L1 distance of their corners (the cheaper of the two corner orders) and of bottom / height, minus the
slot's existence probability; openings by the L1 distance of centre and size, minus the slot's probability of the
target's class. Loss: binary cross-entropy of wall existence over all slots, cross-entropy of the opening class over
all slots (the ``none`` class weighted ``NONE_WEIGHT``), L1 of the matched slots' geometry (metres), and the
token classifier's class-balanced binary cross-entropy.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np
import torch
import torch.nn.functional as F
from scipy.optimize import linear_sum_assignment
from torch import nn

from ..layout import Layout
from ..layout.entities import Door, Wall, Window

OPENING_CLASSES = ("none", "door", "window")
NONE_WEIGHT = 1.0
SCALE_M = 8.0  # metres: positions are divided by this inside the head
_FOURIER = 6


# ============================================================================================== targets
@dataclass
class SceneTargets:
    """One scene's set targets in the shifted frame (metres).

    Attributes:
        walls: (W, 6) ``ax, ay, bx, by, z, height``.
        openings: (O, 5) ``x, y, z, width, height``.
        opening_class: (O,) 1 door, 2 window (indices into :data:`OPENING_CLASSES`).
        opening_wall: (O,) index of the opening's wall in ``walls`` (-1 when its wall is missing).
    """

    walls: np.ndarray
    openings: np.ndarray
    opening_class: np.ndarray
    opening_wall: np.ndarray


def layout_targets(layout: Layout) -> SceneTargets:
    """:class:`SceneTargets` of a metric layout (already in the frame the head predicts in)."""
    walls = np.array([[w.ax, w.ay, w.bx, w.by, w.az, w.height] for w in layout.walls], dtype=np.float64).reshape(-1, 6)
    index = {w.id: k for k, w in enumerate(layout.walls)}
    ops = list(layout.doors) + list(layout.windows)
    openings = np.array([[o.position_x, o.position_y, o.position_z, o.width, o.height] for o in ops],
                        dtype=np.float64).reshape(-1, 5)
    cls = np.array([1] * len(layout.doors) + [2] * len(layout.windows), dtype=np.int64)
    wall = np.array([index.get(o.wall_id, -1) for o in ops], dtype=np.int64)
    return SceneTargets(walls, openings, cls, wall)


def rotate_targets(t: SceneTargets, quarter_turns: int, y_max: float, x_max: float) -> SceneTargets:
    """Targets under the rotation the augmentation applies to the rows (see ``readout.augment_rows``): each quarter
    turn maps ``(x, y) -> (y_max - y, x)`` (then the extents swap for the next turn)."""
    walls, ops = t.walls.copy(), t.openings.copy()
    for _ in range(int(quarter_turns) % 4):
        for arr, cols in ((walls, ((0, 1), (2, 3))), (ops, ((0, 1),))):
            for cx, cy in cols:
                x, y = arr[:, cx].copy(), arr[:, cy].copy()
                arr[:, cx], arr[:, cy] = y_max - y, x
        x_max, y_max = y_max, x_max
    return SceneTargets(walls, ops, t.opening_class.copy(), t.opening_wall.copy())


def translate_targets(t: SceneTargets, dx: float, dy: float) -> SceneTargets:
    walls, ops = t.walls.copy(), t.openings.copy()
    walls[:, [0, 2]] += dx
    walls[:, [1, 3]] += dy
    ops[:, 0] += dx
    ops[:, 1] += dy
    return SceneTargets(walls, ops, t.opening_class.copy(), t.opening_wall.copy())


# ============================================================================================== the head
def fourier(x: torch.Tensor, n: int = _FOURIER) -> torch.Tensor:
    """(..., 3) -> (..., 3 * 2n) sin / cos features at frequencies 2^k * pi / 2 (x in units of SCALE_M)."""
    freqs = (2.0 ** torch.arange(n, device=x.device, dtype=x.dtype)) * (math.pi / 2)
    ang = x[..., None] * freqs
    return torch.cat([ang.sin(), ang.cos()], dim=-1).flatten(-2)


class _Layer(nn.Module):
    def __init__(self, d: int, heads: int) -> None:
        super().__init__()
        self.norm_self, self.norm_cross, self.norm_mlp = nn.LayerNorm(d), nn.LayerNorm(d), nn.LayerNorm(d)
        self.self_attn = nn.MultiheadAttention(d, heads, batch_first=True)
        self.cross_attn = nn.MultiheadAttention(d, heads, batch_first=True)
        self.mlp = nn.Sequential(nn.Linear(d, 2 * d), nn.GELU(), nn.Linear(2 * d, d))

    def forward(self, q: torch.Tensor, mem: torch.Tensor, bias: Optional[torch.Tensor] = None
                ) -> Tuple[torch.Tensor, torch.Tensor]:
        h = self.norm_self(q)
        q = q + self.self_attn(h, h, h, need_weights=False)[0]
        attn, weights = self.cross_attn(self.norm_cross(q), mem, mem, attn_mask=bias, need_weights=True,
                                        average_attn_weights=True)
        q = q + attn
        q = q + self.mlp(self.norm_mlp(q))
        return q, weights


class ReadoutHead(nn.Module):
    """Learned wall / opening queries over one scene's point tokens (module docstring).

    Args:
        token_width: C, the width of the point tokens (the projector's input).
        width: d, the head's width. heads: attention heads. layers: query update rounds.
        wall_queries / opening_queries: slots per set (at least the most walls / openings of a scene).
        wall_height / opening_size: priors (metres) the size outputs are offsets from.
    """

    def __init__(self, token_width: int, width: int = 64, heads: int = 4, layers: int = 2, wall_queries: int = 8,
                 opening_queries: int = 6, wall_height: float = 2.8, opening_size: Tuple[float, float] = (1.0, 1.5)):
        super().__init__()
        self.n_wall, self.n_open = int(wall_queries), int(opening_queries)
        self.token_norm = nn.LayerNorm(token_width)
        self.token_proj = nn.Linear(token_width, width)
        self.pos_proj = nn.Linear(3 * 2 * _FOURIER, width)
        self.queries = nn.Parameter(torch.randn(self.n_wall + self.n_open, width) * 0.5)
        self.layers = nn.ModuleList(_Layer(width, heads) for _ in range(int(layers)))
        self.token_cls = nn.Linear(width, 2)  # per token: holds a door / a window (auxiliary, module docstring)
        self.out_norm = nn.LayerNorm(width)
        self.wall_out = nn.Linear(width, 1 + 4 + 2)
        self.open_out = nn.Linear(width, len(OPENING_CLASSES) + 3 + 2)
        self.register_buffer("wall_prior", torch.tensor([0.0, float(wall_height)]), persistent=False)
        self.register_buffer("open_prior", torch.tensor([float(opening_size[0]), float(opening_size[1])]),
                             persistent=False)
        with torch.no_grad():  # start near the priors: zero offsets
            self.wall_out.weight.mul_(0.1)
            self.open_out.weight.mul_(0.1)
            self.wall_out.bias.zero_()
            self.open_out.bias.zero_()

    def forward(self, tokens: torch.Tensor, coords: torch.Tensor) -> Dict[str, torch.Tensor]:
        """tokens (N, C), coords (N, 3) metres -> ``wall_logit`` (Qw,), ``wall_geom`` (Qw, 6) ``ax, ay, bx, by, z,
        height``, ``open_logits`` (Qo, 3), ``open_geom`` (Qo, 5) ``x, y, z, width, height`` (metres, float32)."""
        c = coords.float() / SCALE_M
        mem = self.token_proj(self.token_norm(tokens.float())) + self.pos_proj(fourier(c))
        token_logits = self.token_cls(mem).float()  # (N, 2) door, window
        opening = F.logsigmoid(token_logits.max(dim=1).values)  # (N,) log P(token holds an opening)
        bias = torch.zeros(self.n_wall + self.n_open, mem.shape[0], device=mem.device, dtype=torch.float32)
        bias = torch.cat([bias[: self.n_wall], bias[self.n_wall:] + opening[None]], dim=0)
        q = self.queries[None]
        weights = None
        for layer in self.layers:
            q, weights = layer(q, mem[None], bias)
        ref = (weights[0].float() @ c) * SCALE_M  # (Q, 3) attention-pooled token position, metres
        h = self.out_norm(q[0]).float()
        w = self.wall_out(h[: self.n_wall])
        o = self.open_out(h[self.n_wall:])
        wref, oref = ref[: self.n_wall], ref[self.n_wall:]
        corners = wref[:, :2].repeat(1, 2) + w[:, 1:5] * (SCALE_M / 2)
        wall_geom = torch.cat([corners, self.wall_prior + w[:, 5:7]], dim=1)
        k = len(OPENING_CLASSES)
        centre = oref + o[:, k:k + 3] * (SCALE_M / 4)
        size = F.softplus(self.open_prior + o[:, k + 3:k + 5], beta=4.0)
        return {"wall_logit": w[:, 0], "wall_geom": wall_geom, "open_logits": o[:, :k],
                "open_geom": torch.cat([centre, size], dim=1), "token_logits": token_logits}


# ============================================================================================== matching
def hungarian(cost: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """(rows, cols) of the minimum-cost assignment of a (slots, targets) cost matrix (empty for no targets)."""
    cost = np.asarray(cost, dtype=np.float64)
    if cost.size == 0:
        return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
    r, c = linear_sum_assignment(cost)
    return r.astype(np.int64), c.astype(np.int64)


def wall_corner_l1(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """(P, 6) x (T, 6) -> (P, T): L1 of the corners in the cheaper order + L1 of bottom and height."""
    a = (pred[:, None, 0:4] - target[None, :, 0:4]).abs().sum(-1)
    swapped = target[:, [2, 3, 0, 1]]
    b = (pred[:, None, 0:4] - swapped[None, :, 0:4]).abs().sum(-1)
    return torch.minimum(a, b) + (pred[:, None, 4:6] - target[None, :, 4:6]).abs().sum(-1)


def match_walls(out: Dict[str, torch.Tensor], walls: torch.Tensor) -> Tuple[np.ndarray, np.ndarray]:
    """Slots and targets of the walls' Hungarian matching (module docstring)."""
    with torch.no_grad():
        cost = wall_corner_l1(out["wall_geom"].float(), walls.float()) - torch.sigmoid(out["wall_logit"].float())[:, None]
    return hungarian(cost.cpu().numpy())


def match_openings(out: Dict[str, torch.Tensor], geom: torch.Tensor, cls: torch.Tensor) -> Tuple[np.ndarray, np.ndarray]:
    """Slots and targets of the openings' Hungarian matching (module docstring)."""
    with torch.no_grad():
        prob = out["open_logits"].float().softmax(-1)[:, cls]  # (P, T)
        cost = (out["open_geom"].float()[:, None, :] - geom.float()[None]).abs().sum(-1) - prob
    return hungarian(cost.cpu().numpy())


def set_loss(out: Dict[str, torch.Tensor], target: SceneTargets, token_labels: Optional[torch.Tensor] = None,
             pos_weight: Optional[torch.Tensor] = None) -> Tuple[torch.Tensor, Dict[str, float]]:
    """The head's loss for one scene (module docstring) and its parts (floats); with ``token_labels`` ((N, 2)
    door / window per token) the auxiliary token term (binary cross-entropy, ``pos_weight`` per class) is added."""
    dev = out["wall_logit"].device
    walls = torch.as_tensor(target.walls, dtype=torch.float32, device=dev)
    geom = torch.as_tensor(target.openings, dtype=torch.float32, device=dev)
    cls = torch.as_tensor(target.opening_class, dtype=torch.long, device=dev)
    wr, wc = match_walls(out, walls)
    exist = torch.zeros_like(out["wall_logit"], dtype=torch.float32)
    exist[torch.as_tensor(wr, device=dev)] = 1.0
    l_exist = F.binary_cross_entropy_with_logits(out["wall_logit"].float(), exist)
    if len(wr):
        pw = out["wall_geom"].float()[torch.as_tensor(wr, device=dev)]
        tw = walls[torch.as_tensor(wc, device=dev)]
        l_wall = wall_corner_l1(pw, tw).diagonal().mean()
    else:
        l_wall = out["wall_geom"].sum() * 0.0
    orow, ocol = match_openings(out, geom, cls)
    labels = torch.zeros(out["open_logits"].shape[0], dtype=torch.long, device=dev)
    if len(orow):
        labels[torch.as_tensor(orow, device=dev)] = cls[torch.as_tensor(ocol, device=dev)]
    weight = torch.ones(len(OPENING_CLASSES), device=dev)
    weight[0] = NONE_WEIGHT
    l_cls = F.cross_entropy(out["open_logits"].float(), labels, weight=weight)
    if len(orow):
        po = out["open_geom"].float()[torch.as_tensor(orow, device=dev)]
        l_open = (po - geom[torch.as_tensor(ocol, device=dev)]).abs().sum(-1).mean()
    else:
        l_open = out["open_geom"].sum() * 0.0
    loss = l_exist + l_wall + l_cls + l_open
    parts = {"wall_exist": l_exist, "wall_l1": l_wall, "open_cls": l_cls, "open_l1": l_open}
    if token_labels is not None:
        l_tok = F.binary_cross_entropy_with_logits(out["token_logits"].float(), token_labels.float().to(dev),
                                                   pos_weight=None if pos_weight is None else pos_weight.to(dev))
        loss = loss + l_tok
        parts["token"] = l_tok
    return loss, {k: float(v.detach()) for k, v in parts.items()}


# ============================================================================================== decoding
def _segment_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> Tuple[float, float]:
    """(distance of p to segment ab, clamped fraction along it) in xy."""
    d = b - a
    length2 = float(d @ d)
    t = 0.0 if length2 <= 1e-12 else float(np.clip((p - a) @ d / length2, 0.0, 1.0))
    return float(np.linalg.norm(p - (a + t * d))), t


def decode_sets(wall_prob: np.ndarray, wall_geom: np.ndarray, open_prob: np.ndarray, open_geom: np.ndarray,
                thickness: float, wall_threshold: float = 0.5, min_size: float = 0.05) -> Layout:
    """Head outputs (numpy) -> a metric :class:`Layout` (same frame): walls whose existence probability exceeds
    ``wall_threshold``; openings whose most probable class is not ``none``, each attached to the nearest kept wall
    (its centre projected onto that wall's segment, so the along-wall position is where the projection lands) and
    dropped when no wall is kept."""
    walls: List[Wall] = []
    for k in np.flatnonzero(np.asarray(wall_prob) > wall_threshold):
        ax, ay, bx, by, z, h = (float(v) for v in wall_geom[k])
        walls.append(Wall(len(walls), ax, ay, z, bx, by, z, max(h, min_size), float(thickness)))
    doors: List[Door] = []
    windows: List[Window] = []
    cls = np.argmax(np.asarray(open_prob), axis=1) if len(open_prob) else np.zeros(0, dtype=int)
    for k in np.flatnonzero(cls > 0):
        if not walls:
            break
        x, y, z, width, height = (float(v) for v in open_geom[k])
        p = np.array([x, y])
        fits = [_segment_distance(p, np.array([w.ax, w.ay]), np.array([w.bx, w.by])) for w in walls]
        j = int(np.argmin([d for d, _ in fits]))
        w, t = walls[j], fits[j][1]
        px, py = w.ax + t * (w.bx - w.ax), w.ay + t * (w.by - w.ay)
        kind = Door if cls[k] == 1 else Window
        bucket = doors if cls[k] == 1 else windows
        bucket.append(kind(len(bucket), w.id, px, py, z, max(width, min_size), max(height, min_size)))
    return Layout(walls=walls, doors=doors, windows=windows)


def decode_output(out: Dict[str, torch.Tensor], thickness: float, wall_threshold: float = 0.5) -> Layout:
    """:func:`decode_sets` of one forward of :class:`ReadoutHead`."""
    return decode_sets(torch.sigmoid(out["wall_logit"].float()).detach().cpu().numpy(),
                       out["wall_geom"].float().detach().cpu().numpy(),
                       out["open_logits"].float().softmax(-1).detach().cpu().numpy(),
                       out["open_geom"].float().detach().cpu().numpy(), thickness, wall_threshold)


def perfect_output(target: SceneTargets, wall_queries: int = 8, opening_queries: int = 6) -> Dict[str, np.ndarray]:
    """The head outputs (numpy, probabilities) that decode to ``target`` exactly: for tests and the ceiling."""
    nw, no = len(target.walls), len(target.openings)
    wall_prob = np.zeros(max(wall_queries, nw))
    wall_prob[:nw] = 1.0
    wall_geom = np.zeros((len(wall_prob), 6))
    wall_geom[:nw] = target.walls
    open_prob = np.zeros((max(opening_queries, no), len(OPENING_CLASSES)))
    open_prob[:, 0] = 1.0
    open_prob[:no] = 0.0
    open_prob[np.arange(no), target.opening_class] = 1.0
    open_geom = np.zeros((len(open_prob), 5))
    open_geom[:no] = target.openings
    return {"wall_prob": wall_prob, "wall_geom": wall_geom, "open_prob": open_prob, "open_geom": open_geom}


__all__: Sequence[str] = [
    "NONE_WEIGHT", "OPENING_CLASSES", "ReadoutHead", "SceneTargets", "decode_output", "decode_sets", "hungarian",
    "layout_targets", "match_openings", "match_walls", "perfect_output", "rotate_targets", "set_loss",
    "translate_targets", "wall_corner_l1",
]
