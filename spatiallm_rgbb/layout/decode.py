"""Model text -> metric layout in the input frame: the decoding step shared by ``infer`` and the benchmark.

A SpatialLM-style host writes its layout in bins of the shifted (positive) frame. Decoding parses it line by line
like SpatialLM (lines that do not parse are skipped and kept in ``layout.warnings``), undiscretizes with the host's
``num_bins`` and translates by the positive shift's minimum corner back to the frame of the input cloud.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional, Sequence

import numpy as np

from .scene import Layout


@dataclass
class DecodedLayout:
    """One decoded prediction.

    Attributes:
        layout: the metric :class:`~spatiallm_rgbb.layout.Layout` in the input frame.
        parsed_lines: entities parsed from the text.
        total_lines: non-blank lines in the text.
    """

    layout: Layout
    parsed_lines: int
    total_lines: int

    @property
    def valid_line_rate(self) -> float:
        """Parsed / non-blank lines (0.0 for an empty text)."""
        return self.parsed_lines / self.total_lines if self.total_lines else 0.0


def decode_layout(text: str, num_bins: int, offset: Sequence[float], source: Optional[str] = None) -> DecodedLayout:
    """Decode generated text (bins, shifted frame) into a metric layout in the input frame.

    Args:
        text: the decoded new tokens of one scene.
        num_bins: the host's ``point_config["num_bins"]`` (grid 32 m / num_bins).
        offset: (3,) metres, the minimum corner the positive shift subtracted.
        source: a name for the text, used in parse warnings.
    """
    if int(num_bins) <= 0:
        raise ValueError(f"num_bins must be a positive integer, got {num_bins!r}")
    off = np.asarray(offset, dtype=np.float64)
    if off.shape != (3,) or not np.isfinite(off).all():
        raise ValueError(f"offset must be 3 finite metres, got {offset!r}")
    layout = Layout.from_text(text, source=source, warn=False)
    parsed = len(layout.entities())
    total = sum(1 for line in text.splitlines() if line.strip())
    layout.undiscretize(int(num_bins))
    layout.translate(off)
    return DecodedLayout(layout, parsed, total)


def prediction_to_layout(text: str, num_bins: int, offset: Sequence[float], source: Optional[str] = None) -> Layout:
    """:func:`decode_layout`'s layout only."""
    return decode_layout(text, num_bins, offset, source).layout


__all__ = ["DecodedLayout", "decode_layout", "prediction_to_layout"]
