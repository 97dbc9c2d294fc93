"""Light does not leak through thin walls: a texel keeps the sample points on its centre's side of a wall
(``gather.TexelGatherer._separated``, ``texel_centres``), and a texel buried in the wall takes its darker
neighbour (``dilate``)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from analytic_scenes import planar_uv, quad_mesh
from photon_bake.engine.bake import bake
from photon_bake.engine.scene import MeshObject, Scene, SunLight
from photon_bake.engine.settings import BakeSettings
from photon_bake.engine.texel_centres import texel_centres

TEXEL_M = 0.1
"""The ground's texel: twice the walls' thickness (``room_on_ground``'s default)."""


def solid_box(name: str, lo, hi, **kwargs) -> MeshObject:
    """A closed axis-aligned box from ``lo`` to ``hi`` (m), normals out."""
    (x0, y0, z0), (x1, y1, z1) = lo, hi
    corners = np.array([[x, y, z] for x in (x0, x1) for y in (y0, y1) for z in (z0, z1)], float)
    quads = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    triangles = [t for a, b, c, d in quads for t in ((a, b, c), (a, c, d))]
    return MeshObject(name, corners, np.array(triangles), **kwargs)


def room_on_ground(half_ground: float = 8.0, inner: float = 1.525, wall: float = 0.05, height: float = 2.5,
                   texel_m: float = TEXEL_M):
    """A closed, unlit room (four 5 cm walls and a roof, not baked) standing on a sunlit ground quad with planar
    UVs of ``texel_m`` texels. The walls' inner faces lie at ±``inner``: with the defaults each wall sits in the
    middle of a row of texels (from 1.5 to 1.6 m), the case where a texel straddles it with room on both sides."""
    res = int(round(2 * half_ground / texel_m))
    ground = quad_mesh("ground", (0, 0, 0), half_ground, half_ground, albedo=0.5, emission=0.0, resolution=res)
    ground = replace(ground, lightmap_uv=planar_uv(ground, half_ground))
    r, t, k = inner, wall, {"albedo": 0.5, "emission": 0.0, "bake": False}
    walls = [solid_box("west", (-r - t, -r - t, -0.02), (-r, r + t, height), **k),
             solid_box("east", (r, -r - t, -0.02), (r + t, r + t, height), **k),
             solid_box("south", (-r, -r - t, -0.02), (r, -r, height), **k),
             solid_box("north", (-r, r, -0.02), (r, r + t, height), **k),
             solid_box("roof", (-r - t, -r - t, height), (r + t, r + t, height + t), **k)]
    sun = SunLight(np.array((0.3, 0.2, -1.0)) / np.linalg.norm((0.3, 0.2, -1.0)), 3.0)
    return Scene([ground, *walls], [sun]), half_ground, res


OPEN_GROUND = 3.0 / np.linalg.norm((0.3, 0.2, -1.0)) / np.pi
"""E/π of the open ground under the sun of ``room_on_ground``: 3 W/m² · cos θ / π."""


def bilinear(pixels: np.ndarray, x: np.ndarray, y: np.ndarray, half: float) -> np.ndarray:
    """Bilinear lookups of a planar map of ``half``-sized ground at world (x, y), texel centres at (i + ½)."""
    res = pixels.shape[0]
    u, v = (x + half) / (2 * half) * res - 0.5, (y + half) / (2 * half) * res - 0.5
    i, j = np.floor(u).astype(int), np.floor(v).astype(int)
    fu, fv = u - i, v - j
    at = lambda jj, ii: pixels[np.clip(jj, 0, res - 1), np.clip(ii, 0, res - 1)]  # noqa: E731
    return (at(j, i) * (1 - fu) * (1 - fv) + at(j, i + 1) * fu * (1 - fv) + at(j + 1, i) * (1 - fu) * fv
            + at(j + 1, i + 1) * fu * fv)


def ring(half_side: float, count: int = 200) -> tuple[np.ndarray, np.ndarray]:
    """Points (x, y) along the square of ``half_side`` round the origin."""
    s = np.linspace(-half_side, half_side, count)
    side = np.full_like(s, half_side)
    return np.concatenate([s, s, -side, side]), np.concatenate([-side, side, s, s])


def test_texel_centres_are_the_surface_points_at_the_uv_centres():
    """A tilted quad with planar UVs: every centre lies on the quad at the world point of its UV centre; none
    outside the triangles' cover."""
    quad = quad_mesh("q", (0, 0, 0), 1.0, 1.0, albedo=0.5, emission=0.0)
    uv = planar_uv(quad, 1.25)  # the quad covers the middle 80 % of the map
    lifted = quad.corners.copy()
    lifted[..., 2] = 0.3 * lifted[..., 0]  # z = 0.3 x
    centres = texel_centres(uv * 10, lifted, 10, 10).reshape(10, 10, 3)
    x = (np.arange(10) + 0.5) / 10 * 2.5 - 1.25
    inside = np.abs(x) < 1.0
    covered = inside[:, None] & inside[None, :]
    assert np.isfinite(centres[..., 0]).reshape(10, 10).tolist() == covered.tolist()
    np.testing.assert_allclose(centres[covered][:, 0], np.broadcast_to(x[None, :], (10, 10))[covered], atol=1e-6)
    np.testing.assert_allclose(centres[covered][:, 1], np.broadcast_to(x[:, None], (10, 10))[covered], atol=1e-6)
    np.testing.assert_allclose(centres[covered][:, 2], 0.3 * centres[covered][:, 0], atol=1e-6)


@pytest.fixture(scope="module")
def room_bakes():
    """The room on the ground baked with the leak rule and without (``PHOTON_BAKE_JOIN_ALL_POINTS=1``)."""
    scene, half, _ = room_on_ground()
    settings = BakeSettings(photons=400_000, seed=5, workers=2, direct_samples=16, gather_samples=32)
    with pytest.MonkeyPatch.context() as patch:
        patch.setenv("PHOTON_BAKE_JOIN_ALL_POINTS", "1")
        joined = bake(scene, settings).lightmaps[0]
    return bake(scene, settings).lightmaps[0], joined, half


def test_no_sunlight_leaks_under_the_walls_into_a_dark_room(room_bakes):
    """Lookups of the ground's map inside the room, half a texel and more from the walls, read under 1 % of the
    open ground's light (the sun's E/π = 3 cos θ / π); with every point joined to its texel they read about 7 %
    on average half a texel in, up to 30 % (the leak this rule removes)."""
    kept, joined, half = room_bakes
    open_ground = OPEN_GROUND
    far = kept.pixels[:20, :20, 0]  # a corner of the ground, far from the room
    # a sun of no angle: the direct light is exact; the room's sunlit walls reflect a few tenths of a per cent back
    assert np.allclose(far, open_ground, rtol=5e-3)
    for inset in (0.5, 1.0, 2.0):
        x, y = ring(1.525 - inset * TEXEL_M)
        inside = bilinear(kept.pixels[..., 0], x, y, half) / open_ground
        assert inside.max() < 0.01, (inset, inside.max())
    x, y = ring(1.525 - 0.5 * TEXEL_M)
    leaking = bilinear(joined.pixels[..., 0], x, y, half) / open_ground
    assert leaking.mean() > 0.03 and leaking.max() > 0.15  # the scene shows the leak without the rule


def test_the_sunlit_ground_outside_keeps_its_light(room_bakes):
    """Two texels and more outside the walls the ground reads as it does with every point joined, in the sun and
    in the room's shadow: only the texels straddling a wall change (darker, as a contact shadow). The texels the
    room's shadow edges cross take points of their own in each bake (the direct pass's second look, whose
    points depend on which texels it looks at), so the lookups there differ by their noise (measured: 0.36 % of
    the open ground's light RMS, 3.4 % at most, 0.02 % on average); the bounds are 1 % RMS and 0.2 % on average
    over 800 lookups, which a rule that darkened the ground outside would exceed."""
    kept, joined, half = room_bakes
    for outset in (2.0, 3.0):
        x, y = ring(1.575 + outset * TEXEL_M)
        a, b = (bilinear(m.pixels[..., 0], x, y, half) for m in (kept, joined))
        assert np.sqrt(np.mean((a - b) ** 2)) < 0.01 * a.max(), (outset, np.sqrt(np.mean((a - b) ** 2)))
        assert abs(np.mean(a - b)) < 0.002 * a.max(), (outset, np.mean(a - b))


def test_the_photons_beyond_a_wall_stay_out_of_a_straddling_texel():
    """20 cm texels and the walls 2 cm inside a texel's edge, gather 'DIRECT' (the indirect light is the photon
    histogram itself): the room-side texels that straddle a wall take no photon deposited beyond it
    (``PhotonTracer``), so lookups half a texel in read under 0.5 % of the open ground's light on average and 2 %
    at most (two seeds of 1 M photons gave 0.12–0.14 % and 0.7 %); with every point and deposit joined, about
    6 % and 22 %."""
    scene, half, _ = room_on_ground(inner=1.52, texel_m=0.2)
    settings = BakeSettings(photons=1_000_000, seed=7, workers=2, direct_samples=16, gather="DIRECT")
    x, y = ring(1.52 - 0.5 * 0.2)
    kept = bilinear(bake(scene, settings).lightmaps[0].pixels[..., 0], x, y, half) / OPEN_GROUND
    assert kept.mean() < 0.005 and kept.max() < 0.02, (kept.mean(), kept.max())
    with pytest.MonkeyPatch.context() as patch:
        patch.setenv("PHOTON_BAKE_JOIN_ALL_POINTS", "1")
        joined = bilinear(bake(scene, settings).lightmaps[0].pixels[..., 0], x, y, half) / OPEN_GROUND
    assert joined.mean() > 0.03, joined.mean()
