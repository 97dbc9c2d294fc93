"""Unwrapping (xatlas, projection charts packed by xatlas, or the user's lightmap UVs): map sizes from texel density, forced and clamped sizes, chart
separation and padding, degenerate faces, clear errors for unusable input, and the guard that releases xatlas
only once its threads sleep."""

from __future__ import annotations

import os
import threading
import time

import numpy as np
import pytest

from analytic_scenes import MATERIAL, box_mesh, grid_plane, icosphere, quad_mesh
from photon_bake.engine.dilate import dilate
from photon_bake.engine.rasterize import rasterize
from photon_bake.engine.scene import MeshObject
from photon_bake.engine import unwrap as unwrap_module
from photon_bake.engine.object_map import Atlas
from photon_bake.engine.settings import UnwrapSettings
from photon_bake.engine.unwrap import unwrap, wait_until_asleep
from photon_bake.engine.validation import MIN_RESOLUTION

def cross2(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    return u[..., 0] * v[..., 1] - u[..., 1] * v[..., 0]


def uv_areas(uv: np.ndarray) -> np.ndarray:
    d = uv.astype(np.float64)
    return 0.5 * np.abs(cross2(d[:, 1] - d[:, 0], d[:, 2] - d[:, 0]))


def charts(uv: np.ndarray) -> np.ndarray:
    """(T,) chart label: triangles sharing a UV corner point belong to one chart."""
    _, corner = np.unique(uv.reshape(-1, 2), axis=0, return_inverse=True)
    corner = corner.reshape(-1, 3)
    parent = np.arange(corner.max() + 1)

    def root(i):
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    for a, b, c in corner:
        for other in (b, c):
            parent[root(other)] = root(a)
    return np.array([root(a) for a in corner[:, 0]])


def chart_masks(mesh: MeshObject, layout: Atlas) -> list[np.ndarray]:
    """(H, W) covered texels of each chart (triangles with UV area only: collapsed ones belong to no chart)."""
    keep = uv_areas(layout.uv) > 0
    label = charts(layout.uv[keep])
    masks = []
    for chart in np.unique(label):
        part = MeshObject("chart", mesh.positions, mesh.triangles[keep][label == chart], **MATERIAL)
        masks.append(rasterize(part, Atlas(layout.width, layout.height, layout.uv[keep][label == chart])).covered)
    return masks


def uv_coverage(layout: Atlas) -> np.ndarray:
    """(H, W) UV area of all triangles inside each texel, in texels² (a flat copy of the layout as the mesh)."""
    corners = np.concatenate([layout.uv * (layout.width, layout.height), np.zeros(layout.uv.shape[:2] + (1,))], -1)
    flat = MeshObject("flat", corners.reshape(-1, 3), np.arange(corners.size // 3).reshape(-1, 3), **MATERIAL)
    return rasterize(flat, layout).area_m2


def assert_valid(layout: Atlas, mesh: MeshObject) -> None:
    assert layout.uv.shape == (len(mesh.triangles), 3, 2) and layout.uv.dtype == np.float32
    assert layout.uv.min() >= 0.0 and layout.uv.max() <= 1.0
    assert layout.width >= MIN_RESOLUTION and layout.height >= MIN_RESOLUTION


def test_size_follows_texel_density():
    quad = quad_mesh("quad", (0, 0, 0), 0.5, 0.5, **MATERIAL)                  # 1 m²
    layout = unwrap(quad, UnwrapSettings(32, 1024))
    assert_valid(layout, quad)
    assert 32 <= layout.width <= 40 and 32 <= layout.height <= 40
    bigger = unwrap(quad_mesh("quad", (0, 0, 0), 1.0, 1.0, **MATERIAL), UnwrapSettings(32, 1024))  # 4 m²: twice as wide
    assert 64 <= bigger.width <= 72


def test_charts_keep_the_texel_density():
    box = box_mesh("box", 0.5, **MATERIAL)
    layout = unwrap(box, UnwrapSettings(20, 1024))
    texels = uv_areas(layout.uv) * layout.width * layout.height / box.triangle_areas()
    np.testing.assert_allclose(texels, 20.0**2, rtol=0.02)                      # per face, in its own order


@pytest.mark.parametrize("resolution", [17, 64, 200])
def test_forced_resolution_is_exact(resolution):
    sphere = icosphere("sphere", 1.0, 2, resolution=resolution, **MATERIAL)
    layout = unwrap(sphere, UnwrapSettings(3, 64))  # both ignored when forced
    assert (layout.width, layout.height) == (resolution, resolution)
    assert_valid(layout, sphere)
    extent = layout.uv.reshape(-1, 2).max(axis=0) - layout.uv.reshape(-1, 2).min(axis=0)
    assert extent.max() > 0.8                                                 # the charts use the map


def test_max_resolution_scales_the_charts_down():
    sphere = icosphere("sphere", 1.0, 2, **MATERIAL)
    free = unwrap(sphere, UnwrapSettings(64, 4096))
    assert max(free.width, free.height) > 128
    layout = unwrap(sphere, UnwrapSettings(64, 128))
    assert 100 <= max(layout.width, layout.height) <= 128
    assert_valid(layout, sphere)


def test_tiny_objects_get_the_minimum_size():
    layout = unwrap(quad_mesh("speck", (0, 0, 0), 0.005, 0.005, **MATERIAL), UnwrapSettings(32, 1024))
    assert (layout.width, layout.height) == (MIN_RESOLUTION, MIN_RESOLUTION)


def test_small_detailed_meshes_keep_every_face():
    tiny = grid_plane("Screw", 0.002, 20, **MATERIAL)                          # faces of 2e-8 m²
    layout = unwrap(tiny, UnwrapSettings(16000, 1024))
    assert (uv_areas(layout.uv) > 0).all()
    same = unwrap(grid_plane("Screw", 2.0, 20, **MATERIAL), UnwrapSettings(16, 1024))  # 1000 × larger, 1000 × coarser
    assert (layout.width, layout.height) == (same.width, same.height)


@pytest.mark.parametrize("mesh", [icosphere("sphere", 1.0, 2, **MATERIAL), box_mesh("box", 0.5, **MATERIAL),
                                  grid_plane("plane", 1.0, 6, **MATERIAL)], ids=["sphere", "box", "plane"])
@pytest.mark.parametrize("texels_per_metre, max_resolution", [(16, 1024), (64, 96)])
def test_charts_do_not_overlap_and_keep_their_padding(mesh, texels_per_metre, max_resolution):
    layout = unwrap(mesh, UnwrapSettings(texels_per_metre, max_resolution, 2))
    assert uv_coverage(layout).max() <= 1.0 + 1e-5                             # no UV overlap at all
    masks = chart_masks(mesh, layout)
    assert (np.sum(masks, axis=0) <= 1).all()                                  # no texel shared by two charts
    everything = np.any(masks, axis=0)
    for mask in masks:                                                         # dilating 2 texels stays clear
        grown = dilate(mask[..., None].astype(np.float32), mask, 2)[..., 0] > 0
        assert not (grown & everything & ~mask).any()


@pytest.mark.parametrize("padding", [1, 3, 4])
def test_every_padding_keeps_the_charts_apart(padding):
    """xatlas is asked for half the gutter (it pads both charts): grown by ``padding`` rings, a chart still
    touches no other chart, for odd and even paddings and a fitted size."""
    sphere = icosphere("sphere", 1.0, 2, **MATERIAL)
    layout = unwrap(sphere, UnwrapSettings(64, 96, padding))
    masks = chart_masks(sphere, layout)
    everything = np.any(masks, axis=0)
    for mask in masks:
        grown = dilate(mask[..., None].astype(np.float32), mask, padding)[..., 0] > 0
        assert not (grown & everything & ~mask).any()


@pytest.mark.parametrize("dense_faces", [unwrap_module.DENSE_FACES, 2], ids=["xatlas", "projection"])
def test_degenerate_triangles_get_a_point_inside_a_chart(monkeypatch, dense_faces):
    monkeypatch.setattr(unwrap_module, "DENSE_FACES", dense_faces)
    quad = quad_mesh("quad", (0, 0, 0), 0.5, 0.5, **MATERIAL)
    positions = np.vstack([quad.positions, [[0.5, 0.5, 0.0]]])
    triangles = np.vstack([quad.triangles, [[0, 0, 1], [1, 2, 4], [4, 4, 4]]])  # repeated index, collinear, point
    mesh = MeshObject("quad", positions, triangles, **MATERIAL)
    layout = unwrap(mesh, UnwrapSettings(32, 1024))
    assert_valid(layout, mesh)
    grid = rasterize(mesh, layout)
    assert grid.area_m2.sum() == pytest.approx(1.0, rel=1e-9)
    np.testing.assert_array_equal(uv_areas(layout.uv[2:]), 0.0)
    point = layout.uv[2:, 0].astype(np.float64)
    texel = np.floor(point * (layout.width, layout.height)).astype(int)
    assert grid.covered[texel[:, 1], texel[:, 0]].all()
    a, b, c = (layout.uv[:2, k, None].astype(np.float64) for k in range(3))   # inside one of the real faces
    det = cross2(b - a, c - a)
    s, t = cross2(point - a, c - a) / det, cross2(b - a, point - a) / det
    assert (((s > 0) & (t > 0) & (s + t < 1)).any(axis=0)).all()


def test_existing_uvs_are_used_and_sized_by_density():
    uv = np.array([[[0, 0], [0.5, 0], [0.5, 0.5]], [[0, 0], [0.5, 0.5], [0, 0.5]]], np.float32)
    quad = quad_mesh("quad", (0, 0, 0), 0.5, 0.5, lightmap_uv=uv, **MATERIAL)  # 1 m² on a quarter of the map
    layout = unwrap(quad, UnwrapSettings(32, 1024))
    np.testing.assert_array_equal(layout.uv, uv)
    assert (layout.width, layout.height) == (64, 64)
    assert unwrap(quad, UnwrapSettings(32, 40)).width == 40  # clamped to the maximum
    forced = quad_mesh("quad", (0, 0, 0), 0.5, 0.5, lightmap_uv=uv, resolution=100, **MATERIAL)
    assert (unwrap(forced, UnwrapSettings(32, 64)).width, unwrap(forced, UnwrapSettings(32, 64)).height) == (100, 100)


def test_refits_aim_along_the_line_through_the_last_two_packs():
    def side(scale):
        return 1500.0 * scale + 400.0                 # the charts grow with the scale, their padding does not

    assert side(unwrap_module._next_scale([(1.0, side(1.0)), (0.5, side(0.5))], 1000.0)) == pytest.approx(1000.0)
    flat = [(1.0, 1900.0), (0.5, 1900.0)]                                      # no usable line: a plain step
    assert unwrap_module._next_scale(flat, 1000.0) == pytest.approx(0.5 * 1000.0 / 1900.0)


def test_too_many_charts_for_a_forced_size_is_an_error(rng):
    corners = rng.random((300, 3, 3))
    mesh = MeshObject("Debris", corners.reshape(-1, 3), np.arange(900).reshape(-1, 3), resolution=16, **MATERIAL)
    with pytest.raises(ValueError, match="Debris.*charts do not fit"):
        unwrap(mesh, UnwrapSettings(32, 1024))


def test_xatlas_is_released_only_once_its_threads_sleep(monkeypatch, tmp_path):
    """The guard against xatlas's destructor deadlock: ``wait_until_asleep`` keeps polling while a thread runs,
    returns at its first look once it sleeps or has ended, and gives up after its timeout on one that never
    sleeps."""
    monkeypatch.setattr(unwrap_module, "_TASKS", str(tmp_path))  # a thread folder exists, as on Linux

    def wait_on(states, timeout_s=10.0):
        polls = []
        monkeypatch.setattr(unwrap_module, "_thread_state", lambda thread: polls.append(thread) or next(states))
        started = time.monotonic()
        wait_until_asleep({"123"}, timeout_s=timeout_s)
        return polls, time.monotonic() - started

    polls, _ = wait_on(iter(["R", "R", "R", "S"]))
    assert polls == ["123"] * 4
    polls, seconds = wait_on(iter([None]))  # ended: one look, no waiting
    assert polls == ["123"] and seconds < 5
    polls, seconds = wait_on(iter(lambda: "R", None), timeout_s=0.05)  # never sleeps: the timeout ends the wait
    assert seconds >= 0.05 and len(polls) > 1


@pytest.mark.skipif(not os.path.isdir("/proc/self/task"), reason="needs Linux's per-thread /proc entries")
def test_thread_states_are_read_from_the_kernel():
    release = threading.Event()
    thread = threading.Thread(target=release.wait)
    thread.start()
    native = str(thread.native_id)
    deadline = time.monotonic() + 10
    while unwrap_module._thread_state(native) != "S" and time.monotonic() < deadline:  # blocked in wait()
        time.sleep(0.001)
    assert unwrap_module._thread_state(native) == "S"
    release.set()
    thread.join()  # the kernel may list the thread for a moment after join returns
    while unwrap_module._thread_state(native) is not None and time.monotonic() < deadline:
        time.sleep(0.001)
    assert unwrap_module._thread_state(native) is None


@pytest.mark.skipif(not os.path.isdir("/proc/self/task"), reason="needs Linux's per-thread /proc entries")
def test_unwrapping_leaves_no_xatlas_threads_behind():
    before = set(os.listdir("/proc/self/task"))
    for _ in range(3):  # a forced size re-packs several atlases
        unwrap(icosphere("sphere", 1.0, 2, resolution=64, **MATERIAL), UnwrapSettings(10, 512))
    assert set(os.listdir("/proc/self/task")) - before == set()


@pytest.mark.parametrize("texels_per_metre, max_resolution", [(16, 1024), (64, 96)])
def test_dense_meshes_are_charted_by_projection_into_one_padded_map(monkeypatch, texels_per_metre,
                                                                    max_resolution):
    """Above DENSE_FACES faces a mesh is charted by projection and xatlas only packs the charts: every face keeps
    its UV area, the texel areas add up to the mesh area, and the padding guarantee holds."""
    monkeypatch.setattr(unwrap_module, "DENSE_FACES", 200)
    calls = []
    real = unwrap_module.projection_charts
    monkeypatch.setattr(unwrap_module, "projection_charts", lambda *args: calls.append(real(*args)) or calls[-1])
    sphere = icosphere("sphere", 1.0, 3, **MATERIAL)                        # 1280 faces
    layout = unwrap(sphere, UnwrapSettings(texels_per_metre, max_resolution, 2))
    assert len(calls) == 1 and calls[0].count >= 6                         # one chart per direction at least
    assert_valid(layout, sphere)
    assert (uv_areas(layout.uv) > 0).all()
    assert rasterize(sphere, layout).area_m2.sum() == pytest.approx(sphere.triangle_areas().sum(), rel=1e-9)
    test_charts_do_not_overlap_and_keep_their_padding(sphere, texels_per_metre, max_resolution)
