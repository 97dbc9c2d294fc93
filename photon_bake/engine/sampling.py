"""Random streams and the sampling warps the lights and the transport draw from, each with its pdf.

``u`` arguments are uniform random numbers in [0, 1); direction and point sets are (3, n) arrays (one row per
component), so every operation runs over long contiguous rows. Each warp ``square_to_X`` has its density
``X_pdf`` beside it (per steradian for directions, per unit area for points), as Mitsuba's warps do, and the
chi-square tests in ``tests/test_sampling.py`` check each pair.
"""

from __future__ import annotations

import math

import numpy as np

TWO_PI = 2.0 * np.pi


def random_generator(seed: int, stream: int) -> np.random.Generator:
    """The random stream (``seed``, ``stream``): SFC64, the fastest of numpy's generators for ``uniform``."""
    return np.random.Generator(np.random.SFC64([seed, stream]))


def uniform(rng: np.random.Generator, *shape: int) -> np.ndarray:
    """float32 uniform random numbers in [0, 1) of ``shape``, the top 24 bits of the generator's raw 32-bit halves
    (half the cost of ``rng.random(dtype=float32)``, which the tracer spends several times per ray)."""
    count = math.prod(shape)  # np.prod of a tuple costs 15 µs
    bits = rng.bit_generator.random_raw((count + 1) // 2).view(np.uint32)[:count]
    bits >>= 8
    return np.multiply(bits, np.float32(2.0**-24), dtype=np.float32).reshape(shape)


class AliasTable:
    """Walker's alias method: index i with probability weights[i] / Σ weights, O(1) per draw whatever the count.

    One 64-bit random word per draw: its low 32 bits pick a column (multiply-shift, bias below count/2³²), its top
    24 bits decide between the column and its alias."""

    def __init__(self, weights: np.ndarray):
        weights = np.asarray(weights, np.float64)
        self.count = len(weights)
        self.pmf = weights / weights.sum()
        scaled = (weights * (self.count / weights.sum())).tolist()
        keep, alias = np.ones(self.count), np.arange(self.count)
        small = [i for i, w in enumerate(scaled) if w < 1.0]
        large = [i for i, w in enumerate(scaled) if w >= 1.0]
        while small and large:  # Vose: fill each short column from a tall one
            s, t = small.pop(), large[-1]
            keep[s], alias[s] = scaled[s], t
            scaled[t] -= 1.0 - scaled[s]
            if scaled[t] < 1.0:
                small.append(large.pop())
        self.keep, self.alias = keep.astype(np.float32), alias.astype(np.intp)  # leftovers keep 1 (rounding)
        self.equal = bool(np.all(self.keep >= 1.0))  # equal weights (a quad's triangles): the column decides

    def sample(self, rng: np.random.Generator, n: int) -> np.ndarray:
        """``n`` indices (intp), index i with probability ``pmf[i]``."""
        bits = rng.bit_generator.random_raw(n)
        column = ((bits & np.uint64(0xFFFFFFFF)) * np.uint64(self.count)) >> np.uint64(32)
        column = column.astype(np.intp)
        if self.equal:
            return column
        bits >>= np.uint64(40)
        accept = np.multiply(bits, np.float32(2.0**-24), dtype=np.float32) < self.keep.take(column)
        return np.where(accept, column, self.alias.take(column))


def square_to_uniform_sphere(u1: np.ndarray, u2: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
    """Uniform unit vectors on the sphere, (3, n) of the dtype of ``u1`` (into ``out`` if given)."""
    if out is None:
        out = np.empty((3, len(u1)), u1.dtype)
    z = out[2]
    np.multiply(u1, -2.0, out=z)
    z += 1.0
    r = np.sqrt(np.maximum(0.0, 1.0 - z * z))
    phi = u2 * TWO_PI
    np.multiply(np.cos(phi), r, out=out[0])
    np.multiply(np.sin(phi), r, out=out[1])
    return out


def uniform_sphere_pdf() -> float:
    """Density of ``square_to_uniform_sphere``: 1/(4π) sr⁻¹."""
    return 1.0 / (4.0 * np.pi)


def square_to_uniform_cone(axis: np.ndarray, cos_max: float, u1: np.ndarray, u2: np.ndarray) -> np.ndarray:
    """Uniform unit vectors within ``acos(cos_max)`` of the unit ``axis`` (3,), (3, n) float32."""
    cos_t = 1.0 - u1 * np.float32(1.0 - cos_max)
    sin_t = np.sqrt(np.maximum(0.0, 1.0 - cos_t * cos_t))
    phi = u2 * TWO_PI
    e1, e2 = (e.astype(np.float32)[:, None] for e in orthonormal_basis(np.asarray(axis, np.float64)))
    return e1 * (np.cos(phi) * sin_t) + e2 * (np.sin(phi) * sin_t) + np.asarray(axis, np.float32)[:, None] * cos_t


def uniform_cone_pdf(cos_max: float) -> float:
    """Density of ``square_to_uniform_cone``: 1/(2π(1 − cos_max)) sr⁻¹ inside the cone."""
    return 1.0 / (TWO_PI * (1.0 - cos_max))


def square_to_cosine_hemisphere(normal: np.ndarray, u1: np.ndarray, u2: np.ndarray) -> np.ndarray:
    """Cosine-distributed directions (not unit length) about the unit ``normal`` (3,) or (3, n).

    A unit normal plus a uniform unit vector points in a cosine-distributed direction."""
    d = square_to_uniform_sphere(u1, u2)
    d += normal.reshape(3, -1).astype(d.dtype)
    return d


def cosine_hemisphere_pdf(cos_theta: np.ndarray) -> np.ndarray:
    """Density of ``square_to_cosine_hemisphere`` at directions ``acos(cos_theta)`` from the normal: cosθ/π sr⁻¹
    (0 below the surface)."""
    return np.maximum(cos_theta, 0.0) / np.pi


def square_to_uniform_disk(u1: np.ndarray, u2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Uniform points (x, y) in the unit disk."""
    r = np.sqrt(u1)
    phi = u2 * TWO_PI
    return r * np.cos(phi), r * np.sin(phi)


def uniform_disk_pdf() -> float:
    """Density of ``square_to_uniform_disk``: 1/π per unit area."""
    return 1.0 / np.pi


def square_to_uniform_triangle(u1: np.ndarray, u2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Uniform barycentric coordinates (b1, b2) of the triangle's second and third corners; density 2 per unit of
    (b1, b2) area, i.e. 1/A on a triangle of area A."""
    s = np.sqrt(u1)
    return s * (1.0 - u2), s * u2


def uniform_triangle_pdf(area_m2: float) -> float:
    """Density of ``square_to_uniform_triangle`` on a triangle of ``area_m2``: 1/A per m²."""
    return 1.0 / area_m2


def dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise dot products (n,) of the vectors ``a`` and ``b`` (3, n), with one temporary (numpy temporaries
    are costly in the photon loop)."""
    out = a[0] * b[0]
    tmp = a[1] * b[1]
    out += tmp
    np.multiply(a[2], b[2], out=tmp)
    out += tmp
    return out


def pick_rescaled(pmf: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Indices (n,) drawn with probabilities ``pmf`` (K,) by inverting its cumulative distribution with ``u``
    (n,) in [0, 1), and ``u`` rescaled to [0, 1) within each pick, so one stratified number serves the pick and
    the sample after it (the pair stays as spread as ``u``). Probability of index k: ``pmf[k]``."""
    cdf = np.cumsum(pmf)
    index = np.minimum(np.searchsorted(cdf, u, side="right"), len(cdf) - 1)
    below = np.where(index > 0, cdf[index - 1], 0.0)
    top = np.nextafter(np.float32(1.0), np.float32(0.0))  # below 1 in float32 too
    return index, np.clip((u - below) / pmf[index], 0.0, top)


def cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise cross products (3, n) of the vectors ``a`` and ``b`` (3, n) (``np.cross`` on axis 0 copies
    through a transpose and is several times slower)."""
    return np.stack([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]])


def normalized(v: np.ndarray) -> np.ndarray:
    """The vectors ``v`` (3, n) scaled to unit length (zero vectors stay zero)."""
    return v / np.maximum(np.sqrt(dot(v, v)), 1e-300)


def spherical_triangle_products(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> tuple[np.ndarray, ...]:
    """The dot products a·b, b·c, c·a and the triple product a·(b×c) (n,) of unit corners ``a``, ``b``, ``c``
    (3, n): all that the solid angle and the inner angles of a spherical triangle need."""
    return dot(a, b), dot(b, c), dot(c, a), dot(a, cross(b, c))


def spherical_triangle_solid_angle(a: np.ndarray, b: np.ndarray, c: np.ndarray,
                                   products: tuple[np.ndarray, ...] | None = None) -> np.ndarray:
    """Solid angle (n,) sr of the spherical triangles with unit corners ``a``, ``b``, ``c`` (3, n)
    (Van Oosterom and Strackee 1983: tan(Ω/2) = |a·(b×c)| / (1 + a·b + b·c + c·a), exact for small ones too).
    ``products``: ``spherical_triangle_products`` of the corners when the caller has them already."""
    ab, bc, ca, det = spherical_triangle_products(a, b, c) if products is None else products
    return 2.0 * np.arctan2(np.abs(det), 1.0 + ab + bc + ca)


def square_to_spherical_triangle(a: np.ndarray, b: np.ndarray, c: np.ndarray, u1: np.ndarray, u2: np.ndarray,
                                 products: tuple[np.ndarray, ...] | None = None,
                                 solid_angle: np.ndarray | None = None) -> np.ndarray:
    """Directions (3, n) uniform in solid angle over the spherical triangles with unit corners ``a``, ``b``, ``c``
    (3, n) (Arvo 1995, "Stratified sampling of spherical triangles"): u1 picks the sub-triangle A, B, C' of area
    u1·Ω (C' on the arc AC), u2 a point on the arc from B to C'. Area preserving, so stratified u stay stratified;
    density ``spherical_triangle_pdf``. ``products`` (``spherical_triangle_products``) and ``solid_angle``: Ω (n,)
    sr (``spherical_triangle_solid_angle``), when the caller has them already. Work in float64: the corners of a
    triangle a few degrees wide differ by little.

    Ω comes from the Van Oosterom–Strackee formula rather than Arvo's sum of the three inner angles − π, which
    loses its digits for small triangles. Only the inner angle α at ``a`` is needed then, the angle between the
    arcs' planes a×b and a×c: for unit vectors (a×b)×(a×c) = (a·(b×c))·a and (a×b)·(a×c) = b·c − (a·b)(a·c),
    so it comes from the corners' dot products and triple product."""
    products = spherical_triangle_products(a, b, c) if products is None else products
    ab, bc, ca, det = products
    area = spherical_triangle_solid_angle(a, b, c, products) if solid_angle is None else solid_angle
    alpha = np.arctan2(np.abs(det), bc - ab * ca)
    s, t = np.sin(u1 * area - alpha), np.cos(u1 * area - alpha)  # of Â − α, the sub-triangle's area Â = u1·Ω
    cos_alpha, sin_alpha = np.cos(alpha), np.sin(alpha)
    p = t - cos_alpha
    q = s + sin_alpha * ab
    denominator = (q * s + p * t) * sin_alpha
    cos_b = np.divide((q * t - p * s) * cos_alpha - q, denominator, out=np.ones_like(t), where=denominator != 0)
    cos_b = np.clip(cos_b, -1.0, 1.0)  # cos of the arc from a to C'
    sin_b = np.sqrt(np.maximum(1.0 - cos_b * cos_b, 0.0))
    c_prime = cos_b * a + sin_b * normalized(c - ca * a)
    cos_theta = 1.0 - u2 * (1.0 - dot(c_prime, b))
    sin_theta = np.sqrt(np.maximum(1.0 - cos_theta * cos_theta, 0.0))
    return cos_theta * b + sin_theta * normalized(c_prime - dot(c_prime, b) * b)


def spherical_triangle_pdf(solid_angle: np.ndarray) -> np.ndarray:
    """Density of ``square_to_spherical_triangle`` per steradian: 1/Ω."""
    return 1.0 / solid_angle


def orthonormal_basis(direction: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors completing each unit ``direction`` ((3,) or (3, n), rows x, y, z) to a right-handed
    orthonormal basis, of the same shape. Branch-free (Duff et al. 2017, "Building an orthonormal basis,
    revisited"): unit length by construction, no normalisation."""
    x, y, z = direction
    sign = np.copysign(np.ones_like(z), z)
    a = -1.0 / (sign + z)
    b = x * y * a
    e1 = np.stack([1.0 + sign * x * x * a, sign * b, -sign * x])
    e2 = np.stack([b, sign + y * y * a, -y])
    return e1, e2


def smoothstep(x: np.ndarray) -> np.ndarray:
    """Hermite smoothstep of x clamped to [0, 1]."""
    t = np.clip(x, 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)
