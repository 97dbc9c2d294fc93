"""Fill the gutter around lightmap charts so bilinear lookups near chart edges never read black texels."""

from __future__ import annotations

import numpy as np

_SIDES = ((0, 1), (0, -1), (1, 0), (-1, 0))
_DIAGONALS = ((1, 1), (1, -1), (-1, 1), (-1, -1))


def dilate(values: np.ndarray, covered: np.ndarray, radius_texels: int,
           darkest: np.ndarray | None = None) -> np.ndarray:
    """Extend ``values`` (H, W, C) from the ``covered`` (H, W) texels into the empty ones, ring by ring.

    Ring r fills each empty texel that has a filled 8-neighbour after ring r − 1: with the mean of its filled side
    neighbours if it has any, else of its filled diagonal ones; a texel of ``darkest`` (H, W) takes the one of its
    filled 8-neighbours whose mean over the channels is least instead. After ``radius_texels`` rings exactly the
    texels within that Chebyshev distance of a covered texel are filled. Covered texels and those further away
    keep their values. Returns a new float32 array.

    The bake fills its buried texels (surface inside other geometry, or straddling a wall with the centre inside
    it) with the darkest neighbour: such a texel is read by lookups on both sides of the wall, and the darker
    side's light reads as a contact shadow on the brighter side, where the brighter side's would read as a light
    leak on the darker one."""
    out = np.array(values, dtype=np.float32)
    h, w, channels = out.shape
    # Work on copies with a one-texel border of empty texels, flattened so neighbours are fixed index offsets;
    # ``known`` holds the values of filled texels and zero elsewhere, so neighbour sums need no mask.
    filled = np.zeros((h + 2, w + 2), bool)
    filled[1:-1, 1:-1] = covered
    known = np.zeros((h + 2, w + 2, channels), np.float32)
    known[1:-1, 1:-1] = out
    known[~filled] = 0.0
    flat_filled, flat_known = filled.ravel(), known.reshape(-1, channels)
    if darkest is not None:
        flat_darkest = np.pad(np.asarray(darkest, bool), 1).ravel()
    sides = np.array([dy * (w + 2) + dx for dy, dx in _SIDES])
    diagonals = np.array([dy * (w + 2) + dx for dy, dx in _DIAGONALS])
    for _ in range(max(int(radius_texels), 0)):
        ring = _ring(filled)
        if len(ring) == 0:
            break
        side_count = flat_filled[ring[:, None] + sides].sum(axis=1)
        use_sides = side_count > 0
        offsets = np.where(use_sides[:, None], sides, diagonals)
        neighbours = ring[:, None] + offsets
        count = np.where(use_sides, side_count, flat_filled[neighbours].sum(axis=1))
        filling = flat_known[neighbours].sum(axis=1) / count[:, None]
        if darkest is not None:
            dark = np.flatnonzero(flat_darkest[ring])
            if len(dark):
                near = ring[dark, None] + np.concatenate([sides, diagonals])
                level = np.where(flat_filled[near], flat_known[near].mean(axis=-1), np.inf)
                filling[dark] = flat_known[near[np.arange(len(dark)), level.argmin(axis=1)]]
        flat_known[ring] = filling
        flat_filled[ring] = True
    done = filled[1:-1, 1:-1] & ~np.asarray(covered, bool)
    out[done] = known[1:-1, 1:-1][done]
    return out


def _ring(filled: np.ndarray) -> np.ndarray:
    """Flat indices (into the bordered array) of the empty inner texels with a filled 8-neighbour."""
    h, w = filled.shape[0] - 2, filled.shape[1] - 2
    near = np.zeros((h, w), bool)
    for dy, dx in _SIDES + _DIAGONALS:
        near |= filled[1 + dy:h + 1 + dy, 1 + dx:w + 1 + dx]
    y, x = np.nonzero(near & ~filled[1:-1, 1:-1])
    return (y + 1) * (w + 2) + x + 1
