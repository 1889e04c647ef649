"""A tiny synthetic room (points + metric layout text) for examples, tests and the README preview.

A 4 m x 3 m room, walls 2.5 m high and 0.1 m thick, with a door in wall 0, a window in wall 1, a
bed and a table rotated by 0.5 rad. Points are sampled (seeded) on the floor, on the inner faces of
the walls (including the closed door leaf and the window pane, in the wall's inner face), and on
the box surfaces. Units: metres, radians; z up.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

TINY_ROOM_LAYOUT = """wall_0=Wall(0.0,0.0,0.0,4.0,0.0,0.0,2.5,0.1)
wall_1=Wall(4.0,0.0,0.0,4.0,3.0,0.0,2.5,0.1)
wall_2=Wall(4.0,3.0,0.0,0.0,3.0,0.0,2.5,0.1)
wall_3=Wall(0.0,3.0,0.0,0.0,0.0,0.0,2.5,0.1)
door_0=Door(wall_0,1.0,0.0,1.0,0.9,2.0)
window_0=Window(wall_1,4.0,1.5,1.5,1.2,1.0)
bbox_0=Bbox(bed,1.2,2.0,0.3,0.0,2.0,1.6,0.6)
bbox_1=Bbox(dining_table,3.0,1.2,0.4,0.5,1.0,0.6,0.8)
"""


@dataclass
class TinyScene:
    """points (N, 3) metres, colors (N, 3) uint8, layout text (metres)."""

    points: np.ndarray
    colors: np.ndarray
    layout_text: str


def _grid(u0: float, u1: float, v0: float, v1: float, step: float):
    u = np.arange(u0 + step / 2, u1, step)
    v = np.arange(v0 + step / 2, v1, step)
    uu, vv = np.meshgrid(u, v, indexing="ij")
    return uu.reshape(-1), vv.reshape(-1)


def _box_surface(center, scale, angle, step):
    sx, sy, sz = scale
    faces = []
    for sign in (-1, 1):
        u, v = _grid(-sx / 2, sx / 2, -sy / 2, sy / 2, step)
        faces.append(np.stack([u, v, np.full_like(u, sign * sz / 2)], axis=1))
        u, v = _grid(-sx / 2, sx / 2, -sz / 2, sz / 2, step)
        faces.append(np.stack([u, np.full_like(u, sign * sy / 2), v], axis=1))
        u, v = _grid(-sy / 2, sy / 2, -sz / 2, sz / 2, step)
        faces.append(np.stack([np.full_like(u, sign * sx / 2), u, v], axis=1))
    local = np.concatenate(faces, axis=0)
    c, s = np.cos(angle), np.sin(angle)
    rot = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return local @ rot.T + np.asarray(center)[None, :]


def tiny_room(step: float = 0.04, noise: float = 0.003, seed: int = 0) -> TinyScene:
    """Sample the tiny room (about 40k points at the default 0.04 m spacing).

    Args:
        step: sample spacing in metres.
        noise: std of the Gaussian jitter added to every coordinate, metres.
        seed: jitter / colour seed.
    """
    rng = np.random.default_rng(seed)
    half_t = 0.05
    parts = []
    u, v = _grid(0.0, 4.0, 0.0, 3.0, step)
    parts.append(np.stack([u, v, np.zeros_like(u)], axis=1))  # floor
    u, v = _grid(0.0, 4.0, 0.0, 2.5, step)
    parts.append(np.stack([u, np.full_like(u, half_t), v], axis=1))  # wall 0 inner face (y = +0.05)
    parts.append(np.stack([u, np.full_like(u, 3.0 - half_t), v], axis=1))  # wall 2
    u, v = _grid(0.0, 3.0, 0.0, 2.5, step)
    parts.append(np.stack([np.full_like(u, 4.0 - half_t), u, v], axis=1))  # wall 1
    parts.append(np.stack([np.full_like(u, half_t), u, v], axis=1))  # wall 3
    parts.append(_box_surface((1.2, 2.0, 0.3), (2.0, 1.6, 0.6), 0.0, step))
    parts.append(_box_surface((3.0, 1.2, 0.4), (1.0, 0.6, 0.8), 0.5, step))
    pts = np.concatenate(parts, axis=0)
    pts = pts + rng.normal(0.0, noise, pts.shape)
    base = np.array([180, 170, 150], dtype=np.float64)
    colors = np.clip(base[None, :] + rng.normal(0, 12, pts.shape), 0, 255).astype(np.uint8)
    return TinyScene(points=pts, colors=colors, layout_text=TINY_ROOM_LAYOUT)
