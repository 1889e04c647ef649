"""Known answers at the oracle's wall boundaries, a sloped wall base and the discretized-layout detection.

A wall's exact claim (its surface layer) beats any tolerance claim; among tolerance claims furniture beats wall.
So a point just outside a wall's solid (an exact wall claim) that also lies within a box's margin (a tolerance
furniture claim) is wall exactly as long as it stays inside the exact layer: these points pin the layer's edges.
"""

from __future__ import annotations

import numpy as np
import pytest

from spatiallm_rgbb.codes import FURNITURE, OTHER, WALL
from spatiallm_rgbb.data.oracle import DEFAULT_MIN_TOL, oracle_from_text, oracle_labels
from spatiallm_rgbb.layout import Layout

WALL_0 = "wall_0=Wall(0.0,0.0,0.0,4.0,0.0,0.0,2.5,0.2)"  # half thickness 0.1 = end cap


def test_the_exact_layer_reaches_min_tol_past_the_end_cap_and_no_further():
    # a box starting 2 cm past the point: the point is within its 3 cm margin (a tolerance furniture claim)
    edge = (4.0 + 0.1) + DEFAULT_MIN_TOL  # the layer's end, computed as the oracle does: length + cap + min_tol
    layout = Layout.from_text(WALL_0 + f"\nbbox_0=Bbox(cabinet,{edge + 0.02 + 0.5},0.0,1.0,0.0,1.0,0.5,1.0)")
    pts = np.array([[edge, 0.0, 1.0], [edge - 0.01, 0.0, 1.0], [edge + 0.005, 0.0, 1.0]])
    assert oracle_labels(pts, layout).groups.tolist() == [WALL, WALL, FURNITURE]


def test_the_exact_layer_reaches_min_tol_above_the_top():
    top = 2.5
    layout = Layout.from_text(WALL_0 + f"\nbbox_0=Bbox(shelf,2.0,0.0,{top + 0.02 + 0.25},0.0,1.0,0.5,0.5)")
    pts = np.array([[2.0, 0.1, top + 0.01], [2.0, 0.1, top + 0.03]])  # on the face plane, above the top
    assert oracle_labels(pts, layout).groups.tolist() == [WALL, FURNITURE]


def test_a_sloped_wall_base_is_interpolated_along_the_wall():
    # base from z 0 at a to z 1 at b (4 m): at along 0.4 m the base is 0.1 m
    layout = Layout.from_text("wall_0=Wall(0.0,0.0,0.0,4.0,0.0,1.0,2.0,0.2)")
    pts = np.array([[0.4, 0.1, 0.5], [3.6, 0.1, 0.5], [3.6, 0.1, 1.2]])  # on the face plane
    assert oracle_labels(pts, layout, floor_band=0.0).groups.tolist() == [WALL, OTHER, WALL]


def test_a_metric_layout_with_some_integer_values_is_not_taken_for_a_discretized_one():
    # integers (40, 0) beside floats: metric (a discretized layout has integers only); 40 m > 32 m on purpose
    text = "wall_0=Wall(0,0,0,40,0,0,2.5,0.2)"
    pts = np.array([[20.0, 0.1, 1.0], [20.0, 1.0, 1.0]])
    assert oracle_from_text(pts, text).groups.tolist() == [WALL, OTHER]


def test_the_floor_level_is_the_lowest_base_of_a_sloped_wall():
    layout = Layout.from_text("wall_0=Wall(0.0,0.0,0.0,4.0,0.0,1.0,2.0,0.2)")  # base 0 at a, 1 at b
    pts = np.array([[0.0, 0.1, 0.01], [3.96, 0.1, 1.0]])  # on the face plane: near z 0 (floor), near z 1 (not)
    assert oracle_labels(pts, layout).groups.tolist() == [OTHER, WALL]
