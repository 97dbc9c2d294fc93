"""The classroom benchmarks keep the 221 m ground quad ``Floor_035`` (the room's floor) but cut it down to the
building (``benchmarks/glb_scene.cut_ground``, used by ``bench.py`` and ``cycles_classroom.py`` alike). A slightly
tilted 200 m square, cut to the box of a few points grown by 1 m, must become exactly that box's rectangle with
its corners still on the square's plane; a ground that is not such a rectangle is refused."""

from __future__ import annotations

import numpy as np
import pytest

from benchmarks.glb_scene import cut_ground

FLOAT_ATOL = 1e-12
"""Float64 slack of a corner of a few metres."""


def test_the_ground_is_cut_to_the_others_box():
    half = 100.0
    corners = np.array([[half, half], [-half, half], [-half, -half], [half, -half]])
    plane = (0.01, 2e-4, -3e-4)  # z = a + b x + c y
    ground = np.column_stack([corners, plane[0] + corners @ plane[1:]])
    others = np.array([[-4.5, -23.0, 0.5], [8.0, 23.5, 3.0], [1.0, 0.0, -0.2]])
    cut = cut_ground(ground, others, margin=1.0)
    expected = np.array([[9.0, 24.5], [-5.5, 24.5], [-5.5, -24.0], [9.0, -24.0]])
    np.testing.assert_allclose(cut[:, :2], expected, rtol=0, atol=FLOAT_ATOL)
    np.testing.assert_allclose(cut[:, 2], plane[0] + expected @ plane[1:], rtol=0, atol=FLOAT_ATOL)


def test_a_ground_that_is_no_axis_aligned_rectangle_is_refused():
    others = np.zeros((1, 3))
    with pytest.raises(ValueError):  # a vertex inside the rectangle
        cut_ground(np.array([[0, 0, 0], [10, 0, 0], [10, 10, 0], [0, 10, 0], [5, 5, 0]], float), others)
    with pytest.raises(ValueError):  # a rotated square
        cut_ground(np.array([[0, -10, 0], [10, 0, 0], [0, 10, 0], [-10, 0, 0]], float), others)
    with pytest.raises(ValueError):  # not flat
        cut_ground(np.array([[0, 0, 0], [10, 0, 0], [10, 10, 1], [0, 10, 0]], float), others)
