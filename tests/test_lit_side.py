"""Which side of a face is baked (``lit_side``): regions, the decision, and bakes of faces lit from behind."""

from __future__ import annotations

import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from analytic_scenes import MATERIAL, box_mesh, grid_plane, planar_uv, quad_mesh
from photon_bake.engine.bake import bake
from photon_bake.engine.lit_side import MIN_DEPOSITS, decide, face_regions, measure_sides
from photon_bake.engine.plan import TraceRules
from photon_bake.engine.scene import AreaLight, MeshObject, PointLight, Scene, SpotLight, SunLight
from photon_bake.engine.settings import BakeSettings
from photon_bake.engine.workers import LocalPool, job_folder

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tools"))
from cornell_box import cornell_box_scene  # noqa: E402

GREY = {"albedo": 0.5, "emission": 0.0}


def flipped(mesh: MeshObject) -> MeshObject:
    """``mesh`` with every triangle's winding reversed (its normals point the other way), its lightmap UVs
    with it."""
    uv = None if mesh.lightmap_uv is None else mesh.lightmap_uv[:, ::-1].copy()
    return replace(mesh, triangles=mesh.triangles[:, ::-1].copy(), lightmap_uv=uv)


def planar(mesh: MeshObject, half: float, res: int) -> MeshObject:
    """``mesh`` (in a plane z = const, inside [−half, half]²) with planar UVs on a ``res``² map: the same texels
    whichever way its faces point."""
    return replace(mesh, lightmap_uv=planar_uv(mesh, half), resolution=res)


def rotated(mesh: MeshObject, axes: tuple[int, int, int]) -> MeshObject:
    """``mesh`` with its coordinates permuted (an even permutation keeps the handedness, so normals follow)."""
    return replace(mesh, positions=mesh.positions[:, list(axes)])


# -- regions and the decision ----------------------------------------------------------------------------------

def test_regions_join_coplanar_faces_and_split_creases_and_flipped_faces():
    """A grid is one region; a cube's six sides are six; a grid with one quad turned over is two; a grid whose
    corners are split (as imported meshes split vertices along seams) is still one."""
    grid = grid_plane("g", 1.0, 6, **MATERIAL)
    assert len(np.unique(face_regions(grid))) == 1
    cube = face_regions(box_mesh("b", 1.0, **MATERIAL))
    assert len(np.unique(cube)) == 6 and all(np.sum(cube == r) == 2 for r in range(6))
    turned = grid.triangles.copy()
    turned[[7, 7 + 36]] = turned[[7, 7 + 36], ::-1]  # the two triangles of quad 7
    labels = face_regions(replace(grid, triangles=turned))
    assert len(np.unique(labels)) == 2 and labels[7] == labels[43] != labels[0]
    split = MeshObject("s", grid.corners.reshape(-1, 3), np.arange(grid.triangles.size).reshape(-1, 3), **MATERIAL)
    assert len(np.unique(face_regions(split))) == 1


def test_decision_needs_a_dark_front_and_enough_deposits_on_the_back():
    """Region 0: front 0.5 % of its back, 40 deposits on its back: flipped. Region 1: 3 %: kept. Region 2: none
    on its front, 10 on its back: too few to tell, left to the probe. Region 3: its front hit: kept, not probed.
    Region 4: one deposit on its front, 12 on its back: not dark enough to be lit from behind, not probed."""
    regions = np.array([0, 0, 1, 1, 2, 2, 3, 4])
    back = np.array([1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 0.0, 1.0])
    front = np.array([0.01, 0.0, 0.03, 0.03, 0.0, 0.0, 5.0, 0.1])
    front_deposits = np.array([1, 0, 2, 2, 0, 0, 40, 1])
    back_deposits = np.array([20, 20, 20, 20, 5, 5, 0, 12])
    flip, thin = decide(front, back, front_deposits, back_deposits, regions)
    assert list(flip) == [True, True, False, False, False, False, False, False]
    assert list(thin) == [False, False, False, False, True, True, False, False]
    assert 20 < MIN_DEPOSITS <= 40


def test_small_parts_the_photons_miss_are_probed():
    """Three 10 cm plates under a sun with 5 000 photons over a 4 m scene (a handful land on each): one faces the
    sun, one faces away from it (its back is lit), one lies inside a closed box. The probe bakes the second from
    behind and leaves the other two on their fronts; none is undecided."""
    small = {"albedo": 0.5, "emission": 0.0}
    up = quad_mesh("Up", (0, 0, 0), 0.05, 0.05, **small)
    down = quad_mesh("Down", (1, 0, 0), 0.05, 0.05, facing_up=False, **small)
    boxed = quad_mesh("Boxed", (-1, 0, 0), 0.05, 0.05, facing_up=False, **small)
    box = replace(box_mesh("Box", 0.2, inward=False, **small), bake=False)
    box = replace(box, positions=box.positions + (-1, 0, 0))
    ground = quad_mesh("Far", (0, 0, -3), 2.0, 2.0, bake=False, albedo=0.0, emission=0.0)  # black: no bounce
    scene = Scene([up, down, boxed, box, ground], [SunLight((0, 0, -1), 3.0)])
    with job_folder() as job_dir:
        sides = measure_sides(scene, TraceRules(seed=3, batch_photons=5000), 5000, [0, 1, 2], LocalPool(2, job_dir),
                              None, None)
    assert list(sides.flipped_m2[:3] > 0) == [False, True, False], sides.flipped_m2
    assert sides.flipped_m2[1] == pytest.approx(0.01)
    assert not sides.undecided_m2.any()


def test_a_wall_of_many_small_faces_is_flipped_whole_with_any_seed():
    """A 24 × 24 grid facing away from the sun (1152 triangles) with 20 000 photons: about 17 deposits per
    triangle, well under ``MIN_DEPOSITS``, so no triangle alone could be decided, yet the region is flipped whole
    for every seed."""
    grid = flipped(grid_plane("wall", 1.0, 24, **GREY))
    scene = Scene([grid], [SunLight((0, 0, -1), 3.0)])
    for seed in range(5):
        with job_folder() as job_dir:
            sides = measure_sides(scene, TraceRules(seed=seed, batch_photons=5000), 20_000, [0],
                                  LocalPool(2, job_dir), None, None)
        assert sides.flipped.all(), seed
        assert sides.flipped_m2[0] == pytest.approx(4.0)


# -- bakes --------------------------------------------------------------------------------------------------------

def closed_room(wall_flipped: bool) -> Scene:
    """A closed 2 m cube of six walls (separate objects, normals in) lit by a point light at its centre; the floor
    has planar UVs on 16² texels and, with ``wall_flipped``, its normals point out of the room."""
    room = box_mesh("room", 1.0, inward=True, **GREY)
    walls = []
    for k in range(6):
        tris = room.triangles[2 * k:2 * k + 2]
        walls.append(MeshObject(f"wall{k}", room.positions, tris, **GREY))
    floor = next(w for w in walls if np.allclose(w.corners[..., 2], -1.0))
    floor = planar(floor, 1.0, 16)
    if wall_flipped:
        floor = flipped(floor)
    others = [w for w in walls if not np.allclose(w.corners[..., 2], -1.0)]
    return Scene([floor, *others], [PointLight((0, 0, 0), 100.0)])


def test_a_wall_with_flipped_normals_bakes_as_if_they_were_right(seed):
    """With AUTO the flipped floor's map equals the correct floor's within the noise: the per-texel RMS of their
    difference is at most 1.3 × that between two seeds of the correct floor (equal for independent bakes of the
    same variance; over 256 texels the RMS's own relative spread is about 1/√512 = 4.4 %, so 1.3 is 6.8 of it).
    With FRONT the flipped floor is black."""
    settings = BakeSettings(photons=200_000, seed=seed, workers=2, denoiser="NONE", direct_samples=16,
                            gather_samples=64)
    right = [bake(closed_room(False), replace(settings, seed=s)).lightmaps[0] for s in (seed, seed + 1)]
    auto = bake(closed_room(True), settings)
    front = bake(closed_room(True), replace(settings, lit_side="FRONT"))
    ok = right[0].valid & right[1].valid & auto.lightmaps[0].valid
    a, b, c = (m.pixels[ok].astype(np.float64) for m in (right[0], right[1], auto.lightmaps[0]))
    noise = np.sqrt(((a - b) ** 2).mean())
    assert np.sqrt(((c - a) ** 2).mean()) <= 1.3 * noise, (np.sqrt(((c - a) ** 2).mean()), noise)
    assert abs(c.mean() / a.mean() - 1) < 3 * noise / a.mean() / np.sqrt(ok.sum())
    assert auto.stats.flipped_m2 == pytest.approx(4.0)
    assert any("'wall" in w and "back of some faces" in w for w in auto.warnings)
    assert front.lightmaps[0].pixels.max() == 0.0 and front.stats.flipped_m2 == 0.0


def test_a_one_sided_wall_lit_on_both_sides_keeps_its_front(seed):
    """A floor facing up, lit by a lamp above (its front) and far more brightly by a sun from below (its back):
    both sides are lit, so AUTO bakes the front, exactly as FRONT does."""
    floor = quad_mesh("floor", (0, 0, 0), 1.0, 1.0, **GREY, resolution=8)
    scene = Scene([floor], [PointLight((0, 0, 1), 20.0), SunLight((0, 0, 1), 30.0)])
    settings = BakeSettings(photons=50_000, seed=seed, workers=2)
    auto, front = bake(scene, settings), bake(scene, replace(settings, lit_side="FRONT"))
    assert auto.stats.flipped_m2 == 0.0
    assert np.array_equal(auto.lightmaps[0].pixels, front.lightmaps[0].pixels)
    assert auto.lightmaps[0].pixels.max() > 0


def test_a_board_facing_the_wall_behind_it_is_baked_from_behind(seed):
    """A 2 m board 2 cm in front of a wall, its normals towards the wall, the sun on its other side (the
    classroom's whiteboard): its front gets only the light the wall reflects in through the 2 cm slit round it
    (about 1 % of its back's), so it is baked from behind and holds the sun's E/π = 3/π in its middle, to the
    texels' noise."""
    wall = quad_mesh("wall", (0, 0, 0), 3.0, 3.0, **GREY, resolution=8)
    board = quad_mesh("board", (0, 0, 0.02), 1.0, 1.0, facing_up=False, **GREY, resolution=8)
    scene = Scene([wall, board], [SunLight((0, 0, -1), 3.0)])
    result = bake(scene, BakeSettings(photons=100_000, seed=seed, workers=2, denoiser="NONE"))
    board_map = result.lightmaps[1]
    assert result.stats.flipped_m2 == pytest.approx(4.0)
    middle = board_map.pixels[2:6, 2:6, 0].astype(np.float64)
    assert np.allclose(middle, 3.0 / np.pi, rtol=0.05), middle


def test_auto_and_front_give_the_same_maps_where_every_face_faces_its_light(seed):
    """The Cornell box (area light) and a floor under each kind of light: nothing is flipped, and the maps are
    bit for bit those of FRONT."""
    floor = quad_mesh("floor", (0, 0, 0), 1.0, 1.0, **GREY, resolution=8)
    scenes = [cornell_box_scene(),
              Scene([floor], [PointLight((0, 0, 1), 20.0), SpotLight((0.3, 0, 1), (0, 0, -1), 20.0, 0.6, 0.2),
                              AreaLight((-0.3, 0, 1), (1, 0, 0), (0, 1, 0), 20.0, "SQUARE", 0.2, 0.2), SunLight((0.1, 0, -1), 2.0)])]
    for scene in scenes:
        settings = BakeSettings(photons=40_000, seed=seed, workers=2, texels_per_unit=6.0, direct_samples=4,
                                gather_samples=16)
        auto, front = bake(scene, settings), bake(scene, replace(settings, lit_side="FRONT"))
        assert auto.stats.flipped_m2 == 0.0
        for a, b in zip(auto.lightmaps, front.lightmaps):
            assert np.array_equal(a.pixels, b.pixels), a.name
