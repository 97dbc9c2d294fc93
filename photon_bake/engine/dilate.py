"""Fill the gutter around lightmap charts so bilinear lookups near chart edges never read black texels."""

from __future__ import annotations

import numpy as np

_SIDES = ((0, 1), (0, -1), (1, 0), (-1, 0))
_DIAGONALS = ((1, 1), (1, -1), (-1, 1), (-1, -1))


def dilate(values: np.ndarray, covered: np.ndarray, radius_texels: int) -> np.ndarray:
    """Extend ``values`` (H, W, C) from the ``covered`` (H, W) texels into the empty ones, ring by ring.

    Ring r fills each empty texel that has a filled 8-neighbour after ring r − 1: with the mean of its filled side
    neighbours if it has any, else of its filled diagonal ones. After ``radius_texels`` rings exactly the texels
    within that Chebyshev distance of a covered texel are filled. Covered texels and those further away keep their
    values. Returns a new float32 array.
    """
    out = np.array(values, dtype=np.float32)
    filled = np.asarray(covered, dtype=bool).copy()
    for _ in range(max(int(radius_texels), 0)):
        padded = _padded(out, filled)
        side_sum, side_count = _neighbour_sums(*padded, _SIDES)
        diag_sum, diag_count = _neighbour_sums(*padded, _DIAGONALS)
        use_sides = side_count > 0
        total = np.where(use_sides[..., None], side_sum, diag_sum)
        count = np.where(use_sides, side_count, diag_count)
        ring = ~filled & (count > 0)
        if not ring.any():
            break
        out[ring] = total[ring] / count[ring, None]
        filled |= ring
    return out


def _padded(values: np.ndarray, filled: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``values`` (zero where not filled) and ``filled`` (as 0/1) with a one-texel border of zeros."""
    h, w = filled.shape
    padded_values = np.zeros((h + 2, w + 2, values.shape[2]), np.float32)
    padded_values[1:-1, 1:-1] = np.where(filled[..., None], values, 0.0)
    padded_filled = np.zeros((h + 2, w + 2), np.int32)
    padded_filled[1:-1, 1:-1] = filled
    return padded_values, padded_filled


def _neighbour_sums(padded_values: np.ndarray, padded_filled: np.ndarray, offsets) -> tuple[np.ndarray, np.ndarray]:
    """Per texel, the sum (H, W, C) and number (H, W) of the filled neighbours at ``offsets`` (dy, dx)."""
    h, w = padded_filled.shape[0] - 2, padded_filled.shape[1] - 2
    total = np.zeros((h, w, padded_values.shape[2]), np.float32)
    count = np.zeros((h, w), np.int32)
    for dy, dx in offsets:
        total += padded_values[1 + dy:h + 1 + dy, 1 + dx:w + 1 + dx]
        count += padded_filled[1 + dy:h + 1 + dy, 1 + dx:w + 1 + dx]
    return total, count
