"""Point-cloud I/O with open3d, and SpatialLM's optional cleanup with per-point labels kept.

* :func:`read_point_cloud` reads points, colours (uint8, 0..255, SpatialLM's convention) and
  optional per-point labels from a PLY property or a side ``.npy``. It uses open3d's tensor API
  (``open3d.t.io.read_point_cloud``), which keeps custom PLY properties (the legacy
  ``PointCloud`` drops them) and returns uchar colours as they are stored. Float colours in [0, 1]
  are scaled by 255 and rounded (SpatialLM truncates ``colors * 255`` instead, which turns a stored
  200 into 199; rounding keeps stored values exact). A PLY's header is checked against its body
  first (:func:`check_ply`): open3d returns uninitialized memory as points, with only a printed
  warning, when a body is malformed or truncated.
* :func:`cleanup` does what SpatialLM's ``cleanup_pcd`` does -- a voxel downsample (open3d's grid:
  voxel ``floor((p - (min - voxel_size / 2)) / voxel_size)``, points and colours averaged per voxel)
  then statistical outlier removal (open3d's, ``num_nb`` neighbours, ``std_ratio``) -- while keeping
  each point's label: a voxel's group is the majority group of its points with ties to the higher
  precedence (:mod:`~spatiallm_rgbb.data.voxel`), a voxel's other labels the most frequent label
  (ties to the smallest). The downsample is done here with the same grid as open3d's, so the
  averaged points equal open3d's; output voxels come in lexicographic voxel order.
* :func:`write_point_cloud` writes a PLY whose colours are the code (``round(code * 255)``) or any
  given colours, plus integer label properties (default ``rgbb_group``).

``open3d`` is imported inside the functions only.
"""

from __future__ import annotations

import math
import os
import re
import warnings
from dataclasses import dataclass, field
from typing import Dict, Optional, Sequence, Union

import numpy as np

from ..codes import codes_to_groups, groups_to_codes, validate_codes
from .groups import GroupLike
from .voxel import unique_voxels, voxel_groups

PathLike = Union[str, os.PathLike]
GROUP_PROPERTY = "rgbb_group"


class NonFinitePointsError(ValueError):
    """Points with NaN/inf coordinates where the caller asked for an error (``nonfinite="error"``).

    Attributes: ``path``, ``count`` (bad rows), ``total`` (rows read), ``first_row`` (index of the first bad row).
    """

    def __init__(self, path: str, count: int, total: int, first_row: int, hint: str = "pass drop_nonfinite=True"):
        self.path, self.count, self.total, self.first_row = path, count, total, first_row
        super().__init__(f"{path}: {count} of {total} points have NaN/inf coordinates (first at row {first_row}); "
                         f"clean the file or {hint}")


@dataclass
class CloudData:
    """A point cloud read from disk (N points).

    Attributes:
        points: (N, 3) float64 metres.
        colors: (N, 3) uint8 0..255, or None if the file has no colours.
        labels: (N,) per-point labels (from a property or a ``.npy``), or None.
        properties: names of the per-point attributes the file has (open3d names: positions, colors, ...).
        path: the file read.
        num_nonfinite: points of the file with a NaN / inf coordinate (kept or dropped, see ``nonfinite``).
    """

    points: np.ndarray
    colors: Optional[np.ndarray]
    labels: Optional[np.ndarray] = None
    properties: Sequence[str] = field(default_factory=tuple)
    path: Optional[str] = None
    num_nonfinite: int = 0

    @property
    def colors_or_black(self) -> np.ndarray:
        """(N, 3) uint8 colours, zeros where the file has none (as SpatialLM does)."""
        if self.colors is None:
            return np.zeros((self.points.shape[0], 3), dtype=np.uint8)
        return self.colors


def colors_to_uint8(colors: np.ndarray, where: str = "colours") -> np.ndarray:
    """(N, 3) colours as uint8 0..255: uint8 kept; floats with max <= 1 scaled by 255; rounded."""
    c = np.asarray(colors)
    if c.ndim != 2 or c.shape[1] < 3:
        raise ValueError(f"{where}: expected (N, 3) colours, got shape {c.shape}")
    c = c[:, :3]
    if c.dtype == np.uint8:
        return c.copy()
    c = c.astype(np.float64)
    if not np.isfinite(c).all():
        raise ValueError(f"{where}: {int((~np.isfinite(c).all(axis=1)).sum())} colours are not finite")
    if c.size and c.max() <= 1.0:
        c = c * 255.0
    if c.size and (c.min() < 0 or c.max() > 255):
        raise ValueError(f"{where}: colours must be in [0, 1] or 0..255, got range [{c.min()}, {c.max()}]")
    return np.rint(c).astype(np.uint8)


def load_labels(path: PathLike, num_points: Optional[int] = None) -> np.ndarray:
    """Per-point labels from a ``.npy`` file: (N,) ints or strings (no pickles).

    Raises:
        ValueError: wrong shape, object arrays, or a count different from ``num_points``.
    """
    if not os.path.exists(path):
        raise FileNotFoundError(f"labels file not found: {path}")
    if os.path.isdir(path):
        raise IsADirectoryError(f"labels path {path} is a folder; expected a .npy file")
    try:
        arr = np.load(path, allow_pickle=False)
    except (ValueError, EOFError, OSError) as e:
        raise ValueError(f"{path}: could not read labels ({e}); save them as a plain int or str array") from None
    if not isinstance(arr, np.ndarray):  # an .npz archive
        raise ValueError(f"{path}: expected a .npy array of labels, got a {type(arr).__name__}")
    if arr.dtype.kind == "f" and np.isfinite(arr).all() and not np.mod(arr, 1).any():
        arr = arr.astype(np.int64)  # integral floats, as some tools save ids
    if arr.dtype.kind not in "iuUS":
        raise ValueError(f"{path}: labels must be integers or strings, got dtype {arr.dtype}")
    if arr.ndim == 2 and arr.shape[1] == 1:
        arr = arr[:, 0]
    if arr.ndim != 1:
        raise ValueError(f"{path}: labels must have shape (N,), got {arr.shape}")
    if num_points is not None and arr.shape[0] != num_points:
        raise ValueError(f"{path}: {arr.shape[0]} labels for {num_points} points; expected one label per point")
    return arr


_PLY_SIZES = {
    "char": 1, "int8": 1, "uchar": 1, "uint8": 1, "short": 2, "int16": 2, "ushort": 2, "uint16": 2,
    "int": 4, "int32": 4, "uint": 4, "uint32": 4, "float": 4, "float32": 4, "double": 8, "float64": 8,
}


_PLY_FORMATS = ("ascii", "binary_little_endian", "binary_big_endian")
#: an ASCII PLY token open3d's reader (RPly) reads correctly: a plain decimal or ``nan`` (reported later
#: as a non-finite point). Python's ``float`` also takes ``inf``, ``1e999`` and ``1_0``, on which RPly fails
#: and open3d then returns uninitialized rows with only a printed warning.
_PLAIN_NUMBER = re.compile(rb"[+-]?(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?|[+-]?[nN][aA][nN]")


def _ascii_row_problem(tokens: Sequence[bytes]) -> Optional[str]:
    """None when open3d reads every token right; ``"nonfinite"`` for inf-like tokens (``inf``, ``1e999``),
    ``"numbers"`` for anything else that is not a plain number or ``nan``."""
    for token in tokens:
        if _PLAIN_NUMBER.fullmatch(token) and (token.lower().lstrip(b"+-") == b"nan" or math.isfinite(float(token))):
            continue
        try:
            return "numbers" if math.isfinite(float(token)) else "nonfinite"
        except ValueError:
            return "numbers"
    return None


def _parse_ply_header(path: str, head: bytes) -> tuple[str, list, int]:
    """Validate a PLY header strictly -> (format, elements ``[name, count, [property tokens]]``, body start).

    Every header line must be one of ``ply`` (first), ``format <ascii|binary_*> 1.0``, ``comment ...``,
    ``obj_info ...``, ``element <name> <count >= 0>``, ``property <type> <name>``,
    ``property list <count type> <item type> <name>``, ``end_header``; the types are PLY's. open3d's reader
    is only given files that pass (a malformed header can make it read garbage).
    """
    end = head.find(b"end_header")
    if end < 0:
        raise ValueError(f"{path}: PLY header has no 'end_header' in its first 64 KiB")
    nl = head.find(b"\n", end)
    if nl < 0:
        raise ValueError(f"{path}: truncated PLY: nothing after 'end_header'")
    if head[end:nl].strip() != b"end_header":
        raise ValueError(f"{path}: bad PLY header line {head[end:nl].decode('latin-1')!r}")
    try:
        lines = head[:end].decode("ascii").split("\n")
    except UnicodeDecodeError:
        raise ValueError(f"{path}: PLY header holds non-ASCII bytes") from None
    if lines[0].strip() != "ply":
        raise ValueError(f"{path}: not a PLY file (first line {lines[0]!r}, expected 'ply')")
    fmt, elements = None, []
    for number, line in enumerate(lines[1:], start=2):
        tok = line.split()
        bad = f"{path}: bad PLY header line {number} {line.strip()!r}"
        if not tok or tok[0] in ("comment", "obj_info"):
            continue
        if tok[0] == "format":
            if len(tok) != 3 or tok[1] not in _PLY_FORMATS or tok[2] != "1.0" or fmt is not None:
                raise ValueError(f"{bad}: expected 'format <{'|'.join(_PLY_FORMATS)}> 1.0' once")
            fmt = tok[1]
        elif tok[0] == "element":
            if len(tok) != 3 or not tok[2].isdigit():
                raise ValueError(f"{bad}: expected 'element <name> <count>'")
            elements.append([tok[1], int(tok[2]), []])
        elif tok[0] == "property":
            types = tok[2:4] if len(tok) == 5 and tok[1] == "list" else tok[1:2]
            if not elements or len(tok) not in (3, 5) or (len(tok) == 5 and tok[1] != "list") \
                    or any(t not in _PLY_SIZES for t in types):
                raise ValueError(f"{bad}: expected 'property <type> <name>' after an element line")
            elements[-1][2].append(tok[1:])
        else:
            raise ValueError(f"{bad}: not a PLY header keyword")
    if fmt is None or not elements:
        raise ValueError(f"{path}: PLY header lacks a format or an element line")
    return fmt, elements, nl + 1


def check_ply(path: PathLike) -> int:
    """Check a PLY file's header against its body; return the declared vertex count.

    open3d's readers print a warning and still return a cloud of the declared size filled with
    uninitialized memory when a PLY body is malformed or truncated; this check turns that into an
    error. The header is validated strictly (:func:`_parse_ply_header`); the vertex element must
    have ``x``, ``y`` and ``z``. Binary files: the body must hold at least (vertices x vertex row
    size) bytes (when the vertex element comes first and has no list properties). ASCII files: the
    first ``N`` body lines must each hold one number per vertex property.

    Raises:
        ValueError: naming the file: not a PLY, a malformed header, a truncated or unparsable body.
    """
    path = str(path)
    with open(path, "rb") as f:
        head = f.read(1 << 16)
    if not head.startswith(b"ply"):
        raise ValueError(f"{path}: not a PLY file (no 'ply' magic)")
    fmt, elements, body_start = _parse_ply_header(path, head)
    vertex = [e for e in elements if e[0] == "vertex"]
    if not vertex:
        raise ValueError(f"{path}: PLY header declares no vertex element")
    n, props = vertex[0][1], vertex[0][2]
    names = {p[-1] for p in props}
    if not {"x", "y", "z"} <= names:
        raise ValueError(f"{path}: the PLY vertex element has no x/y/z properties (has {sorted(names)})")
    first = elements[0][0] == "vertex"
    scalar = all(p and p[0] != "list" for p in props)
    if fmt.startswith("binary"):
        if first and scalar:
            row = sum(_PLY_SIZES[p[0]] for p in props)
            have = os.path.getsize(path) - body_start
            if have < n * row:
                raise ValueError(
                    f"{path}: truncated PLY: the header declares {n} vertices of {row} bytes "
                    f"({n * row} bytes) but the file holds {have} bytes after the header"
                )
    elif fmt == "ascii" and first and scalar:
        with open(path, "rb") as f:
            f.seek(body_start)
            for i in range(n):
                line = f.readline()
                if not line:
                    raise ValueError(f"{path}: truncated PLY: {i} vertex lines for {n} declared")
                tok = line.split()
                problem = _ascii_row_problem(tok[: len(props)]) if len(tok) >= len(props) else "numbers"
                if problem == "nonfinite":
                    raise ValueError(
                        f"{path}: vertex {i} (body line {i + 1}) holds NaN/inf values (first at row {i}): "
                        f"{line.decode('latin-1').strip()!r}"
                    )
                if problem:
                    raise ValueError(
                        f"{path}: vertex {i} (body line {i + 1}): expected {len(props)} numbers, got "
                        f"{line.decode('latin-1').strip()!r}"
                    )
    return n


def read_point_cloud(
    path: PathLike,
    label_property: Optional[str] = None,
    labels_path: Optional[PathLike] = None,
    drop_nonfinite: bool = False,
    nonfinite: Optional[str] = None,
) -> CloudData:
    """Read a point cloud (PLY or any format open3d reads) with optional per-point labels.

    Args:
        path: the cloud file.
        label_property: name of a per-point PLY property holding labels (e.g. ``"label"``).
        labels_path: a side ``.npy`` with (N,) labels (alternative to ``label_property``).
        drop_nonfinite: drop the points with a NaN / inf coordinate (with their colours and labels; a
            ``UserWarning`` gives the count) instead of raising; same as ``nonfinite="drop"``.
        nonfinite: what to do with points that have a NaN / inf coordinate (always counted in
            ``CloudData.num_nonfinite``): ``"error"`` (the default: ``ValueError`` naming the file, the
            count and the first row), ``"drop"`` (see ``drop_nonfinite``) or ``"keep"`` (returned as they
            are, for a caller with its own policy).

    Raises:
        FileNotFoundError / ValueError, each naming the file: missing file, a folder, not a PLY / a
        malformed or truncated PLY, no points, points with NaN / inf coordinates (count and first
        row; unless dropped or kept on request), a missing property (the error lists the properties found),
        mismatched label count.
    """
    import open3d as o3d

    if label_property is not None and labels_path is not None:
        raise ValueError("give label_property or labels_path, not both")
    path = os.fspath(path)
    if not os.path.exists(path):
        raise FileNotFoundError(f"point cloud file not found: {path}")
    if os.path.isdir(path):
        raise IsADirectoryError(f"point cloud path {path} is a folder; expected a file")
    declared = check_ply(path) if path.lower().endswith(".ply") else None
    pc = o3d.t.io.read_point_cloud(path)
    props = tuple(pc.point)
    if "positions" not in props or pc.point["positions"].shape[0] == 0:
        raise ValueError(f"{path}: no points read (empty or unreadable point cloud)")
    pts = pc.point["positions"].numpy().astype(np.float64)
    if declared is not None and pts.shape[0] != declared:
        raise ValueError(f"{path}: open3d read {pts.shape[0]} points, the header declares {declared}")
    if nonfinite is None:
        nonfinite = "drop" if drop_nonfinite else "error"
    if nonfinite not in ("keep", "error", "drop"):
        raise ValueError(f"nonfinite must be 'keep', 'error' or 'drop', got {nonfinite!r}")
    n_read = len(pts)
    pts, keep, num_nonfinite = _apply_nonfinite(pts, path, nonfinite)
    colors = None
    if "colors" in props:
        raw = pc.point["colors"].numpy()
        colors = colors_to_uint8(raw if keep is None else raw[keep], where=path)
    labels = None
    if label_property is not None:
        labels = _property_labels(pc, props, label_property, keep, path)
    elif labels_path is not None:
        labels = load_labels(labels_path, n_read)
        if keep is not None:
            labels = labels[keep]
    return CloudData(points=pts, colors=colors, labels=labels, properties=props, path=path, num_nonfinite=num_nonfinite)


def _apply_nonfinite(pts: np.ndarray, path: str, nonfinite: str) -> tuple:
    """``(points, kept-row mask or None, count of NaN / inf rows)`` under the ``nonfinite`` policy."""
    bad = ~np.isfinite(pts).all(axis=1)
    num_nonfinite = int(bad.sum())
    if num_nonfinite and nonfinite == "error":
        raise NonFinitePointsError(str(path), num_nonfinite, len(pts), int(np.flatnonzero(bad)[0]))
    if num_nonfinite and nonfinite == "drop":
        if bad.all():
            raise ValueError(f"{path}: all {len(pts)} points have NaN/inf coordinates")
        warnings.warn(f"{path}: dropped {num_nonfinite} of {len(pts)} points with NaN/inf coordinates", UserWarning,
                      stacklevel=3)
        return pts[~bad], ~bad, num_nonfinite
    return pts, None, num_nonfinite


def _property_labels(pc, props: tuple, label_property: str, keep: Optional[np.ndarray], path: str) -> np.ndarray:
    """(N,) labels from a per-point PLY property (integral floats become int64)."""
    if label_property not in props:
        raise ValueError(
            f"{path}: no per-point property {label_property!r}; the file has {list(props)}"
        )
    lab = pc.point[label_property].numpy()
    if lab.ndim == 2 and lab.shape[1] == 1:
        lab = lab[:, 0]
    if keep is not None and lab.ndim == 1:
        lab = lab[keep]
    if lab.ndim != 1:
        raise ValueError(f"{path}: property {label_property!r} has shape {lab.shape}, expected one value per point")
    if np.issubdtype(lab.dtype, np.floating):
        if np.isfinite(lab).all() and not np.mod(lab, 1).any():
            lab = lab.astype(np.int64)
        else:
            raise ValueError(f"{path}: property {label_property!r} holds non-integer values")
    return lab


def write_point_cloud(
    path: PathLike,
    points: np.ndarray,
    colors: Optional[np.ndarray] = None,
    codes: Optional[np.ndarray] = None,
    groups: Optional[np.ndarray] = None,
    labels: Optional[Dict[str, np.ndarray]] = None,
    write_groups: bool = True,
    position_dtype=np.float32,
    ascii: bool = False,
) -> str:
    """Write a PLY. Colours: ``colors`` as given, else ``round(code * 255)`` from ``codes`` or ``groups``.

    Args:
        path: output file.
        points: (N, 3) metres.
        colors: (N, 3) uint8 / 0..255 colours (exclusive with codes / groups as colour source).
        codes: (N, 3) RGBB codes.
        groups: (N,) group ids (gives the codes when ``codes`` is None).
        labels: extra integer per-point properties {name: (N,) ints}.
        write_groups: also write the group ids as property ``rgbb_group`` (when groups or codes are given).
        position_dtype: float32 (default) or float64 coordinates.
        ascii: write ASCII instead of binary.

    Returns:
        the path written.
    """
    import open3d as o3d

    p = np.asarray(points)
    if p.ndim != 2 or p.shape[1] != 3 or p.shape[0] == 0:
        raise ValueError(f"points must have shape (N, 3) with N > 0, got {p.shape}")
    if not np.isfinite(p).all():
        raise ValueError(f"{int((~np.isfinite(p).all(axis=1)).sum())} points have non-finite coordinates")
    n = p.shape[0]
    g = None
    if groups is not None:
        g = np.asarray(groups)
        if g.shape != (n,):
            raise ValueError(f"{g.shape[0] if g.ndim else 0} groups for {n} points; expected shape ({n},)")
        if codes is None:
            codes = groups_to_codes(g)
    if codes is not None:
        codes = np.asarray(codes, dtype=np.float64)
        if codes.shape != (n, 3):
            raise ValueError(f"codes have shape {codes.shape}, expected ({n}, 3)")
        validate_codes(codes)
        if g is None:
            g = codes_to_groups(codes)
    if colors is not None:
        col = np.asarray(colors)
        if col.shape != (n, 3):
            raise ValueError(f"colours have shape {col.shape}, expected ({n}, 3)")
        col = colors_to_uint8(col) if col.dtype != np.uint8 else col
    elif codes is not None:
        col = np.rint(np.clip(codes, 0, 1) * 255).astype(np.uint8)
    else:
        col = None

    t = o3d.t.geometry.PointCloud()
    t.point["positions"] = o3d.core.Tensor(np.ascontiguousarray(p.astype(position_dtype)))
    if col is not None:
        t.point["colors"] = o3d.core.Tensor(np.ascontiguousarray(col))
    extra = dict(labels or {})
    if write_groups and g is not None:
        extra.setdefault(GROUP_PROPERTY, g)
    for name, arr in extra.items():
        a = np.asarray(arr)
        if a.shape != (n,):
            raise ValueError(f"label property {name!r} has shape {a.shape}, expected ({n},)")
        if not np.issubdtype(a.dtype, np.integer):
            raise ValueError(f"label property {name!r} must hold integers (PLY has no strings), got {a.dtype}")
        t.point[name] = o3d.core.Tensor(np.ascontiguousarray(a.astype(np.int32).reshape(-1, 1)))
    d = os.path.dirname(os.path.abspath(str(path)))
    os.makedirs(d, exist_ok=True)
    if not o3d.t.io.write_point_cloud(str(path), t, write_ascii=ascii):
        raise OSError(f"open3d could not write {path}")
    return str(path)


@dataclass
class CleanupResult:
    """Result of :func:`cleanup` (M points kept out of N).

    Attributes:
        points: (M, 3) float64 voxel-averaged points.
        colors: (M, 3) uint8 rounded voxel-averaged colours, or None.
        groups: (M,) int64 voxel groups, or None.
        labels: (M,) voxel labels (most frequent, ties to the smallest), or None.
        inverse: (N,) int64 row of each input point in the output, -1 if its voxel was an outlier.
    """

    points: np.ndarray
    colors: Optional[np.ndarray]
    groups: Optional[np.ndarray]
    labels: Optional[np.ndarray]
    inverse: np.ndarray


def _majority_label(inverse: np.ndarray, labels: np.ndarray, m: int) -> np.ndarray:
    uniq, k = np.unique(labels, return_inverse=True)
    k = k.reshape(-1)
    pair = inverse.astype(np.int64) * len(uniq) + k
    pu, pc = np.unique(pair, return_counts=True)
    pv, pk = pu // len(uniq), pu % len(uniq)
    order = np.lexsort((pk, -pc, pv))  # per voxel: highest count, then smallest label
    pv_o = pv[order]
    first = np.r_[True, pv_o[1:] != pv_o[:-1]]
    out_k = np.empty(m, dtype=np.int64)
    out_k[pv_o[first]] = pk[order][first]
    return uniq[out_k]


def voxel_downsample(
    points: np.ndarray,
    voxel_size: float,
    colors: Optional[np.ndarray] = None,
    groups: Optional[np.ndarray] = None,
    labels: Optional[np.ndarray] = None,
    precedence: Union[str, Sequence[GroupLike], None] = None,
) -> CleanupResult:
    """open3d's voxel downsample (same grid, means) keeping groups and labels (see module docstring)."""
    p = np.asarray(points, dtype=np.float64)
    n = p.shape[0]
    if not voxel_size > 0:
        raise ValueError(f"voxel_size must be positive, got {voxel_size!r}")
    vmin = p.min(axis=0) - 0.5 * voxel_size
    _, inv = unique_voxels(np.floor((p - vmin) / voxel_size).astype(np.int64))
    m = int(inv.max()) + 1
    cnt = np.bincount(inv, minlength=m).astype(np.float64)
    mean = np.stack([np.bincount(inv, weights=p[:, j], minlength=m) for j in range(3)], axis=1) / cnt[:, None]
    col = None
    if colors is not None:
        c = np.asarray(colors, dtype=np.float64)
        col = np.stack([np.bincount(inv, weights=c[:, j], minlength=m) for j in range(3)], axis=1) / cnt[:, None]
        col = np.clip(np.rint(col), 0, 255).astype(np.uint8)
    grp = None
    if groups is not None:
        grp, _ = voxel_groups(inv, np.asarray(groups, dtype=np.int64), m, precedence=precedence)
    lab = _majority_label(inv, np.asarray(labels), m) if labels is not None else None
    return CleanupResult(points=mean, colors=col, groups=grp, labels=lab, inverse=inv)


def cleanup(
    points: np.ndarray,
    voxel_size: float,
    colors: Optional[np.ndarray] = None,
    groups: Optional[np.ndarray] = None,
    labels: Optional[np.ndarray] = None,
    num_nb: int = 15,
    std_ratio: float = 2.0,
    precedence: Union[str, Sequence[GroupLike], None] = None,
    where: str = "point cloud",
) -> CleanupResult:
    """SpatialLM's cleanup (voxel downsample + statistical outlier removal) keeping labels.

    Args:
        points: (N, 3) metres.
        voxel_size: metres (SpatialLM uses the host grid, 32 m / num_bins).
        colors: (N, 3) 0..255 colours, optional.
        groups: (N,) group ids, optional.
        labels: (N,) any per-point labels (ints or strings), optional.
        num_nb: neighbours for the outlier statistics (SpatialLM: 15).
        std_ratio: standard-deviation ratio (SpatialLM: 2.0).
        precedence: tie precedence for groups.
        where: a name for error messages.
    """
    import open3d as o3d

    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3 or p.shape[0] == 0:
        raise ValueError(f"{where}: points must have shape (N, 3) with N > 0, got {p.shape}")
    n = p.shape[0]
    if not np.isfinite(p).all():
        bad = ~np.isfinite(p).all(axis=1)
        raise ValueError(f"{where}: {int(bad.sum())} of {n} points have non-finite coordinates "
                         f"(first at row {int(np.flatnonzero(bad)[0])})")
    for name, arr in (("colors", colors), ("groups", groups), ("labels", labels)):
        if arr is not None and np.asarray(arr).shape[0] != n:
            raise ValueError(f"{where}: {np.asarray(arr).shape[0]} {name} for {n} points; expected one per point")
    ds = voxel_downsample(p, voxel_size, colors, groups, labels, precedence)
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(ds.points))
    _, ind = pc.remove_statistical_outlier(int(num_nb), std_ratio=float(std_ratio))
    keep = np.sort(np.asarray(ind, dtype=np.int64))
    remap = np.full(ds.points.shape[0], -1, dtype=np.int64)
    remap[keep] = np.arange(keep.size)
    return CleanupResult(
        points=ds.points[keep],
        colors=None if ds.colors is None else ds.colors[keep],
        groups=None if ds.groups is None else ds.groups[keep],
        labels=None if ds.labels is None else ds.labels[keep],
        inverse=remap[ds.inverse],
    )
