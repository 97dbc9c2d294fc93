"""Ring dilation: fills exactly the texels within the radius, from filled neighbours, sides first."""

from __future__ import annotations

import numpy as np

from photon_bake.engine.dilate import dilate


def chebyshev_distance_to(covered: np.ndarray) -> np.ndarray:
    """(H, W) distance in texels (8-connected rings) to the nearest covered texel, by brute force."""
    ys, xs = np.nonzero(covered)
    gy, gx = np.mgrid[:covered.shape[0], :covered.shape[1]]
    return np.max(np.abs(np.stack([gy[..., None] - ys, gx[..., None] - xs])), axis=0).min(axis=-1)


def test_fills_exactly_the_rings_within_the_radius(rng):
    covered = rng.random((40, 50)) < 0.01
    values = np.where(covered[..., None], rng.random((40, 50, 3)), -7.0).astype(np.float32)
    distance = chebyshev_distance_to(covered)
    for radius in (0, 1, 2, 5):
        out = dilate(values, covered, radius)
        filled = (out != -7.0).all(axis=-1)
        np.testing.assert_array_equal(filled, distance <= radius)
        np.testing.assert_array_equal(out[covered], values[covered])


def test_constant_chart_spreads_its_value_and_input_is_untouched():
    covered = np.zeros((9, 9), bool)
    covered[4, 4] = True
    values = np.full((9, 9, 3), np.nan, np.float32)
    values[4, 4] = (1.0, 2.0, 3.0)
    before = values.copy()
    out = dilate(values, covered, 2)
    np.testing.assert_array_equal(out[2:7, 2:7], np.broadcast_to([1.0, 2.0, 3.0], (5, 5, 3)))
    assert np.isnan(out[1]).all() and np.isnan(out[:, 7:]).all()
    assert out.dtype == np.float32
    np.testing.assert_array_equal(values, before)


def test_mean_of_side_neighbours_before_diagonals():
    covered = np.zeros((3, 3), bool)
    values = np.zeros((3, 3, 1), np.float32)
    covered[1, 0], values[1, 0] = True, 1.0          # left of the centre
    covered[1, 2], values[1, 2] = True, 3.0          # right of the centre
    covered[0, 0], values[0, 0] = True, 100.0        # diagonal of the centre: ignored, sides exist
    out = dilate(values, covered, 1)
    assert out[1, 1, 0] == 2.0                       # mean of the two sides
    assert out[0, 1, 0] == 100.0                     # sides (0,0) only: 100
    assert out[2, 0, 0] == 1.0                       # side (1,0) only
    assert out[2, 1, 0] == 2.0                       # diagonals (1,0) and (1,2), no side neighbours


def test_second_ring_reads_the_first():
    covered = np.zeros((1, 5), bool)
    covered[0, 0] = True
    values = np.zeros((1, 5, 2), np.float32)
    values[0, 0] = (4.0, 8.0)
    out = dilate(values, covered, 3)
    np.testing.assert_array_equal(out[0, :4], np.broadcast_to([4.0, 8.0], (4, 2)))
    np.testing.assert_array_equal(out[0, 4], [0.0, 0.0])


def test_darkest_texels_take_their_darkest_filled_neighbour_diagonals_included():
    """A row of buried texels between a bright and a dark side takes the dark side's value; a corner texel whose
    only dark neighbour is diagonal takes that one; the gutter beside still takes the mean."""
    values = np.zeros((5, 5, 3), np.float32)
    known = np.zeros((5, 5), bool)
    values[:, 0] = 9.0       # bright column
    values[:, 2:] = 1.0      # dark columns
    known[:, 0] = known[:, 2:] = True
    known[0, 3] = known[0, 4] = False   # an empty gutter pair in the dark side's top row
    values[1, 3] = 3.0
    buried = np.zeros((5, 5), bool)
    buried[:, 1] = True      # the wall between them
    out = dilate(values, known, 1, darkest=buried)
    np.testing.assert_array_equal(out[:, 1], 1.0)
    assert np.allclose(out[0, 3], 2.0)  # the mean of its filled side neighbours (1 and 3)
    corner = np.zeros((3, 3), bool)
    corner[0, :] = corner[:, 0] = True   # bright on two sides, dark only on the diagonal
    corner[2, 2] = True
    corner_values = np.where(corner[..., None], 9.0, 0.0).astype(np.float32)
    corner_values[2, 2] = 1.0
    dark = np.zeros((3, 3), bool)
    dark[1, 1] = True
    assert dilate(corner_values, corner, 1, darkest=dark)[1, 1, 0] == 1.0
    assert dilate(corner_values, corner, 1)[1, 1, 0] == 9.0  # without: the mean of its side neighbours
