"""The Japanese classroom baked by photon_bake and by Cycles into the same lightmap UVs, in the ``bpy`` module.

The classroom GLB is imported with Blender's glTF importer (the 221 m ground quad ``Floor_035``, which is the
room's floor too, cut down to the other objects' x, y bounding box and 1 m around: ``cut_ground``; a constant sky
of (0.3, 0.35, 0.45) as the world, as ``bench.py`` bakes it). photon_bake bakes first
(extract, bake, assign; a quick pure-histogram bake at 10 texels/m) so the lightmap UV layer exists; then, in
turn, photon_bake at its default settings with ``unwrap='EXISTING'`` and Cycles (DIFFUSE, pass filter DIRECT +
INDIRECT, no COLOR, 16 samples, CPU, no denoising, 64 diffuse bounces, no caustics) into float images of each
map's size, each twice with two seeds; then Cycles twice more at ``--reference-samples`` (128), the reference
for the means. Both give E/π per texel.

Figures on the compared texels (``compared_texels``: interior texels, covered with their 8 neighbours, that
photon_bake baked from wholly open surface in both seeds), per object and in total:
the relative noise of one bake (RMS of the two seeds' difference / √2, over texels and RGB, divided by the
mean), noise-per-time 1 / (noise² · seconds), and the ratio of the means (photon_bake / Cycles, per texel, RGB
summed) against the reference bakes, with its standard error (``mean_and_error``, both sides' seeds). At 16
samples Cycles' own noise per texel is 55–130 % on the black boards and some walls, so an object mean of a few
hundred texels there is uncertain by several per cent: the means are judged against the reference, and an object
counts as within 3 % when its ratio is (the standard error is printed beside it). Texels that Cycles bakes
(about) 0 in both seeds where photon_bake does not are left out: its DIFFUSE bake without COLOR is 0 where the
diffuse colour is (black and metallic materials). The summary noise is the median over objects with at least
``MIN_TEXELS`` of those texels that are not dark (``DARK_SHARE``); the means are judged on the same objects.
The two bakes define a texel's value alike only there: Cycles jitters each sample within the texel (its bake's anti-aliasing, kept inside the triangle of the
texel's centre), so it averages the whole texel, a part buried in other geometry dark; photon_bake averages the
open part, so that a contact shows no dark rim (Methods in the README). On a desk top's underside half inside the
frame below it Cycles reads half of what photon_bake does, and chart borders (partly covered) differ likewise. The
last line printed is JSON. Usage:
``.venv/bin/python benchmarks/cycles_classroom.py [--scenes DIR]`` (``make bench`` runs it).
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import resource
import sys
import tempfile
import time

import numpy as np

REPO = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

SKY = (0.3, 0.35, 0.45)
MIN_TEXELS = 200
"""Objects with fewer compared texels are listed but left out of the median noise and the per-object means check:
with both bakes' per-texel noise of 20–40 %, a mean of 200 texels and two seeds is uncertain by 1–2 %."""
DARK_SHARE = 0.01
"""Objects whose reference mean is below this share of the mean over all compared texels are listed as dark and
left out of the median noise and the per-object means check, as those with few texels are: their light is
what leaks into a gap, a per-texel noise of several hundred per cent in both bakes, and a ratio of nearly
nothing. Whiteboard_017 faces the wall 1.85 cm behind it: its reference mean is 0.01 % of the room's, its
per-texel noise 330–550 % (photon_bake) and 670–700 % (Cycles at 128 samples) in two runs, its ratio 0.43 ± 0.12
and 0.62 ± 0.21."""
CYCLES = {"device": 'CPU', "use_denoising": False, "use_adaptive_sampling": False, "light_sampling_threshold": 0.0,
          "max_bounces": 64, "diffuse_bounces": 64, "glossy_bounces": 0, "transmission_bounces": 0,
          "volume_bounces": 0, "transparent_max_bounces": 0, "sample_clamp_direct": 0.0,
          "sample_clamp_indirect": 0.0, "caustics_reflective": False, "caustics_refractive": False}
"""Cycles as a reference: full diffuse global illumination, nothing clamped, denoised or adaptive, on the CPU.
No glossy bounces still lets a path end at a glossy reflection with the sun and sky sampled there; with caustics
off, a path that has left the baked surface meets only the Lambertian part of each surface, base colour ×
(1 − metallic) without metal or specular reflection: the surfaces photon_bake models. (With caustics on, metal
and specular surfaces reflecting the sky and the sun made ChairWood_034 0.88 of Cycles' and Whiteboard3_043
0.95.)"""
TARGET_NOISE_PER_TIME = 5.0
TARGET_MEANS = 0.03


def interior(covered: np.ndarray) -> np.ndarray:
    """Covered texels whose 8 neighbours are covered too."""
    h, w = covered.shape
    pad = np.pad(covered, 1)
    out = covered.copy()
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            out &= pad[1 + dy:1 + dy + h, 1 + dx:1 + dx + w]
    return out


def noise(a: np.ndarray, b: np.ndarray) -> float:
    """Relative noise of one bake from two seeds' texels (n, 3): RMS of the difference / √2 over the mean."""
    return float(np.sqrt(np.mean((a - b) ** 2) / 2) / max(np.mean((a + b) / 2), 1e-30))


def mean_and_error(a: np.ndarray, b: np.ndarray) -> tuple[float, float]:
    """The mean of two seeds' texels (n, 3) (RGB summed, averaged over texels and seeds) and its standard error,
    from each texel's variance estimate (a − b)²/4 (texels independent: true of Cycles, and of photon_bake up to
    the photon lookups its final gather shares between neighbours)."""
    first, second = a.sum(axis=1), b.sum(axis=1)
    n = max(len(first), 1)
    return float((first + second).mean() / 2), float(np.sqrt(((first - second) ** 2 / 4).sum()) / n)


def load_classroom(path: pathlib.Path):
    import bpy

    bpy.ops.wm.read_homefile(use_empty=True)
    bpy.ops.import_scene.gltf(filepath=str(path))
    ground = bpy.data.objects.get("Floor_035")
    if ground is not None:
        cut_blender_ground(ground)
    scene = bpy.context.scene
    if scene.world is None:
        scene.world = bpy.data.worlds.new("Sky")
    world = scene.world
    if world.node_tree is None:
        world.use_nodes = True
    background = next(n for n in world.node_tree.nodes if n.type == 'BACKGROUND')
    background.inputs["Color"].default_value = (*SKY, 1.0)
    background.inputs["Strength"].default_value = 1.0
    return scene


def world_vertices(ob) -> np.ndarray:
    """(V, 3) float64 world-space vertex positions of a mesh object."""
    co = np.empty(len(ob.data.vertices) * 3, np.float32)
    ob.data.vertices.foreach_get("co", co)
    matrix = np.array(ob.matrix_world, np.float64)
    return co.reshape(-1, 3).astype(np.float64) @ matrix[:3, :3].T + matrix[:3, 3]


def cut_blender_ground(ground) -> None:
    """Cut the ground quad object ``ground`` down to the other mesh objects' x, y box as ``bench.py`` cuts the
    engine's (``glb_scene.cut_ground``), in place in its mesh (the mesh is made single-user first)."""
    import bpy

    from benchmarks.glb_scene import cut_ground

    others = np.concatenate([world_vertices(ob) for ob in bpy.context.scene.objects
                             if ob.type == 'MESH' and ob != ground and len(ob.data.vertices)])
    if ground.data.users > 1:
        ground.data = ground.data.copy()
    world = cut_ground(world_vertices(ground), others)
    matrix = np.array(ground.matrix_world, np.float64)
    local = (world - matrix[:3, 3]) @ np.linalg.inv(matrix[:3, :3]).T
    ground.data.vertices.foreach_set("co", local.astype(np.float32).ravel())
    ground.data.update()


def photon_bake_texels(result) -> dict:
    """{object: (pixels (H, W, 3) float64, covered (H, W), open (H, W))} of an engine ``BakeResult``: ``open``
    holds the texels baked from wholly open surface (valid, not filled by dilation, and none of their sample
    points buried in other geometry)."""
    return {lm.name: (np.asarray(lm.pixels, np.float64), np.asarray(lm.covered),
                      np.asarray(lm.valid) & (np.asarray(lm.open_fraction) >= 1.0)) for lm in result.lightmaps}


def compared_texels(first: tuple, second: tuple) -> np.ndarray:
    """(H, W) bool the texels of one object that the comparison uses, from two photon_bake bakes' (pixels,
    covered, open) of it (``photon_bake_texels``): interior texels that are open in both."""
    return interior(first[1] & second[1]) & first[2] & second[2]


def photon_bake_maps(seed: int) -> tuple[dict, float]:
    """``photon_bake_texels`` of an engine bake at the scene's settings, and the seconds from reading the scene
    to the finished maps."""
    import bpy
    from photon_bake.blender.extract import extract
    from photon_bake.engine.bake import bake

    bpy.context.scene.photon_bake.seed = seed
    start, cpu = time.perf_counter(), cpu_seconds()
    extracted = extract(bpy.context)
    result = bake(extracted.scene, extracted.settings)
    seconds, cpu = time.perf_counter() - start, cpu_seconds() - cpu
    return photon_bake_texels(result), seconds, cpu


def cpu_seconds() -> float:
    """CPU time of this process (Cycles' threads included) and of its finished children (photon_bake's workers)."""
    own, children = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + children.ru_utime + children.ru_stime


def prepare_cycles(sizes: dict, samples: int) -> dict:
    """Per object: a float image of its map's size as the active image node of object-linked copies of its
    materials (Cycles bakes each object into the active image of its own materials). Returns {object: image}."""
    import bpy

    scene = bpy.context.scene
    scene.render.engine = 'CYCLES'
    for key, value in {**CYCLES, "samples": samples}.items():
        if hasattr(scene.cycles, key):  # adaptive sampling and the light threshold are not in every version
            setattr(scene.cycles, key, value)
    images = {}
    for name, (width, height) in sizes.items():
        ob = bpy.data.objects[name]
        image = bpy.data.images.new(f"cycles_{name}", width, height, alpha=True, float_buffer=True)
        if not ob.material_slots:
            ob.data.materials.append(bpy.data.materials.new(f"grey_{name}"))
        for slot in ob.material_slots:
            material = slot.material.copy() if slot.material else bpy.data.materials.new(f"grey_{name}")
            if material.node_tree is None:
                material.use_nodes = True
            slot.link = 'OBJECT'
            slot.material = material
            node = material.node_tree.nodes.new("ShaderNodeTexImage")
            node.image = image
            material.node_tree.nodes.active = node
        images[name] = image
    return images


def cycles_maps(images: dict, seed: int, uv_layer: str) -> tuple[dict, float]:
    import bpy

    bpy.context.scene.cycles.seed = seed
    for ob in bpy.context.scene.objects:  # (the view layer's list can lag behind objects just linked, in 5.x)
        ob.select_set(ob.name in images)
    bpy.context.view_layer.objects.active = bpy.data.objects[next(iter(images))]
    start, cpu = time.perf_counter(), cpu_seconds()
    bpy.ops.object.bake(type='DIFFUSE', pass_filter={'DIRECT', 'INDIRECT'}, uv_layer=uv_layer, margin=0,
                        use_clear=True, target='IMAGE_TEXTURES')
    seconds, cpu = time.perf_counter() - start, cpu_seconds() - cpu
    out = {}
    for name, image in images.items():
        px = np.empty(image.size[0] * image.size[1] * 4, np.float32)
        image.pixels.foreach_get(px)
        out[name] = px.reshape(image.size[1], image.size[0], 4)[..., :3].astype(np.float64)
    return out, seconds, cpu


def report(photon: list, cycles: list, reference: list, texels_per_unit: float, samples: int,
           reference_samples: int) -> dict:
    """Prints the figures on the compared texels (``compared_texels``) of two photon_bake bakes, two Cycles
    bakes at ``samples`` and two at the reference's samples ([(maps, seconds, CPU seconds)] each) and returns
    them."""
    rows, pooled = [], {k: [] for k in ("p1", "p2", "c1", "c2", "r1", "r2")}
    for name, first in photon[0][0].items():
        p1 = first[0]
        mask = compared_texels(first, photon[1][0][name])
        # Cycles' DIFFUSE bake without COLOR divides by the diffuse colour and gives 0 where it is 0 (black or
        # metallic materials); photon_bake gives E/π there. Such texels are left out.
        cycles_max = np.maximum(cycles[0][0][name].sum(axis=2), cycles[1][0][name].sum(axis=2))
        mask &= ~(cycles_max < 1e-6 * (p1 + photon[1][0][name][0]).sum(axis=2))
        values = {"p1": p1[mask], "p2": photon[1][0][name][0][mask], "c1": cycles[0][0][name][mask],
                  "c2": cycles[1][0][name][mask], "r1": reference[0][0][name][mask],
                  "r2": reference[1][0][name][mask]}
        n = int(mask.sum())
        if n == 0:
            continue
        for k in pooled:
            pooled[k].append(values[k])
        (p_mean, p_error), (r_mean, r_error) = (mean_and_error(values[a], values[b]) for a, b in
                                                (("p1", "p2"), ("r1", "r2")))
        ratio = p_mean / max(r_mean, 1e-30)
        error = ratio * float(np.hypot(p_error / max(p_mean, 1e-30), r_error / max(r_mean, 1e-30)))
        rows.append({"object": name, "interior": n, "reference_mean": r_mean,
                     "photon_noise": noise(values["p1"], values["p2"]),
                     "cycles_noise": noise(values["c1"], values["c2"]),
                     "reference_noise": noise(values["r1"], values["r2"]), "means_ratio": float(ratio),
                     "means_ratio_error": error})
    pooled = {k: np.concatenate(v) for k, v in pooled.items()}
    total_ratio = float((pooled["p1"] + pooled["p2"]).sum() / (pooled["r1"] + pooled["r2"]).sum())
    room = float((pooled["r1"] + pooled["r2"]).sum(axis=1).mean() / 2)  # RGB summed, as the objects' means
    for r in rows:
        r["dark"] = r["reference_mean"] < DARK_SHARE * room
    # (a coarse test layout may have none)
    big = [r for r in rows if r["interior"] >= MIN_TEXELS and not r["dark"]] or rows
    p_noise = float(np.median([r["photon_noise"] for r in big]))
    c_noise = float(np.median([r["cycles_noise"] for r in big]))
    p_s, p_cpu = (float(np.mean([run[k] for run in photon])) for k in (1, 2))
    c_s, c_cpu = (float(np.mean([run[k] for run in cycles])) for k in (1, 2))
    p_npt, c_npt = 1 / (p_noise ** 2 * p_s), 1 / (c_noise ** 2 * c_s)
    cpu_ratio = (c_noise ** 2 * c_cpu) / (p_noise ** 2 * p_cpu)
    within = sum(abs(r["means_ratio"] - 1) <= TARGET_MEANS for r in big)
    worst = max(big, key=lambda r: abs(r["means_ratio"] - 1))

    print(f"  {'object':<28} {'interior':>9} {'photon':>8} {'Cycles':>8} {'ref.':>8} {'means':>7} {'± s.e.':>7}"
          f"   (noise per texel at the defaults, {samples} and {reference_samples} samples; means: photon_bake / "
          "Cycles' reference)")
    for r in sorted(rows, key=lambda r: -r["interior"]):
        mark = "   (few texels)" if r["interior"] < MIN_TEXELS else "   (dark)" if r["dark"] else ""
        print(f"  {r['object'][:28]:<28} {r['interior']:>9,} {r['photon_noise'] * 100:7.1f}% "
              f"{r['cycles_noise'] * 100:7.1f}% {r['reference_noise'] * 100:7.1f}% {r['means_ratio']:7.3f} "
              f"{r['means_ratio_error']:7.3f}{mark}")
    texels = sum(r["interior"] for r in rows)
    print(f"  compared   {texels:,} texels in {len(rows)} objects ({len(big)} with ≥ {MIN_TEXELS:,}, not dark): "
          "interior, wholly open in both photon_bake bakes, those Cycles bakes 0 left out; "
          f"{texels_per_unit:g} texels/m")
    print(f"  noise      photon_bake {p_noise * 100:.1f} % in {p_s:.1f} s, Cycles {c_noise * 100:.1f} % in "
          f"{c_s:.1f} s (median over objects); all compared texels pooled: photon_bake "
          f"{noise(pooled['p1'], pooled['p2']) * 100:.1f} %, Cycles {noise(pooled['c1'], pooled['c2']) * 100:.1f} %")
    verdict = "met" if p_npt >= TARGET_NOISE_PER_TIME * c_npt else "NOT met"
    print(f"  noise/time photon_bake {p_npt:.3g}, Cycles {c_npt:.3g} (1 / (noise² · s)): ×{p_npt / c_npt:.2f} "
          f"of Cycles'; target ≥ ×{TARGET_NOISE_PER_TIME:.0f}: {verdict}")
    print(f"  per CPU s  ×{cpu_ratio:.2f} of Cycles' (CPU s: photon_bake {p_cpu:.1f}, Cycles {c_cpu:.1f}; less "
          "sensitive to the machine's other load than wall time)")
    verdict = "met" if abs(total_ratio - 1) <= TARGET_MEANS and within == len(big) else "NOT met"
    median = float(np.median([r["means_ratio"] for r in big]))
    print(f"  means      against Cycles at {reference_samples} samples: total {total_ratio:.4f}; per object median "
          f"{median:.4f}, {within} of {len(big)} within {TARGET_MEANS * 100:.0f} %, worst {worst['object']} "
          f"{worst['means_ratio']:.3f} ± {worst['means_ratio_error']:.3f}; target within "
          f"{TARGET_MEANS * 100:.0f} %: {verdict}", flush=True)
    return {"texels_per_unit": texels_per_unit, "cycles_samples": samples, "reference_samples": reference_samples,
            "reference_seconds": [run[1] for run in reference],
            "photon_seconds": [run[1] for run in photon], "cycles_seconds": [run[1] for run in cycles],
            "photon_cpu_seconds": [run[2] for run in photon], "cycles_cpu_seconds": [run[2] for run in cycles],
            "noise_per_cpu_time_ratio": cpu_ratio,
            "photon_noise": p_noise, "cycles_noise": c_noise, "noise_per_time_ratio": p_npt / c_npt,
            "total_means_ratio": total_ratio, "objects_within": within, "objects_checked": len(big),
            "interior_texels": texels, "objects": rows}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", default=str(REPO.parent / "shared" / "scenes"),
                        help="folder of the shared test scenes (holding japanese-classroom/)")
    parser.add_argument("--texels-per-unit", type=float, default=10.0)
    parser.add_argument("--samples", type=int, default=16, help="Cycles samples (default 16)")
    parser.add_argument("--reference-samples", type=int, default=128,
                        help="Cycles samples of the reference for the means (default 128)")
    parser.add_argument("--photons", type=int, help="photons per photon_bake bake (default: the engine's)")
    args = parser.parse_args(argv)
    path = pathlib.Path(args.scenes) / "japanese-classroom" / "japanese_classroom.glb"
    if not path.exists():
        print(f"error: {path} not found: the classroom comparison needs the shared scenes (pass --scenes DIR)",
              file=sys.stderr)
        return 1
    os.environ.setdefault("BLENDER_USER_RESOURCES", tempfile.mkdtemp(prefix="photon_bake_bench_user_"))
    try:
        import bpy
        import addon_utils
    except ImportError:
        print(f"error: the Cycles comparison needs the bpy module; {sys.executable} has none (use .venv)",
              file=sys.stderr)
        return 1
    from photon_bake.blender.assign import assign
    from photon_bake.blender.extract import extract
    from photon_bake.engine.bake import bake
    from photon_bake.engine.settings import BakeSettings

    if addon_utils.enable("photon_bake", default_set=True, handle_error=None) is None:
        print("error: the photon_bake add-on could not be enabled", file=sys.stderr)
        return 1
    scene = load_classroom(path)
    s = scene.photon_bake
    defaults = BakeSettings()
    s.texels_per_unit, s.apply_materials, s.workers = args.texels_per_unit, False, 0
    s.lit_side = 'FRONT'  # Cycles' bake lights the side each normal points to: compare like with like
    # the layout: a quick pure-histogram bake writes the lightmap UV layer that every later bake uses
    s.gather, s.photons = 'NONE', 100_000
    start = time.perf_counter()
    extracted = extract(bpy.context)
    assign(bpy.context, extracted, bake(extracted.scene, extracted.settings))
    print(f"  layout     {time.perf_counter() - start:.1f} s (import, xatlas, UV layer '{s.uv_layer}')", flush=True)
    s.unwrap, s.gather, s.photons = 'EXISTING', defaults.gather, args.photons or defaults.photons
    s.direct_samples, s.gather_samples = defaults.direct_samples, defaults.gather_samples

    photon, cycles, images = [], [], None
    for seed in (1, 2):  # alternately, so a busy spell of the machine hits both
        maps, seconds, cpu = photon_bake_maps(seed)
        photon.append((maps, seconds, cpu))
        print(f"  photon_bake seed {seed}: {seconds:6.1f} s, {cpu:6.1f} CPU s ({s.photons:,} photons, "
              f"{s.direct_samples} direct / {s.gather_samples} gather samples per texel)", flush=True)
        if images is None:
            images = prepare_cycles({n: (px.shape[1], px.shape[0]) for n, (px, *_) in maps.items()},
                                    args.samples)
        maps, seconds, cpu = cycles_maps(images, seed, s.uv_layer)
        cycles.append((maps, seconds, cpu))
        print(f"  Cycles      seed {seed}: {seconds:6.1f} s, {cpu:6.1f} CPU s ({args.samples} samples)", flush=True)

    reference = []
    bpy.context.scene.cycles.samples = args.reference_samples
    for seed in (3, 4):  # other seeds than the bakes above, whose first samples these would repeat
        maps, seconds, cpu = cycles_maps(images, seed, s.uv_layer)
        reference.append((maps, seconds, cpu))
        print(f"  Cycles      seed {seed}: {seconds:6.1f} s, {cpu:6.1f} CPU s ({args.reference_samples} samples, the "
              "reference for the means)", flush=True)

    print(json.dumps(report(photon, cycles, reference, args.texels_per_unit, args.samples,
                            args.reference_samples)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
