"""``make demo``: build the Cornell box in Blender, bake it with the Photon Bake extension, save the .blend with
its lightmaps and render a picture of the lightmapped scene.

Runs with the bpy module (``.venv/bin/python tools/demo.py``) or inside Blender
(``blender -b --python tools/demo.py -- --out out``). The geometry comes from the published Cornell Box data
(``photon_bake.engine.cornell_box``, millimetres converted to Blender metres, z up); the camera is the published
one (position (278, 273, −800) mm looking along +z, 35 mm lens, 25 mm sensor).

Output (``out/`` by default, gitignored): ``cornell_box.blend``, ``lightmaps/*.exr``, ``cornell_box.png``.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
TOOLS = Path(__file__).resolve().parent


def parse(argv):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", default=str(REPO / "out"), help="output folder (default: out/)")
    p.add_argument("--photons", type=int, default=4_000_000, help="photons to trace (default 4,000,000)")
    p.add_argument("--texels-per-unit", type=float, default=128.0, help="lightmap texels per metre")
    p.add_argument("--workers", type=int, default=0, help="worker processes (0 = all cores)")
    p.add_argument("--size", type=int, default=384, help="rendered image size in pixels")
    p.add_argument("--samples", type=int, default=16, help="render samples")
    return p.parse_args(argv)


def enable_addon():
    import addon_utils
    import bpy

    if not hasattr(bpy.ops.photon_bake, "bake") or "photon_bake" not in bpy.context.preferences.addons:
        if str(REPO) not in sys.path:
            sys.path.insert(0, str(REPO))
        addon_utils.enable("photon_bake", default_set=True, handle_error=None)


def build_cornell_box():
    """Create the Cornell box objects, materials and camera in the current (empty) scene."""
    import bpy

    from photon_bake.blender import compat

    if str(TOOLS) not in sys.path:
        sys.path.insert(0, str(TOOLS))
    import cornell_box as cb

    scene = bpy.context.scene
    for name in cb.QUADS_MM:
        quads = cb.quads(name)
        verts = [tuple(map(float, v)) for v in quads.reshape(-1, 3)]
        faces = [tuple(range(4 * i, 4 * i + 4)) for i in range(len(quads))]
        me = bpy.data.meshes.new(name)
        me.from_pydata(verts, [], faces)
        me.update()
        mat = bpy.data.materials.new(name)
        compat.ensure_nodes(mat)
        bsdf = mat.node_tree.nodes["Principled BSDF"]
        bsdf.inputs["Base Color"].default_value = (*cb.ALBEDO[name], 1.0)
        bsdf.inputs["Roughness"].default_value = 1.0
        if bsdf.inputs.get("Specular IOR Level") is not None:
            bsdf.inputs["Specular IOR Level"].default_value = 0.0
        if name == "light":
            radiance = cb.LIGHT_RADIANCE
            strength = max(radiance)
            bsdf.inputs["Emission Color"].default_value = (*[c / strength for c in radiance], 1.0)
            bsdf.inputs["Emission Strength"].default_value = strength
            one_sided(mat.node_tree, bsdf)  # the lamp lights the box from its front face only
        me.materials.append(mat)
        ob = bpy.data.objects.new(name, me)
        scene.collection.objects.link(ob)
        if name == "light":
            ob.photon_bake.include = False  # the lamp itself needs no lightmap; it still emits
    cam_data = bpy.data.cameras.new("Camera")
    cam_data.lens = 35.0
    cam_data.sensor_width = 25.0
    cam_data.sensor_fit = 'HORIZONTAL'
    cam = bpy.data.objects.new("Camera", cam_data)
    cam.location = (-0.278, -0.800, 0.273)  # (278, 273, -800) mm → (−x, z, y) m
    cam.rotation_euler = (math.pi / 2, 0.0, 0.0)  # look along +y, z up
    scene.collection.objects.link(cam)
    scene.camera = cam


def one_sided(nt, shader):
    """Show ``shader`` on front faces and black on back faces (Geometry ▸ Backfacing into a Mix Shader), the
    emitter convention photon_bake bakes; Cycles would otherwise emit from both sides."""
    out = nt.get_output_node('ALL') or [n for n in nt.nodes if n.type == 'OUTPUT_MATERIAL'][0]
    geo = nt.nodes.new("ShaderNodeNewGeometry")
    black = nt.nodes.new("ShaderNodeEmission")
    black.inputs["Strength"].default_value = 0.0
    mix = nt.nodes.new("ShaderNodeMixShader")
    nt.links.new(geo.outputs["Backfacing"], mix.inputs[0])
    nt.links.new(shader.outputs[0], mix.inputs[1])
    nt.links.new(black.outputs[0], mix.inputs[2])
    nt.links.new(mix.outputs[0], out.inputs["Surface"])


def render(scene, path, size, samples):
    """Render the lightmapped scene with Cycles: every baked surface is emission (albedo × lightmap), so direct
    visibility is all it takes; exposure is set from the maps so the picture is neither dark nor clipped."""
    import bpy
    import numpy as np

    scene.render.engine = 'CYCLES'
    scene.cycles.device = 'CPU'
    scene.cycles.samples = samples
    scene.cycles.max_bounces = 0
    scene.cycles.use_denoising = False
    scene.render.resolution_x = scene.render.resolution_y = size
    scene.render.resolution_percentage = 100
    scene.render.image_settings.file_format = 'PNG'
    scene.view_settings.view_transform = 'Standard'
    values = []
    for ob in scene.objects:
        img = getattr(ob, "photon_bake", None) and ob.photon_bake.image
        if img:
            px = np.empty(img.size[0] * img.size[1] * 4, np.float32)
            img.pixels.foreach_get(px)
            values.append(px.reshape(-1, 4)[:, :3].max(axis=1) * 0.7)
    if values:
        ref = float(np.percentile(np.concatenate(values), 95))
        if ref > 0:
            scene.view_settings.exposure = math.log2(0.8 / ref)
    scene.render.filepath = str(path)
    bpy.ops.render.render(write_still=True)


def main(argv=None) -> int:
    args = parse(sys.argv[1:] if argv is None else argv)
    if "bpy" not in sys.modules:  # the bpy module: keep the user's Blender configuration out of it
        os.environ.setdefault("BLENDER_USER_RESOURCES", tempfile.mkdtemp(prefix="photon_bake_demo_"))
    import bpy

    enable_addon()
    out = Path(args.out).resolve()
    out.mkdir(parents=True, exist_ok=True)
    blend = out / "cornell_box.blend"
    bpy.ops.wm.read_homefile(use_empty=True)
    build_cornell_box()
    scene = bpy.context.scene
    s = scene.photon_bake
    s.photons = args.photons
    s.texels_per_unit = args.texels_per_unit
    s.max_resolution = 256
    s.workers = args.workers
    s.output_dir = "//lightmaps/"
    bpy.ops.wm.save_as_mainfile(filepath=str(blend))  # saved first, so the lightmaps go to out/lightmaps/
    t0 = time.perf_counter()
    bpy.ops.photon_bake.bake()
    print(f"Demo: baked in {time.perf_counter() - t0:.1f} s "
          f"({s.stat_photons:,.0f} photons, {s.stat_photons_per_second:,.0f} photons/s, "
          f"{s.stat_texels:,.0f} texels, {s.stat_workers} workers)")
    bpy.ops.wm.save_mainfile()
    png = out / "cornell_box.png"
    render(scene, png, args.size, args.samples)
    bpy.ops.wm.save_mainfile()
    print(f"Demo: scene with lightmaps: {blend}")
    print(f"Demo: lightmaps: {out / 'lightmaps'}")
    print(f"Demo: rendered picture: {png}")
    return 0


if __name__ == "__main__":
    if "--" in sys.argv:  # blender -b --python tools/demo.py -- [options]
        sys.exit(main(sys.argv[sys.argv.index("--") + 1:]))
    sys.exit(main([] if "bpy" in sys.modules else None))  # inside Blender, sys.argv holds Blender's own options
