"""The post-passes through whole bakes: the denoised maps against references the test computes (the exact
irradiance, or the same scene with many times the samples, undenoised), every chart's light kept through
denoising and stitching, UV seams stitched on a smooth sphere, and Refine, which re-runs the post-passes on a
kept raw bake without tracing."""

from __future__ import annotations

import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from analytic_scenes import planar_uv, point_light_texel_means, quad_mesh, texel_centres
from photon_bake.engine import workers
from photon_bake.engine.bake import bake, refine
from photon_bake.engine.post.flux import chart_flux
from photon_bake.engine.post.oidn import oidn_available
from photon_bake.engine.post.stitch import find_seams, seam_mismatch
from photon_bake.engine.scene import MeshObject, PointLight, Scene
from photon_bake.engine.settings import BakeSettings

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tools"))
from cornell_box import cornell_box_scene  # noqa: E402


def relative_rmse(value: np.ndarray, reference: np.ndarray, where: np.ndarray) -> float:
    """RMS of (value − reference) over ``where`` and the channels, over the mean of the reference there."""
    diff = (value - reference)[where]
    return float(np.sqrt(np.mean(diff ** 2)) / np.mean(reference[where]))


def sphere_light_over_a_plane(seed: int, denoiser: str) -> tuple[float, float]:
    """(raw, denoised) relative RMSE against the exact map of a black plane under a sphere light: only direct
    light, whose exact texel means are known (a sphere fully above the plane lights it as a point at its centre
    would); the raw map's noise comes from the light samples over the sphere, 16 per texel (4 from each of 4
    points: a point's own samples give its variance, ``gather.point_variance``)."""
    half, res, height, power = 2.0, 96, 1.0, 100.0
    plane = quad_mesh("plane", (0, 0, 0), half, half, albedo=0.0, emission=0.0, resolution=res)
    plane = replace(plane, lightmap_uv=planar_uv(plane, half))
    scene = Scene([plane], [PointLight((0, 0, height), power, radius_m=0.5)])
    result = bake(scene, BakeSettings(photons=20_000, seed=seed, workers=2, direct_samples=16, gather_samples=32,
                                      denoiser=denoiser))
    raw = result.raw[0]
    exact = np.repeat((point_light_texel_means(power, height, half, res) / np.pi)[..., None], 3, -1)
    x, y = texel_centres(res, half)
    inside = (np.hypot(x, y) < 1.8) & raw.valid
    return (relative_rmse(raw.direct + raw.indirect, exact, inside),
            relative_rmse(result.lightmaps[0].pixels, exact, inside))


def test_denoising_a_sphere_light_over_a_plane_comes_twice_as_close_to_the_exact_map(seed):
    # measured: 1.42 % raw, 0.45 % denoised (0.32; another seed gives 0.28), with the direct light's 5 × 5
    # patches (3 × 3 gave 0.43: over a 3 × 3 patch the light's falloff, up to 6 % a texel, looks like an edge)
    before, after = sphere_light_over_a_plane(seed, "NLM")
    assert before > 0.01  # the raw map is noisy enough for the ratio to mean something
    assert after <= before / 3, (before, after)


@pytest.mark.skipif(not oidn_available(), reason="the module pyoidn is not installed "
                                                   "(pip install -r requirements/oidn.txt)")
def test_oidn_in_a_bake_comes_twice_as_close_to_the_exact_map(seed):
    # OIDN, in the post workers, knows no variance: the bound is that it takes out half the raw map's error
    # (measured: 1.42 % raw, 0.57 % denoised)
    before, after = sphere_light_over_a_plane(seed, "OIDN")
    assert after <= before / 2, (before, after)


@pytest.mark.slow
def test_denoising_the_cornell_box_comes_twice_as_close_to_a_converged_bake(seed):
    # the reference: 16 times the samples and 10 times the photons of the raw bake, not denoised; its own
    # noise (about 1/4 of the raw's) adds at most 3 % of the raw's error to the comparison. Measured: 8.8 % raw,
    # 4.2 % denoised (0.48). The walls are 22 texels wide, so the 2-texel rings along the charts' borders,
    # where a window holds half its neighbours or fewer, are 46 % of the texels and hold two thirds of what is
    # left; the bound is a half, which a bake without the denoiser (1.0) fails. A third holds at 100 texels/m
    # (below)
    low = BakeSettings(photons=300_000, seed=seed, workers=2, texels_per_unit=40, direct_samples=16,
                       gather_samples=32)
    before, after = cornell_errors(low, replace(low, photons=3_000_000, seed=seed + 1, direct_samples=256,
                                                gather_samples=512, denoiser="NONE"))
    assert after <= before / 2, (before, after)


@pytest.mark.slow
def test_denoising_the_cornell_box_at_100_texels_a_metre_comes_three_times_as_close(seed):
    # walls of 55 texels, where the 2-texel border rings are 22 % of the texels (46 % at 40 texels/m). The
    # references: 10 times the photons and 16 times the samples, two seeds, whose mean's own noise is taken
    # out. Measured: 7.5 % raw, 2.2 % denoised (0.29)
    low = BakeSettings(photons=1_875_000, seed=seed, workers=2, texels_per_unit=100, direct_samples=16,
                       gather_samples=32)
    reference = replace(low, photons=18_750_000, direct_samples=256, gather_samples=512, denoiser="NONE")
    before, after = cornell_errors(low, replace(reference, seed=seed + 1), replace(reference, seed=seed + 2))
    assert after <= before / 3, (before, after)


@pytest.mark.slow
def test_denoising_never_makes_the_cornell_box_at_its_default_density_worse(seed):
    # 20 texels/m gives the box's walls 13 texels: a 7×7 window spans half a wall, so a filter that took the
    # light's change over a texel for noise blurs its gradients (variances from the spread of a texel's
    # points did: 4.5 % raw, 7.4 % denoised, before slivers had points of their own; from a point's own samples:
    # 4.9 % raw, 3.9 % denoised). The reference has 16 times the samples and twice the photons
    before, after = cornell_errors(BakeSettings(seed=seed, workers=2),
                                   BakeSettings(seed=seed + 1, workers=2, photons=16_000_000, direct_samples=512,
                                                gather_samples=2048, denoiser="NONE"))
    assert after <= before, (before, after)


def cornell_errors(settings: BakeSettings, *reference_settings: BakeSettings) -> tuple[float, float]:
    """(raw, denoised) relative RMSE of the Cornell box baked with ``settings`` against the mean of bakes with
    ``reference_settings``, over the texels valid in all and wholly open (a partly buried texel's value is that
    of its open part, which the references measure with other points). Given two references (other seeds),
    their mean's own noise, estimated from their difference (its square over 4 per texel), is taken out of both
    errors."""
    scene = cornell_box_scene()
    result, references = bake(scene, settings), [bake(scene, r) for r in reference_settings]
    squares = {"raw": 0.0, "denoised": 0.0}
    total, count = 0.0, 0
    for k, (lm, raw) in enumerate(zip(result.lightmaps, result.raw)):
        refs = [ref.lightmaps[k] for ref in references]
        where = raw.valid & (raw.open_fraction == 1)
        for ref in refs:
            where &= ref.valid
        mean = sum(ref.pixels for ref in refs) / len(refs)
        own = float(((refs[0].pixels - refs[1].pixels)[where] ** 2).sum()) / 4 if len(refs) == 2 else 0.0
        squares["raw"] += float((((raw.direct + raw.indirect) - mean)[where] ** 2).sum()) - own
        squares["denoised"] += float(((lm.pixels - mean)[where] ** 2).sum()) - own
        total += float(mean[where].sum())
        count += 3 * int(where.sum())
    mean_light = total / count
    return (np.sqrt(squares["raw"] / count) / mean_light, np.sqrt(max(squares["denoised"], 0.0) / count) / mean_light)


@pytest.mark.parametrize("denoiser", ["NLM", pytest.param("OIDN", marks=pytest.mark.skipif(
    not oidn_available(), reason="the module pyoidn is not installed (pip install -r requirements/oidn.txt)"))])
def test_every_charts_light_is_kept_through_denoising_and_stitching(seed, denoiser):
    sphere = smooth_uv_sphere("ball", 0.5, 32, 16)
    floor = quad_mesh("floor", (0, 0, -0.6), 2, 2, albedo=0.6, emission=0.0)
    scene = Scene([sphere, floor], [PointLight((1.0, 0.5, 1.5), 200.0, radius_m=0.1)])
    result = bake(scene, BakeSettings(photons=200_000, seed=seed, workers=2, texels_per_unit=40,
                                      direct_samples=8, gather_samples=32, denoiser=denoiser))
    for lm, raw in zip(result.lightmaps, result.raw):
        want = chart_flux(raw.direct + raw.indirect, raw.open_area_m2, raw.chart, raw.valid)
        denoised = chart_flux(lm.direct + lm.indirect, raw.open_area_m2, raw.chart, raw.valid)
        stitched = chart_flux(lm.pixels, raw.open_area_m2, raw.chart, raw.valid)
        np.testing.assert_allclose(denoised, want, rtol=1e-6, atol=1e-9 * want.max())
        np.testing.assert_allclose(stitched, want, rtol=1e-6, atol=1e-9 * want.max())


def smooth_uv_sphere(name: str, radius: float, segments: int, rings: int) -> MeshObject:
    """A UV sphere with smooth shading normals (the normalised positions)."""
    theta = np.linspace(0, np.pi, rings + 1)
    phi = np.linspace(0, 2 * np.pi, segments + 1)
    t, p = np.meshgrid(theta, phi, indexing="ij")
    unit = np.stack([np.sin(t) * np.cos(p), np.sin(t) * np.sin(p), np.cos(t)], -1).reshape(-1, 3)
    index = np.arange((rings + 1) * (segments + 1)).reshape(rings + 1, segments + 1)
    a, b, c, d = index[:-1, :-1], index[:-1, 1:], index[1:, 1:], index[1:, :-1]
    triangles = np.concatenate([np.stack([a, d, c], -1).reshape(-1, 3), np.stack([a, c, b], -1).reshape(-1, 3)])
    corners = unit[triangles]
    area = np.linalg.norm(np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0]), axis=1)
    triangles = triangles[area > 1e-12]
    return MeshObject(name, unit * radius, triangles, albedo=0.7, emission=0.0,
                      corner_normals=unit[triangles])


def test_a_smooth_spheres_seams_agree_after_stitching(seed):
    sphere = smooth_uv_sphere("ball", 0.5, 48, 24)
    scene = Scene([sphere], [PointLight((1.0, 0.5, 1.5), 200.0)])
    settings = BakeSettings(photons=100_000, seed=seed, workers=2, texels_per_unit=100, gather="DIRECT",
                            direct_samples=16)
    stitched = bake(scene, settings)
    plain = refine(list(stitched.raw), replace(settings, stitch_seams=False).post)
    raw = stitched.raw[0]
    seams = find_seams(raw.uv, raw.corners_m.astype(np.float64), raw.corner_normals, raw.width, raw.height)
    assert seams.count > 50
    before = seam_mismatch(plain.lightmaps[0].pixels, seams)
    after = seam_mismatch(stitched.lightmaps[0].pixels, seams)
    assert after <= 0.01 and after < before, (before, after)


def test_stitching_leaves_parts_smaller_than_their_seams_need_as_they_are(seed):
    # 24 smooth balls of 3 cm radius in one mesh at 20 texels/m: 144 charts of about 4 texels, each ball under a
    # texel and a half across, as a chair's rubber feet in the classroom. Their seams cannot agree without giving
    # up the texels' own light: stitching them all moved the valid texels by 64 % RMS (the classroom's chair
    # frames went from 18 % to 170 % per-texel error); now they are left as they are (measured: 0)
    ball = smooth_uv_sphere("ball", 0.03, 16, 8)
    offsets = [np.array([0.2 * (i % 6), 0.2 * (i // 6), 0.0]) for i in range(24)]
    balls = MeshObject("balls", np.concatenate([ball.positions + o for o in offsets]),
                       np.concatenate([ball.triangles + i * len(ball.positions) for i in range(24)]),
                       albedo=0.7, emission=0.0, corner_normals=np.concatenate([ball.corner_normals] * 24))
    settings = BakeSettings(photons=100_000, seed=seed, workers=2, gather="DIRECT", direct_samples=16,
                            denoiser="NONE")
    stitched = bake(Scene([balls], [PointLight((0.5, 0.3, 1.0), 50.0)]), settings)
    plain = refine(list(stitched.raw), replace(settings, stitch_seams=False).post)
    raw = stitched.raw[0]
    assert raw.chart.max() > 100  # many charts of a few texels
    assert relative_rmse(stitched.lightmaps[0].pixels, plain.lightmaps[0].pixels, raw.valid) <= 0.05


def test_refine_gives_the_maps_of_a_bake_with_its_settings_and_traces_nothing(seed, monkeypatch):
    sphere = smooth_uv_sphere("ball", 0.5, 24, 12)
    floor = quad_mesh("floor", (0, 0, -0.6), 2, 2, albedo=0.6, emission=0.0)
    scene = Scene([sphere, floor], [PointLight((1.0, 0.5, 1.5), 200.0, radius_m=0.1)])
    first = BakeSettings(photons=100_000, seed=seed, workers=2, texels_per_unit=30, direct_samples=8,
                         gather_samples=32)
    second = replace(first, denoise_strength=2.5, stitch_seams=False)
    baked, wanted = bake(scene, first), bake(scene, second)

    def must_not_run(*args, **kwargs):
        raise AssertionError("Refine traced")

    for name in ("trace_in_workers", "gather_in_workers", "unwrap_in_workers"):
        monkeypatch.setattr(workers, name, must_not_run)
    refined = refine(list(baked.raw), second.post, workers=2)
    assert refined.stats.photons == 0 and refined.stats.rays == {}
    for got, want, old in zip(refined.lightmaps, wanted.lightmaps, baked.lightmaps):
        np.testing.assert_array_equal(got.pixels, want.pixels)
        assert not np.array_equal(got.pixels, old.pixels)
