"""Which side of each face the bake lights (``BakeSettings.lit_side``): the sides pass and its decision per region.

With ``FRONT`` a face is baked on the side its normal points to, as Cycles' bake does. Imported scenes are full of
faces whose normal points away from where they are seen (glTF's double-sided materials and Mitsuba's two-sided
BSDFs render both sides, so nobody flipped them), and Cycles' render shows such a face lit where that bake is
black. With ``AUTO`` a region whose front gets almost no light while its back is clearly lit is baked from its
back: the trace plan reverses its triangles (``TracePlan.build``'s ``flipped``), so every pass — the direct light,
the buried-point probes, the photons' deposits, the final gather and the lookups of the rays that hit them —
takes the lit side for the front, and the map holds the irradiance on that side.

The decision comes before the gathering passes, from a photon pass of its own (``measure_sides``): the photons the
photon pass traces (same seed and batches; a photon's path does not depend on which side of a face is baked),
deposited at every hit, on the front or the back of each triangle. One triangle catches too few photons to
decide on, and a wall of many small faces must not flicker between sides, so the deposits are pooled over
regions (``face_regions``): the triangles of an object joined across shared edges where their faces bend by at
most ``REGION_ANGLE_DEG``. A region is baked from its back when its back got at least ``MIN_BACK_DEPOSITS``
deposits and its front's irradiance is below ``FRONT_SHARE`` of its back's; an object's dark-fronted regions
that caught fewer are decided together (``decide``).
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, replace
from typing import Callable

import numpy as np

from .components import component_labels
from .object_map import per_triangle_map
from .plan import TracePlan, TraceRules
from .scene import MeshObject, Scene
from .workers import trace_in_workers

FRONT_SHARE = 0.02
"""A region is baked from its back when its front's irradiance is below this share of its back's."""

MIN_BACK_DEPOSITS = 30
"""Photon deposits a region's back needs before it may be baked from behind. Deposits arrive about as a Poisson
count, so with 30 on the back a region whose front truly gets a fifth of its back's light (6 deposits expected)
reads below ``FRONT_SHARE`` (no deposit at all) with a probability of e⁻⁶ = 0.25 %. Fewer would leave small parts
(the staircase's brass fittings of 100–200 cm² catch 30–40 of the default 8 M photons) black on their front."""

REGION_ANGLE_DEG = 30.0
"""Neighbouring faces whose normals differ by at most this angle belong to one region: the faces of a curved
wall or a smooth sphere join, two faces of a box, or a face flipped against its neighbours, do not."""

_WELD = 1e-6
"""Corners closer than this share of an object's size are one point (imported meshes split their vertices
along UV seams and sharp edges)."""


@dataclass(frozen=True)
class LitSides:
    """The sides pass's decision. ``flipped``: (T,) bool over every triangle of the scene, in object order: the
    triangles baked from their back. Per object, m²: ``flipped_m2`` the area baked from behind, ``undecided_m2``
    the area of regions whose back caught some photons, fewer than ``MIN_BACK_DEPOSITS``, and whose front caught
    less than ``FRONT_SHARE`` of that (too few photons to tell), and ``area_m2`` the whole area."""

    flipped: np.ndarray
    flipped_m2: np.ndarray
    undecided_m2: np.ndarray
    area_m2: np.ndarray

    @classmethod
    def front(cls, scene: Scene) -> "LitSides":
        """Every face baked on its front."""
        areas = [obj.triangle_areas() for obj in scene.objects]
        total = sum(len(a) for a in areas)
        return cls(np.zeros(total, bool), np.zeros(len(areas)), np.zeros(len(areas)),
                   np.array([a.sum() for a in areas]))

    def undecided(self, scene: Scene) -> set[str]:
        """The names of the objects with regions too thinly hit to tell which side is lit."""
        return {scene.objects[i].name for i in np.flatnonzero(self.undecided_m2 > 0)}

    def warning(self, scene: Scene) -> tuple[str, ...]:
        """One line naming the objects with faces baked from behind and how much of their area; none if none."""
        objects = [(scene.objects[i].name, self.flipped_m2[i] / self.area_m2[i])
                   for i in np.flatnonzero(self.flipped_m2 > 0)]
        if not objects:
            return ()
        objects.sort(key=lambda item: -item[1])
        shown = ", ".join(f"'{name}' ({share:.0%} of its area)" for name, share in objects[:50])
        more = f" and {len(objects) - 50} more" if len(objects) > 50 else ""
        return (f"{len(objects)} object(s) are baked on the back of some faces, the side the light reaches (their "
                f"front gets almost none): {shown}{more}. Set Lit Side to 'Front' to bake only the side each "
                "normal points to.",)


def face_regions(obj: MeshObject) -> np.ndarray:
    """(T,) int64 the region of each of ``obj``'s triangles (see the module): triangles sharing an edge of
    welded corners whose normals differ by at most ``REGION_ANGLE_DEG``, numbered from 0."""
    corners = obj.corners.astype(np.float64)
    count = len(corners)
    if count == 0:
        return np.zeros(0, np.int64)
    flat = corners.reshape(-1, 3)
    size = float(np.ptp(flat, axis=0).max()) or 1.0
    _, point = np.unique(np.round(flat / (size * _WELD)).astype(np.int64), axis=0, return_inverse=True)
    point = point.reshape(count, 3)
    cross = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
    length = np.linalg.norm(cross, axis=1, keepdims=True)
    normal = np.divide(cross, length, out=np.zeros_like(cross), where=length > 0)
    ends = np.sort(np.stack([point, np.roll(point, -1, axis=1)], axis=2).reshape(-1, 2), axis=1)
    key = ends[:, 0] * (int(point.max()) + 1) + ends[:, 1]
    face = np.repeat(np.arange(count), 3)
    order = np.argsort(key, kind="stable")
    key, face = key[order], face[order]
    same = np.flatnonzero(key[1:] == key[:-1])  # consecutive faces along one edge (two, or more where non-manifold)
    a, b = face[same], face[same + 1]
    bends = (normal[a] * normal[b]).sum(axis=1) >= math.cos(math.radians(REGION_ANGLE_DEG))
    return component_labels(count, a[bends], b[bends])


def decide(front: np.ndarray, back: np.ndarray, back_deposits: np.ndarray,
           regions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(flipped, undecided) (T,) bool each: the triangles of one object to bake from behind, and those of
    regions too thinly hit to tell (see ``LitSides``), from each triangle's photon ``front`` and ``back`` flux
    (T,) (any unit, both sides alike: their ratio is that of the irradiances, the area being the same), the
    deposits on its back (T,) and its region (T,). A region decides on its own deposits where its back has
    ``MIN_BACK_DEPOSITS``; the dark-fronted regions with fewer (the sides of a small box with inward normals)
    are decided together, on their summed deposits, and stay undecided only if those are still too few."""
    count = int(regions.max(initial=-1)) + 1
    front_r = np.bincount(regions, front, count)
    back_r = np.bincount(regions, back, count)
    deposits_r = np.bincount(regions, back_deposits, count)
    dark_front = front_r < FRONT_SHARE * back_r
    enough = deposits_r >= MIN_BACK_DEPOSITS
    flip = enough & dark_front
    thin = ~enough & dark_front & (deposits_r > 0)
    pooled = (deposits_r[thin].sum() >= MIN_BACK_DEPOSITS) and (front_r[thin].sum() < FRONT_SHARE * back_r[thin].sum())
    if pooled:
        flip |= thin
    undecided = thin & ~flip
    return flip[regions], undecided[regions]


def measure_sides(scene: Scene, rules: TraceRules, photons: int, baked: list[int], workers: int, job_dir: str,
                  progress: Callable[[int, int], None] | None,
                  cancel: Callable[[], bool] | None) -> LitSides:
    """The sides pass: trace ``photons`` photons with ``rules``' method, seed and batches in ``workers``
    processes (files in a folder of ``job_dir``), every hit depositing on its triangle's front or back, and
    decide per region which of the ``baked`` objects' faces are baked from behind."""
    maps = [per_triangle_map(obj.triangle_areas()) for obj in scene.objects]
    sides_rules = replace(rules, deposit_from_bounce=0, halves=2, back_faces=True)
    plan = TracePlan.build(scene, maps, sides_rules)
    folder = os.path.join(job_dir, "sides")
    os.makedirs(folder, exist_ok=True)
    tally = trace_in_workers(plan, photons, workers, folder, progress, cancel)
    count = plan.texel_count  # one texel per triangle: texel t is triangle t, its back row texel_count + 1 + t
    halves = sides_rules.split_halves(tally.flux)
    luminance = (halves[0, :, :3] + halves[1, :, :3]).mean(axis=1)
    deposits = halves[0, :, 3] + halves[1, :, 3]
    front, back = luminance[:count], luminance[count + 1:]
    back_deposits = deposits[count + 1:]
    sides = LitSides.front(scene)
    flipped, flipped_m2, undecided_m2 = sides.flipped.copy(), sides.flipped_m2.copy(), sides.undecided_m2.copy()
    first = np.cumsum([0] + [len(obj.triangles) for obj in scene.objects])
    for i in baked:
        part = slice(first[i], first[i + 1])
        obj = scene.objects[i]
        flipped[part], undecided = decide(front[part], back[part], back_deposits[part], face_regions(obj))
        flipped_m2[i] = float(obj.triangle_areas()[flipped[part]].sum())
        undecided_m2[i] = float(obj.triangle_areas()[undecided].sum())
    return LitSides(flipped, flipped_m2, undecided_m2, sides.area_m2)
