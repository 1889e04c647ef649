"""Shared pure-torch building blocks of the project's Sonata-like and Utonia-like point encoders.

Everything here is vectorized torch (no spconv, torch_scatter or flash attention) and runs on
whatever device the input tensors live on.

Contents
- :class:`Point`: the dict-with-attributes point structure (``point.feat`` ...), with
  ``batch``/``offset`` completion like upstream Pointcept.
- batch/offset helpers: :func:`batch2offset`, :func:`offset2batch`, :func:`offset2bincount`.
- serialization: :func:`morton_code` (z-order), :func:`serialization_code` ("z" / "z-trans",
  batch index in the top bits) and :func:`serialize` (sets ``serialized_*`` keys on a Point).
- :func:`submanifold_neighbors`, :func:`neighbor_pairs`, :func:`submanifold_conv3d`, :class:`SubMConv3d`: submanifold sparse
  3D convolution found by hashing (batch, grid coord) keys with sort/searchsorted.
- :func:`build_patch_layout`, :class:`SerializedAttention`: attention inside serialized patches
  that never span two scenes; optional 3D rotary position embedding (:func:`apply_rope_3d`).
- :class:`GridPooling` (stride-2 voxel max pooling), :class:`DropPath`, :class:`MLP`,
  :class:`ConvPositionEncoding`, :class:`Block`, :class:`Embedding` and the shared encoder
  body :class:`SerializedEncoder` used by ``sonata_like`` and ``utonia_like``.

Shapes: n = points (tokens) in the call, C = channels, B = scenes (batch entries).
Units: ``coord`` is metres, ``grid_coord`` is integer voxel indices (>= 0).
"""

from __future__ import annotations

from collections import OrderedDict
from typing import Any, List, Optional, Sequence, Tuple

import torch
import torch.nn as nn
import torch.nn.functional as F

SUPPORTED_ORDERS = ("z", "z-trans")


# --------------------------------------------------------------------------------------------
# Point structure
# --------------------------------------------------------------------------------------------


def offset2bincount(offset: torch.Tensor) -> torch.Tensor:
    """(B,) cumulative end offsets -> (B,) point counts per scene."""
    offset = offset.long()
    return torch.diff(offset, prepend=offset.new_zeros(1))


def offset2batch(offset: torch.Tensor) -> torch.Tensor:
    """(B,) cumulative end offsets -> (n,) long batch index per point."""
    counts = offset2bincount(offset)
    return torch.arange(len(counts), device=offset.device).repeat_interleave(counts)


def batch2offset(batch: torch.Tensor) -> torch.Tensor:
    """(n,) batch index per point (sorted) -> (B,) long cumulative end offsets (like upstream)."""
    if batch.numel() == 0:
        return batch.new_zeros(0, dtype=torch.long)
    return torch.cumsum(torch.bincount(batch.long()), dim=0).long()


class Point(dict):
    """A batched point cloud as a dict with attribute access (``point.feat`` == ``point["feat"]``).

    ``Point(d)`` makes a shallow copy of ``d`` (the caller's dict is never mutated by the encoders).
    On construction:
    - ``offset`` absent, ``batch`` present: ``offset = cumsum(bincount(batch))``;
    - ``batch`` absent, ``offset`` present: ``batch`` rebuilt from ``offset``;
    - both absent: ``batch = zeros(n)`` (one scene), ``offset = [n]``; n is read from ``feat``,
      ``coord`` or ``grid_coord`` (the first present).
    A present pair is kept as given (the encoders check that they agree).

    Common keys: ``coord`` (n, 3) float metres, ``grid_coord`` (n, 3) int voxels, ``feat`` (n, C),
    ``batch`` (n,) long, ``offset`` (B,) long; serialization adds ``serialized_code`` /
    ``serialized_order`` / ``serialized_inverse`` (k, n); pooling adds ``pooling_inverse`` (parent
    point -> pooled token index) and ``pooling_parent`` (the parent Point).
    """

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        if "batch" not in self and "offset" in self:
            self["batch"] = offset2batch(self["offset"])
        elif "offset" not in self and "batch" in self:
            self["offset"] = batch2offset(self["batch"])
        elif "offset" not in self and "batch" not in self:
            ref = next((self[k] for k in ("feat", "coord", "grid_coord") if k in self), None)
            if isinstance(ref, torch.Tensor):
                n = ref.shape[0]
                self["batch"] = torch.zeros(n, dtype=torch.long, device=ref.device)
                self["offset"] = batch2offset(self["batch"])

    def __getattr__(self, name: str) -> Any:
        try:
            return self[name]
        except KeyError:
            raise AttributeError(f"Point has no key {name!r} (keys: {sorted(self.keys())})") from None

    def __setattr__(self, name: str, value: Any) -> None:
        self[name] = value

    def __delattr__(self, name: str) -> None:
        try:
            del self[name]
        except KeyError:
            raise AttributeError(f"Point has no key {name!r}") from None


class SparseFeatView:
    """Minimal stand-in for spconv's ``SparseConvTensor`` as far as a host reads it.

    ``features`` (n, C), ``indices`` (n, 4) int32 ``[batch, x, y, z]``, ``spatial_shape`` (3 ints),
    ``batch_size``. ``replace_feature(f)`` returns a copy with new features.
    """

    def __init__(self, features: torch.Tensor, batch: torch.Tensor, grid_coord: torch.Tensor) -> None:
        self.features = features
        self.indices = torch.cat([batch.view(-1, 1), grid_coord], dim=1).int()
        self.spatial_shape = (grid_coord.max(0).values + 1).tolist() if grid_coord.numel() else [0, 0, 0]
        self.batch_size = int(batch.max()) + 1 if batch.numel() else 0

    def replace_feature(self, features: torch.Tensor) -> "SparseFeatView":
        out = SparseFeatView.__new__(SparseFeatView)
        out.__dict__.update(self.__dict__)
        out.features = features
        return out


def scene_counts(batch: torch.Tensor) -> torch.Tensor:
    """(n,) batch indices -> (B,) long points per scene, B = max(batch) + 1."""
    return torch.bincount(batch.long())


def check_encoder_input(point: Point, name: str) -> None:
    """Validate an encoder input Point; raise ValueError/TypeError saying what was expected.

    Expected: ``coord`` (n, 3) floating metres, ``grid_coord`` (n, 3) integer >= 0, ``feat`` (n, F)
    floating, ``batch`` (n,) integer non-decreasing with every scene 0..B-1 non-empty, and (when
    given) ``offset`` equal to ``cumsum(bincount(batch))``. n must be >= 1.
    """
    for key in ("coord", "grid_coord", "feat"):
        if key not in point:
            raise ValueError(f"{name}: input dict needs key {key!r}; got keys {sorted(point.keys())}")
        if not isinstance(point[key], torch.Tensor):
            raise TypeError(f"{name}: {key!r} must be a torch.Tensor, got {type(point[key]).__name__}")
    coord, grid, feat = point["coord"], point["grid_coord"], point["feat"]
    if feat.dim() != 2:
        raise ValueError(f"{name}: 'feat' must be (n, F), got shape {tuple(feat.shape)}")
    n = feat.shape[0]
    if n == 0:
        raise ValueError(
            f"{name}: got a cloud with 0 points ('feat' has shape {tuple(feat.shape)}); the encoder needs "
            "at least 1 point per call - skip empty clouds instead of encoding them"
        )
    if coord.shape != (n, 3):
        raise ValueError(f"{name}: 'coord' must be (n, 3) = ({n}, 3) metres, got shape {tuple(coord.shape)}")
    if grid.shape != (n, 3):
        raise ValueError(f"{name}: 'grid_coord' must be (n, 3) = ({n}, 3), got shape {tuple(grid.shape)}")
    if not coord.is_floating_point():
        raise TypeError(f"{name}: 'coord' must be a floating tensor (metres), got {coord.dtype}")
    if not feat.is_floating_point():
        raise TypeError(f"{name}: 'feat' must be a floating tensor, got {feat.dtype}")
    if grid.is_floating_point() or grid.dtype == torch.bool:
        raise TypeError(f"{name}: 'grid_coord' must be an integer tensor, got {grid.dtype}")
    gmin = int(grid.min())
    if gmin < 0:
        raise ValueError(f"{name}: 'grid_coord' must be >= 0 (shift the cloud to positive), got min {gmin}")
    batch = point["batch"]
    if not isinstance(batch, torch.Tensor) or batch.shape != (n,) or batch.is_floating_point():
        shape = tuple(batch.shape) if isinstance(batch, torch.Tensor) else type(batch).__name__
        raise ValueError(f"{name}: 'batch' must be an integer (n,) = ({n},) tensor, got {shape}")
    if int(batch.min()) < 0:
        raise ValueError(f"{name}: 'batch' must be >= 0, got min {int(batch.min())}")
    if n > 1 and bool((batch[1:] < batch[:-1]).any()):
        raise ValueError(f"{name}: 'batch' must be non-decreasing (scene 0's points first, contiguous)")
    counts = scene_counts(batch)
    empty = torch.nonzero(counts == 0).flatten().tolist()
    if empty:
        raise ValueError(
            f"{name}: scene(s) {empty} of the batch have 0 points (batch ids must be 0..B-1 without gaps)"
        )
    if "offset" in point:
        offset = point["offset"]
        expected = torch.cumsum(counts, 0)
        if not isinstance(offset, torch.Tensor) or offset.shape != expected.shape or not bool(
            (offset.to(expected.device).long() == expected).all()
        ):
            got = offset.tolist() if isinstance(offset, torch.Tensor) else offset
            raise ValueError(
                f"{name}: 'offset' {got} disagrees with 'batch' (expected {expected.tolist()}); "
                "drop 'offset' when changing 'batch'"
            )


# --------------------------------------------------------------------------------------------
# Serialization (z-order)
# --------------------------------------------------------------------------------------------


def _spread_bits3(v: torch.Tensor) -> torch.Tensor:
    """Spread the low 21 bits of int64 ``v`` so bit i moves to bit 3i."""
    v = v & 0x1FFFFF
    v = (v | (v << 32)) & 0x1F00000000FFFF
    v = (v | (v << 16)) & 0x1F0000FF0000FF
    v = (v | (v << 8)) & 0x100F00F00F00F00F
    v = (v | (v << 4)) & 0x10C30C30C30C30C3
    v = (v | (v << 2)) & 0x1249249249249249
    return v


def morton_code(grid_coord: torch.Tensor) -> torch.Tensor:
    """Z-order (Morton) code of integer grid coords.

    Args:
        grid_coord: (n, 3) integer, each in [0, 2**21).
    Returns:
        (n,) int64 with bit 3i+2 = bit i of x, 3i+1 = bit i of y, 3i = bit i of z.
    """
    g = grid_coord.long()
    return (_spread_bits3(g[:, 0]) << 2) | (_spread_bits3(g[:, 1]) << 1) | _spread_bits3(g[:, 2])


def serialization_depth(grid_coord: torch.Tensor) -> int:
    """Bits per axis needed for ``grid_coord`` (like upstream: bit_length(max + 1))."""
    return int(grid_coord.max() + 1).bit_length()


def serialization_code(
    grid_coord: torch.Tensor, batch: Optional[torch.Tensor], depth: int, order: str = "z"
) -> torch.Tensor:
    """Serialization code per point, batch index in the bits above the 3*depth coordinate bits.

    Args:
        grid_coord: (n, 3) integer >= 0, < 2**depth.
        batch: (n,) integer scene index or None.
        depth: bits per axis.
        order: "z" (Morton over x, y, z) or "z-trans" (Morton with x and y swapped).
    Returns:
        (n,) int64 codes; sorting them groups points by scene, then by curve position.
    """
    if order == "z":
        code = morton_code(grid_coord)
    elif order == "z-trans":
        code = morton_code(grid_coord[:, [1, 0, 2]])
    else:
        raise ValueError(f"serialization order must be one of {SUPPORTED_ORDERS}, got {order!r}")
    if batch is not None:
        code = (batch.long() << (3 * depth)) | code
    return code


def serialize(point: Point, order: Sequence[str] = ("z", "z-trans"), shuffle_orders: bool = False) -> Point:
    """Serialize ``point`` in place by each order of ``order`` (per scene) and return it.

    Sets ``order`` (the order names as given), ``shuffle_orders``, ``serialized_depth``,
    ``serialized_order_names`` (after shuffling), and (k, n) long tensors ``serialized_code``,
    ``serialized_order`` (serial position -> point index; stable sort, so ties keep input order)
    and ``serialized_inverse`` (point index -> serial position). With ``shuffle_orders`` the k orders
    are permuted by ``torch.randperm(k)`` (consumes the default torch RNG, like upstream).
    """
    order = (order,) if isinstance(order, str) else tuple(order)
    for o in order:
        if o not in SUPPORTED_ORDERS:
            raise ValueError(f"serialization order must be one of {SUPPORTED_ORDERS}, got {o!r}")
    grid, batch = point["grid_coord"], point["batch"]
    depth = serialization_depth(grid)
    batch_bits = int(batch.max()).bit_length() if batch.numel() else 0
    if depth > 21 or 3 * depth + batch_bits > 63:
        raise ValueError(
            f"grid_coord max {int(grid.max())} needs {depth} bits per axis; with {batch_bits} batch bits the "
            "code exceeds 63 bits (max 21 bits per axis)"
        )
    names = list(order)
    if shuffle_orders:
        names = [names[i] for i in torch.randperm(len(names)).tolist()]
    code = torch.stack([serialization_code(grid, batch, depth, o) for o in names])
    ser_order = torch.argsort(code, dim=1, stable=True)
    inverse = torch.empty_like(ser_order)
    ar = torch.arange(code.shape[1], device=code.device).expand_as(ser_order)
    inverse.scatter_(1, ser_order, ar)
    point["order"] = order
    point["shuffle_orders"] = bool(shuffle_orders)
    point["serialized_depth"] = depth
    point["serialized_order_names"] = tuple(names)
    point["serialized_code"] = code
    point["serialized_order"] = ser_order
    point["serialized_inverse"] = inverse
    return point


# --------------------------------------------------------------------------------------------
# Voxel hashing and submanifold sparse convolution
# --------------------------------------------------------------------------------------------


def _pack_keys(batch: torch.Tensor, grid: torch.Tensor, size: int) -> torch.Tensor:
    """Pack (batch, x, y, z) with 0 <= x, y, z < size into one int64 key (mixed radix)."""
    b = batch.long()
    g = grid.long()
    return ((b * size + g[:, 0]) * size + g[:, 1]) * size + g[:, 2]


def _check_key_range(n_batch: int, size: int) -> None:
    if n_batch * size**3 >= 2**62:
        raise ValueError(f"voxel keys overflow int64: {n_batch} scenes x grid extent {size}^3")


def kernel_offsets(kernel_size: int = 3, device: Optional[torch.device] = None) -> torch.Tensor:
    """(kernel_size**3, 3) long neighbour offsets, x slowest, z fastest (offset index k =
    ((dx+r)*ks + (dy+r))*ks + (dz+r), r = kernel_size // 2)."""
    if kernel_size < 1 or kernel_size % 2 == 0:
        raise ValueError(f"kernel_size must be a positive odd int, got {kernel_size}")
    r = kernel_size // 2
    a = torch.arange(-r, r + 1, device=device)
    return torch.stack(torch.meshgrid(a, a, a, indexing="ij"), dim=-1).reshape(-1, 3)


def submanifold_neighbors(
    grid_coord: torch.Tensor, batch: torch.Tensor, kernel_size: int = 3
) -> Tuple[torch.Tensor, torch.Tensor]:
    """Voxel table and kernel neighbours of the occupied voxels.

    Points with the same (batch, grid_coord) share one voxel.

    Args:
        grid_coord: (n, 3) integer >= 0.
        batch: (n,) integer scene index.
        kernel_size: odd kernel edge.
    Returns:
        voxel_of_point: (n,) long voxel index of each point (voxels sorted by (batch, x, y, z)).
        neighbors: (V, kernel_size**3) long; entry [v, k] is the voxel at offset k of
        :func:`kernel_offsets` from voxel v in the same scene, or -1 where that voxel is empty.
    """
    r = kernel_size // 2
    size = int(grid_coord.max()) + 1 + 2 * r
    n_batch = int(batch.max()) + 1
    _check_key_range(n_batch, size)
    keys = _pack_keys(batch, grid_coord.long() + r, size)
    uniq, voxel_of_point = torch.unique(keys, sorted=True, return_inverse=True)
    off = kernel_offsets(kernel_size, device=grid_coord.device)
    delta = (off[:, 0] * size + off[:, 1]) * size + off[:, 2]  # (K3,)
    query = uniq[:, None] + delta[None, :]  # (V, K3); no carries: coords + r + d stay in [0, size)
    pos = torch.searchsorted(uniq, query).clamp_(max=len(uniq) - 1)
    found = uniq[pos] == query
    neighbors = torch.where(found, pos, torch.full_like(pos, -1))
    return voxel_of_point, neighbors


def neighbor_pairs(neighbors: torch.Tensor) -> List[Tuple[torch.Tensor, torch.Tensor]]:
    """Per kernel offset k, the (dst voxel, src voxel) pairs with src = neighbors[dst, k] >= 0.

    Args:
        neighbors: (V, K3) from :func:`submanifold_neighbors`.
    Returns:
        K3 pairs of (P_k,) long tensors (dst ascending).
    """
    valid = neighbors.t() >= 0  # (K3, V)
    k_idx, dst = torch.nonzero(valid, as_tuple=True)  # sorted by k, then dst
    src = neighbors.t()[k_idx, dst]
    sizes = valid.sum(1).tolist()
    return list(zip(torch.split(dst, sizes), torch.split(src, sizes)))


def submanifold_conv3d(
    feat: torch.Tensor,
    voxel_of_point: torch.Tensor,
    pairs: Sequence[Tuple[torch.Tensor, torch.Tensor]],
    weight: torch.Tensor,
    bias: Optional[torch.Tensor] = None,
) -> torch.Tensor:
    """Submanifold sparse 3D convolution (outputs only at occupied voxels).

    out[i] = bias + sum_k sum_{j in voxel(v_i + offset_k)} feat[j] @ weight[k]; points sharing a voxel
    are summed as that voxel's input and all receive the voxel's output. Work is proportional to the
    number of occupied neighbour pairs (a loop over the K3 kernel offsets, none over points).

    Args:
        feat: (n, Cin).
        voxel_of_point: (n,) from :func:`submanifold_neighbors`.
        pairs: K3 (dst, src) voxel pairs from :func:`neighbor_pairs`.
        weight: (K3, Cin, Cout), offset order of :func:`kernel_offsets`.
        bias: (Cout,) or None.
    Returns:
        (n, Cout).
    """
    if len(pairs) != weight.shape[0]:
        raise ValueError(f"got {len(pairs)} offset pair lists for a kernel of {weight.shape[0]} offsets")
    n_vox = int(voxel_of_point.max()) + 1 if voxel_of_point.numel() else 0
    cin, cout = weight.shape[1], weight.shape[2]
    if n_vox == feat.shape[0]:
        # one point per voxel: voxel v holds exactly one point -> permute instead of summing
        vox_feat = feat.new_empty(feat.shape).index_copy(0, voxel_of_point, feat)
    else:
        vox_feat = feat.new_zeros(n_vox, cin).index_add(0, voxel_of_point, feat)
    out = vox_feat.new_zeros(n_vox, cout)
    for k, (dst, src) in enumerate(pairs):
        if dst.numel():
            out.index_add_(0, dst, vox_feat[src] @ weight[k])
    if bias is not None:
        out = out + bias
    return out[voxel_of_point]


class SubMConv3d(nn.Module):
    """Submanifold sparse conv over a Point (``feat``, ``grid_coord``, ``batch``).

    ``forward(point) -> (n, out_channels)``. ``(voxel_of_point, neighbor pairs)`` are cached on the
    Point under ``"subm_neighbors_k{kernel_size}"`` (shared by all blocks of one stage).
    """

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int = 3, bias: bool = True) -> None:
        super().__init__()
        kernel_offsets(kernel_size)  # validates
        self.in_channels, self.out_channels, self.kernel_size = in_channels, out_channels, kernel_size
        k3 = kernel_size**3
        self.weight = nn.Parameter(torch.empty(k3, in_channels, out_channels))
        self.bias = nn.Parameter(torch.empty(out_channels)) if bias else None
        bound = 1.0 / (k3 * in_channels) ** 0.5
        nn.init.uniform_(self.weight, -bound, bound)
        if self.bias is not None:
            nn.init.uniform_(self.bias, -bound, bound)

    def forward(self, point: Point) -> torch.Tensor:
        key = f"subm_neighbors_k{self.kernel_size}"
        if key not in point:
            voxel_of_point, neighbors = submanifold_neighbors(point["grid_coord"], point["batch"], self.kernel_size)
            point[key] = (voxel_of_point, neighbor_pairs(neighbors))
        voxel_of_point, pairs = point[key]
        return submanifold_conv3d(point["feat"], voxel_of_point, pairs, self.weight, self.bias)

    def extra_repr(self) -> str:
        return f"{self.in_channels}, {self.out_channels}, kernel_size={self.kernel_size}"


# --------------------------------------------------------------------------------------------
# Serialized patch attention
# --------------------------------------------------------------------------------------------

PatchGroup = Tuple[int, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]


def build_patch_layout(
    counts: torch.Tensor, patch_size: int, from_smallest_cloud: bool = False
) -> List[PatchGroup]:
    """Split each scene's serialized tokens into patches of K tokens (never across scenes).

    Scene b owns serial positions [s_b, s_b + n_b) (s_b = tokens of earlier scenes). K_b =
    min(patch_size, n_b), or min(patch_size, min_b n_b) with ``from_smallest_cloud`` (upstream rule
    without flash attention). Patch j of scene b covers [s_b + min(j K_b, n_b - K_b), + K_b): the last
    patch is the scene's last K_b tokens (equal to upstream's padding by repeated tokens); each token
    takes its output from the patch floor(local / K_b).

    Args:
        counts: (B,) long tokens per scene, all >= 1.
    Returns:
        One group per distinct K: (K, idx (P_K, K) serial positions of each patch, tok (T,) serial
        positions owned by these patches, row (T,) patch row in idx, slot (T,) position in that row).
    """
    if patch_size < 1:
        raise ValueError(f"patch_size must be >= 1, got {patch_size}")
    counts = counts.long()
    device = counts.device
    n_scene = counts.shape[0]
    if from_smallest_cloud:
        k_scene = torch.full_like(counts, min(patch_size, int(counts.min())))
    else:
        k_scene = counts.clamp(max=patch_size)
    start_scene = torch.cumsum(counts, 0) - counts
    n_patch_scene = (counts + k_scene - 1) // k_scene
    first_patch_scene = torch.cumsum(n_patch_scene, 0) - n_patch_scene
    scenes = torch.arange(n_scene, device=device)
    scene_of_patch = scenes.repeat_interleave(n_patch_scene)
    j = torch.arange(len(scene_of_patch), device=device) - first_patch_scene[scene_of_patch]
    k_patch = k_scene[scene_of_patch]
    patch_start = start_scene[scene_of_patch] + torch.minimum(j * k_patch, counts[scene_of_patch] - k_patch)
    n_tok = int(counts.sum())
    tok_all = torch.arange(n_tok, device=device)
    scene_of_tok = scenes.repeat_interleave(counts)
    local = tok_all - start_scene[scene_of_tok]
    patch_of_tok = first_patch_scene[scene_of_tok] + local // k_scene[scene_of_tok]
    slot_all = tok_all - patch_start[patch_of_tok]
    groups: List[PatchGroup] = []
    for k in torch.unique(k_scene).tolist():
        pmask = k_patch == k
        row_of_patch = torch.cumsum(pmask.long(), 0) - 1
        idx = patch_start[pmask][:, None] + torch.arange(k, device=device)[None, :]
        tok = torch.nonzero(pmask[patch_of_tok]).flatten()
        groups.append((int(k), idx, tok, row_of_patch[patch_of_tok[tok]], slot_all[tok]))
    return groups


def apply_rope_3d(x: torch.Tensor, pos: torch.Tensor, theta: float = 100.0, unit: float = 0.025) -> torch.Tensor:
    """3D rotary position embedding.

    The head dim d is split into three blocks of m = 2 * (d // 6) channels, one per axis (x, y, z);
    the remaining d - 3m channels pass unrotated. In the block of axis a, channel pair (i, i + m/2)
    is rotated by the angle (pos_a / unit) * theta ** (-i / (m/2)), i = 0..m/2-1.

    Args:
        x: (..., K, d) queries or keys.
        pos: (..., K, 3) positions in metres, broadcastable to x's leading dims.
        theta: frequency base; unit: metres per radian at the highest frequency.
    Returns:
        (..., K, d) rotated x. q·k of rotated vectors depends only on pos_q - pos_k.
    """
    d = x.shape[-1]
    m = 2 * (d // 6)
    if m == 0:
        raise ValueError(f"3D rotary embedding needs a head dim >= 6, got {d}")
    half = m // 2
    ang_dtype = torch.float64 if x.dtype == torch.float64 else torch.float32  # angles never below fp32
    inv_freq = theta ** (-torch.arange(half, device=x.device, dtype=ang_dtype) / half)
    ang = (pos.to(ang_dtype) / unit)[..., None] * inv_freq  # (..., K, 3, half)
    cos, sin = ang.cos().to(x.dtype), ang.sin().to(x.dtype)
    xr = x[..., : 3 * m].unflatten(-1, (3, 2, half))  # (..., K, 3, 2, half)
    x1, x2 = xr[..., 0, :], xr[..., 1, :]
    rot = torch.stack([x1 * cos - x2 * sin, x1 * sin + x2 * cos], dim=-2).flatten(-3)
    return torch.cat([rot, x[..., 3 * m :]], dim=-1)


class SerializedAttention(nn.Module):
    """Multi-head softmax attention inside serialized patches of each scene.

    ``forward(point, feat) -> (n, C)``: ``feat`` (n, C) is the (normed) input; uses
    ``point.serialized_order/inverse[order_index]`` and ``point.batch`` (and ``point.coord`` for the
    rotary variant). Patch layout per :func:`build_patch_layout`, cached on the point.
    """

    def __init__(
        self,
        channels: int,
        num_heads: int,
        patch_size: int,
        qkv_bias: bool = True,
        qk_scale: Optional[float] = None,
        attn_drop: float = 0.0,
        proj_drop: float = 0.0,
        order_index: int = 0,
        patch_size_from_smallest_cloud: bool = False,
        rope: bool = False,
        rope_theta: float = 100.0,
        rope_unit: float = 0.025,
    ) -> None:
        super().__init__()
        if channels % num_heads != 0:
            raise ValueError(f"channels {channels} must be divisible by num_heads {num_heads}")
        self.channels, self.num_heads, self.head_dim = channels, num_heads, channels // num_heads
        if rope and self.head_dim < 6:
            raise ValueError(f"rotary attention needs head dim >= 6, got {channels}/{num_heads}={self.head_dim}")
        self.patch_size = int(patch_size)
        self.scale = qk_scale
        self.attn_drop = float(attn_drop)
        self.order_index = int(order_index)
        self.patch_size_from_smallest_cloud = bool(patch_size_from_smallest_cloud)
        self.rope, self.rope_theta, self.rope_unit = bool(rope), float(rope_theta), float(rope_unit)
        self.qkv = nn.Linear(channels, 3 * channels, bias=qkv_bias)
        self.proj = nn.Linear(channels, channels)
        self.proj_drop = nn.Dropout(proj_drop)

    def layout(self, point: Point) -> List[PatchGroup]:
        key = f"patch_layout_{self.patch_size}_{int(self.patch_size_from_smallest_cloud)}"
        if key not in point:
            point[key] = build_patch_layout(
                scene_counts(point["batch"]), self.patch_size, self.patch_size_from_smallest_cloud
            )
        return point[key]

    def forward(self, point: Point, feat: torch.Tensor) -> torch.Tensor:
        if "serialized_order" not in point:
            raise ValueError("SerializedAttention needs a serialized Point (call serialize(point, ...) first)")
        n, c = feat.shape
        h, d = self.num_heads, self.head_dim
        oi = self.order_index % point["serialized_order"].shape[0]
        order = point["serialized_order"][oi]
        inverse = point["serialized_inverse"][oi]
        qkv_s = self.qkv(feat)[order]  # (n, 3C) in serial order
        pos_s = point["coord"][order] if self.rope else None
        dropout = self.attn_drop if self.training else 0.0
        out_s = feat.new_zeros(n, c)
        for k, idx, tok, row, slot in self.layout(point):
            q, kk, v = qkv_s[idx].view(idx.shape[0], k, 3, h, d).permute(2, 0, 3, 1, 4).unbind(0)
            if pos_s is not None:
                pos = pos_s[idx]
                pos = (pos - pos[:, :1])[:, None]  # per-patch relative (exactly translation invariant)
                q = apply_rope_3d(q, pos, self.rope_theta, self.rope_unit)
                kk = apply_rope_3d(kk, pos, self.rope_theta, self.rope_unit)
            o = F.scaled_dot_product_attention(q, kk, v, dropout_p=dropout, scale=self.scale)
            o = o.transpose(1, 2).reshape(idx.shape[0], k, c)
            out_s = out_s.index_put((tok,), o[row, slot])
        return self.proj_drop(self.proj(out_s[inverse]))


# --------------------------------------------------------------------------------------------
# Blocks, pooling, embedding
# --------------------------------------------------------------------------------------------


class DropPath(nn.Module):
    """Stochastic depth per row: in training, zero a whole row (token) of the residual with
    probability p and scale the kept rows by 1 / (1 - p). Identity in eval or with p = 0."""

    def __init__(self, drop_prob: float = 0.0) -> None:
        super().__init__()
        if not 0.0 <= drop_prob < 1.0:
            raise ValueError(f"drop_prob must be in [0, 1), got {drop_prob}")
        self.drop_prob = float(drop_prob)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.drop_prob == 0.0 or not self.training:
            return x
        keep = 1.0 - self.drop_prob
        mask = x.new_empty((x.shape[0],) + (1,) * (x.dim() - 1)).bernoulli_(keep)
        return x * mask / keep

    def extra_repr(self) -> str:
        return f"drop_prob={self.drop_prob}"


class MLP(nn.Module):
    """fc1 -> GELU -> dropout -> fc2 -> dropout, (n, C) -> (n, C)."""

    def __init__(self, channels: int, hidden: int, drop: float = 0.0) -> None:
        super().__init__()
        self.fc1 = nn.Linear(channels, hidden)
        self.act = nn.GELU()
        self.fc2 = nn.Linear(hidden, channels)
        self.drop = nn.Dropout(drop)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.drop(self.fc2(self.drop(self.act(self.fc1(x)))))


class ConvPositionEncoding(nn.Module):
    """Conditional positional encoding: submanifold conv (k=3) -> Linear -> LayerNorm; (n, C)."""

    def __init__(self, channels: int) -> None:
        super().__init__()
        self.conv = SubMConv3d(channels, channels, kernel_size=3, bias=True)
        self.linear = nn.Linear(channels, channels)
        self.norm = nn.LayerNorm(channels)

    def forward(self, point: Point) -> torch.Tensor:
        return self.norm(self.linear(self.conv(point)))


class Block(nn.Module):
    """Pre-norm transformer block on a serialized Point; ``forward(point) -> point`` (feat updated).

    feat += cpe(point); feat += drop_path(attn(norm1(feat))); feat += drop_path(mlp(norm2(feat))).
    ``rope=True`` gives the Utonia-like rotary attention.
    """

    def __init__(
        self,
        channels: int,
        num_heads: int,
        patch_size: int,
        mlp_ratio: float = 4.0,
        qkv_bias: bool = True,
        qk_scale: Optional[float] = None,
        attn_drop: float = 0.0,
        proj_drop: float = 0.0,
        drop_path: float = 0.0,
        order_index: int = 0,
        patch_size_from_smallest_cloud: bool = False,
        rope: bool = False,
        rope_theta: float = 100.0,
        rope_unit: float = 0.025,
    ) -> None:
        super().__init__()
        self.cpe = ConvPositionEncoding(channels)
        self.norm1 = nn.LayerNorm(channels)
        self.attn = SerializedAttention(
            channels,
            num_heads,
            patch_size,
            qkv_bias=qkv_bias,
            qk_scale=qk_scale,
            attn_drop=attn_drop,
            proj_drop=proj_drop,
            order_index=order_index,
            patch_size_from_smallest_cloud=patch_size_from_smallest_cloud,
            rope=rope,
            rope_theta=rope_theta,
            rope_unit=rope_unit,
        )
        self.norm2 = nn.LayerNorm(channels)
        self.mlp = MLP(channels, int(channels * mlp_ratio), drop=proj_drop)
        self.drop_path = DropPath(drop_path) if drop_path > 0.0 else nn.Identity()

    def forward(self, point: Point) -> Point:
        point["feat"] = point["feat"] + self.cpe(point)
        point["feat"] = point["feat"] + self.drop_path(self.attn(point, self.norm1(point["feat"])))
        point["feat"] = point["feat"] + self.drop_path(self.mlp(self.norm2(point["feat"])))
        return point


class GridPooling(nn.Module):
    """Stride-s voxel pooling: cluster points by (batch, grid_coord // s).

    ``forward(point) -> Point`` with V clusters sorted by (batch, x, y, z): ``feat`` =
    act(norm(amax over the cluster of proj(feat))) (V, out_channels), ``coord`` = cluster mean (metres),
    ``grid_coord`` = cluster coords (V, 3) long, ``batch`` kept, ``offset`` rebuilt, ``pooling_inverse``
    (n,) cluster of each parent point, ``pooling_parent`` the parent Point; re-serialized with the
    parent's order names and shuffle flag. ``grid_size`` (if present) is multiplied by s.
    """

    def __init__(self, in_channels: int, out_channels: int, stride: int = 2) -> None:
        super().__init__()
        if stride < 1:
            raise ValueError(f"stride must be >= 1, got {stride}")
        self.stride = int(stride)
        self.proj = nn.Linear(in_channels, out_channels)
        self.norm = nn.LayerNorm(out_channels)
        self.act = nn.GELU()

    def forward(self, point: Point) -> Point:
        grid = torch.div(point["grid_coord"].long(), self.stride, rounding_mode="floor")
        batch = point["batch"].long()
        size = int(grid.max()) + 1
        _check_key_range(int(batch.max()) + 1, size)
        keys = _pack_keys(batch, grid, size)
        _, cluster, counts = torch.unique(keys, sorted=True, return_inverse=True, return_counts=True)
        n_clu = counts.shape[0]
        n = keys.shape[0]
        head = torch.full((n_clu,), n, dtype=torch.long, device=keys.device).scatter_reduce(
            0, cluster, torch.arange(n, device=keys.device), reduce="amin", include_self=True
        )
        feat = self.proj(point["feat"])
        c = feat.shape[1]
        pooled = feat.new_zeros(n_clu, c).scatter_reduce(
            0, cluster[:, None].expand(-1, c), feat, reduce="amax", include_self=False
        )
        coord = point["coord"]
        coord_mean = coord.new_zeros(n_clu, 3).index_add(0, cluster, coord) / counts[:, None].to(coord.dtype)
        new = Point(
            feat=pooled,
            coord=coord_mean,
            grid_coord=grid[head],
            batch=batch[head],
            pooling_inverse=cluster,
            pooling_parent=point,
        )
        if "grid_size" in point:
            new["grid_size"] = point["grid_size"] * self.stride
        new["feat"] = self.act(self.norm(new["feat"]))
        return serialize(new, point.get("order", SUPPORTED_ORDERS), point.get("shuffle_orders", False))


class Embedding(nn.Module):
    """Input stem: ``stem.linear`` (Linear in_channels -> C) -> ``stem.norm`` (LayerNorm) ->
    ``stem.act`` (GELU); ``forward(point) -> point`` with ``feat`` (n, C)."""

    def __init__(self, in_channels: int, embed_channels: int) -> None:
        super().__init__()
        self.in_channels, self.embed_channels = in_channels, embed_channels
        self.stem = nn.Sequential(
            OrderedDict(
                linear=nn.Linear(in_channels, embed_channels),
                norm=nn.LayerNorm(embed_channels),
                act=nn.GELU(),
            )
        )

    def forward(self, point: Point) -> Point:
        point["feat"] = self.stem(point["feat"])
        return point


def _as_tuple(value: Any, n: int, name: str) -> tuple:
    t = tuple(value) if isinstance(value, (list, tuple)) else (value,) * n
    if len(t) != n:
        raise ValueError(f"{name} needs {n} entries (one per stage), got {len(t)}: {t}")
    return t


class SerializedEncoder(nn.Module):
    """Shared encoder body: stem -> serialization -> stages ``enc.enc0 .. enc.enc{S-1}``.

    Stage s > 0 starts with ``down`` (:class:`GridPooling`, stride[s-1]) and every stage holds
    ``block0 .. block{depth-1}`` (:class:`Block`, order_index = i % len(order)). Drop-path rates rise
    linearly from 0 to ``drop_path`` over all blocks. :meth:`encode` returns the last stage's Point.
    """

    def __init__(
        self,
        *,
        in_channels: int,
        order: Sequence[str],
        stride: Sequence[int],
        enc_depths: Sequence[int],
        enc_channels: Sequence[int],
        enc_num_head: Sequence[int],
        enc_patch_size: Sequence[int],
        mlp_ratio: float,
        qkv_bias: bool,
        qk_scale: Optional[float],
        attn_drop: float,
        proj_drop: float,
        drop_path: float,
        shuffle_orders: bool,
        patch_size_from_smallest_cloud: bool,
        rope: bool = False,
        rope_theta: float = 100.0,
        rope_unit: float = 0.025,
    ) -> None:
        super().__init__()
        self.order = (order,) if isinstance(order, str) else tuple(order)
        for o in self.order:
            if o not in SUPPORTED_ORDERS:
                raise ValueError(f"order entries must be in {SUPPORTED_ORDERS}, got {o!r}")
        n_stage = len(enc_depths)
        if n_stage < 1:
            raise ValueError("enc_depths needs at least one stage")
        stride = tuple(stride)
        if len(stride) != n_stage - 1:
            raise ValueError(f"stride needs {n_stage - 1} entries for {n_stage} stages, got {len(stride)}")
        enc_channels = _as_tuple(enc_channels, n_stage, "enc_channels")
        enc_num_head = _as_tuple(enc_num_head, n_stage, "enc_num_head")
        enc_patch_size = _as_tuple(enc_patch_size, n_stage, "enc_patch_size")
        self.in_channels = in_channels
        self.stride = stride
        self.enc_channels = enc_channels
        self.num_stages = n_stage
        self.shuffle_orders = bool(shuffle_orders)
        self.patch_size_from_smallest_cloud = bool(patch_size_from_smallest_cloud)
        self.embedding = Embedding(in_channels, enc_channels[0])
        rates = torch.linspace(0, drop_path, sum(enc_depths)).tolist() if sum(enc_depths) else []
        stages = OrderedDict()
        for s in range(n_stage):
            mods = OrderedDict()
            if s > 0:
                mods["down"] = GridPooling(enc_channels[s - 1], enc_channels[s], stride[s - 1])
            for i in range(enc_depths[s]):
                mods[f"block{i}"] = Block(
                    enc_channels[s],
                    enc_num_head[s],
                    enc_patch_size[s],
                    mlp_ratio=mlp_ratio,
                    qkv_bias=qkv_bias,
                    qk_scale=qk_scale,
                    attn_drop=attn_drop,
                    proj_drop=proj_drop,
                    drop_path=rates[sum(enc_depths[:s]) + i],
                    order_index=i % len(self.order),
                    patch_size_from_smallest_cloud=patch_size_from_smallest_cloud,
                    rope=rope,
                    rope_theta=rope_theta,
                    rope_unit=rope_unit,
                )
            stages[f"enc{s}"] = nn.Sequential(mods)
        self.enc = nn.Sequential(stages)

    def encode(self, data_dict: dict) -> Point:
        """Run stem, serialization and all stages; return the last stage's Point (see class doc)."""
        point = Point(data_dict)
        check_encoder_input(point, type(self).__name__)
        point = self.embedding(point)
        serialize(point, self.order, shuffle_orders=self.shuffle_orders)
        for key in [k for k in point if k.startswith("subm_neighbors") or k.startswith("patch_layout")]:
            del point[key]  # stale caches from a caller-supplied Point
        return self.enc(point)


def fourier_encode(vec: torch.Tensor, num_bands: int = 10, sample_rate: float = 60.0) -> torch.Tensor:
    """Fourier features of (n, D) values (typically in [0, 1]).

    Frequencies f_j = pi * linspace(1, sample_rate / 2, num_bands). Returns (n, (2 num_bands + 1) D)
    laid out as [vec, sin(f_0 vec), cos(f_0 vec), sin(f_1 vec), ...], each a block of D columns.
    """
    n, d = vec.shape
    freqs = torch.linspace(1.0, sample_rate / 2.0, num_bands, device=vec.device, dtype=vec.dtype) * torch.pi
    ang = freqs[None, :, None] * vec[:, None, :]  # (n, bands, D)
    enc = torch.stack([ang.sin(), ang.cos()], dim=2).reshape(n, 2 * num_bands, d)
    return torch.cat([vec[:, None, :], enc], dim=1).flatten(1)
