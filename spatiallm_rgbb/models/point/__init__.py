"""Shared pure-torch building blocks of the project's Sonata-like and Utonia-like point encoders.

One module per job, re-exported here (``from spatiallm_rgbb.models.point import Point`` keeps working):
:mod:`.structure` (the point structure), :mod:`.serialization` (z-order), :mod:`.sparse_conv` (submanifold
convolution), :mod:`.attention` (serialized patch attention), :mod:`.blocks` (CPE + attention + MLP block),
:mod:`.pooling` (grid pooling), :mod:`.encoder` (embedding and the staged encoder).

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

from .structure import (
    Point,
    SparseFeatView,
    batch2offset,
    check_encoder_input,
    offset2batch,
    offset2bincount,
    scene_counts,
)
from .serialization import SUPPORTED_ORDERS, morton_code, serialization_code, serialization_depth, serialize
from .sparse_conv import (
    SubMConv3d,
    check_key_range,
    kernel_offsets,
    neighbor_pairs,
    pack_keys,
    submanifold_conv3d,
    submanifold_neighbors,
)
from .attention import PatchGroup, SerializedAttention, apply_rope_3d, build_patch_layout
from .blocks import Block, ConvPositionEncoding, DropPath, MLP
from .pooling import GridPooling
from .encoder import Embedding, SerializedEncoder, fourier_encode

__all__ = [
    "Block",
    "ConvPositionEncoding",
    "DropPath",
    "Embedding",
    "GridPooling",
    "MLP",
    "PatchGroup",
    "Point",
    "SUPPORTED_ORDERS",
    "SerializedAttention",
    "SerializedEncoder",
    "SparseFeatView",
    "SubMConv3d",
    "apply_rope_3d",
    "batch2offset",
    "build_patch_layout",
    "check_encoder_input",
    "check_key_range",
    "fourier_encode",
    "kernel_offsets",
    "morton_code",
    "neighbor_pairs",
    "offset2batch",
    "offset2bincount",
    "pack_keys",
    "scene_counts",
    "serialization_code",
    "serialization_depth",
    "serialize",
    "submanifold_conv3d",
    "submanifold_neighbors",
]
