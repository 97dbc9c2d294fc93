"""Projection charts of dense meshes: compact cells, every face in one edge-connected chart with a positive UV
orientation and at most 1 / MIN_FACING of texel stretch, no chart that overlaps itself (a ramp that winds round
over itself is split, and without the split it would overlap), specks joined to their neighbours."""

from __future__ import annotations

import numpy as np
import pytest

from analytic_scenes import MATERIAL, icosphere
from photon_bake.engine import projection_charts as charts_module
from photon_bake.engine.projection_charts import MIN_FACING, projection_charts, spatial_cells


def signed_uv_areas(uv: np.ndarray) -> np.ndarray:
    e1, e2 = uv[:, 1] - uv[:, 0], uv[:, 2] - uv[:, 0]
    return 0.5 * (e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0])


def world_areas(positions: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    p = positions[triangles]
    return 0.5 * np.linalg.norm(np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]), axis=1)


def overlapping_charts(uv: np.ndarray, chart: np.ndarray, rng, points_per_face: int = 8) -> set[int]:
    """Charts in which a random point of one face lies inside another face of the chart (brute force, per chart:
    independent of the module's own grid test)."""
    found = set()
    for c in np.unique(chart[chart >= 0]):
        tri = uv[chart == c]
        a, b = rng.random((2, len(tri), points_per_face))
        flip = a + b > 1
        a[flip], b[flip] = 1 - a[flip], 1 - b[flip]
        points = (tri[:, None, 0] + a[..., None] * (tri[:, None, 1] - tri[:, None, 0])
                  + b[..., None] * (tri[:, None, 2] - tri[:, None, 0])).reshape(-1, 2)
        owner = np.repeat(np.arange(len(tri)), points_per_face)
        inside = np.ones((len(points), len(tri)), bool)
        for i in range(3):
            p, q = tri[:, i], tri[:, (i + 1) % 3]
            edge = ((q[:, 0] - p[:, 0]) * (points[:, 1, None] - p[:, 1])
                    - (q[:, 1] - p[:, 1]) * (points[:, 0, None] - p[:, 0]))
            inside &= edge > 1e-12
        inside[np.arange(len(points)), owner] = False
        if inside.any():
            found.add(int(c))
    return found


def winding_ramp(turns: float = 1.5, steps: int = 90, rings: int = 4):
    """A ramp round the z axis between radii 1 and 2 m, climbing 0.1 m a turn: its faces all face up (within
    3°), so one chart projected along z would lay the ramp's turns on top of each other."""
    theta = np.linspace(0.0, 2 * np.pi * turns, steps + 1)
    radius = np.linspace(1.0, 2.0, rings + 1)
    t, r = np.meshgrid(theta, radius, indexing="ij")
    positions = np.stack([r * np.cos(t), r * np.sin(t), 0.1 * t / (2 * np.pi)], axis=-1).reshape(-1, 3)
    index = np.arange(positions.shape[0]).reshape(steps + 1, rings + 1)
    a, b, c, d = index[:-1, :-1], index[:-1, 1:], index[1:, 1:], index[1:, :-1]
    triangles = np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3), np.stack([a, c, d], -1).reshape(-1, 3)])
    return positions, triangles


def test_spatial_cells_hold_every_face_once_in_compact_cells(rng):
    centroids = rng.random((1000, 3)) * (4.0, 1.0, 1.0)                     # a 4 m × 1 m × 1 m slab of faces
    cells = spatial_cells(centroids, 300)
    assert len(cells) == 4 and all(len(cell) <= 300 for cell in cells)
    np.testing.assert_array_equal(np.sort(np.concatenate(cells)), np.arange(1000))
    spans = sorted((centroids[cell, 0].min(), centroids[cell, 0].max()) for cell in cells)
    assert all(a[1] <= b[0] for a, b in zip(spans, spans[1:]))              # cut across the long side: 4 slices


@pytest.fixture
def bumpy_sphere(rng):
    """A 5120-face sphere of radius 1 m with 2 % radial noise, as a scan has, and three faces of zero area."""
    sphere = icosphere("scan", 1.0, 4, inward=False, **MATERIAL)
    positions = sphere.positions * (1 + 0.02 * rng.standard_normal((len(sphere.positions), 1)))
    degenerate = np.array([[0, 0, 1], [2, 2, 2], [3, 4, 4]])
    return positions, np.vstack([sphere.triangles, degenerate])


def test_every_face_lies_in_one_connected_chart_facing_its_projection(bumpy_sphere, monkeypatch):
    monkeypatch.setattr(charts_module, "CELL_FACES", 600)
    positions, triangles = bumpy_sphere
    result = projection_charts(positions, triangles)
    solid = world_areas(positions, triangles) > 0
    np.testing.assert_array_equal(result.chart >= 0, solid)                 # zero-area faces: in no chart
    assert set(result.chart[solid]) == set(range(result.count))
    area = signed_uv_areas(result.uv[solid])
    assert (area >= MIN_FACING * world_areas(positions, triangles)[solid] * (1 - 1e-9)).all()
    assert (area <= world_areas(positions, triangles)[solid] * (1 + 1e-9)).all()
    # each chart is one edge-connected piece: its faces' components under the chart's own links
    first, second, _ = charts_module._shared_edges(triangles)
    own = charts_module._components(np.where(solid, result.chart, -1), first, second)
    assert len(np.unique(own[solid])) == result.count
    sizes = np.bincount(result.chart[solid])
    assert sizes.max() <= 600 and result.count < 60                         # cells bound them; noise does not shred


def test_specks_of_noise_join_their_neighbours(bumpy_sphere, monkeypatch):
    positions, triangles = bumpy_sphere
    joined = projection_charts(positions, triangles)
    monkeypatch.setattr(charts_module, "MIN_CHART_FACES", 0)
    separate = projection_charts(positions, triangles)
    small = lambda result: int((np.bincount(result.chart[result.chart >= 0]) < 16).sum())  # noqa: E731
    assert small(separate) > 0 and small(joined) < small(separate)


def test_a_ramp_that_winds_over_itself_is_split_into_charts_that_do_not_overlap(rng, monkeypatch):
    positions, triangles = winding_ramp()
    monkeypatch.setattr(charts_module, "CELL_FACES", len(triangles))        # one cell: only the fold test splits
    result = projection_charts(positions, triangles)
    assert result.count > 1
    assert overlapping_charts(result.uv, result.chart, rng) == set()
    monkeypatch.setattr(charts_module, "_folded", lambda uv, chart, rim: np.zeros(len(chart), bool))
    unchecked = projection_charts(positions, triangles)
    assert unchecked.count == 1 and overlapping_charts(unchecked.uv, unchecked.chart, rng) == {0}


def test_a_fan_of_slivers_is_charted_without_overlap(rng):
    """A shallow cone of 3000 slivers round its tip (as a cylinder's cap is often cut, raised so that its chart
    is not flat): boxes far larger than the faces, which the fold test's grid must bin without overlap going
    unseen."""
    angle = np.linspace(0.0, 2 * np.pi, 3001)[:-1]
    positions = np.vstack([[0.0, 0.0, 0.2], np.stack([np.cos(angle), np.sin(angle), np.zeros(3000)], axis=1)])
    rim = np.arange(1, 3001)
    triangles = np.stack([np.zeros(3000, np.int64), rim, np.roll(rim, -1)], axis=1)
    result = projection_charts(positions, triangles)
    assert (result.chart >= 0).all()
    assert overlapping_charts(result.uv, result.chart, rng, points_per_face=2) == set()
    area = signed_uv_areas(result.uv)
    assert (area > 0.9 * world_areas(positions, triangles)).all()          # the cone's slope: cos 11°
