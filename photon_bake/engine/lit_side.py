"""Which side of each face the bake lights (``BakeSettings.lit_side``): the sides pass and its decision per region.

With ``FRONT`` a face is baked on the side its normal points to, as Cycles' bake does. Imported scenes are full of
faces whose normal points away from where they are seen (glTF's double-sided materials and Mitsuba's two-sided
BSDFs render both sides, so nobody flipped them), and Cycles' render shows such a face lit where that bake is
black. With ``AUTO`` a region whose front gets almost no light while its back is clearly lit is baked from its
back: the trace plan reverses its triangles (``TracePlan.build``'s ``flipped``), so every pass — the direct light,
the buried-point probes, the photons' deposits, the final gather and the lookups of the rays that hit them —
takes the lit side for the front, and the map holds the irradiance on that side.

The decision comes before the gathering passes, from a pass of its own (``measure_sides``). First a quarter of the
photons the photon pass traces (``SIDES_PHOTON_SHARE``: its first batches; a photon's path does not depend on
which side of a face is baked),
deposited at every hit, on the front or the back of each triangle. One triangle catches too few photons to
decide on, and a wall of many small faces must not flicker between sides, so the deposits are pooled over
regions (``face_regions``): the triangles of an object joined across shared edges where their faces bend by at
most ``REGION_ANGLE_DEG``. A region with ``MIN_DEPOSITS`` deposits on a side is decided by them (``decide``):
baked from its back when its front's irradiance is below ``FRONT_SHARE`` of its back's. A region that caught
fewer on both sides (a switch plate, a lamp's fitting, a panel by the ceiling lit only by what the walls
reflect) is decided by a probe instead (``_probe``): the direct pass and a final gather over the photons'
per-triangle irradiance, on its front and on its back, at a few points per region, which read the light that
the well-hit surfaces around it reflect rather than count the few photons it caught itself.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Callable

import numpy as np

from .components import component_labels
from .executor import Executor
from .object_map import per_triangle_map
from .photon_density import triangle_irradiance
from .plan import TracePlan, TraceRules, half_photons
from .scene import MeshObject, Scene

SIDES_PHOTON_SHARE = 4
"""The sides pass traces one in this many of the photon pass's photons (its first batches: the same paths): the
big regions catch thousands of them, and the probe takes the small ones, which would not catch enough with all
of them either. The staircase's sides pass (glTF import, 8 texels/m, 2 workers): 10.4 s with all 8 M photons
(4.5 s of photons), 8.2 s with 2 M (1.8 s of photons, 3.9 s probing 2 097 regions) of a 57 s bake."""

FRONT_SHARE = 0.02
"""A region is baked from its back when its front's irradiance is below this share of its back's."""

MIN_DEPOSITS = 30
"""Photon deposits a region needs on one side to be decided by the photons. Deposits arrive about as a Poisson
count, so with 30 on the back a region whose front truly gets a fifth of its back's light (6 deposits expected)
reads below ``FRONT_SHARE`` (no deposit at all) with a probability of e⁻⁶ = 0.25 %; with 30 on a front that
reads dark, the back would need 1500 for the region to flip. Regions with fewer on both sides are probed."""

PROBE_SAMPLES = 64
"""Samples per region of the probe on each side (``gather``'s ``probe`` pass: each a light sample and a gather
ray; a region is sampled as one texel, and each of its triangles gets a point at least)."""

PROBE_ERROR = 0.3
"""A probed region is baked from behind only where the probe's estimate of its back's irradiance has a relative
standard error below this: a back seen lit by one lucky ray is not enough."""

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
    the area of probed regions whose front read dark and whose back read lit, but too noisily to tell
    (``PROBE_ERROR``), and ``area_m2`` the whole area."""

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


def decide(front: np.ndarray, back: np.ndarray, front_deposits: np.ndarray, back_deposits: np.ndarray,
           regions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(flipped, thin) (T,) bool each, from the photons: the triangles of one object to bake from behind, and
    those of regions too thinly hit to tell (no deposit on the front, fewer than ``MIN_DEPOSITS`` on the back:
    left to ``_probe``), from each triangle's ``front``
    and ``back`` flux (T,) (any unit, both sides alike: their ratio is that of the irradiances, the area being
    the same), the deposits on each side (T,) and its region (T,)."""
    count = int(regions.max(initial=-1)) + 1
    front_r, back_r = np.bincount(regions, front, count), np.bincount(regions, back, count)
    front_n, back_n = np.bincount(regions, front_deposits, count), np.bincount(regions, back_deposits, count)
    flip = (back_n >= MIN_DEPOSITS) & (front_r < FRONT_SHARE * back_r)
    # a front that caught a deposit while the back caught fewer than MIN_DEPOSITS gets more than 1/30 of the
    # back's light, above FRONT_SHARE: only a region whose front caught none may be lit from behind
    thin = (back_n < MIN_DEPOSITS) & (front_n == 0)
    return flip[regions], thin[regions]


def measure_sides(scene: Scene, rules: TraceRules, photons: int, baked: list[int], executor: Executor,
                  progress: Callable[[int, int], None] | None,
                  cancel: Callable[[], bool] | None) -> LitSides:
    """The sides pass: trace ``photons`` photons with ``rules``' method, seed and batches on
    ``executor``'s workers, every hit depositing on its triangle's front or back, and
    decide per region which of the ``baked`` objects' faces are baked from behind; probe the regions the
    photons hit too thinly."""
    maps = [per_triangle_map(obj.triangle_areas()) for obj in scene.objects]
    sides_rules = replace(rules, deposit_from_bounce=0, halves=2, back_faces=True)
    plan = TracePlan.build(scene, maps, sides_rules)
    tally = executor.trace(plan, photons, progress, cancel)
    count = plan.texel_count  # one texel per triangle: texel t is triangle t, its back row texel_count + 1 + t
    halves = sides_rules.split_halves(tally.flux)
    luminance = (halves[0, :, :3] + halves[1, :, :3]).mean(axis=1)
    deposits = halves[0, :, 3] + halves[1, :, 3]
    first = np.cumsum([0] + [len(obj.triangles) for obj in scene.objects])
    flipped, thin = np.zeros(count, bool), np.zeros(count, bool)
    regions = np.full(count, -1, np.int64)
    for i in baked:
        part = slice(first[i], first[i + 1])
        labels = face_regions(scene.objects[i])
        flipped[part], thin[part] = decide(luminance[:count][part], luminance[count + 1:][part],
                                           deposits[:count][part], deposits[count + 1:][part], labels)
        regions[part] = labels + (regions.max() + 1)
    undecided = np.zeros(count, bool)
    if thin.any():
        lookups = _lookups(plan, scene, halves, half_photons(photons, sides_rules))
        probed_flip, undecided = _probe(plan, scene, maps, sides_rules, lookups, thin, regions, executor,
                                        cancel)
        flipped |= probed_flip
    areas = plan.triangle_areas()
    owner = scene.triangle_owners()

    def per_object(mask: np.ndarray) -> np.ndarray:  # m² of each object's triangles in ``mask``
        return np.bincount(owner, areas * mask, minlength=len(scene.objects))

    return LitSides(flipped, per_object(flipped), per_object(undecided), np.bincount(owner, areas,
                                                                                    minlength=len(scene.objects)))


def _lookups(plan: TracePlan, scene: Scene, halves: np.ndarray, photons: tuple[int, ...]) -> np.ndarray:
    """(2T + 1, 3) W/m² what the probe's final gather looks up: each triangle's front irradiance (rows 0 … T −
    1), the dummy row, and each triangle's back irradiance (rows T + 1 … 2T), from the sides pass's photon
    ``halves`` (2, 2T + 1, 4), per triangle where enough photons hit it and pooled over the object's others
    (``photon_density.triangle_irradiance``)."""
    count = plan.texel_count
    group = scene.triangle_owners()
    areas = plan.triangle_areas()
    front = triangle_irradiance(halves[:, :count, :3], halves[:, :count, 3], areas, group, tuple(photons))
    back = triangle_irradiance(halves[:, count + 1:, :3], halves[:, count + 1:, 3], areas, group, tuple(photons))
    return np.concatenate([front, np.zeros((1, 3)), back])


def _probe(plan: TracePlan, scene: Scene, maps: list, rules: TraceRules, lookups: np.ndarray, thin: np.ndarray,
           regions: np.ndarray, executor: Executor, cancel) -> tuple[np.ndarray, np.ndarray]:
    """(flipped, undecided) (T,) bool for the ``thin`` triangles' ``regions`` (T,): the irradiance on each side
    of them, as the light samples and gather rays over ``lookups`` of ``gather``'s probe pass measure it at
    ``PROBE_SAMPLES`` per region; a region is baked from behind where its front reads below
    ``FRONT_SHARE`` of its back and its back's relative standard error is below ``PROBE_ERROR``, and is
    undecided where only the error is too large."""
    from .texel_light import weighted_mean

    count = plan.texel_count
    groups = int(regions.max()) + 1
    picked = np.flatnonzero(thin)
    region_m2 = np.bincount(regions[picked], plan.triangle_areas()[picked], groups)
    density = np.zeros(count + 1)  # sample points per m²: each region is sampled as one texel
    density[1 + picked] = np.divide(1.0, region_m2[regions[picked]], out=np.zeros(len(picked)),
                                    where=region_m2[regions[picked]] > 0)
    light, variance = [], []
    for reverse in (None, thin):
        side_plan = plan if reverse is None else TracePlan.build(scene, maps, rules, reverse)
        side_plan = replace(side_plan, sample_density=density)
        side_lookups = lookups.copy()
        if reverse is not None:  # a reversed triangle's front is what was its back
            front_rows, back_rows = np.flatnonzero(reverse), count + 1 + np.flatnonzero(reverse)
            side_lookups[front_rows], side_lookups[back_rows] = lookups[back_rows], lookups[front_rows]
        tally, _ = executor.gather(side_plan, "probe", PROBE_SAMPLES, side_lookups, None, None, cancel)
        value, weight, _, point_variance = weighted_mean(tally.flux)
        weight, total, point_variance = weight[:count], value[:count].mean(axis=1), point_variance[:count]
        sums = np.bincount(regions[picked], (weight * total)[picked], groups)
        weights = np.bincount(regions[picked], weight[picked], groups)
        spread = np.bincount(regions[picked], (weight ** 2 * point_variance)[picked], groups)
        light.append(np.divide(sums, weights, out=np.zeros(groups), where=weights > 0))
        variance.append(np.divide(spread, weights ** 2, out=np.zeros(groups), where=weights > 0))
    front, back = light
    dark_front = (back > 0) & (front < FRONT_SHARE * back)
    sure = np.sqrt(variance[1]) < PROBE_ERROR * back
    flip, unsure = dark_front & sure, dark_front & ~sure
    labels = np.where(thin, regions, 0)
    return thin & flip[labels], thin & unsure[labels]
