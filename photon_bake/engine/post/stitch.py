"""Least-squares seam stitching of one object's lightmap (Iwanicki, "Lighting Technology of The Last of Us",
SIGGRAPH 2013).

Where the unwrap cuts a smooth surface into charts, the two sides of the cut read different texels, and since the
two texel grids do not line up, bilinear lookups on either side differ even for an exact smooth map: the cut shows
as a line. ``find_seams`` finds those edges; ``seam_mismatch`` measures how much the two sides disagree;
``stitch`` changes the texels that the lookups along the seams read (their bilinear footprints) as little as
possible so that both sides agree, by solving a sparse linear least-squares problem with conjugate gradients,
keeping every chart's flux and no texel below 0.

Conventions (those of ``rasterize``): maps are (H, W, 3) indexed [y, x]; a UV (u, v) is at texel coordinates
(u·W, v·H), so texel (x, y) spans [x, x + 1) × [y, y + 1) and its centre is at (x + 0.5, y + 0.5); bilinear lookups
interpolate between texel centres and clamp to the image.

Pure numpy (no scipy, which Blender does not ship): the least-squares rows are kept as 8-tap arrays (4 bilinear
taps per side) and the normal equations are applied as Aᵀ(A x) with ``np.bincount``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .flux import restore_flux

POSITION_STEP = 2.0 ** -20
"""Corner positions are matched after rounding to this share of the object's size (its bounding box's longest
side): 1 µm on a 1 m object. Copies of one vertex (Blender's glTF importer duplicates vertices at UV seams) have
equal coordinates, so they always match; two positions that differ by float noise can still fall on both sides of
a rounding step and then stay apart (that edge is not stitched)."""

SAME_UV_TEXELS = 0.01
"""Two triangles' ends of an edge whose lightmap UVs are within this many texels (in u and v) of each other read
the same texels: not a seam."""

SMOOTH_DOT = 0.999
"""Normals whose dot product is above this (within 2.6°) count as the same: both sides of the edge are lit alike.
Compared at both ends of the edge for corner normals, once per triangle for flat shading."""

CG_TOLERANCE = 1e-2
"""Conjugate gradients stop when the normal equations' residual is below this share of their right-hand side in
every channel. The mismatch left on the test sphere (4 rounds, 8 rows per texel): 0.11 % at 1e-2, 0.058 % at
1e-3, 0.056 % at 1e-4; the classroom's chair frames (1555 charts, 54 k unknowns) took 42 s at 1e-3 and 17 s at
1e-2, for 0.49 and 0.48 of their mismatch (1.62 unstitched: their tubes are thinner than a few texels)."""

CG_MAX_ITERATIONS = 1000
"""Conjugate gradients stop after this many iterations at most (see ``stitch`` for how many they take)."""

NONNEGATIVE_ROUNDS = 2
"""How many times the least squares are solved, each time with the texels that went below 0 so far held at 0
(see ``stitch``). The mismatch left on the test sphere after 1, 2, 3, 4 rounds (at 1e-3): 0.50, 0.17, 0.092,
0.058 %; each round costs about as much as the first."""

SOLVE_SAMPLES_PER_TEXEL = 4
"""Rows per texel of seam length in the solve (the metric, ``seam_mismatch``, samples 8): the bilinear lookups
change linearly between texel centres, so 4 points a texel already tie both sides together. At the defaults
(1e-2, 2 rounds) the test sphere keeps 0.20 % with 4 and 0.24 % with 8, in 0.09 s against 0.14 s; the classroom's
chair frames 0.69 of their mismatch in 4.4 s (42 s with 8 rows, 1e-3 and 4 rounds, for 0.49)."""

DARK_ALLOWANCE = 0.5
"""A stitch may change a valid texel by at most its own light plus this share of the map's mean light (a dark
texel next to lit ones may take some light); the seams of a chart where it changed a texel more are left
unstitched and the rest solved again. Stitching a smooth map changes its texels by about as much as the mismatch
it removes, a few per cent. Where the two sides of a seam cannot agree without giving up the texels' own light,
the least squares swing the texels far from it instead: in the classroom at the defaults, stitching every seam
took ChairFrame_027 (1555 charts, tubes a few texels thick) from 18 % to 170 % per-texel error against a bake
with 16 × the samples, some texels to 45 times the map's mean."""

HARM_ROUNDS = 3
"""How many times the charts a solve harmed are taken out and the rest solved again (each costs one solve); what
the last solve does is kept."""

_EDGE_ENDS = ((0, 1), (1, 2), (2, 0))
"""Each triangle's edges as pairs of its corners."""


@dataclass(frozen=True)
class Seams:
    """The seam edges of one object's lightmap of ``width`` × ``height`` texels.

    ``a_texel``, ``b_texel``: (E, 2, 2) float64 texel coordinates (u·W, v·H) of both ends of each seam edge, as
    the two triangles that share the edge map it: [edge, end, (x, y)]. End k of ``b_texel`` is at the same world
    position as end k of ``a_texel``.
    """

    a_texel: np.ndarray
    b_texel: np.ndarray
    width: int
    height: int

    @property
    def count(self) -> int:
        return len(self.a_texel)


@dataclass(frozen=True)
class _Problem:
    """The least squares of one stitch over n unknown texels, channel-major (one row of n values per colour
    channel, which keeps numpy's gathers and sums contiguous: 2× faster than (n, 3)).

    ``unknown``, ``weight``: (8, P) the rows' taps (``_Rows``, transposed) as indices into the unknowns, and their
    weights; ``start``: (3, n) the unknowns' values x₀; ``chart``: (n,) the chart each unknown counts in for the
    flux (−1: a gutter or unbaked texel, which counts in none); ``area_m2``: (n,) its open area, m²; ``pull``:
    the weight of x − x₀ = 0."""

    unknown: np.ndarray
    weight: np.ndarray
    start: np.ndarray
    chart: np.ndarray
    area_m2: np.ndarray
    pull: float

    @property
    def charts(self) -> int:
        return int(self.chart.max(initial=0)) + 1

    def along_rows(self, x: np.ndarray) -> np.ndarray:
        """A x: (3, P) each row's difference A − B for values ``x`` (3, n) of the unknowns."""
        return np.stack([np.sum(self.weight * channel[self.unknown], axis=0) for channel in x])

    def back(self, r: np.ndarray) -> np.ndarray:
        """Aᵀ r: (3, n) for one value per row and channel ``r`` (3, P)."""
        flat, n = self.unknown.ravel(), self.start.shape[1]
        return np.stack([np.bincount(flat, (self.weight * channel).ravel(), minlength=n) for channel in r])

    def normal(self, x: np.ndarray) -> np.ndarray:
        """(AᵀA + pull² I) x, the normal equations' matrix times ``x`` (3, n)."""
        return self.back(self.along_rows(x)) + self.pull ** 2 * x

    def diagonal(self) -> np.ndarray:
        """(n,) the diagonal of AᵀA + pull² I."""
        n = self.start.shape[1]
        return np.bincount(self.unknown.ravel(), self.weight.ravel() ** 2, minlength=n) + self.pull ** 2

    def flux(self, change: np.ndarray) -> np.ndarray:
        """(3, charts) how much ``change`` (3, n) of the unknowns changes each chart's flux Σ E·A_open, W."""
        counts = self.chart >= 0
        weighted = change[:, counts] * self.area_m2[counts]
        return np.stack([np.bincount(self.chart[counts], channel, minlength=self.charts) for channel in weighted])


@dataclass(frozen=True)
class _Freedom:
    """The changes d (3, n) of the unknowns that a solve may still make: zero at the ``held`` (3, n) unknowns
    (those held at 0, whose change is fixed) and keeping every chart's flux, Σ area · d = 0 over the unknowns that
    count in it, per channel (``problem``). Derived: ``free_area_m2`` (3, n) each unknown's open area where it is
    free and counts in a chart, else 0; ``norm2`` (3, charts) Σ free_area_m2² over each chart."""

    problem: _Problem
    held: np.ndarray
    free_area_m2: np.ndarray = field(init=False)
    norm2: np.ndarray = field(init=False)

    def __post_init__(self):
        p = self.problem
        free_area = np.where(self.held | (p.chart < 0), 0.0, p.area_m2)
        label = np.maximum(p.chart, 0)                              # free_area is 0 where the chart is −1
        norm2 = np.stack([np.bincount(label, channel ** 2, minlength=p.charts) for channel in free_area])
        object.__setattr__(self, "free_area_m2", free_area)
        object.__setattr__(self, "norm2", norm2)

    def project(self, change: np.ndarray) -> np.ndarray:
        """The orthogonal projection of ``change`` (3, n) onto these changes: held entries set to 0, and the free
        unknowns of each chart losing their share of its flux change in proportion to their area (the charts'
        constraints touch disjoint unknowns, so each is projected out on its own)."""
        out = np.where(self.held, 0.0, change)
        return out - self.spread(self.problem.flux(out))

    def spread(self, flux: np.ndarray) -> np.ndarray:
        """(3, n) the smallest change of the free unknowns that changes each chart's flux by ``flux`` (3, charts)
        W: proportional to their area (zero for a chart without free area)."""
        ratio = np.divide(flux, self.norm2, out=np.zeros_like(flux), where=self.norm2 > 0)
        return ratio[:, np.maximum(self.problem.chart, 0)] * self.free_area_m2


@dataclass(frozen=True)
class _Rows:
    """The least-squares rows "bilinear(side A) − bilinear(side B) = 0" at the seams' sample points (P of them):
    ``texel`` (P, 8) flat texel indices (y·W + x), the 4 bilinear taps of side A then those of side B, and
    ``weight`` (P, 8) float64 their bilinear weights, side B's negated, so that Σ weight · value is the
    difference A − B."""

    texel: np.ndarray
    weight: np.ndarray


def find_seams(uv: np.ndarray, corners_m: np.ndarray, corner_normals: np.ndarray | None, width: int,
               height: int) -> Seams:
    """The seam edges of one object: edges shared by exactly two triangles with equal world positions at both
    ends (matched by value, see ``POSITION_STEP``, never by vertex index), different lightmap UVs (either end by
    more than ``SAME_UV_TEXELS``) and continuous lighting: the ``corner_normals`` (T, 3, 3) at both ends agree, or
    without them (flat shading) both triangles' geometric normals do (``SMOOTH_DOT``); a crease is no seam.

    ``uv``: (T, 3, 2) per-corner lightmap UVs in [0, 1] on a ``width`` × ``height`` map; ``corners_m``: (T, 3, 3)
    world corner positions in metres (``MeshObject.corners``). Edges of zero length and edges shared by three or
    more triangles are left out. Sorting-based: O(T log T), no loop over edges.
    """
    corners_m = np.asarray(corners_m, np.float64)
    tex = np.asarray(uv, np.float64) * (width, height)
    vertex = _vertex_ids(corners_m.reshape(-1, 3)).reshape(-1, 3)
    first = np.array([a for a, _ in _EDGE_ENDS])
    second = np.array([b for _, b in _EDGE_ENDS])
    # all 3T edges, numbered 3·triangle + slot, keyed by their two vertices in either order
    start, end = vertex[:, first].ravel(), vertex[:, second].ravel()
    key = np.minimum(start, end) * (int(vertex.max(initial=0)) + 1) + np.maximum(start, end)
    proper = np.flatnonzero(start != end)
    order = proper[np.argsort(key[proper], kind="stable")]
    sorted_key = key[order]
    group_start = np.flatnonzero(np.r_[True, sorted_key[1:] != sorted_key[:-1]])
    group_size = np.diff(np.r_[group_start, len(order)])
    pair = group_start[group_size == 2]
    edge_a, edge_b = order[pair], order[pair + 1]

    tri_a, slot_a = np.divmod(edge_a, 3)
    tri_b, slot_b = np.divmod(edge_b, 3)
    ends_a = np.stack([first[slot_a], second[slot_a]], axis=1)      # (E, 2) corners of A's ends
    ends_b = np.stack([first[slot_b], second[slot_b]], axis=1)
    # orient B like A: its first end is at A's first end's vertex
    flip = vertex[tri_b, ends_b[:, 0]] != vertex[tri_a, ends_a[:, 0]]
    ends_b[flip] = ends_b[flip, ::-1]

    a_texel = tex[tri_a[:, None], ends_a]                            # (E, 2, 2)
    b_texel = tex[tri_b[:, None], ends_b]
    cut = (np.abs(a_texel - b_texel) > SAME_UV_TEXELS).any(axis=(1, 2))
    if corner_normals is None:
        normal = _unit_normals(corners_m)
        smooth = np.einsum("ij,ij->i", normal[tri_a], normal[tri_b]) > SMOOTH_DOT
    else:
        corner_normals = np.asarray(corner_normals, np.float64)
        dots = np.einsum("ijk,ijk->ij", corner_normals[tri_a[:, None], ends_a], corner_normals[tri_b[:, None], ends_b])
        smooth = (dots > SMOOTH_DOT).all(axis=1)
    seam = cut & smooth
    return Seams(a_texel[seam], b_texel[seam], int(width), int(height))


def seam_mismatch(pixels: np.ndarray, seams: Seams, samples_per_texel: int = 8) -> float:
    """How much the two sides of the seams disagree in ``pixels`` (H, W, 3): bilinear lookups on both sides at
    about ``samples_per_texel`` points per texel of edge length (of the longer side), the RMS of their difference
    over all points and channels divided by the mean of all lookups. 0.0 without seams (or when every lookup is
    0); an exact smooth map still gives a few per cent before stitching, since the sides' texel grids differ."""
    _check_size(pixels, seams)
    if seams.count == 0:
        return 0.0
    rows = _seam_rows(seams, samples_per_texel)
    values = np.asarray(pixels, np.float64).reshape(-1, 3)
    taps = rows.weight[..., None] * values[rows.texel]              # (P, 8, 3)
    difference = taps.sum(axis=1)
    lookup_mean = 0.5 * (taps[:, :4].sum(axis=1) - taps[:, 4:].sum(axis=1)).mean()
    rms = np.sqrt(np.mean(difference ** 2))
    if lookup_mean <= 0:
        return 0.0 if rms == 0 else float("inf")
    return float(rms / lookup_mean)


def stitch(pixels: np.ndarray, seams: Seams, valid: np.ndarray, open_area_m2: np.ndarray, chart: np.ndarray,
           samples_per_texel: int = SOLVE_SAMPLES_PER_TEXEL, pull: float = 0.1) -> np.ndarray:
    """``pixels`` (H, W, 3) (already dilated) with the seams' two sides made to agree, in least squares.

    The unknowns are the texels in the bilinear footprints of the seam sample points (``samples_per_texel`` per
    texel of edge length): those a lookup there reads with a weight above 0. Each sample point gives the equation
    bilinear(A) − bilinear(B) = 0, each unknown texel ``pull``·(x − x₀) = 0 (a weak pull to its own value x₀).

    The change x − x₀ is restricted to changes that keep each chart's flux Σ E·A_open over its ``valid`` texels
    (``open_area_m2`` (H, W) m², ``chart`` (H, W) from ``chart_labels``, −1 for none). Scaling each chart's
    footprint afterwards to restore its flux would undo the stitch, since the two sides of a seam lie in different
    charts: on the test sphere that left 1.5 % of its 3 % mismatch, while with the constraint 0.06 % remain. The
    normal equations on that subspace, a sparse SPD system, are solved by projected, Jacobi-preconditioned
    conjugate gradients, all three channels at once (``_solve_change``).

    Least squares overshoot next to black texels (beyond a terminator, in a shadow), and irradiance cannot be
    negative: the texels that went below 0 are held at 0 and the rest solved again, up to ``NONNEGATIVE_ROUNDS``
    times (simply clamping them and restoring the flux left 0.5 % on the test sphere). What is still below 0 is
    then raised to 0, and ``restore_flux`` (scaling footprint texels only) removes the flux change that this and
    float32 rounding leave.

    Seams the least squares cannot serve are left as they are: a lookup that reads a valid texel of a chart other
    than its side's, a side whose chart is nowhere 3 texels thick (``_row_charts``), and the seams of a chart in
    which the solve moved a texel by more than its own light plus ``DARK_ALLOWANCE`` of the map's mean
    (``_harmed_charts``; the rest is then solved again, up to ``HARM_ROUNDS`` times).

    Texels outside the footprints are returned bit-identical; no seams: a copy of ``pixels``. Returns float32.

    Measured on one core of a busy 2-core machine, at 8 rows per texel, 1e-3 and four rounds: the 2208-triangle
    sphere of ``tests/test_stitch.py`` on a 217 × 254 map (293 seam edges, 13 k sample points, 6.5 k unknowns):
    91 + 19 + 14 + 11 iterations, 0.36 s, mismatch 3.0 % → 0.058 %; a 65 k-triangle sphere on a 995 × 971 map
    (3007 seam edges, 122 k sample points, 62 k unknowns): 132 + 23 + 3 + 1 iterations, 4.6 s (26 ms an
    iteration), 0.46 % → 0.008 %. The defaults (``SOLVE_SAMPLES_PER_TEXEL``, ``CG_TOLERANCE``,
    ``NONNEGATIVE_ROUNDS``) trade some of that for time: 0.09 s and 0.20 % on the test sphere.
    """
    _check_size(pixels, seams)
    out = np.array(pixels, np.float32)
    if seams.count == 0:
        return out
    rows = _seam_rows(seams, samples_per_texel)
    label = np.where(np.asarray(valid, bool) & (chart >= 0), chart, -1).ravel()
    sides, keep = _row_charts(rows, label, out.shape[:2])
    before = out.reshape(-1, 3).astype(np.float64)
    for attempt in range(HARM_ROUNDS + 1):
        if not keep.any():
            return out
        stitched, footprint = _stitched(out, _Rows(rows.texel[keep], rows.weight[keep]), label, open_area_m2, pull)
        harmed = _harmed_charts(before, stitched.reshape(-1, 3), label)
        if not harmed.any() or attempt == HARM_ROUNDS:
            break
        keep &= ~harmed[np.maximum(sides, 0)].any(axis=1)
    return restore_flux(stitched, pixels, open_area_m2, chart, valid, changeable=footprint)


def _stitched(pixels: np.ndarray, rows: _Rows, label: np.ndarray, open_area_m2: np.ndarray,
              pull: float) -> tuple[np.ndarray, np.ndarray]:
    """``pixels`` (H, W, 3) with the least squares of ``rows`` solved (see ``stitch``; ``label`` (H·W,) each
    valid texel's chart, −1 elsewhere), float32, before its flux is restored; and (H, W) bool the unknowns."""
    out = np.array(pixels, np.float32)
    # the unknowns: the texels some lookup reads with a weight above 0; a tap of weight 0 points at unknown 0
    read = rows.weight != 0
    texel = np.unique(rows.texel[read])
    problem = _Problem(np.where(read, np.searchsorted(texel, rows.texel), 0).T.copy(), rows.weight.T.copy(),
                       out.reshape(-1, 3)[texel].T.astype(np.float64), label[texel],
                       np.asarray(open_area_m2, np.float64).ravel()[texel], float(pull))
    held = np.zeros(problem.start.shape, bool)
    change = np.zeros_like(problem.start)
    for _ in range(NONNEGATIVE_ROUNDS):
        change = _solve_change(problem, _Freedom(problem, held), change)
        below = problem.start + change < 0
        if not below.any():
            break
        held |= below
    out.reshape(-1, 3)[texel] = np.maximum(problem.start + change, 0.0).T.astype(np.float32)
    footprint = np.zeros(out.shape[:2], bool)
    footprint.ravel()[texel] = True
    return out, footprint


def _row_charts(rows: _Rows, label: np.ndarray, shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Each row's side charts (P, 2): the chart of the heaviest tap on a valid texel of either side (−1 where a
    side reads no valid texel), and (P,) bool whether the row is clean: both sides have a chart that is at least
    3 texels thick somewhere (a valid texel of it has 8 neighbours of it), and read only it and texels that are
    not valid (its gutter), never a valid texel of another chart. ``label`` (H·W,) holds each valid texel's
    chart, −1 elsewhere, on a map of ``shape`` (H, W). A chart thinner than that (a part smaller than a texel, a
    thin tube) holds too few texels for its seams to agree without giving up their own light."""
    h, w = shape
    image = label.reshape(h, w)
    padded = np.pad(image, 1, constant_values=-1)
    interior = image >= 0
    for dy in range(3):
        for dx in range(3):
            interior &= padded[dy:dy + h, dx:dx + w] == image
    thick = np.zeros(int(label.max(initial=-1)) + 2, bool)  # indexed by chart + 1: −1 is never thick
    thick[image[interior] + 1] = True
    charts, clean = [], np.ones(len(rows.texel), bool)
    for side in (slice(0, 4), slice(4, 8)):
        labels, weight = label[rows.texel[:, side]], np.abs(rows.weight[:, side])
        heaviest = np.argmax(np.where(labels >= 0, weight, -1.0), axis=1)
        own = labels[np.arange(len(labels)), heaviest]
        foreign = (weight > 0) & (labels >= 0) & (labels != own[:, None])
        clean &= thick[own + 1] & ~foreign.any(axis=1)
        charts.append(own)
    return np.stack(charts, axis=1), clean


def _harmed_charts(before: np.ndarray, after: np.ndarray, label: np.ndarray) -> np.ndarray:
    """(charts,) bool the charts in which a stitch from ``before`` to ``after`` (H·W, 3) changed a valid texel by
    more than its own light plus ``DARK_ALLOWANCE`` of the map's mean light (in some channel)."""
    counted = label >= 0
    charts = int(label.max(initial=-1)) + 1
    if not counted.any():
        return np.zeros(charts, bool)
    old = np.abs(before[counted])
    allowance = DARK_ALLOWANCE * float(old.mean())
    too_much = (np.abs(after[counted] - before[counted]) > old + allowance).any(axis=1)
    return np.bincount(label[counted][too_much], minlength=charts) > 0


def _vertex_ids(points_m: np.ndarray) -> np.ndarray:
    """(N,) int64 one id per distinct position of ``points_m`` (N, 3), rounded to ``POSITION_STEP`` of their
    bounding box's longest side."""
    if len(points_m) == 0:
        return np.zeros(0, np.int64)
    low = points_m.min(axis=0)
    size = float((points_m.max(axis=0) - low).max())
    step = size * POSITION_STEP if size > 0 else 1.0
    grid = np.rint((points_m - low) / step).astype(np.int64)        # each in [0, 2^20]: 21 bits
    packed = (grid[:, 0] << 42) | (grid[:, 1] << 21) | grid[:, 2]
    return np.unique(packed, return_inverse=True)[1].ravel()


def _unit_normals(corners_m: np.ndarray) -> np.ndarray:
    """(T, 3) unit geometric normals of the triangles (T, 3, 3); zero for triangles of zero area."""
    normal = np.cross(corners_m[:, 1] - corners_m[:, 0], corners_m[:, 2] - corners_m[:, 0])
    length = np.linalg.norm(normal, axis=1, keepdims=True)
    return np.divide(normal, length, out=np.zeros_like(normal), where=length > 0)


def _seam_rows(seams: Seams, samples_per_texel: int) -> _Rows:
    """The sample points along every seam edge and their bilinear taps on both sides. An edge whose longer side
    spans L texels gets n = ⌈samples_per_texel · L⌉ points (at least one), at the middles of n equal parts, so
    the ends, which neighbouring edges share, are never sampled twice."""
    a, b = seams.a_texel, seams.b_texel
    length = np.maximum(np.linalg.norm(a[:, 1] - a[:, 0], axis=1), np.linalg.norm(b[:, 1] - b[:, 0], axis=1))
    points = np.maximum(np.ceil(samples_per_texel * length).astype(np.int64), 1)
    edge = np.repeat(np.arange(seams.count), points)
    offset = np.repeat(np.cumsum(points) - points, points)
    t = ((np.arange(len(edge)) - offset + 0.5) / points[edge])[:, None]  # (P, 1) position along the edge
    a_texel, a_weight = _bilinear_taps(a[edge, 0] + t * (a[edge, 1] - a[edge, 0]), seams.width, seams.height)
    b_texel, b_weight = _bilinear_taps(b[edge, 0] + t * (b[edge, 1] - b[edge, 0]), seams.width, seams.height)
    return _Rows(np.concatenate([a_texel, b_texel], axis=1), np.concatenate([a_weight, -b_weight], axis=1))


def _bilinear_taps(point: np.ndarray, width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    """The 4 texels (P, 4) flat indices and weights (P, 4) of a bilinear lookup at each texel-coordinate point
    (P, 2), between texel centres, clamped to the image."""
    axes = []
    for coordinate, size in ((point[:, 0], width), (point[:, 1], height)):
        centred = np.clip(coordinate - 0.5, 0.0, size - 1.0)        # in units of texel centres
        low = np.minimum(np.floor(centred), max(size - 2, 0)).astype(np.int64)
        frac = np.clip(centred - low, 0.0, 1.0)
        axes.append((low, np.minimum(low + 1, size - 1), frac))
    (x0, x1, fx), (y0, y1, fy) = axes
    texel = np.stack([y0 * width + x0, y0 * width + x1, y1 * width + x0, y1 * width + x1], axis=1)
    weight = np.stack([(1 - fx) * (1 - fy), fx * (1 - fy), (1 - fx) * fy, fx * fy], axis=1)
    return texel, weight


def _solve_change(problem: _Problem, freedom: _Freedom, guess: np.ndarray) -> np.ndarray:
    """(3, n) the change d = x − x₀ of the unknowns minimising Σ_rows (row · (x₀ + d))² + pull² · |d|², per
    channel, with the held unknowns at 0 (d = −x₀ there) and every chart's flux kept.

    Normal equations (AᵀA + pull² I) d = −Aᵀ A x₀ on the affine subspace of such changes, solved by projected
    conjugate gradients preconditioned with their diagonal (projected too, so that every iterate stays in the
    subspace), starting from ``guess`` (3, n) (the previous round's change) brought into the subspace, until the
    residual is below ``CG_TOLERANCE`` of the right-hand side in every channel."""
    held_change = np.where(freedom.held, -problem.start, 0.0)
    # the free unknowns make up for the flux that the held ones change
    change = held_change + freedom.project(guess) - freedom.spread(problem.flux(held_change))
    rhs = -problem.back(problem.along_rows(problem.start))
    residual = freedom.project(rhs - problem.normal(change))
    goal = CG_TOLERANCE * np.linalg.norm(freedom.project(rhs), axis=1)
    inverse_diagonal = 1.0 / problem.diagonal()
    preconditioned = freedom.project(residual * inverse_diagonal)
    direction = preconditioned.copy()
    rz = np.sum(residual * preconditioned, axis=1)
    for _ in range(CG_MAX_ITERATIONS):
        active = np.linalg.norm(residual, axis=1) > goal            # channels not yet converged
        if not active.any():
            break
        product = freedom.project(problem.normal(direction))
        curvature = np.sum(direction * product, axis=1)
        step = np.divide(rz, curvature, out=np.zeros(3), where=active & (curvature > 0))[:, None]
        change += step * direction
        residual -= step * product
        preconditioned = freedom.project(residual * inverse_diagonal)
        rz_next = np.sum(residual * preconditioned, axis=1)
        beta = np.divide(rz_next, rz, out=np.zeros(3), where=active & (rz > 0))[:, None]
        direction = preconditioned + beta * direction
        rz = rz_next
    return change


def _check_size(pixels: np.ndarray, seams: Seams) -> None:
    if np.shape(pixels) != (seams.height, seams.width, 3):
        raise ValueError(f"The map has shape {np.shape(pixels)}, the seams were found on a "
                         f"{seams.width} × {seams.height} map: expected ({seams.height}, {seams.width}, 3).")
