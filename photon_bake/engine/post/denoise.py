"""The built-in denoiser: a variance-aware, mask-aware, guided non-local-means (NL-means) filter for one pass of
one object's lightmap.

What. ``denoise_nlm`` replaces each valid texel of a pass (the direct or the indirect light, E/π in W/(m²·sr)) by
a weighted mean of the valid texels of its own chart in a (2·SEARCH_RADIUS + 1)² window around it. A
neighbour's weight is the product of
- a patch similarity on the light: the variance-cancelled patch distance of Rousselle, Knaus & Zwicker (2012),
  as NFOR (Bitterli et al. 2016) uses it, over a square patch (3×3; 5×5 for the direct light) and the three
  channels,
- a position guide on the texels' world positions, in units of the texel's world size, and
- a normal guide on the texels' shading normals.

Why. Photon noise is independent from texel to texel and the bake knows each texel's variance, so the patch
distance can subtract the difference that noise alone explains and keep only what is light: hard shadow edges,
which a filter guided by geometry alone blurs over many texels, stay sharp. The variance is itself estimated
from few samples, so it is smoothed first (a 3×3 box over the valid texels of the chart). The guides keep
apart what the light alone may not: texels that the UV layout put close but the world did not, and the two
sides of a crease. The filter never reads an invalid texel (empty, masked or buried; their values may be
anything, NaN included) and never mixes two charts, since charts that lie side by side in the atlas need not
touch in the world.

How. The image is laid out flat, with a margin of invalid texels around it, so that a window offset is a fixed
index shift; the loop runs over blocks of texels (sized for the CPU caches) and window offsets, never over
texels. Each offset o and its mirror −o are done together, since a pair's difference, variance sum and guides
are shared. Arithmetic is float32.

Cost, measured on one core of an AMD EPYC (2 cores, shared) on a 1024² map with 88 % of its texels valid:
0.75–0.85 s per million texels (H·W, valid or not) per pass with 3×3 patches (5×5: 0–20 % more, measured
again on 2026-12-24: 0.95–1.14 s against 1.13–1.16 s), and a peak of about 120 bytes of memory per texel;
small maps pay numpy's per-call overhead (a 64² map takes 7 ms, 1.8 s per million texels). Blocks without a
valid texel are skipped.
"""

from __future__ import annotations

import numpy as np

SEARCH_RADIUS = 3
"""Half-width in texels of the square search window: a 7×7 window (24 mirrored offset pairs) meets the noise
target (the RMSE of the tests' 10 % noisy maps cut to below 1/3 of the raw) in under 1 s per million texels;
radius 4 would cost 1.7 times that."""

PATCH_RADIUS = 1
"""Half-width in texels of the square patch the light is compared over, by default and for the indirect light:
3×3. A 5×5 patch (with k = 0.5) cut the tests' noise a little more (RMSE 0.25 of the raw against 0.27) but took
20 % more time, blurred a low-contrast step more (3.0 texels against 2.8 for the fold of the tests without its
normal guide) and filled a one-texel dark line twice as much (2.2 % against 1.1 % of its depth)."""

DIRECT_PATCH_RADIUS = 2
"""Half-width of the patch for the direct light: 5×5. Direct light changes fast but smoothly over most of a
map (a lamp's falloff: up to 6 % a texel over a plane under a sphere light), and over a 3×3 patch a neighbour
up or down such a slope looks as different as a real edge, so it is dropped; 25 places tell the slope from
noise better. Relative RMSE after ÷ before against references (k = 0.9): the sphere light over a plane 0.30–0.31
with 5×5 against 0.41–0.42 with 3×3; the Cornell box's direct light at 40, 60, 100 and 200 texels/m 0.73, 0.58,
0.42 and 0.30 against 0.70, 0.60, 0.48 and 0.35. Its indirect light, with the 5×5 patch, fared no better at
100 and 200 texels/m and worse at 40 and 60 (0.41 and 0.35 against 0.40 and 0.32), so it keeps 3×3."""

BANDWIDTH_K = 0.9
"""k of the patch distance at strength 1 (a difference of k standard deviations at every patch place costs one
unit of d²). A 3×3 patch whose channels share one noise (a texel's channels share its photons and light
samples) holds only nine independent differences, so d² of two equal patches scatters by about √(2/9)/k²:
NFOR's 0.45 (with its 7×7 patches) would reject many equal neighbours here. Measured on bakes against references
(relative RMSE after / before; tests/test_post.py's scenes): k = 0.6 gave 0.45 on a sphere light over a plane
(16 direct samples), 0.86 on the Cornell box at the default density (13 texels a wall) and 0.50 at 40 texels/m
(16/32 samples); 0.9 gave 0.43, 0.87 and 0.47; 1.2 gave 0.43, 0.94 and 0.47, blurring the small maps' real
gradients. A 5×5 patch reached 0.32 on the plane but no better on the Cornell box, for 20 % more time."""

POSITION_SIGMA_TEXELS = 3.0
"""σ of the position guide in texel sizes: a neighbour at the window's edge along an axis keeps exp(−½) of its
weight, one that the UV layout stretched to twice that world distance (or a fold) at most exp(−2)."""

NORMAL_SIGMA = 0.1
"""σ_n of the normal guide exp(−(1 − nᵢ·nⱼ)/σ_n): a crease of 26° costs a factor e, one of 45° a factor 19 (the
tests' 90° fold keeps a 15 % step sharp that blurs to 2.8 texels without the guide), while a surface that turns
1° per texel loses at most 3 % of a neighbour's weight across the window."""

EPSILON_REL = 1e-6
"""ε of the patch distance's denominator, relative to the square of the map's mean light (over its valid texels
and channels): it keeps texels that carry no noise (no photon reached them, or all paths agree) comparable, a
difference of 0.1 % of the mean light counting as one unit of d², and is far below the variance of any noisy
texel."""

BLOCK_TEXELS = 1 << 15
"""Texels per block of the loop, so that a block's work arrays stay in the CPU's caches: 2¹⁴ and 2¹⁷ were 7 %
slower, 2¹³ 28 % (on the machine of the cost figure above, 1 MiB of L2 cache per core)."""


def denoise_nlm(value: np.ndarray, variance: np.ndarray, valid: np.ndarray, chart: np.ndarray,
                position_m: np.ndarray, normal: np.ndarray, texel_m: np.ndarray,
                strength: float = 1.0, patch_radius: int = PATCH_RADIUS) -> np.ndarray:
    """One pass ``value`` (H, W, 3) of a map (W/(m²·sr)) filtered by variance-aware NL-means.

    ``variance`` (H, W, 3) is the estimated variance of each texel's value ((W/(m²·sr))²); as it is itself a noisy
    estimate it is first smoothed by a 3×3 box over the valid texels of the same chart. ``valid`` (H, W) marks the
    texels whose values may be read and are filtered, ``chart`` (H, W) each texel's chart (−1 none; a texel of
    no chart is not valid), ``position_m`` (H, W, 3) its mean world position (m), ``normal`` (H, W, 3) its unit
    shading normal and ``texel_m`` (H, W) its world size (m, the square root of its area). ``strength`` ≥ 0
    scales the patch bandwidth, k = BANDWIDTH_K · strength (more strength, more smoothing); 0 returns the input.
    ``patch_radius``: the patch's half-width in texels (``PATCH_RADIUS``, ``DIRECT_PATCH_RADIUS``).

    Neighbour j of texel i weighs exp(−max(0, d²) − |pᵢ − pⱼ|²/(2(c·τ)²) − (1 − nᵢ·nⱼ)/σ_n) if both are valid
    and of one chart, else 0, with
        d² = mean over the patch and channels of (ΔE² − (σᵢ² + min(σᵢ², σⱼ²))) / (ε + k²(σᵢ² + σⱼ²)),
    where ΔE and the σ are those of the texels at the same place in the two patches, the patch places where
    either texel is invalid or of another chart are left out of the mean, c = POSITION_SIGMA_TEXELS, τ² is the
    mean of the two texels' squared sizes and σ_n = NORMAL_SIGMA (1 − nᵢ·nⱼ is computed as |nᵢ − nⱼ|²/2, the
    same for unit normals). A texel's own weight is 1.

    Returns (H, W, 3) float32: the filtered light on valid texels, 0 on the others. No value, variance or guide of
    an invalid texel is read, so the valid output does not depend on them (NaN included).
    """
    ok = np.asarray(valid, bool) & (np.asarray(chart) >= 0)
    if not ok.any():
        return np.zeros(ok.shape + (3,), np.float32)
    grid = _FlatGrid(ok, np.asarray(chart), margin=SEARCH_RADIUS + max(patch_radius, 1) + 1,
                     steps=max(patch_radius, 1))
    light = grid.flat(value)
    if strength <= 0:
        return grid.image(light)
    # an estimate from sums of squares may round to slightly below 0
    variance_flat = _smoothed_variance(grid, np.maximum(grid.flat(variance), 0.0))
    # world positions in units of the position guide's σ (the texel size is divided out per pair); normals
    # scaled so that the squared difference is (1 − nᵢ·nⱼ)/σ_n
    geometry = np.concatenate([grid.flat(position_m) / np.float32(POSITION_SIGMA_TEXELS),
                               grid.flat(normal) / np.float32(np.sqrt(2.0 * NORMAL_SIGMA))])
    texel2 = grid.flat(np.square(np.asarray(texel_m, np.float64))[..., None])[0]
    texel2[~(texel2 > 0)] = 1.0  # invalid texels (0 here) and degenerate sizes must not divide by 0
    mean_light = float(np.abs(light[:, grid.valid]).mean())
    epsilon = EPSILON_REL * max(mean_light ** 2, 1e-30)  # the floor keeps an all-dark map's ε above 0
    filtered = _filter(grid, light, variance_flat, geometry, texel2, (BANDWIDTH_K * strength) ** 2, epsilon,
                       patch_radius)
    return grid.image(filtered)


class _FlatGrid:
    """An (H, W) image laid out flat, (channels, texels), with ``margin`` invalid texels on every side, so that a
    2-D offset (dy, dx) is the index shift dy·row + dx and no shift of up to ``margin`` wraps from a valid texel
    onto another row. ``label`` holds each valid texel's chart and a distinct negative number for every other
    texel, so two texels' labels are equal exactly when both are valid and of one chart. ``same[d]`` (float32) is
    1 where a texel's label equals that of the texel d further on, for the box sums' row and column steps of up to
    ``steps`` texels."""

    def __init__(self, ok: np.ndarray, chart: np.ndarray, margin: int, steps: int):
        self.ok = ok
        self.margin = margin
        self.row = ok.shape[1] + 2 * margin
        self.size = (ok.shape[0] + 2 * margin) * self.row
        self.valid = self._pad(ok, False)
        self.label = -1 - np.arange(self.size, dtype=np.int64)
        self.label[self.valid] = chart[ok]
        texels = np.flatnonzero(self.valid)
        self.first, self.end = int(texels[0]), int(texels[-1]) + 1
        self.same = {}
        for step in range(1, steps + 1):
            for d in (step, step * self.row):
                equal = self.label[:-d] == self.label[d:]
                self.same[d] = np.concatenate([equal, np.zeros(d, bool)]).astype(np.float32)
                self.same[-d] = np.concatenate([np.zeros(d, bool), equal]).astype(np.float32)

    def _pad(self, image: np.ndarray, fill) -> np.ndarray:
        """(size, …) copy of ``image`` (H, W, …) with ``fill`` in the margin."""
        h, w = self.ok.shape
        m = self.margin
        out = np.full((h + 2 * m, w + 2 * m) + image.shape[2:], fill, image.dtype)
        out[m:m + h, m:m + w] = image
        return out.reshape((self.size,) + image.shape[2:])

    def flat(self, image: np.ndarray) -> np.ndarray:
        """(C, size) float32 of ``image`` (H, W, C); invalid texels, whatever they hold, become 0."""
        image = np.asarray(image)
        kept = np.where(self.ok[..., None], image, 0).astype(np.float32)
        return np.ascontiguousarray(self._pad(kept, np.float32(0)).T)

    def image(self, flat: np.ndarray) -> np.ndarray:
        """(H, W, C) float32 of ``flat`` (C, size), 0 on invalid texels."""
        h, w = self.ok.shape
        m = self.margin
        full = flat.T.reshape(h + 2 * m, w + 2 * m, flat.shape[0])[m:m + h, m:m + w]
        return np.where(self.ok[..., None], full, 0).astype(np.float32)


def _box_sum(x: np.ndarray, grid: _FlatGrid, radius: int, start: int, end: int) -> np.ndarray:
    """(C, end − start) sums of ``x`` (C, L) over the (2·radius + 1)² box around each texel of [start, end),
    ``x`` covering [start − radius·(row + 1), end + radius·(row + 1)). Only texels of the centre's chart count:
    the sum runs along each row of the box over the texels labelled like that row's texel in the centre column,
    then down that column over the texels labelled like the centre (a texel whose column texel is invalid is
    left out too, a small loss)."""
    row, same = grid.row, grid.same
    reach = radius * row
    length = x.shape[1]
    rows = x[:, radius:length - radius].copy()
    lo, hi = start - reach, end + reach
    for q in range(1, radius + 1):
        rows += x[:, radius - q:length - radius - q] * same[-q][lo:hi]
        rows += x[:, radius + q:length - radius + q] * same[q][lo:hi]
    length = rows.shape[1]
    box = rows[:, reach:length - reach].copy()
    for q in range(1, radius + 1):
        box += rows[:, reach - q * row:length - reach - q * row] * same[-q * row][start:end]
        box += rows[:, reach + q * row:length - reach + q * row] * same[q * row][start:end]
    return box


def _smoothed_variance(grid: _FlatGrid, variance: np.ndarray) -> np.ndarray:
    """``variance`` (3, size) replaced on valid texels by its mean over the 3×3 box of valid texels of the same
    chart: a texel's variance estimate is about as noisy as its value, and a 9-texel mean steadies the
    cancellation in the patch distance while changing little where the light changes (a 3×3 box reaches only
    one texel across a shadow edge)."""
    reach = grid.row + 1
    lo, hi = grid.first - reach, grid.end + reach
    count = _box_sum(grid.valid[None, lo:hi].astype(np.float32), grid, 1, grid.first, grid.end)
    smoothed = variance.copy()
    total = _box_sum(variance[:, lo:hi], grid, 1, grid.first, grid.end)
    smoothed[:, grid.first:grid.end] = total / np.maximum(count, 1)
    return smoothed


def _filter(grid: _FlatGrid, light: np.ndarray, variance: np.ndarray, geometry: np.ndarray, texel2: np.ndarray,
            k2: float, epsilon: float, patch_radius: int) -> np.ndarray:
    """(3, size) NL-means of ``light`` (3, size) (see ``denoise_nlm``), from its smoothed ``variance`` (3, size),
    ``geometry`` (6, size) (positions over c, normals over √(2σ_n)), the texels' squared sizes ``texel2``
    (size,), the squared bandwidth ``k2``, ``epsilon`` and the patch's half-width."""
    row, radius = grid.row, SEARCH_RADIUS
    reach = patch_radius * (row + 1)
    # the denominator of a channel's term, times 3 to take the mean of the channels as a plain sum:
    # 3(ε + k²(σᵢ² + σⱼ²)) = scaled_i + scaled_j
    scaled = np.float32(3 * k2) * variance + np.float32(1.5 * epsilon)
    numerator = light.copy()  # each texel's own weight is 1
    weight_sum = np.ones(grid.size, np.float32)
    # one of each mirrored pair of window offsets: the pair (p, p + o) serves p's neighbour +o and (p + o)'s −o
    offsets = [dy * row + dx for dy in range(radius + 1) for dx in range(-radius, radius + 1) if dy > 0 or dx > 0]
    for start in range(grid.first, grid.end, BLOCK_TEXELS):
        end = min(start + BLOCK_TEXELS, grid.end)
        if not grid.valid[start:end].any():
            continue
        block = end - start
        lo, hi = start - reach, end + reach  # the pair places the patches of [start, end) cover
        terms = np.empty((3, hi - lo), np.float32)
        for o in offsets:
            here, there = slice(lo, hi), slice(lo + o, hi + o)
            var_here, var_there = variance[:, here], variance[:, there]
            # per pair place and channel: ΔE² − min(σᵢ², σⱼ²), then minus σᵢ² (i = p) or σⱼ² (i = p + o)
            excess = np.square(light[:, there] - light[:, here])
            excess -= np.minimum(var_here, var_there)
            inverse = 1.0 / (scaled[:, here] + scaled[:, there])
            np.sum((excess - var_here) * inverse, axis=0, out=terms[0])
            np.sum((excess - var_there) * inverse, axis=0, out=terms[1])
            terms[2] = grid.label[here] == grid.label[there]  # both valid and of one chart
            terms[:2] *= terms[2]
            patch = _box_sum(terms, grid, patch_radius, start, end)
            places = np.maximum(patch[2], 1.0)
            # guides of the pair (centre, centre + o), shared by both directions
            centre, other = slice(start, end), slice(start + o, end + o)
            apart = np.square(geometry[:, other] - geometry[:, centre])
            guide = apart[:3].sum(axis=0) / (texel2[centre] + texel2[other]) + apart[3:].sum(axis=0)
            # the weights of centre + o for the centre (forward) and of the centre for centre + o (backward)
            weights = np.maximum(patch[:2], 0.0)
            weights /= places
            weights += guide
            np.exp(np.negative(weights, out=weights), out=weights)
            weights *= terms[2, reach:reach + block]
            forward, backward = weights
            numerator[:, centre] += forward * light[:, other]
            weight_sum[centre] += forward
            numerator[:, other] += backward * light[:, centre]
            weight_sum[other] += backward
    return numerator / weight_sum
