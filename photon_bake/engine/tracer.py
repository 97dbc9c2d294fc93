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
from .lights import LightSources, uniform_sphere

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
    last row is the dummy texel of objects without a lightmap. Deposits are buffered and added with one
    ``bincount`` per channel when the buffer fills, so a deposit costs the same however many texels there are.
    """

    _BUFFER_DEPOSITS = 1 << 22

    def __init__(self, flux: np.ndarray, photons: int = 0, segments: int = 0):
        self._flux = flux
        self.photons = photons
        self.segments = segments
        self._pending: list[tuple[np.ndarray, np.ndarray]] = []
        self._pending_count = 0

    @classmethod
    def empty(cls, texel_count: int) -> "FluxTally":
        return cls(np.zeros((texel_count + 1, 3)))

    def add(self, texel: np.ndarray, rgb: np.ndarray) -> None:
        """Deposit ``rgb`` (3, n) W into flat texels ``texel`` (n,)."""
        self._pending.append((texel, rgb))
        self._pending_count += len(texel)
        if self._pending_count >= self._BUFFER_DEPOSITS:
            self._flush()

    def _flush(self) -> None:
        if not self._pending:
            return
        texel = np.concatenate([t for t, _ in self._pending])
        rgb = np.concatenate([c for _, c in self._pending], axis=1)
        for c in range(3):
            self._flux[:, c] += np.bincount(texel, weights=rgb[c], minlength=len(self._flux))
        self._pending, self._pending_count = [], 0

    @property
    def flux(self) -> np.ndarray:
        self._flush()
        return self._flux

    def merge(self, other: "FluxTally") -> None:
        """Add another tally (same layout) into this one."""
        self.flux[:] += other.flux  # in float64, whatever precision the other tally travelled in
        self.photons += other.photons
        self.segments += other.segments

    def save(self, path: str) -> None:
        """Write the tally for the parent process; the texel sums travel as float32 (half the bytes; 6e-8
        relative rounding, far below the Monte Carlo noise) and are merged in float64."""
        np.savez(path, flux=self.flux.astype(np.float32), photons=self.photons, segments=self.segments)

    @classmethod
    def load(cls, path: str) -> "FluxTally":
        with np.load(path) as data:  # float32 texel sums; merge() adds them into float64
            return cls(data["flux"], int(data["photons"]), int(data["segments"]))


class PhotonTracer:
    """Traces photon batches of a ``TracePlan`` against one Embree scene (one per process).

    Photon state is kept as (3, n) float32 arrays (one row per component), so every numpy operation runs over
    long contiguous rows; Embree gets (n, 3) copies."""

    def __init__(self, plan: TracePlan):
        from embreex import rtcore_scene
        from embreex.mesh_construction import TriangleMesh

        self.plan = plan
        self.rules = plan.rules
        self.embree = rtcore_scene.EmbreeScene()
        TriangleMesh(self.embree, np.ascontiguousarray(plan.corners, dtype=np.float32))
        self.emitters = plan.sources.emitters(plan.surface_offset_m)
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
        self.offset = np.float32(plan.surface_offset_m)
        self.wavefront = 32768  # rays per Embree call: large enough to amortise numpy, small enough for cache

    def _lookup(self, tri: np.ndarray) -> np.ndarray:
        """Per-triangle constants of ``tri`` (table indices) as contiguous (16, n) float32 rows."""
        if self.rows_table is not None:
            return np.take(self.rows_table, tri, axis=1)
        return _rows_of(np.take(self.table, tri, axis=0))

    def _emit(self, n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        emitted = self.emitters.sample(n, rng)
        power = emitted.paper_color if self.rules.method == "PAPER" else emitted.power
        return emitted.origin, emitted.direction, power

    def trace_batch(self, batch_index: int, photons: int, tally: FluxTally) -> None:
        """Trace ``photons`` photons drawn from the random stream (seed, ``batch_index``) into ``tally``.

        The photons go through a wavefront of at most ``wavefront`` rays: whenever half of it has died, new
        photons are emitted into it, so Embree and numpy always work on large arrays."""
        rng = np.random.default_rng([self.rules.seed, batch_index])
        paper = self.rules.method == "PAPER"
        covered, max_bounces = self.plan.covered, self.rules.max_bounces
        origin = direction = power = np.empty((3, 0), np.float32)  # (3, n): m, any length, W or colour
        bounces = np.empty(0, np.int32)  # bounces each photon has made
        to_emit = photons
        while True:
            if to_emit and origin.shape[1] <= self.wavefront // 2:
                n = min(to_emit, self.wavefront - origin.shape[1])
                origin, direction, power = (np.concatenate([old, new], axis=1) for old, new in
                                            zip((origin, direction, power), self._emit(n, rng)))
                bounces = np.concatenate([bounces, np.zeros(n, np.int32)])
                to_emit -= n
            if origin.shape[1] == 0:
                break
            hit = self.embree.run(_rows_to_points(origin), _rows_to_points(direction), output=1)
            tally.segments += origin.shape[1]
            prim, u, v, t = hit["primID"], hit["u"], hit["v"], hit["tfar"]
            missed = prim < 0
            if np.count_nonzero(missed) > 0.3 * len(prim):  # many photons left the scene: drop them now
                keep = np.flatnonzero(~missed)
                origin, direction, power = origin.take(keep, 1), direction.take(keep, 1), power.take(keep, 1)
                bounces, prim, u, v, t = bounces.take(keep), prim.take(keep), u.take(keep), v.take(keep), t.take(keep)
            else:  # the few misses look up table row 0 (zero normal and albedo): they deposit nothing and die
                t = np.where(missed, np.float32(0), t)
            tri = np.add(prim, 1, dtype=np.intp)  # table index; intp indices take twice as fast as int32
            col = self._lookup(tri)
            position = direction * t
            position += origin
            normal = col[0:3]
            d_dot_n = _dot(direction, normal)
            front = d_dot_n < 0.0

            # deposit into the texel the hit falls in (x, y ≥ 0 up to rounding, so truncation is floor)
            first, width, x_max, y_max = col[12:16].view(np.int32)
            x = _affine(col[6], u, col[8], v, col[10]).astype(np.int32)
            y = _affine(col[7], u, col[9], v, col[11]).astype(np.int32)
            np.minimum(x, x_max, out=x)
            np.minimum(y, y_max, out=y)
            y *= width
            texel = x
            texel += y
            texel += first
            empty = np.flatnonzero(~covered.take(texel))
            texel[empty] = self.fallback.take(tri.take(empty))
            reflected = power * col[3:6]
            tally.add(texel, (reflected if paper else power) * front)  # back faces add 0

            # Russian roulette (and the bounce limit)
            if paper:
                length = np.sqrt(direction[0] ** 2 + direction[1] ** 2 + direction[2] ** 2)
                reflected *= np.abs(d_dot_n) / length
                survive_p = self._survival(reflected, None)
            else:
                survive_p = self._survival(reflected, power)
            survive_p[bounces >= max_bounces] = 0.0
            alive = np.flatnonzero(rng.random(len(survive_p), dtype=np.float32) < survive_p)
            power = reflected.take(alive, 1)
            if not paper:
                power /= survive_p.take(alive)
            bounces = bounces.take(alive) + 1

            # cosine-distributed diffuse bounce about the facing normal: normal + a uniform unit vector
            facing = normal.take(alive, 1)
            facing *= np.where(front.take(alive), np.float32(1), np.float32(-1))
            n = len(alive)
            direction = uniform_sphere(rng.random(n, dtype=np.float32), rng.random(n, dtype=np.float32))
            direction += facing
            origin = position.take(alive, 1)
            origin += facing * self.offset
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


def _rows_of(points: np.ndarray) -> np.ndarray:
    """(n, k) → C-contiguous (k, n), one strided column copy at a time (faster than a transposing copy)."""
    rows = np.empty(points.shape[::-1], points.dtype)
    for k in range(points.shape[1]):
        rows[k] = points[:, k]
    return rows


def _rows_to_points(rows: np.ndarray) -> np.ndarray:
    """(3, n) → C-contiguous (n, 3) for Embree; three strided row copies beat numpy's transposing copy."""
    points = np.empty((rows.shape[1], 3), np.float32)
    points[:, 0], points[:, 1], points[:, 2] = rows
    return points


def batch_sizes(photons: int, batch_photons: int) -> list[int]:
    """Split ``photons`` into batches of ``batch_photons`` (the last one smaller); batch i always has the same
    size and random stream, whatever the number of workers."""
    full, rest = divmod(int(photons), int(batch_photons))
    return [int(batch_photons)] * full + ([rest] if rest else [])
