"""The point structure: :class:`Point` (a dict with attribute access, ``batch``/``offset`` completion like
Pointcept), the batch/offset helpers, :class:`SparseFeatView` and the encoders' input check.

Shapes: n = points in the call, C = channels, B = scenes. ``coord`` in metres, ``grid_coord`` integer voxels.
"""

from __future__ import annotations

from typing import Any

import torch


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
