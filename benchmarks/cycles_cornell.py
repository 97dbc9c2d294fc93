"""The Cornell box baked by photon_bake at the panel's defaults against converged Cycles in the same lightmap UVs,
with its emissive quad and with a Blender area light in its stead, in the ``bpy`` module.

The box is built as ``make demo`` builds it (``tools/demo.py``: the published geometry, an emissive quad just below
the ceiling with radiance (17, 12, 4) W/(m²·sr), one-sided). The area-light scene replaces the quad by a
rectangular area light of the same size, place and radiance (Blender's L = P / (π·A)). For each scene:
photon_bake lays out the UVs (a quick bake that writes the lightmap UV layer), then bakes twice at the defaults
(seeds 1, 2; ``unwrap='EXISTING'``); Cycles (``cycles_classroom.CYCLES``: full diffuse GI, nothing clamped or
denoised, CPU) bakes the reference twice at ``--reference-samples`` (seeds 1, 2) and once at ``PROBE_SAMPLES``.
Both give E/π per texel. The layout is the benchmark's Cornell box (``bench.py``: 200 texels/m, at most 256²), at
the engine's default photons and samples; ``--texels-per-unit`` changes it.

Compared texels: those photon_bake baked (valid, not filled) from wholly open surface in both seeds, with
Cycles' reference not 0 there; the texels at the blocks' contact with the floor, partly buried, are left out
(photon_bake averages a texel's open part, Cycles the whole texel, by design: README, Methods). The same figures
over the interior texels alone (their 8 neighbours covered) are printed beside. Figures:

* relative RMSE (RMS over texels and RGB, over the mean) of each photon_bake bake against the mean of the two
  reference bakes, the reference's own noise ((R1 − R2)²/4 per texel) taken out in quadrature;
* every object's mean (photon_bake's two seeds against the reference's two) as a ratio;
* the seconds Cycles needs for photon_bake's error: Cycles is unbiased and samples no adaptively, so its error at
  N samples is its noise, (RMS of R1 − R2 / √2) · √(N_ref / N), and its seconds are a fixed cost plus a cost per
  sample, both from the probe and the reference bakes; the ratio of photon_bake's seconds (extract and bake, the
  slower seed) to those.

The last line printed is JSON. Usage: ``.venv/bin/python benchmarks/cycles_cornell.py [--reference-samples N]``
(about 16 min on the 2-core VM, most of it the four 1024-sample Cycles bakes).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import pathlib
import sys
import tempfile
import time

import numpy as np

REPO = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "benchmarks"))
sys.path.insert(0, str(REPO / "tools"))

PROBE_SAMPLES = 16
"""Cycles' samples of the bake that measures its fixed cost per bake (scene sync, image writes)."""
TARGET_RMSE, TARGET_MEANS, TARGET_TIME_SHARE = 0.015, 0.005, 0.03
"""The issue's targets: relative RMSE ≤ 1.5 %, every object's mean within 0.5 %, in at most 0.03 of the time
Cycles needs for that error."""
SEEDS = (1, 2)
LIGHT_CROSSINGS = 8
"""Transparent bounces Cycles allows in the area-light scene: the times a path may pass through the light."""


def replace_quad_by_area_light() -> None:
    """Remove the emissive quad ``light`` and put a rectangular area light of its size, place and radiance there,
    emitting down (−Z)."""
    import bpy

    import cornell_box as cb

    quad = bpy.data.objects["light"]
    corners = cb.quads("light").reshape(-1, 3)
    low, high = corners.min(axis=0), corners.max(axis=0)
    bpy.data.objects.remove(quad)
    radiance = np.array(cb.LIGHT_RADIANCE, np.float64)
    data = bpy.data.lights.new("light", 'AREA')
    data.shape = 'RECTANGLE'
    data.size, data.size_y = float(high[0] - low[0]), float(high[1] - low[1])
    area = data.size * data.size_y
    data.energy = float(radiance.max() * math.pi * area)  # L = P / (π·A) for Blender's area lights
    data.color = tuple(float(c) for c in radiance / radiance.max())
    light = bpy.data.objects.new("light", data)
    light.location = tuple(float(c) for c in (low + high) / 2)
    bpy.context.scene.collection.objects.link(light)


def photon_bake_bakes(texels_per_unit: float, max_resolution: int) -> list:
    """Two bakes of the current scene at the defaults but the layout: [(Lightmaps by object, seconds)]."""
    import bpy
    from photon_bake.blender.assign import assign
    from photon_bake.blender.extract import extract
    from photon_bake.engine.bake import bake
    from photon_bake.engine.settings import BakeSettings

    s = bpy.context.scene.photon_bake
    defaults = BakeSettings()
    s.apply_materials = False  # Cycles bakes the scene's own materials
    s.texels_per_unit, s.max_resolution = texels_per_unit, max_resolution
    s.gather, s.photons = 'NONE', 100_000  # the layout: this bake writes the UV layer the others use
    extracted = extract(bpy.context)
    assign(bpy.context, extracted, bake(extracted.scene, extracted.settings))
    s.unwrap, s.gather, s.photons = 'EXISTING', defaults.gather, defaults.photons
    out = []
    for seed in SEEDS:
        s.seed = seed
        start = time.perf_counter()
        extracted = extract(bpy.context)
        result = bake(extracted.scene, extracted.settings)
        out.append(({lm.name: lm for lm in result.lightmaps}, time.perf_counter() - start))
    return out


def rmse(values: np.ndarray, reference: np.ndarray, reference_variance: np.ndarray) -> float:
    """Relative RMSE of ``values`` against ``reference`` (n, 3), the reference's noise (its per-texel variance
    ``reference_variance``) taken out in quadrature."""
    square = float(np.mean((values - reference) ** 2)) - float(np.mean(reference_variance))
    return math.sqrt(max(square, 0.0)) / float(np.mean(reference))


def cycles_seconds_for(error: float, noise: float, reference: list, probe: tuple) -> float:
    """Seconds Cycles needs for ``error``, from one reference bake's relative ``noise`` per texel, the reference
    bakes [(maps, seconds, samples)] and the probe bake (maps, seconds, samples)."""
    samples = reference[0][2]
    seconds = float(np.mean([run[1] for run in reference]))
    per_sample = (seconds - probe[1]) / (samples - probe[2])
    needed = samples * (noise / error) ** 2
    return probe[1] + per_sample * (needed - probe[2])


def compare(name: str, photon: list, reference: list, probe: tuple) -> dict:
    """Prints and returns the figures of one scene."""
    from cycles_classroom import interior

    rows, pooled = [], {key: {"p": [], "r1": [], "r2": []} for key in ("open", "interior")}
    for obj, first in photon[0][0].items():
        second = photon[1][0][obj]
        r1, r2 = reference[0][0][obj], reference[1][0][obj]
        open_ = first.valid & second.valid & (first.open_fraction >= 1) & (second.open_fraction >= 1)
        open_ &= (r1 + r2).sum(axis=2) > 0
        for key, mask in (("open", open_), ("interior", open_ & interior(first.covered))):
            pooled[key]["p"].append(np.stack([first.pixels[mask], second.pixels[mask]]).astype(np.float64))
            pooled[key]["r1"].append(r1[mask])
            pooled[key]["r2"].append(r2[mask])
        if open_.any():
            p_mean = float((first.pixels[open_].sum() + second.pixels[open_].sum()) / 2)
            rows.append((obj, int(open_.sum()), p_mean / float((r1[open_].sum() + r2[open_].sum()) / 2)))
    figures = {"objects": {obj: {"texels": n, "means_ratio": ratio} for obj, n, ratio in rows}}
    for key, parts in pooled.items():
        p = np.concatenate(parts["p"], axis=1)
        r1, r2 = np.concatenate(parts["r1"]), np.concatenate(parts["r2"])
        ref, var = (r1 + r2) / 2, (r1 - r2) ** 2 / 4
        errors = [rmse(p[i], ref, var) for i in range(2)]
        noise = float(np.sqrt(np.mean((r1 - r2) ** 2) / 2) / np.mean(ref))
        figures[key] = {"texels": int(len(ref)), "rmse": errors, "reference_noise": noise,
                        "cycles_seconds_for_error": cycles_seconds_for(max(errors), noise, reference, probe)}
    seconds = max(run[1] for run in photon)
    share = seconds / figures["open"]["cycles_seconds_for_error"]
    worst = max(rows, key=lambda row: abs(row[2] - 1))
    within = sum(abs(row[2] - 1) <= TARGET_MEANS for row in rows)
    figures.update(photon_seconds=[run[1] for run in photon], time_share=share,
                   reference_seconds=[run[1] for run in reference], probe_seconds=probe[1])
    o, i = figures["open"], figures["interior"]
    print(f"== Cornell box, {name}: photon_bake at the defaults ({seconds:.1f} s) against Cycles at "
          f"{reference[0][2]} samples ({reference[0][1]:.1f} s)")
    print(f"  texels     {o['texels']:,} wholly open ({i['texels']:,} of them interior); the reference's own noise "
          f"{o['reference_noise'] * 100:.2f} % per texel")
    print(f"  RMSE       {o['rmse'][0] * 100:.2f} % and {o['rmse'][1] * 100:.2f} % (interior {i['rmse'][0] * 100:.2f} "
          f"% and {i['rmse'][1] * 100:.2f} %), the reference's noise taken out")
    print(f"  Cycles     {PROBE_SAMPLES} samples in {probe[1]:.1f} s; one reference bake's noise is its error")
    print(f"  time       Cycles needs {o['cycles_seconds_for_error']:.1f} s for {max(o['rmse']) * 100:.2f} %: "
          f"photon_bake takes {share:.3f} of that")
    print("  means      " + ", ".join(f"{obj} {ratio:.4f}" for obj, _, ratio in rows))
    met = (max(o["rmse"]) <= TARGET_RMSE, within == len(rows), share <= TARGET_TIME_SHARE)
    print(f"  targets    RMSE ≤ {TARGET_RMSE * 100:.1f} %: {'met' if met[0] else 'NOT met'}; means within "
          f"{TARGET_MEANS * 100:.1f} %: {within} of {len(rows)} (worst {worst[0]} {worst[2]:.4f}): "
          f"{'met' if met[1] else 'NOT met'}; ≤ {TARGET_TIME_SHARE} of Cycles' time: "
          f"{'met' if met[2] else 'NOT met'}", flush=True)
    return figures


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--reference-samples", type=int, default=1024)
    parser.add_argument("--texels-per-unit", type=float, default=200.0)
    parser.add_argument("--max-resolution", type=int, default=256)
    parser.add_argument("--scenes", default="emissive,area", help="which of emissive,area to bake")
    args = parser.parse_args(argv)
    os.environ.setdefault("BLENDER_USER_RESOURCES", tempfile.mkdtemp(prefix="photon_bake_bench_user_"))
    try:
        import bpy
    except ImportError:
        print(f"error: this comparison needs the bpy module; {sys.executable} has none (use .venv)", file=sys.stderr)
        return 1
    from cycles_classroom import cycles_maps, prepare_cycles
    from demo import build_cornell_box, enable_addon

    enable_addon()
    figures = {}
    for name in args.scenes.split(","):
        bpy.ops.wm.read_homefile(use_empty=True)
        build_cornell_box()
        if name == "area":
            replace_quad_by_area_light()
        photon = photon_bake_bakes(args.texels_per_unit, args.max_resolution)
        uv_layer = bpy.context.scene.photon_bake.uv_layer
        sizes = {obj: (lm.width, lm.height) for obj, lm in photon[0][0].items()}
        images = prepare_cycles(sizes, args.reference_samples)
        if name == "area":
            # Cycles lets a path pass through a light it meets, counting that as a transparent bounce, and the
            # comparison's settings allow none: the path would end there, as if the light were an opaque black
            # sheet hiding the ceiling behind it from the box's reflected light (0.7 % less on every object).
            # photon_bake's lights are not geometry; Blender's default is 8 transparent bounces
            bpy.context.scene.cycles.transparent_max_bounces = LIGHT_CROSSINGS
        reference = []
        for seed in SEEDS:
            maps, seconds, _ = cycles_maps(images, seed, uv_layer)
            reference.append((maps, seconds, args.reference_samples))
        bpy.context.scene.cycles.samples = PROBE_SAMPLES
        probe = (*cycles_maps(images, 3, uv_layer)[:2], PROBE_SAMPLES)
        figures[name] = compare({"emissive": "emissive quad", "area": "area light"}[name], photon, reference, probe)
    print(json.dumps(figures))
    return 0


if __name__ == "__main__":
    sys.exit(main())
