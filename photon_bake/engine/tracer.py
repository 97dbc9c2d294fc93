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
from dataclasses import asdict, dataclass, field, fields

import numpy as np

from . import scene as scene_types
from .lights import LightSources, uniform_sphere

METHODS = ("PHYSICAL", "PAPER")
SURVIVAL_RULES = ("MAX", "MEAN")

# Columns of TracePlan.tri_float
_NORMAL, _ALBEDO, _TEX0, _TEX_E1, _TEX_E2 = slice(0, 3), slice(3, 6), slice(6, 8), slice(8, 10), slice(10, 12)
# Columns of TracePlan.tri_int
_BASE, _WIDTH, _HEIGHT, _FALLBACK = 0, 1, 2, 3


@dataclass
class TraceRules:
    """How photons are traced (JSON-serialisable)."""

    method: str = "PHYSICAL"
    survival: str = "MAX"
    max_bounces: int = 64
    seed: int = 0
    batch_photons: int = 65536

    def __post_init__(self):
        if self.method not in METHODS:
            raise ValueError(f"method must be one of {METHODS}, not {self.method!r}")
        if self.survival not in SURVIVAL_RULES:
            raise ValueError(f"survival must be one of {SURVIVAL_RULES}, not {self.survival!r}")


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
        corners, floats, ints, covered = [], [np.zeros((1, 12), np.float32)], [np.zeros((1, 4), np.int64)], []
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
        meta = {"rules": asdict(self.rules), "lights": lights, "surface_offset_m": self.surface_offset_m,
                "radius_m": self.sources.radius_m}
        np.savez(path, corners=self.corners, tri_float=self.tri_float, tri_int=self.tri_int, covered=self.covered,
                 emissive_corners=self.sources.emissive_corners, emissive_radiance=self.sources.emissive_radiance,
                 world_radiance=self.sources.world_radiance, centre=self.sources.centre,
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
                                   data["world_radiance"], data["centre"], meta["radius_m"])
            return cls(data["corners"], data["tri_float"], data["tri_int"], data["covered"], sources,
                       TraceRules(**meta["rules"]), meta["surface_offset_m"])


@dataclass
class FluxTally:
    """Flux deposited per texel, summed in float64. ``flux``: (texel_count + 1, 3) W·photons (the sum of photon
    powers; divide by the photon count); the last row is the dummy texel of objects without a lightmap."""

    flux: np.ndarray
    photons: int = 0
    segments: int = 0
    deposited: np.ndarray = field(default_factory=lambda: np.zeros(3))  # total deposited into real texels

    @classmethod
    def empty(cls, texel_count: int) -> "FluxTally":
        return cls(np.zeros((texel_count + 1, 3)))

    def merge(self, other: "FluxTally") -> None:
        """Add another tally (same layout) into this one."""
        self.flux += other.flux
        self.photons += other.photons
        self.segments += other.segments
        self.deposited = self.deposited + other.deposited

    def save(self, path: str) -> None:
        np.savez(path, flux=self.flux, photons=self.photons, segments=self.segments, deposited=self.deposited)

    @classmethod
    def load(cls, path: str) -> "FluxTally":
        with np.load(path) as data:
            return cls(data["flux"], int(data["photons"]), int(data["segments"]), data["deposited"])


class _DepositBuffer:
    """Collects (texel, RGB) deposits and adds them to a tally with one ``bincount`` per channel when full, so
    the cost of a deposit does not grow with the number of texels."""

    def __init__(self, tally: FluxTally, capacity: int = 1 << 21):
        self.tally = tally
        self.texel = np.empty(capacity, np.intp)
        self.rgb = np.empty((3, capacity), np.float64)
        self.size = 0

    def add(self, texel: np.ndarray, rgb: np.ndarray) -> None:
        n = len(texel)
        if self.size + n > len(self.texel):
            self.flush()
        if n > len(self.texel):
            self.texel = np.empty(n, np.intp)
            self.rgb = np.empty((3, n), np.float64)
        self.texel[self.size:self.size + n] = texel
        self.rgb[:, self.size:self.size + n] = rgb.T
        self.size += n

    def flush(self) -> None:
        n, size = len(self.tally.flux), self.size
        if size == 0:
            return
        texel = self.texel[:size]
        for c in range(3):
            self.tally.flux[:, c] += np.bincount(texel, weights=self.rgb[c, :size], minlength=n)
        self.size = 0


class PhotonTracer:
    """Traces photon batches of a ``TracePlan`` against one Embree scene (one per process)."""

    def __init__(self, plan: TracePlan):
        from embreex import rtcore_scene
        from embreex.mesh_construction import TriangleMesh

        self.plan = plan
        self.rules = plan.rules
        self.embree = rtcore_scene.EmbreeScene()
        TriangleMesh(self.embree, np.ascontiguousarray(plan.corners, dtype=np.float32))
        self.emitters = plan.sources.emitters(plan.surface_offset_m)

    def trace_batch(self, batch_index: int, photons: int, tally: FluxTally) -> None:
        """Trace ``photons`` photons drawn from the random stream (seed, ``batch_index``) into ``tally``."""
        rng = np.random.default_rng([self.rules.seed, batch_index])
        buffer = _DepositBuffer(tally, capacity=max(4 * photons, 1 << 16))
        emitted = self.emitters.sample(photons, rng)
        paper = self.rules.method == "PAPER"
        origin = emitted.origin.astype(np.float32)
        direction = emitted.direction.astype(np.float32)
        power = (emitted.paper_color if paper else emitted.power).astype(np.float32)
        plan = self.plan
        for bounce in range(self.rules.max_bounces + 1):
            if len(origin) == 0:
                break
            hit = self.embree.run(origin, direction, output=1)
            tally.segments += len(origin)
            keep = np.flatnonzero(hit["primID"] >= 0)
            tri = hit["primID"][keep] + 1
            origin, direction, power = origin[keep], direction[keep], power[keep]
            t, u, v = hit["tfar"][keep], hit["u"][keep], hit["v"][keep]
            table = np.take(plan.tri_float, tri, axis=0)
            ints = np.take(plan.tri_int, tri, axis=0)
            normal, albedo = table[:, _NORMAL], table[:, _ALBEDO]
            position = origin + t[:, None] * direction
            d_dot_n = np.einsum("ij,ij->i", direction, normal)
            front = d_dot_n < 0.0

            # deposit into the texel the hit falls in
            tex = table[:, _TEX0] + u[:, None] * table[:, _TEX_E1] + v[:, None] * table[:, _TEX_E2]
            x = np.clip(np.floor(tex[:, 0]).astype(np.int64), 0, ints[:, _WIDTH] - 1)
            y = np.clip(np.floor(tex[:, 1]).astype(np.int64), 0, ints[:, _HEIGHT] - 1)
            texel = ints[:, _BASE] + y * ints[:, _WIDTH] + x
            empty = ~plan.covered[texel]
            texel[empty] = ints[empty, _FALLBACK]
            reflected = power * albedo
            deposit = reflected if paper else power
            at = np.flatnonzero(front)
            buffer.add(texel[at], deposit[at])
            tally.deposited += deposit[at][texel[at] < plan.texel_count].sum(axis=0, dtype=np.float64)
            if bounce == self.rules.max_bounces:
                break

            # Russian roulette
            if paper:
                cos = np.abs(d_dot_n) / np.linalg.norm(direction, axis=1)
                reflected *= cos[:, None]
                survive_p = self._survival(reflected, None)
            else:
                survive_p = self._survival(reflected, power)
            alive = np.flatnonzero(rng.random(len(survive_p)) < survive_p)
            power = reflected[alive]
            if not paper:
                power /= survive_p[alive, None]

            # cosine-distributed diffuse bounce about the facing normal
            facing = np.where(front[alive, None], normal[alive], -normal[alive])
            n = len(alive)
            direction = (facing + uniform_sphere(rng.random(n), rng.random(n))).astype(np.float32)
            origin = (position[alive] + facing * np.float32(plan.surface_offset_m)).astype(np.float32)
        buffer.flush()
        tally.photons += photons

    def _survival(self, reflected: np.ndarray, power: np.ndarray | None) -> np.ndarray:
        """Survival probability per photon from its colour after reflection (relative to before, if given)."""
        reduce = np.max if self.rules.survival == "MAX" else np.mean
        p = reduce(reflected, axis=1)
        if power is not None:
            before = reduce(power, axis=1)
            p = np.divide(p, before, out=np.zeros_like(p), where=before > 0)
        return np.minimum(p, 1.0)


def batch_sizes(photons: int, batch_photons: int) -> list[int]:
    """Split ``photons`` into batches of ``batch_photons`` (the last one smaller); batch i always has the same
    size and random stream, whatever the number of workers."""
    full, rest = divmod(int(photons), int(batch_photons))
    return [int(batch_photons)] * full + ([rest] if rest else [])
