"""The RGBB point code: four coarse groups in three channels.

| group     | id | code (R, G, B) |
|-----------|----|----------------|
| other     | 0  | (0, 0, 0)  "black" |
| furniture | 1  | (1, 0, 0) |
| wall      | 2  | (0, 1, 0) |
| opening   | 3  | (0, 0, 1)  (doors and windows) |

Foreground order everywhere (ratios, router outputs, channel blocks) is (furniture, wall, opening),
i.e. the channel order R, G, B. A code value in (0, 1] on exactly one channel is valid: intensity
scaling multiplies the code by s in (0, 1].

The code rides in the tensor the host already takes: every ``point_clouds`` row gets 3 trailing
columns, so SpatialLM rows ``[grid(3), xyz(3), rgb(3)]`` become ``[grid(3), xyz(3), rgb(3), code(3)]``.
"""

from __future__ import annotations

import sys
from typing import TYPE_CHECKING, Any, Union

import numpy as np

if TYPE_CHECKING:  # pragma: no cover
    import torch

OTHER, FURNITURE, WALL, OPENING = 0, 1, 2, 3
GROUP_NAMES = ("other", "furniture", "wall", "opening")
FOREGROUND_NAMES = ("furniture", "wall", "opening")
NUM_CODE_CHANNELS = 3
#: the grid coordinates that lead every host row ``[grid(3), feat(F)]``
GRID_COLUMNS = 3

ArrayLike = Union[np.ndarray, "torch.Tensor"]


def _is_torch(x: Any) -> bool:
    """Whether ``x`` is a torch tensor (without importing torch: a tensor exists only once torch is imported, so
    ``spatiallm-rgbb colorize --help`` and the numpy-only data tools stay free of the torch import)."""
    torch_module = sys.modules.get("torch")
    return torch_module is not None and isinstance(x, torch_module.Tensor)


def _torch():
    import torch

    return torch


def groups_to_codes(groups: ArrayLike, intensity: float = 1.0) -> ArrayLike:
    """Per-point group ids -> RGBB codes.

    Args:
        groups: (N,) integer ids in {0 other, 1 furniture, 2 wall, 3 opening}; numpy or torch.
        intensity: scalar s in (0, 1] multiplying the code.

    Returns:
        (N, 3) float32 codes of the same array type as ``groups``.
    """
    if not 0.0 < float(intensity) <= 1.0:
        raise ValueError(f"intensity must be in (0, 1], got {intensity}")
    if _is_torch(groups):
        torch = _torch()
        g = groups.long()
        if g.ndim != 1:
            raise ValueError(f"groups must have shape (N,), got {tuple(groups.shape)}")
        bad = (g < 0) | (g > 3)
        if bool(bad.any()):
            raise ValueError(
                f"group ids must be in 0..3 (other, furniture, wall, opening); "
                f"{int(bad.sum())} of {g.numel()} points have other values, e.g. {int(g[bad][0])}"
            )
        eye = torch.cat([torch.zeros(1, 3), torch.eye(3)], dim=0).to(g.device)
        return eye[g] * float(intensity)
    g = np.asarray(groups)
    if g.ndim != 1:
        raise ValueError(f"groups must have shape (N,), got {g.shape}")
    if g.size and not np.issubdtype(g.dtype, np.integer):
        if not np.all(np.equal(np.mod(g, 1), 0)):
            raise ValueError(f"group ids must be integers, got dtype {g.dtype}")
        g = g.astype(np.int64)
    bad = (g < 0) | (g > 3)
    if bad.any():
        raise ValueError(
            f"group ids must be in 0..3 (other, furniture, wall, opening); "
            f"{int(bad.sum())} of {g.size} points have other values, e.g. {int(g[bad][0])}"
        )
    eye = np.concatenate([np.zeros((1, 3)), np.eye(3)], axis=0).astype(np.float32)
    return eye[g.astype(np.int64)] * np.float32(intensity)


def codes_to_groups(codes: ArrayLike) -> ArrayLike:
    """RGBB codes -> group ids (the active channel + 1; 0 for black). Validates the codes first.

    Args:
        codes: (N, 3) codes.

    Returns:
        (N,) int64 group ids of the same array type.
    """
    validate_codes(codes)
    if _is_torch(codes):
        torch = _torch()
        active = codes > 0
        return torch.where(active.any(dim=1), active.float().argmax(dim=1) + 1, torch.zeros_like(active[:, 0], dtype=torch.long))
    c = np.asarray(codes)
    active = c > 0
    return np.where(active.any(axis=1), active.argmax(axis=1) + 1, 0).astype(np.int64)


def code_violations(codes: ArrayLike) -> dict:
    """Count invalid code rows: NaN, negative, above 1, and more than one non-zero channel.

    Args:
        codes: (N, 3) codes (numpy or torch, any float dtype).

    Returns:
        dict with integer counts ``nan``, ``negative``, ``above_one``, ``multi_channel``.
    """
    if _is_torch(codes):
        torch = _torch()
        c = codes.detach()
        nan = torch.isnan(c).any(dim=1)
        cz = torch.nan_to_num(c, nan=0.0)
        return {
            "nan": int(nan.sum()),
            "negative": int((cz < 0).any(dim=1).sum()),
            "above_one": int((cz > 1).any(dim=1).sum()),
            "multi_channel": int(((cz != 0).sum(dim=1) > 1).sum()),
        }
    c = np.asarray(codes, dtype=np.float64)
    nan = np.isnan(c).any(axis=1)
    cz = np.nan_to_num(c, nan=0.0)
    return {
        "nan": int(nan.sum()),
        "negative": int((cz < 0).any(axis=1).sum()),
        "above_one": int((cz > 1).any(axis=1).sum()),
        "multi_channel": int(((cz != 0).sum(axis=1) > 1).sum()),
    }


def codes_are_valid(codes: "torch.Tensor") -> bool:
    """One fused check (a single host sync) that every (N, 3) row is black or one channel in (0, 1]."""
    nonzero = codes != 0  # NaN != 0 is True, so NaN rows fail the range test below
    in_range = (codes >= 0) & (codes <= 1)
    return bool((in_range.all(dim=1) & (nonzero.sum(dim=1) <= 1)).all())


def validate_codes(codes: ArrayLike, where: str = "RGBB code") -> None:
    """Raise a ValueError if any code row is not a valid RGBB code.

    Valid rows: all zero (black), or exactly one channel in (0, 1] and the others zero.

    Args:
        codes: (N, 3) codes.
        where: a name for the error message (e.g. the tensor or file the codes came from).
    """
    shape = tuple(codes.shape)
    if len(shape) != 2 or shape[1] != NUM_CODE_CHANNELS:
        raise ValueError(f"{where}: expected shape (N, 3), got {shape}")
    v = code_violations(codes)
    problems = []
    if v["nan"]:
        problems.append(f"{v['nan']} points have NaN in the code")
    if v["negative"]:
        problems.append(f"{v['negative']} points have a negative code value")
    if v["above_one"]:
        problems.append(f"{v['above_one']} points have a code value above 1")
    if v["multi_channel"]:
        problems.append(f"{v['multi_channel']} points have more than one non-zero code channel")
    if problems:
        raise ValueError(
            f"{where}: invalid RGBB code ({'; '.join(problems)}) out of {shape[0]} points. "
            "Each point needs one of black (0,0,0), furniture (s,0,0), wall (0,s,0), opening (0,0,s) with s in (0, 1]."
        )


def append_codes(point_clouds: ArrayLike, codes: ArrayLike) -> ArrayLike:
    """Append 3 code columns to host ``point_clouds`` rows.

    Args:
        point_clouds: (N, 3 + F) or (B, N, 3 + F) host rows ``[grid(3), feat(F)]`` (NaN padding rows allowed).
        codes: (N, 3) or (B, N, 3) codes matching the leading dimensions. Rows that are NaN padding in
            ``point_clouds`` may carry any code; they become NaN too so the host drops them whole.

    Returns:
        (…, N, 3 + F + 3) rows, same array type and dtype as ``point_clouds``.
    """
    _check_host_rows(point_clouds)
    if tuple(point_clouds.shape[:-1]) != tuple(codes.shape[:-1]) or codes.shape[-1] != NUM_CODE_CHANNELS:
        raise ValueError(
            f"codes of shape {tuple(codes.shape)} do not match point_clouds of shape {tuple(point_clouds.shape)}: "
            f"expected codes of shape {tuple(point_clouds.shape[:-1]) + (3,)}"
        )
    if _is_torch(point_clouds):
        torch = _torch()
        c = codes if _is_torch(codes) else torch.as_tensor(np.asarray(codes))
        c = c.to(device=point_clouds.device, dtype=point_clouds.dtype)
        pad = torch.isnan(point_clouds).any(dim=-1, keepdim=True)
        validate_codes(c[~pad.squeeze(-1)].reshape(-1, 3))
        c = torch.where(pad, torch.full_like(c, float("nan")), c)
        return torch.cat([point_clouds, c], dim=-1)
    pc = np.asarray(point_clouds)
    c = np.asarray(codes.detach().cpu().numpy() if _is_torch(codes) else codes).astype(pc.dtype)
    pad = np.isnan(pc).any(axis=-1, keepdims=True)
    validate_codes(c[~pad[..., 0]].reshape(-1, 3))
    c = np.where(pad, np.nan, c)
    return np.concatenate([pc, c], axis=-1)


def _check_host_rows(point_clouds: ArrayLike) -> None:
    shape = tuple(point_clouds.shape)
    if len(shape) not in (2, 3) or shape[-1] <= GRID_COLUMNS:
        raise ValueError(
            f"point_clouds of shape {shape} are not host rows: expected (N, 3 + F) or (B, N, 3 + F) rows "
            f"[grid(3), feat(F)] with F >= 1 (SpatialLM: 9 columns [grid, xyz, rgb]); an (N, 3) array of xyz alone "
            "has no feature columns for the code to follow"
        )


def append_groups(point_clouds: ArrayLike, groups: ArrayLike, intensity: float = 1.0) -> ArrayLike:
    """Shortcut: ``append_codes(point_clouds, groups_to_codes(groups, intensity))`` for (N,) or (B, N) groups."""
    _check_host_rows(point_clouds)
    group_shape = tuple(groups.shape) if hasattr(groups, "shape") else np.shape(groups)
    if group_shape != tuple(point_clouds.shape[:-1]):
        raise ValueError(
            f"groups of shape {group_shape} do not match point_clouds of shape {tuple(point_clouds.shape)}: "
            f"expected one group id per row, shape {tuple(point_clouds.shape[:-1])}"
        )
    if _is_torch(groups):
        codes = groups_to_codes(groups.reshape(-1), intensity).reshape(*groups.shape, 3)
    else:
        g = np.asarray(groups)
        codes = groups_to_codes(g.reshape(-1), intensity).reshape(*g.shape, 3)
    return append_codes(point_clouds, codes)


def group_counts(codes: ArrayLike) -> ArrayLike:
    """(N, 3) codes -> (3,) number of points per foreground group (furniture, wall, opening)."""
    if _is_torch(codes):
        return (codes > 0).sum(dim=0)
    return (np.asarray(codes) > 0).sum(axis=0)
