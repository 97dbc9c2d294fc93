"""The trace plan: everything a tracing worker process needs, as plain arrays, and its .npz file format.

One per-triangle table (``TracePlan.table``) holds what a hit needs, in the named columns below; the transport
loop reads it as it is. Its integer columns are stored bit for bit in float32 cells so one gather fetches a
triangle's whole row.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, fields

import numpy as np

from . import scene as scene_types
from .lights import SceneLights
from .object_map import ObjectMap
from .settings import BakeSettings
from .texel_centres import texel_centres

# Columns of TracePlan.table (float32 unless noted)
NORMAL = slice(0, 3)        # unit geometric normal of the front face
ALBEDO = slice(3, 6)        # diffuse reflectance, RGB
TEXEL_ORIGIN = slice(6, 8)  # the first corner in texel coordinates (x, y), texels
TEXEL_EDGE1 = slice(8, 10)  # second corner − first, texels
TEXEL_EDGE2 = slice(10, 12) # third corner − first, texels
MAP = slice(12, 16)         # int32: flat index of the map's first texel, map width, largest x, largest y
COLUMNS = 16

SURFACE_OFFSET = 2e-5
"""New rays start this fraction of the scene's bounding radius off a surface (Embree's tnear is fixed at 0)."""


@dataclass(frozen=True)
class TraceRules:
    """How photons are traced (JSON-serialisable): the estimator's name and survival rule, the bounce limit, the
    seed and the photons per batch (batch i uses random stream (seed, i)). ``halves`` 2: the even and the odd
    batches are tallied apart, each with a count of its deposits, for the final gather's density estimate
    (``photon_density``). ``back_faces``: photons also deposit at every back-face hit, per triangle, into the
    tally rows after the texels' (``TracePlan.photon_rows``), for the final gather's rays that meet a back face
    (faces reflect on both sides, as Cycles renders them, but only front faces have lightmaps). The halves also
    give each texel's photon estimate its variance (``texel_light.halves_variance``)."""

    method: str = "PHYSICAL"
    survival: str = "AUTO"
    max_bounces: int = 64
    seed: int = 0
    batch_photons: int = 262144
    deposit_from_bounce: int = 0
    halves: int = 1
    back_faces: bool = False

    @property
    def half_channels(self) -> int:
        """Channels of one half's photon tally: RGB, and a count of the deposits where the tally is halved."""
        return 4 if self.halves == 2 else 3

    @property
    def tally_channels(self) -> int:
        """Channels of the photon tally: each half's ``half_channels`` side by side."""
        return self.half_channels * self.halves

    def split_halves(self, flux: np.ndarray) -> np.ndarray:
        """(``halves``, n, ``half_channels``) a view of a photon tally's ``flux`` (n, ``tally_channels``), one
        half after the other: RGB, and the count of deposits where the tally is halved."""
        return np.moveaxis(flux.reshape(len(flux), self.halves, self.half_channels), 1, 0)

    def summed_rgb(self, flux: np.ndarray) -> np.ndarray:
        """(n, 3) the RGB deposits of a photon tally's ``flux`` (n, ``tally_channels``), the halves added."""
        halves = self.split_halves(flux)[..., :3]
        return halves[0] + halves[1] if self.halves == 2 else halves[0]

    @classmethod
    def from_settings(cls, settings: BakeSettings) -> "TraceRules":
        """The rules of ``settings``; photons deposit from their second hit on when the direct light is
        gathered instead (their first hits are the direct light), always in two halves, and at back faces too
        when the final gather reads them."""
        return cls(settings.method, settings.survival, settings.max_bounces, settings.seed, settings.batch_photons,
                   1 if settings.gathers_direct else 0, 2, settings.gathers_final)


@dataclass(frozen=True)
class TracePlan:
    """All inputs of the photon tracer.

    ``corners``: (T, 3, 3) float32 every triangle of every object, metres.
    ``table``: (T + 1, COLUMNS) float32 per-triangle constants (see the column names above); row 0 is what
    misses look up (Embree's primID −1): zero normal and albedo, and the dummy texel.
    ``fallback_texel``: (T + 1,) intp a flat texel the triangle surely covers, for hits that rounding puts in an
    empty texel. Objects without a lightmap point at the dummy texel ``texel_count``.
    ``covered``: (texel_count + 1,) bool, whether each flat texel has surface area; the dummy texel is True.
    ``coverage``: (texel_count + 1,) float32 the share of each flat texel's square its map's UVs cover
    (``TexelGrid.coverage``); 1 for the dummy texel and one-texel-per-triangle maps.
    ``surface_offset_m``: how far new rays start off a surface.
    ``sample_density``: (T + 1,) float64 texel sample points per m² for one point per texel on average over the
    triangle's map (covered texels / surface area; per triangle for one-texel-per-triangle maps); 0 without a map.
    ``shading_normals``: (T, 3, 3) float32 unit shading normal at each triangle corner, on the front side of its
    geometric normal (``shading_normals``); the geometric normal itself for flat triangles and objects without a
    map.
    ``centre_m``: (texel_count + 1, 3) float32 the surface point at each texel's UV centre, m (``texel_centres``);
    NaN where none is covered, in one-texel-per-triangle maps and for the dummy texel.
    ``resampled``: None, or (R,) int64 flat texels that a gathering pass over this plan samples alone, each with
    a whole texel's points from its own square (``texel_samples.square_texels``): the direct pass's second look at
    the texels whose points disagreed (``texel_light.resampled_texels``).
    """

    corners: np.ndarray
    table: np.ndarray
    fallback_texel: np.ndarray
    covered: np.ndarray
    lights: SceneLights
    rules: TraceRules
    surface_offset_m: float
    sample_density: np.ndarray
    shading_normals: np.ndarray
    centre_m: np.ndarray
    coverage: np.ndarray
    resampled: np.ndarray | None = None

    @classmethod
    def build(cls, scene: scene_types.Scene, maps: list[ObjectMap | None], rules: TraceRules,
              flipped: np.ndarray | None = None) -> "TracePlan":
        """Assemble the plan from the scene and each object's ``ObjectMap`` (None: no lightmap). ``flipped``:
        (T,) bool, the triangles (every object's, in order) whose back is baked (``lit_side``): they are
        reversed, so that every pass takes their back for the front (``_reverse``)."""
        texel_count = sum(m.grid.width * m.grid.height for m in maps if m is not None)
        dummy = np.zeros((1, COLUMNS), np.float32)
        dummy[:, MAP].view(np.int32)[:] = (texel_count, 1, 0, 0)
        corners, tables, fallbacks, covered, coverage, centres = [], [dummy], [np.array([texel_count])], [], [], []
        densities, shading = [np.zeros(1)], []
        first = 0
        for obj, entry in zip(scene.objects, maps):
            c = obj.corners
            cross = np.cross(c[:, 1] - c[:, 0], c[:, 2] - c[:, 0])
            length = np.linalg.norm(cross, axis=1, keepdims=True)
            table = np.zeros((len(c), COLUMNS), np.float32)
            table[:, NORMAL] = np.divide(cross, length, out=np.zeros_like(cross), where=length > 0)
            table[:, ALBEDO] = obj.albedo
            ints = table[:, MAP].view(np.int32)
            if entry is None:
                ints[:] = (texel_count, 1, 0, 0)
                fallbacks.append(np.full(len(c), texel_count))
                densities.append(np.zeros(len(c)))
            else:
                grid = entry.grid
                tex = entry.atlas.uv.astype(np.float64) * (grid.width, grid.height)
                table[:, TEXEL_ORIGIN] = tex[:, 0]
                table[:, TEXEL_EDGE1] = tex[:, 1] - tex[:, 0]
                table[:, TEXEL_EDGE2] = tex[:, 2] - tex[:, 0]
                ints[:] = (first, grid.width, grid.width - 1, grid.height - 1)
                fallbacks.append(first + grid.fallback_texel.astype(np.intp))
                covered.append(grid.covered.ravel())
                coverage.append(grid.coverage.ravel())
                centres.append(np.full((grid.width * grid.height, 3), np.nan, np.float32) if entry.per_triangle
                               else texel_centres(tex, c, grid.width, grid.height))
                first += grid.width * grid.height
                densities.append(_sample_density(entry, obj.triangle_areas()))
            corners.append(c.astype(np.float32))
            tables.append(table)
            shading.append(shading_normals(obj.corner_normals if entry is not None else None,
                                           table[:, NORMAL].astype(np.float64)))
        covered.append(np.ones(1, bool))
        coverage.append(np.ones(1, np.float32))
        centres.append(np.full((1, 3), np.nan, np.float32))
        lights = SceneLights.from_scene(scene)
        corners, table, shading = np.concatenate(corners), np.concatenate(tables), np.concatenate(shading)
        if flipped is not None and flipped.any():
            _reverse(np.flatnonzero(flipped), corners, table, shading)
        return cls(corners, table, np.concatenate(fallbacks).astype(np.intp), np.concatenate(covered), lights,
                   rules, SURFACE_OFFSET * lights.radius_m, np.concatenate(densities), shading, np.concatenate(centres),
                   np.concatenate(coverage).astype(np.float32))

    @property
    def texel_count(self) -> int:
        return len(self.covered) - 1

    def triangle_areas(self) -> np.ndarray:
        """(T,) float64 world-space areas of the plan's triangles (table rows 1 … T), m²."""
        c = self.corners.astype(np.float64)
        return 0.5 * np.linalg.norm(np.cross(c[:, 1] - c[:, 0], c[:, 2] - c[:, 0]), axis=1)

    def shading_rows(self) -> np.ndarray:
        """(9, T) float64 per triangle: the first corner's shading normal and the other two's differences from it,
        so that the interpolated normal at Embree's barycentrics (u, v) is rows[0:3] + u·rows[3:6] + v·rows[6:9]
        (not of unit length)."""
        s = self.shading_normals.astype(np.float64)
        return np.concatenate([s[:, 0], s[:, 1] - s[:, 0], s[:, 2] - s[:, 0]], axis=1).T

    def smooth_triangles(self) -> np.ndarray:
        """(T,) bool: whether a triangle's shading normals differ from its geometric normal (smooth shading,
        custom normals)."""
        flat = self.table[1:, None, NORMAL]
        return np.any(np.abs(self.shading_normals - flat) > 1e-6, axis=(1, 2))

    @property
    def photon_rows(self) -> int:
        """Rows of the photon tally but its last (``FluxTally``'s size): the texels, the dummy texel, and where
        the rules tally back faces, one row per triangle after them (table row r at ``texel_count`` + r)."""
        return self.texel_count + (len(self.corners) if self.rules.back_faces else 0)

    def save(self, path: str) -> None:
        """Write the plan to ``path`` (.npz, no pickled objects) for a worker process."""
        lights = [{"kind": type(light).__name__, **{k: np.asarray(v).tolist() for k, v in asdict(light).items()}}
                  for light in self.lights.lights]
        meta = {"rules": asdict(self.rules), "lights": lights, "surface_offset_m": self.surface_offset_m}
        np.savez(path, corners=self.corners, table=self.table, fallback_texel=self.fallback_texel,
                 sample_density=self.sample_density, shading_normals=self.shading_normals,
                 covered=self.covered, centre_m=self.centre_m, coverage=self.coverage,
                 **({} if self.resampled is None else {"resampled": self.resampled}),
                 emissive_corners=self.lights.emissive_corners,
                 emissive_radiance=self.lights.emissive_radiance, world_radiance=self.lights.world_radiance,
                 centre=self.lights.centre, half_extent=self.lights.half_extent, meta=np.array(json.dumps(meta)))

    @classmethod
    def load(cls, path: str) -> "TracePlan":
        """Read a plan written by ``save``."""
        with np.load(path, allow_pickle=False) as data:
            meta = json.loads(str(data["meta"]))
            records = []
            for item in meta["lights"]:
                kind = getattr(scene_types, item.pop("kind"))
                records.append(kind(**{f.name: item[f.name] for f in fields(kind)}))
            lights = SceneLights(tuple(records), data["emissive_corners"], data["emissive_radiance"],
                                 data["world_radiance"], data["centre"], data["half_extent"])
            return cls(data["corners"], data["table"], data["fallback_texel"], data["covered"], lights,
                       TraceRules(**meta["rules"]), meta["surface_offset_m"], data["sample_density"],
                       data["shading_normals"], data["centre_m"], data["coverage"],
                       data["resampled"] if "resampled" in data else None)


def _reverse(triangles: np.ndarray, corners: np.ndarray, table: np.ndarray, shading: np.ndarray) -> None:
    """Turn the plan's ``triangles`` (plan numbering, from 0) over, in place: their second and third corners
    change places in the corners (so Embree's geometric normal, and with it what every pass calls the front,
    turns round), the texel edges and the shading normals (Embree's barycentrics u and v change places with
    them, so a hit still finds its texel), and the normals are negated."""
    swap = [0, 2, 1]
    corners[triangles] = corners[triangles][:, swap]
    rows = table[triangles + 1]
    rows[:, NORMAL] *= -1.0
    rows[:, TEXEL_EDGE1], rows[:, TEXEL_EDGE2] = rows[:, TEXEL_EDGE2].copy(), rows[:, TEXEL_EDGE1].copy()
    table[triangles + 1] = rows
    shading[triangles] = -shading[triangles][:, swap]


def shading_normals(corner_normals: np.ndarray | None, normal: np.ndarray) -> np.ndarray:
    """(T, 3, 3) float32 unit shading normals at the corners of triangles with unit geometric ``normal`` (T, 3):
    ``corner_normals`` (T, 3, 3), or the geometric normal where they are None, not finite or of zero length. A
    corner normal behind its face (from a flipped or broken custom normal) is mirrored to the front side through
    the face's plane, so that every interpolated normal lies on the side the face is lit from."""
    flat = np.repeat(normal[:, None, :], 3, axis=1)
    if corner_normals is None:
        return flat.astype(np.float32)
    n = corner_normals.astype(np.float64)
    length = np.linalg.norm(n, axis=2, keepdims=True)
    usable = np.isfinite(length) & (length > 1e-12)
    n = np.where(usable, n / np.where(usable, length, 1.0), flat)
    behind = np.minimum((n * flat).sum(axis=2, keepdims=True), 0.0)
    n -= 2.0 * behind * flat
    return (n / np.maximum(np.linalg.norm(n, axis=2, keepdims=True), 1e-300)).astype(np.float32)


def _sample_density(entry: ObjectMap, areas_m2: np.ndarray) -> np.ndarray:
    """Per triangle of one object: sample points per m² for one point per covered texel on average."""
    grid = entry.grid
    if entry.per_triangle:
        return np.divide(1.0, areas_m2, out=np.zeros_like(areas_m2), where=areas_m2 > 0)
    total = float(areas_m2.sum())
    return np.full(len(areas_m2), np.count_nonzero(grid.covered) / total if total > 0 else 0.0)


def hit_texels(col: np.ndarray, u: np.ndarray, v: np.ndarray, tri: np.ndarray, uncovered: np.ndarray,
               fallback: np.ndarray) -> np.ndarray:
    """Flat texel index (n,) of surface points from their triangles' table columns ``col`` (COLUMNS, n) and
    barycentrics ``u``, ``v`` (of the second and third corner, Embree's convention); points that rounding puts
    in an ``uncovered`` texel move to their triangle's (``tri``, table rows) ``fallback`` texel, so nothing is
    lost at chart edges."""
    first, width, x_max, y_max = col[MAP].view(np.int32)
    x0, y0 = col[TEXEL_ORIGIN]
    x1, y1 = col[TEXEL_EDGE1]
    x2, y2 = col[TEXEL_EDGE2]
    x = _affine(x0, u, x1, v, x2).astype(np.intp)  # ≥ 0 up to rounding: truncation is floor
    y = _affine(y0, u, y1, v, y2).astype(np.intp)
    np.minimum(x, x_max, out=x)
    np.minimum(y, y_max, out=y)
    y *= width
    x += y
    x += first
    empty = np.flatnonzero(uncovered.take(x))
    x[empty] = fallback.take(tri.take(empty))
    return x


def _affine(c: np.ndarray, u: np.ndarray, a: np.ndarray, v: np.ndarray, b: np.ndarray) -> np.ndarray:
    """c + u·a + v·b with one temporary."""
    out = u * a
    out += c
    tmp = v * b
    out += tmp
    return out


def batch_sizes(photons: int, batch_photons: int, at_least: int = 1) -> list[int]:
    """Split ``photons`` into batches of ``batch_photons`` (the last one smaller), or into ``at_least`` batches
    of (nearly) equal size where that makes fewer; batch i always has the same size and random stream, whatever
    the number of workers."""
    full, rest = divmod(int(photons), int(batch_photons))
    sizes = [int(batch_photons)] * full + ([rest] if rest else [])
    if len(sizes) < at_least:
        share, extra = divmod(int(photons), at_least)
        sizes = [share + (k < extra) for k in range(at_least)]
    return sizes


def half_photons(photons: int, rules: TraceRules) -> tuple[int, ...]:
    """Photons in each half of a pass of ``photons`` photons in ``rules``' batches (``batch_sizes``): half h
    holds the batches i with i mod ``rules.halves`` = h."""
    sizes = batch_sizes(photons, rules.batch_photons, rules.halves)
    return tuple(sum(sizes[h::rules.halves]) for h in range(rules.halves))
