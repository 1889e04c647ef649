"""Write (and read back) a synthetic dataset in SpatialLM's on-disk layout.

``out_dir/``::

    pcd/<id>.ply          xyz (float64 from the float32 points) + RGB (uchar), written with open3d
    layout/<id>.txt       ground truth in SpatialLM's layout language
    labels/<id>.npy       (N,) int64 group ids (0 other, 1 furniture, 2 wall, 3 opening)
    instances/<id>.npy    (N,) int64 instance ids (-1 none; see ``synth.scene.instance_table``)
    split.csv             scene_id,split  (train / val / test; note SpatialLM's own create_dataset.py
                          names the first column ``id``: metadata.csv has ``id`` and ``split`` too)
    metadata.csv          id,pcd,layout (what SpatialLM's eval.py reads: ``id``) + split, seed and
                          per-scene stats for failure slices (num_points, min_opening_width,
                          num_furniture, ...); missing values (no window in a scene) are empty cells
    config.json           generator config, dataset seed, split fractions

Scene ``i`` is generated from a seed derived from (dataset seed, i) only, so it does not depend on
``n_scenes``; the split is a seeded permutation. Same arguments -> identical files.
"""

from __future__ import annotations

import csv
import json
import math
import os
from pathlib import Path
from typing import Optional, Sequence, Union

import numpy as np

from .config import SceneConfig
from .scene import Scene, generate_scene

SPLITS = ("train", "val", "test")
SUBDIRS = ("pcd", "layout", "labels", "instances")
METADATA_COLUMNS = (
    "id", "pcd", "layout", "split", "seed", "num_points", "min_opening_width", "min_door_width",
    "min_window_width", "num_furniture", "num_touching_pairs", "num_walls", "num_doors", "num_windows",
    "num_rooms", "l_shaped", "low_support", "density_factor", "wall_height", "floor_area",
)
_SPLIT_STREAM = 0xFFFFFFFF  # spawn key of the split permutation (scene streams use 0 .. n-1)

PathLike = Union[str, os.PathLike]


def scene_id(index: int) -> str:
    """The id of scene ``index`` (``scene_00042``)."""
    return f"scene_{int(index):05d}"


def scene_seeds(seed: int, n_scenes: int) -> list[int]:
    """Per-scene seeds: scene ``i`` gets a 63-bit seed from ``SeedSequence(seed).spawn`` child ``i``."""
    children = np.random.SeedSequence(int(seed)).spawn(int(n_scenes))
    return [int(c.generate_state(1, dtype=np.uint64)[0] >> np.uint64(1)) for c in children]


def assign_splits(n_scenes: int, seed: int, split: Sequence[float] = (0.7, 0.15, 0.15)) -> list[str]:
    """A fixed train/val/test assignment: ``round(n * frac)`` val and test scenes, the rest train,
    by a permutation seeded from ``seed``."""
    fr = [float(x) for x in split]
    if len(fr) != 3 or min(fr) < 0 or abs(sum(fr) - 1.0) > 1e-6:
        raise ValueError(f"split must be 3 non-negative fractions (train, val, test) summing to 1, got {tuple(split)!r}")
    n = int(n_scenes)
    n_val, n_test = int(round(n * fr[1])), int(round(n * fr[2]))
    n_val = min(n_val, n)
    n_test = min(n_test, n - n_val)
    rng = np.random.default_rng(np.random.SeedSequence(int(seed), spawn_key=(_SPLIT_STREAM,)))
    perm = rng.permutation(n)
    out = ["train"] * n
    for k in perm[n - n_val - n_test:n - n_test]:
        out[int(k)] = "val"
    for k in perm[n - n_test:]:
        out[int(k)] = "test"
    return out


def _fmt(v) -> str:
    if isinstance(v, bool):
        return str(int(v))
    if isinstance(v, float):
        return "" if math.isnan(v) else repr(round(v, 4))
    return str(v)


def write_ply(path: PathLike, points: np.ndarray, colors: np.ndarray) -> None:
    """Binary PLY with xyz (m) and uchar RGB, written with open3d."""
    import open3d as o3d

    pts = np.asarray(points)
    col = np.asarray(colors)
    if pts.ndim != 2 or pts.shape[1] != 3 or col.shape != pts.shape:
        raise ValueError(f"write_ply({path}): expected points (N, 3) and colors (N, 3), got {pts.shape} and {col.shape}")
    pcd = o3d.geometry.PointCloud()
    pcd.points = o3d.utility.Vector3dVector(pts.astype(np.float64))
    pcd.colors = o3d.utility.Vector3dVector(col.astype(np.float64) / 255.0)
    if not o3d.io.write_point_cloud(str(path), pcd, write_ascii=False):
        raise OSError(f"open3d could not write {path}")


def read_ply(path: PathLike) -> tuple[np.ndarray, np.ndarray]:
    """(points (N, 3) float32, colors (N, 3) uint8) from a PLY file, read with open3d."""
    import open3d as o3d

    if not Path(path).is_file():
        raise FileNotFoundError(f"no point cloud at {path}")
    pcd = o3d.io.read_point_cloud(str(path))
    pts = np.asarray(pcd.points).astype(np.float32)
    col = np.zeros_like(pts, dtype=np.uint8)
    if pcd.has_colors():
        col = np.clip(np.rint(np.asarray(pcd.colors) * 255.0), 0, 255).astype(np.uint8)
    return pts, col


def write_scene(out_dir: PathLike, sid: str, scene: Scene) -> None:
    """Write one scene's four files under ``out_dir`` (the subfolders must exist)."""
    out = Path(out_dir)
    write_ply(out / "pcd" / f"{sid}.ply", scene.points, scene.colors)
    (out / "layout" / f"{sid}.txt").write_text(scene.layout_text() + "\n", encoding="utf-8")
    np.save(out / "labels" / f"{sid}.npy", scene.groups.astype(np.int64))
    np.save(out / "instances" / f"{sid}.npy", scene.instances.astype(np.int64))


def existing_dataset(out_dir: PathLike) -> list[Path]:
    """The dataset files (``metadata.csv``, ``split.csv``) already in ``out_dir``: writing there needs overwrite."""
    out = Path(out_dir)
    return [p for p in (out / "metadata.csv", out / "split.csv") if p.exists()]


def write_dataset(
    out_dir: PathLike,
    n_scenes: int,
    seed: int,
    config: Optional[SceneConfig] = None,
    split: Sequence[float] = (0.7, 0.15, 0.15),
    overwrite: bool = False,
) -> list[dict]:
    """Generate ``n_scenes`` scenes and write them (see the module docstring for the files).

    Args:
        out_dir: target folder (created). If it already holds a ``metadata.csv`` or ``split.csv``,
            ``overwrite=True`` is required; then the old ``scene_*`` files of the four subfolders go first.
        n_scenes: number of scenes (>= 1).
        seed: dataset seed (non-negative int).
        config: generator config (default ``SceneConfig()``).
        split: (train, val, test) fractions summing to 1.

    Returns:
        The metadata rows (one dict per scene, the columns of ``metadata.csv``).
    """
    if isinstance(n_scenes, bool) or not isinstance(n_scenes, (int, np.integer)) or n_scenes < 1:
        raise ValueError(f"n_scenes must be a positive integer, got {n_scenes!r}")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
    cfg = SceneConfig() if config is None else config
    if not isinstance(cfg, SceneConfig):
        raise TypeError(f"config must be a SceneConfig or None, got {type(cfg).__name__}")
    splits = assign_splits(int(n_scenes), int(seed), split)
    out = Path(out_dir)
    existing = existing_dataset(out)
    if existing and not overwrite:
        raise FileExistsError(f"{out} already holds a dataset ({', '.join(p.name for p in existing)}); "
                              "pass overwrite=True or choose an empty folder")
    for sub in SUBDIRS:
        (out / sub).mkdir(parents=True, exist_ok=True)
        if existing:
            for old in (out / sub).glob("scene_*"):
                old.unlink()
    rows = []
    for i, s in enumerate(scene_seeds(int(seed), int(n_scenes))):
        sid = scene_id(i)
        scene = generate_scene(s, cfg)
        write_scene(out, sid, scene)
        row = {"id": sid, "pcd": f"pcd/{sid}.ply", "layout": f"layout/{sid}.txt", "split": splits[i], "seed": s}
        row.update({k: scene.stats[k] for k in METADATA_COLUMNS if k in scene.stats})
        rows.append(row)
    with open(out / "split.csv", "w", newline="", encoding="utf-8") as fh:
        w = csv.writer(fh)
        w.writerow(["scene_id", "split"])
        w.writerows([[r["id"], r["split"]] for r in rows])
    with open(out / "metadata.csv", "w", newline="", encoding="utf-8") as fh:
        w = csv.writer(fh)
        w.writerow(METADATA_COLUMNS)
        w.writerows([[_fmt(r[c]) for c in METADATA_COLUMNS] for r in rows])
    meta = {"generator": "spatiallm_rgbb.synth", "seed": int(seed), "n_scenes": int(n_scenes),
            "split": [float(x) for x in split], "config": cfg.to_dict()}
    (out / "config.json").write_text(json.dumps(meta, indent=2, sort_keys=True) + "\n", encoding="utf-8")
    return rows


def read_scene(dataset_dir: PathLike, sid: str) -> Scene:
    """Read back one written scene (points, colours, labels, instances, layout) as a :class:`Scene`.

    ``seed`` and ``stats`` come from ``metadata.csv`` when present (seed -1 otherwise). Raises a
    ``ValueError`` naming the files when their point counts differ.
    """
    from ..layout import Layout

    root = Path(dataset_dir)
    pts, col = read_ply(root / "pcd" / f"{sid}.ply")
    groups = np.load(root / "labels" / f"{sid}.npy")
    inst = np.load(root / "instances" / f"{sid}.npy")
    if not (len(pts) == len(groups) == len(inst)):
        raise ValueError(f"scene {sid} in {root}: pcd has {len(pts)} points, labels {len(groups)}, instances {len(inst)}")
    layout = Layout.from_file(str(root / "layout" / f"{sid}.txt"))
    seed, stats = -1, {}
    meta = root / "metadata.csv"
    if meta.exists():
        with open(meta, newline="", encoding="utf-8") as fh:
            for row in csv.DictReader(fh):
                if row.get("id") == sid:
                    seed = int(row["seed"])
                    stats = {k: v for k, v in row.items() if k not in ("id", "pcd", "layout", "seed")}
                    break
    return Scene(seed, pts, col, groups.astype(np.int64), inst.astype(np.int64), layout, stats)
