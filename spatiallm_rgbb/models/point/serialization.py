"""Serialization of voxel grids into 1-D orders: z-order (Morton) codes, the "z" / "z-trans" orders with the batch
index in the top bits, and :func:`serialize`, which sets a Point's ``serialized_*`` keys."""

from __future__ import annotations

from typing import Optional, Sequence

import torch

from .structure import Point


SUPPORTED_ORDERS = ("z", "z-trans")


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
