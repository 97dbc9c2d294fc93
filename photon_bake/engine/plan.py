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
    seed and the photons per batch (batch i uses random stream (seed, i))."""

    method: str = "PHYSICAL"
    survival: str = "AUTO"
    max_bounces: int = 64
    seed: int = 0
    batch_photons: int = 262144

    @classmethod
    def from_settings(cls, settings: BakeSettings) -> "TraceRules":
        return cls(settings.method, settings.survival, settings.max_bounces, settings.seed, settings.batch_photons)


@dataclass(frozen=True)
class TracePlan:
    """All inputs of the photon tracer.

    ``corners``: (T, 3, 3) float32 every triangle of every object, metres.
    ``table``: (T + 1, COLUMNS) float32 per-triangle constants (see the column names above); row 0 is what
    misses look up (Embree's primID −1): zero normal and albedo, and the dummy texel.
    ``fallback_texel``: (T + 1,) intp a flat texel the triangle surely covers, for hits that rounding puts in an
    empty texel. Objects without a lightmap point at the dummy texel ``texel_count``.
    ``covered``: (texel_count + 1,) bool, whether each flat texel has surface area; the dummy texel is True.
    ``surface_offset_m``: how far new rays start off a surface.
    """

    corners: np.ndarray
    table: np.ndarray
    fallback_texel: np.ndarray
    covered: np.ndarray
    lights: SceneLights
    rules: TraceRules
    surface_offset_m: float

    @classmethod
    def build(cls, scene: scene_types.Scene, maps: list[ObjectMap | None], rules: TraceRules) -> "TracePlan":
        """Assemble the plan from the scene and each object's ``ObjectMap`` (None: no lightmap)."""
        texel_count = sum(m.grid.width * m.grid.height for m in maps if m is not None)
        dummy = np.zeros((1, COLUMNS), np.float32)
        dummy[:, MAP].view(np.int32)[:] = (texel_count, 1, 0, 0)
        corners, tables, fallbacks, covered = [], [dummy], [np.array([texel_count])], []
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
            else:
                grid = entry.grid
                tex = entry.atlas.uv.astype(np.float64) * (grid.width, grid.height)
                table[:, TEXEL_ORIGIN] = tex[:, 0]
                table[:, TEXEL_EDGE1] = tex[:, 1] - tex[:, 0]
                table[:, TEXEL_EDGE2] = tex[:, 2] - tex[:, 0]
                ints[:] = (first, grid.width, grid.width - 1, grid.height - 1)
                fallbacks.append(first + grid.fallback_texel.astype(np.intp))
                covered.append(grid.covered.ravel())
                first += grid.width * grid.height
            corners.append(c.astype(np.float32))
            tables.append(table)
        covered.append(np.ones(1, bool))
        lights = SceneLights.from_scene(scene)
        return cls(np.concatenate(corners), np.concatenate(tables), np.concatenate(fallbacks).astype(np.intp),
                   np.concatenate(covered), lights, rules, surface_offset_m=SURFACE_OFFSET * lights.radius_m)

    @property
    def texel_count(self) -> int:
        return len(self.covered) - 1

    def save(self, path: str) -> None:
        """Write the plan to ``path`` (.npz, no pickled objects) for a worker process."""
        lights = [{"kind": type(light).__name__, **{k: np.asarray(v).tolist() for k, v in asdict(light).items()}}
                  for light in self.lights.lights]
        meta = {"rules": asdict(self.rules), "lights": lights, "surface_offset_m": self.surface_offset_m}
        np.savez(path, corners=self.corners, table=self.table, fallback_texel=self.fallback_texel,
                 covered=self.covered, emissive_corners=self.lights.emissive_corners,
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
                       TraceRules(**meta["rules"]), meta["surface_offset_m"])


def batch_sizes(photons: int, batch_photons: int) -> list[int]:
    """Split ``photons`` into batches of ``batch_photons`` (the last one smaller); batch i always has the same
    size and random stream, whatever the number of workers."""
    full, rest = divmod(int(photons), int(batch_photons))
    return [int(batch_photons)] * full + ([rest] if rest else [])
