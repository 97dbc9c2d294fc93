"""Photon transport with Embree: emit, intersect, deposit into texels, Russian roulette, diffuse bounce.

One ``TracePlan`` holds everything a worker process needs (all triangles, a per-triangle lookup table, the texel
coverage, the light sources and the method's rules); ``PhotonTracer`` traces batches of photons against one Embree
scene and adds every photon's contribution to a ``FluxTally``. Photons are processed as whole numpy arrays, one
bounce at a time, with no Python loop over photons.

Estimators (both deposit at front-face hits only; back faces reflect but do not deposit):

* ``PHYSICAL``: a photon carries flux in watts. At a hit it deposits its flux in the texel; the reflected flux is
  ``power · albedo``; it survives with probability q = max(power·albedo)/max(power) (or the mean rule) and is
  reweighted by 1/q, so the expected tally is unbiased. Texel irradiance E = tally / (photons · texel area).
* ``PAPER`` (Bigler, Shirley, Parker): a photon carries the light's colour c. At a hit it deposits c·albedo;
  the new colour is c·albedo·(−d·n); it survives with probability mean (or max) of the new colour, without
  reweighting.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, fields

import numpy as np

from . import scene as scene_types
from .lights import LightSources, random_generator, uniform, uniform_sphere

METHODS = ("PHYSICAL", "PAPER")
SURVIVAL_RULES = ("AUTO", "MAX", "MEAN")  # AUTO: MAX for PHYSICAL, MEAN (the paper's (r+g+b)/3) for PAPER

_ROW_TABLE_LIMIT = 1 << 18  # triangles up to which the per-triangle table is gathered row by row
# Columns of TracePlan.tri_float
_NORMAL, _ALBEDO, _TEX0, _TEX_E1, _TEX_E2 = slice(0, 3), slice(3, 6), slice(6, 8), slice(8, 10), slice(10, 12)
# Columns of TracePlan.tri_int
_BASE, _WIDTH, _HEIGHT, _FALLBACK = 0, 1, 2, 3


@dataclass
class TraceRules:
    """How photons are traced (JSON-serialisable)."""

    method: str = "PHYSICAL"
    survival: str = "AUTO"
    max_bounces: int = 64
    seed: int = 0
    batch_photons: int = 262144

    def __post_init__(self):
        if self.method not in METHODS:
            raise ValueError(f"method must be one of {METHODS}, not {self.method!r}")
        if self.survival not in SURVIVAL_RULES:
            raise ValueError(f"survival must be one of {SURVIVAL_RULES}, not {self.survival!r}")
        if self.survival == "AUTO":
            self.survival = "MEAN" if self.method == "PAPER" else "MAX"


@dataclass
class TracePlan:
    """All inputs of the photon tracer as plain arrays.

    ``corners``: (T, 3, 3) float32 every triangle of every object, metres.
    ``tri_float``: (T + 1, 12) float32 per-triangle constants; row 0 is padding for misses (Embree's primID −1):
    unit geometric normal, albedo, the first corner's texel coordinates (x, y in texels) and the two edge vectors
    in texels.
    ``tri_int``: (T + 1, 4) int64: flat texel index where the object's map starts, map width, height, and a
    texel the triangle surely covers (the fallback for hits that rounding puts in an empty texel). Objects without
    a lightmap point at the dummy texel ``texel_count``.
    ``covered``: (texel_count + 1,) bool, whether each flat texel has surface area; the dummy texel is True.
    ``surface_offset_m``: how far new rays start off a surface (Embree's tnear is fixed at 0).
    """

    corners: np.ndarray
    tri_float: np.ndarray
    tri_int: np.ndarray
    covered: np.ndarray
    sources: LightSources
    rules: TraceRules
    surface_offset_m: float

    @classmethod
    def build(cls, scene: scene_types.Scene, maps: list, rules: TraceRules) -> "TracePlan":
        """Assemble the plan from the scene and, per object, ``(atlas, grid)`` for objects that get a lightmap
        or ``None`` for the others (``Atlas`` from ``unwrap``, ``TexelGrid`` from ``rasterize``)."""
        texel_count = sum(m[1].width * m[1].height for m in maps if m is not None)
        # row 0 is what misses look up: zero normal and albedo, and the dummy texel
        corners, floats, covered = [], [np.zeros((1, 12), np.float32)], []
        ints = [np.array([[texel_count, 1, 1, texel_count]], np.int64)]
        base = 0
        for obj, entry in zip(scene.objects, maps):
            c = obj.corners
            cross = np.cross(c[:, 1] - c[:, 0], c[:, 2] - c[:, 0])
            length = np.linalg.norm(cross, axis=1, keepdims=True)
            normal = np.divide(cross, length, out=np.zeros_like(cross), where=length > 0)
            table = np.zeros((len(c), 12), np.float64)
            table[:, _NORMAL], table[:, _ALBEDO] = normal, obj.albedo
            itab = np.zeros((len(c), 4), np.int64)
            if entry is None:
                itab[:] = (texel_count, 1, 1, texel_count)
            else:
                atlas, grid = entry
                tex = atlas.uv.astype(np.float64) * (grid.width, grid.height)
                table[:, _TEX0], table[:, _TEX_E1], table[:, _TEX_E2] = tex[:, 0], tex[:, 1] - tex[:, 0], tex[:, 2] - tex[:, 0]
                itab[:, _BASE], itab[:, _WIDTH], itab[:, _HEIGHT] = base, grid.width, grid.height
                itab[:, _FALLBACK] = base + grid.fallback_texel
                covered.append(grid.covered.ravel())
                base += grid.width * grid.height
            corners.append(c.astype(np.float32))
            floats.append(table.astype(np.float32))
            ints.append(itab)
        covered.append(np.ones(1, bool))
        sources = LightSources.from_scene(scene)
        return cls(np.concatenate(corners), np.concatenate(floats), np.concatenate(ints), np.concatenate(covered),
                   sources, rules, surface_offset_m=2e-5 * sources.radius_m)

    @property
    def texel_count(self) -> int:
        return len(self.covered) - 1

    def save(self, path: str) -> None:
        """Write the plan to ``path`` (.npz) so a worker process can load it without pickling classes."""
        lights = [{"kind": type(light).__name__, **{k: np.asarray(v).tolist() for k, v in asdict(light).items()}}
                  for light in self.sources.lights]
        meta = {"rules": asdict(self.rules), "lights": lights, "surface_offset_m": self.surface_offset_m}
        np.savez(path, corners=self.corners, tri_float=self.tri_float, tri_int=self.tri_int, covered=self.covered,
                 emissive_corners=self.sources.emissive_corners, emissive_radiance=self.sources.emissive_radiance,
                 world_radiance=self.sources.world_radiance, centre=self.sources.centre,
                 half_extent=self.sources.half_extent,
                 meta=np.array(json.dumps(meta)))

    @classmethod
    def load(cls, path: str) -> "TracePlan":
        """Read a plan written by ``save``."""
        with np.load(path) as data:
            meta = json.loads(str(data["meta"]))
            lights = []
            for item in meta["lights"]:
                kind = getattr(scene_types, item.pop("kind"))
                names = {f.name for f in fields(kind)}
                lights.append(kind(**{k: v for k, v in item.items() if k in names}))
            sources = LightSources(lights, data["emissive_corners"], data["emissive_radiance"],
                                   data["world_radiance"], data["centre"], data["half_extent"])
            return cls(data["corners"], data["tri_float"], data["tri_int"], data["covered"], sources,
                       TraceRules(**meta["rules"]), meta["surface_offset_m"])


class FluxTally:
    """Flux deposited per texel, summed in float64.

    ``flux``: (texel_count + 1, 3) the sum of deposited photon powers (W·photons: divide by ``photons``); the
    last row is the dummy texel of objects without a lightmap. It is stored as one row per channel. Deposits are
    buffered (in float64, the sums' type) and added per channel when the buffer fills: with one ``bincount`` when
    there are at least as many deposits as texels, else with ``np.add.at``, whose cost does not grow with the
    texel count (measured at 3.4 M texels, per channel: 7 ms per million random deposits, 12–15 ms per million of
    a classroom bake's own, against 15 ms for every ``bincount``, which always spans all the texels).
    """

    _BUFFER_DEPOSITS = 1 << 18  # 8 MiB of buffer

    def __init__(self, texel_count: int):
        self._flux = np.zeros((3, texel_count + 1))  # float64 texel sums, one row per channel
        self.photons = 0
        self.segments = 0
        self._texel = self._rgb = None  # deposit buffer, allocated by the first deposit
        self._pending = 0

    @classmethod
    def empty(cls, texel_count: int) -> "FluxTally":
        """A tally of ``texel_count`` texels (plus the dummy texel) with nothing deposited."""
        return cls(texel_count)

    def add(self, texel: np.ndarray, rgb: np.ndarray, where: np.ndarray) -> None:
        """Deposit ``rgb`` (3, n) W into flat texels ``texel`` (n,) where ``where`` (n,) is true."""
        n = len(texel)
        if self._texel is None:
            self._texel = np.empty(self._BUFFER_DEPOSITS, np.intp)
            self._rgb = np.empty((3, self._BUFFER_DEPOSITS), np.float64)
        if n > self._BUFFER_DEPOSITS:
            raise ValueError(f"at most {self._BUFFER_DEPOSITS} deposits at once, not {n}")
        if self._pending + n > self._BUFFER_DEPOSITS:
            self._flush()
        end = self._pending + n
        self._texel[self._pending:end] = texel
        np.multiply(rgb, where, out=self._rgb[:, self._pending:end])
        self._pending = end

    def _flush(self) -> None:
        count, texels = self._pending, self._flux.shape[1]
        if count == 0:
            return
        texel = self._texel[:count]
        for c in range(3):
            weights = self._rgb[c, :count]
            if count >= texels:
                self._flux[c] += np.bincount(texel, weights=weights, minlength=texels)
            else:
                np.add.at(self._flux[c], texel, weights)  # float64 into float64: numpy's fast path
        self._pending = 0

    @property
    def flux(self) -> np.ndarray:
        self._flush()
        return self._flux.T

    def save(self, path: str) -> None:
        """Write the texel sums to ``path`` (.npy) for the parent process, as float32 (half the bytes; 6e-8
        relative rounding, far below the Monte Carlo noise), converted straight into the file."""
        self._flush()
        rows = np.lib.format.open_memmap(path, mode="w+", dtype=np.float32, shape=self._flux.shape)
        rows[:] = self._flux
        rows.flush()
        del rows

    def merge_saved(self, path: str, photons: int, segments: int) -> None:
        """Add the texel sums that ``save`` wrote to ``path``, read in place (no copy), and their photon and
        segment counts."""
        rows = np.load(path, mmap_mode="r")
        if rows.shape != self._flux.shape:
            raise ValueError(f"{path} holds a tally of shape {rows.shape}, not {self._flux.shape}")
        self._flush()
        np.add(self._flux, rows, out=self._flux)  # in float64
        del rows  # closes the file (Windows cannot delete an open one)
        self.photons += photons
        self.segments += segments


class _Wavefront:
    """The state of up to ``size`` photons in flight, as (3, size) float32 rows; a loop uses the first n slots."""

    def __init__(self, size: int):
        self.origin = np.empty((3, size), np.float32)  # m
        self.direction = np.empty((3, size), np.float32)  # any length
        self.power = np.empty((3, size), np.float32)  # W (PHYSICAL) or colour (PAPER)
        self.bounces = np.empty(size, np.int32)  # bounces made so far


class PhotonTracer:
    """Traces photon batches of a ``TracePlan`` against one Embree scene (one per process).

    Photon state is kept as (3, n) float32 arrays (one row per component), so every numpy operation runs over
    long contiguous rows; Embree reads them as (n, 3) transposed views, without copies."""

    def __init__(self, plan: TracePlan):
        from embreex import rtcore_scene
        from embreex.mesh_construction import TriangleMesh

        self.plan = plan
        self.rules = plan.rules
        self.embree = rtcore_scene.EmbreeScene()
        TriangleMesh(self.embree, np.ascontiguousarray(plan.corners, dtype=np.float32))
        self.emitters = plan.sources.emitters(plan.surface_offset_m, paper=plan.rules.method == "PAPER")
        # 16 float32 values per triangle (index 0: padding for misses), the integer ones stored bit for bit:
        # normal, albedo, texel mapping, then the map's first flat texel, width, largest x and largest y
        table = np.zeros((len(plan.tri_float), 16), np.float32)
        table[:, :12] = plan.tri_float
        ints = plan.tri_int
        table[:, 12:].view(np.int32)[:] = np.stack(
            [ints[:, _BASE], ints[:, _WIDTH], ints[:, _WIDTH] - 1, ints[:, _HEIGHT] - 1], axis=1)
        self.fallback = ints[:, _FALLBACK].astype(np.intp)
        # Gathering from 16 contiguous rows is fastest while they stay in cache; for big scenes one 64-byte row per
        # triangle (one cache line per hit), transposed after the gather, wins.
        self.rows_table = np.ascontiguousarray(table.T) if len(table) <= _ROW_TABLE_LIMIT else None
        self.table = table
        self.uncovered = ~plan.covered
        self.offset = np.float32(plan.surface_offset_m)
        self.wavefront = 32768  # rays per Embree call: large enough to amortise numpy, small enough for cache

    def _lookup(self, tri: np.ndarray, out: np.ndarray) -> np.ndarray:
        """Per-triangle constants of ``tri`` (table indices) into the contiguous (16, n) float32 ``out``."""
        if self.rows_table is not None:
            return np.take(self.rows_table, tri, axis=1, mode="clip", out=out)
        points = np.take(self.table, tri, axis=0, mode="clip")
        for k in range(16):  # one strided column copy at a time beats numpy's transposing copy
            out[k] = points[:, k]
        return out

    def _emit(self, into: "_Wavefront", start: int, n: int, rng: np.random.Generator) -> None:
        """Emit ``n`` photons into slots ``start`` … ``start + n − 1`` of ``into``."""
        emitted = self.emitters.sample(n, rng)
        end = start + n
        into.origin[:, start:end] = emitted.origin
        into.direction[:, start:end] = emitted.direction
        into.power[:, start:end] = emitted.power
        into.bounces[start:end] = 0

    def _texels(self, col: np.ndarray, u: np.ndarray, v: np.ndarray, tri: np.ndarray) -> np.ndarray:
        """Flat texel index (n,) of each hit from its barycentrics, the uncovered ones moved to their
        triangle's fallback texel (so no flux is lost to rounding at chart edges)."""
        first, width, x_max, y_max = col[12:16].view(np.int32)
        x = _affine(col[6], u, col[8], v, col[10]).astype(np.intp)  # ≥ 0 up to rounding: truncation is floor
        y = _affine(col[7], u, col[9], v, col[11]).astype(np.intp)
        np.minimum(x, x_max, out=x)
        np.minimum(y, y_max, out=y)
        y *= width
        x += y
        x += first
        empty = np.flatnonzero(self.uncovered.take(x))
        x[empty] = self.fallback.take(tri.take(empty))
        return x

    def trace_batch(self, batch_index: int, photons: int, tally: FluxTally) -> None:
        """Trace ``photons`` photons drawn from the random stream (seed, ``batch_index``) into ``tally``.

        The photons go through a wavefront of at most ``wavefront`` rays: whenever half of it has died, new
        photons are emitted into it, so Embree and numpy always work on large arrays. The survivors of each
        bounce are gathered into the other of two preallocated wavefronts."""
        rng = random_generator(self.rules.seed, batch_index)
        paper = self.rules.method == "PAPER"
        max_bounces, size = self.rules.max_bounces, self.wavefront
        current, following = _Wavefront(size), _Wavefront(size)
        columns, scratch = np.empty(16 * size, np.float32), np.empty((3, size), np.float32)
        n, to_emit = 0, photons
        while True:
            if to_emit and n <= size // 2:
                new = min(to_emit, size - n)
                self._emit(current, n, new, rng)
                n, to_emit = n + new, to_emit - new
            if n == 0:
                break
            origin, direction = current.origin[:, :n], current.direction[:, :n]
            power, bounces = current.power[:, :n], current.bounces[:n]
            hit = self.embree.run(origin.T, direction.T, output=1)  # (n, 3) views: embreex reads any strides
            tally.segments += n
            prim, u, v, t = hit["primID"], hit["u"], hit["v"], hit["tfar"]
            missed = np.count_nonzero(prim < 0)
            if missed > 0.3 * n:  # many photons left the scene (sun and sky photons, open scenes): drop them now
                keep = np.flatnonzero(prim >= 0)
                origin, direction, power = origin.take(keep, 1), direction.take(keep, 1), power.take(keep, 1)
                bounces, prim, u, v, t = bounces.take(keep), prim.take(keep), u.take(keep), v.take(keep), t.take(keep)
                n = len(keep)
            # Any other miss has primID −1, u = v = 0 and a finite tfar (1e37): it looks up table row 0 (zero normal
            # and albedo), deposits nothing and dies; its far-away position is never used.
            tri = np.add(prim, 1, dtype=np.intp)  # intp indices take twice as fast as int32
            col = self._lookup(tri, columns[:16 * n].reshape(16, n))
            position = np.multiply(direction, t, out=scratch[:, :n])
            position += origin
            normal = col[0:3]
            d_dot_n = _dot(direction, normal)
            front = d_dot_n < 0.0
            texel = self._texels(col, u, v, tri)
            reflected = power * col[3:6]
            tally.add(texel, reflected if paper else power, front)  # back faces add 0

            # Russian roulette (and the bounce limit)
            if paper:
                length = np.sqrt(_dot(direction, direction))
                reflected *= np.abs(d_dot_n) / length
                survive_p = self._survival(reflected, None)
            else:
                survive_p = self._survival(reflected, power)
            survive_p[bounces >= max_bounces] = 0.0
            alive = np.flatnonzero(uniform(rng, n) < survive_p)
            n = len(alive)
            for k in range(3):  # row by row into contiguous slices: gathering into a strided 2-D view is slow
                np.take(reflected[k], alive, out=following.power[k, :n])
                np.take(position[k], alive, out=following.origin[k, :n])
            if not paper:
                following.power[:, :n] /= survive_p.take(alive)
            np.add(bounces.take(alive), 1, out=following.bounces[:n])

            # cosine-distributed diffuse bounce about the facing normal: normal + a uniform unit vector
            facing = normal.take(alive, 1)
            np.negative(facing, out=facing, where=~front.take(alive))
            direction = uniform_sphere(uniform(rng, n), uniform(rng, n), out=following.direction[:, :n])
            direction += facing
            facing *= self.offset
            following.origin[:, :n] += facing
            current, following = following, current
        tally.photons += photons

    def _survival(self, reflected: np.ndarray, power: np.ndarray | None) -> np.ndarray:
        """Survival probability per photon from its colour (3, n) after reflection (relative to before)."""
        if self.rules.survival == "MAX":
            def reduce(c):
                return np.maximum(np.maximum(c[0], c[1]), c[2])
        else:
            def reduce(c):
                return (c[0] + c[1] + c[2]) / np.float32(3)
        p = reduce(reflected)
        if power is not None:  # a photon of zero power (outside a spot's cone) gets p = 0
            p /= np.maximum(reduce(power), np.float32(1e-30))
        return np.minimum(p, np.float32(1), out=p)


def _dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise dot product of two (3, n) arrays, with one temporary (numpy temporaries are costly here)."""
    out = a[0] * b[0]
    tmp = a[1] * b[1]
    out += tmp
    np.multiply(a[2], b[2], out=tmp)
    out += tmp
    return out


def _affine(c: np.ndarray, u: np.ndarray, a: np.ndarray, v: np.ndarray, b: np.ndarray) -> np.ndarray:
    """c + u·a + v·b with one temporary."""
    out = u * a
    out += c
    tmp = v * b
    out += tmp
    return out


def batch_sizes(photons: int, batch_photons: int) -> list[int]:
    """Split ``photons`` into batches of ``batch_photons`` (the last one smaller); batch i always has the same
    size and random stream, whatever the number of workers."""
    full, rest = divmod(int(photons), int(batch_photons))
    return [int(batch_photons)] * full + ([rest] if rest else [])
