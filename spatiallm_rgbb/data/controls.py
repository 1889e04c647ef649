"""The paper's input controls, all seeded and reproducible (numpy ``Generator``).

* :func:`random_code`: a random four-colour code with the same per-group counts as the real code
  (a random permutation of the group labels across the points), so colour carries no semantics;
* :func:`perturb_groups`: colour perturbation, a fraction of the points re-assigned to a random
  *different* group;
* :func:`scale_intensity`: the code multiplied by s in (0, 1];
* :func:`switch_groups` / :func:`switch_instances`: support manipulation, groups or given instances
  turned off (black) or on.

Seeds: every random control takes ``seed``, an int or a ``numpy.random.Generator``; the same int
gives the same result on every call.
"""

from __future__ import annotations

from typing import Iterable, Mapping, Optional, Union

import numpy as np

from ..codes import OTHER, groups_to_codes, validate_codes
from .groups import GroupLike, group_id

Seed = Union[int, np.random.Generator, None]


def _rng(seed: Seed) -> np.random.Generator:
    if isinstance(seed, np.random.Generator):
        return seed
    if seed is None:
        raise ValueError("controls need a seed (an int or a numpy Generator) to be reproducible")
    return np.random.default_rng(int(seed))


def _groups(groups: np.ndarray) -> np.ndarray:
    g = np.asarray(groups)
    groups_to_codes(g)  # validates shape (N,) and ids 0..3
    return g.astype(np.int64)


def random_code(groups: np.ndarray, seed: Seed) -> np.ndarray:
    """A random permutation of the group labels across the points.

    Args:
        groups: (N,) group ids.
        seed: int or Generator.

    Returns:
        (N,) int64 groups with exactly the same number of points per group.
    """
    g = _groups(groups)
    return g[_rng(seed).permutation(g.shape[0])]


def perturb_groups(groups: np.ndarray, fraction: float, seed: Seed) -> np.ndarray:
    """Re-assign ``round(fraction * N)`` points, chosen without replacement, to a different group.

    The new group is uniform over the three groups (of four, other included) that differ from
    the point's own.

    Args:
        groups: (N,) group ids.
        fraction: in [0, 1].
        seed: int or Generator.

    Returns:
        (N,) int64 groups; exactly ``round(fraction * N)`` points differ from the input.
    """
    if not 0.0 <= float(fraction) <= 1.0:
        raise ValueError(f"fraction must be in [0, 1], got {fraction}")
    g = _groups(groups).copy()
    rng = _rng(seed)
    k = int(round(float(fraction) * g.shape[0]))
    idx = rng.choice(g.shape[0], size=k, replace=False)
    shift = rng.integers(1, 4, size=k)  # 1..3: a different group, uniform
    g[idx] = (g[idx] + shift) % 4
    return g


def scale_intensity(codes: np.ndarray, s: float) -> np.ndarray:
    """(N, 3) codes multiplied by s in (0, 1] (float dtype kept; integer codes become float32)."""
    if not 0.0 < float(s) <= 1.0:
        raise ValueError(f"intensity scale s must be in (0, 1], got {s}")
    c = np.asarray(codes)
    validate_codes(c)
    c = c if np.issubdtype(c.dtype, np.floating) else c.astype(np.float32)
    return c * c.dtype.type(s)


def switch_groups(
    groups: np.ndarray,
    off: Iterable[GroupLike] = (),
    only: Optional[Iterable[GroupLike]] = None,
) -> np.ndarray:
    """Turn whole groups off (their points become black).

    Args:
        groups: (N,) group ids.
        off: groups to turn off.
        only: if given, keep only these groups on (every other group off); combines with ``off``.

    Returns:
        (N,) int64 groups.
    """
    g = _groups(groups).copy()
    off_ids = {group_id(x, "switch_groups off") for x in off}
    if only is not None:
        keep = {group_id(x, "switch_groups only") for x in only}
        off_ids |= {1, 2, 3} - keep
    for k in off_ids:
        g[g == k] = OTHER
    return g


def switch_instances(
    groups: np.ndarray,
    instance_ids: np.ndarray,
    off: Iterable[int] = (),
    on: Optional[Mapping[int, GroupLike]] = None,
) -> np.ndarray:
    """Turn given instances off (black) or on (to a given group).

    Args:
        groups: (N,) group ids.
        instance_ids: (N,) integer instance id per point.
        off: instance ids whose points become black.
        on: {instance id -> group} whose points get that group (applied after ``off``).

    Raises:
        ValueError: mismatched lengths, or an instance id that no point has.
    """
    g = _groups(groups).copy()
    inst = np.asarray(instance_ids)
    if inst.shape != g.shape:
        raise ValueError(f"{inst.shape[0] if inst.ndim else 0} instance ids for {g.shape[0]} points; expected shape {g.shape}")
    present = set(np.unique(inst).tolist())
    off = list(off)
    on = dict(on or {})
    missing = sorted({int(i) for i in list(off) + list(on)} - present)
    if missing:
        raise ValueError(f"instance ids {missing} have no points (present ids: {sorted(present)[:20]}...)")
    if off:
        g[np.isin(inst, np.asarray(off))] = OTHER
    for i, grp in on.items():
        g[inst == i] = group_id(grp, f"switch_instances on[{i}]")
    return g
