"""Blender-side helpers of the real-Blender tier (tests/real_blender/run.sh): build the test scenes and inspect a baked
.blend. Runs inside Debian's Blender 4.3.2 and, for the reference values, in the bpy module of .venv.

  blender -b --python tests/real_blender/bl_tier.py -- scenes OUT_DIR PHOTONS TEXELS_PER_METRE
      writes OUT_DIR/cornell.blend (the demo's Cornell box, tools/demo.py) and OUT_DIR/nolight.blend
  blender -b FILE --python tests/real_blender/bl_tier.py -- inspect JSON
      writes what a bake left in FILE (images and their pixels, UV maps, materials, statistics) as JSON, and each
      map's RGB pixels (raw float32, little-endian, bottom row first) as JSON_STEM_maps/OBJECT.f32, and those of
      its raw bake before the post-passes (the direct and indirect light on its valid texels, 0 elsewhere) as
      JSON_STEM_maps/OBJECT.raw.f32
  python tests/real_blender/bl_tier.py reference FILE JSON        (the bpy module, .venv)
      bakes FILE with the repository's add-on (imported directly) and writes the same JSON and pixels
  blender -b --python tests/real_blender/bl_tier.py -- staircase GLB OUT_DIR [LIT_SIDE]
      imports the wooden staircase with Blender's glTF importer, bakes it (Lit Side: Auto by default) and renders its camera
      with the lightmaps (emission only) into OUT_DIR/staircase.png; OUT_DIR/staircase.json holds how many of the
      points of the far stairwell wall that the camera sees from behind (faces whose normals point away from it)
      show light in the render

The scene builder needs the extension enabled (it sets ``Object.photon_bake``); it borrows ``build_cornell_box``
from tools/demo.py, which reads the published geometry from tools/cornell_box.py and imports the repository's
``photon_bake.blender.compat``.
"""

from __future__ import annotations

import importlib.util
import json
import os
import sys

HERE = os.path.dirname(os.path.abspath(__file__))
REPO = os.path.dirname(os.path.dirname(HERE))
BAKED = ("floor", "ceiling", "back_wall", "left_wall", "right_wall", "short_block", "tall_block")


def _demo():
    if REPO not in sys.path:
        sys.path.append(REPO)  # build_cornell_box imports photon_bake.blender.compat
    spec = importlib.util.spec_from_file_location("photon_bake_demo", os.path.join(REPO, "tools", "demo.py"))
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def make_scenes(out_dir: str, photons: int, texels: float):
    import bpy

    os.makedirs(out_dir, exist_ok=True)
    bpy.ops.wm.read_homefile(use_empty=True)  # keeps the UI (Layout workspace) of the startup file
    _demo().build_cornell_box()
    scene = bpy.context.scene
    s = scene.photon_bake
    s.photons = photons
    s.texels_per_unit = texels
    s.max_resolution = 256
    s.seed = 7
    s.workers = 0
    s.output_dir = "//lightmaps/"
    scene.render.resolution_x = scene.render.resolution_y = 512  # a square camera frame for the viewport shot
    bpy.ops.wm.save_as_mainfile(filepath=os.path.join(out_dir, "cornell.blend"))

    bpy.ops.wm.read_homefile(use_empty=True)
    me = bpy.data.meshes.new("Plane")
    me.from_pydata([(-1, -1, 0), (1, -1, 0), (1, 1, 0), (-1, 1, 0)], [], [(0, 1, 2, 3)])
    ob = bpy.data.objects.new("Plane", me)
    bpy.context.scene.collection.objects.link(ob)
    bpy.context.scene.photon_bake.photons = 10_000
    bpy.ops.wm.save_as_mainfile(filepath=os.path.join(out_dir, "nolight.blend"))
    print(f"TIER scenes written to {out_dir}", flush=True)


def _pixels(img):
    import numpy as np

    w, h = img.size
    px = np.empty(w * h * 4, np.float32)
    img.pixels.foreach_get(px)
    return px.reshape(h, w, 4)


def surface_mean(ob, img, uv_name: str):
    """Area-weighted mean over the object's surface of the map's RGB, sampled through its lightmap UVs
    (nearest texel at 2080 barycentric points per triangle, world areas). Independent of the chart layout, so
    that two bakes of the same scene compare even when their unwraps differ."""
    import numpy as np

    me = ob.data
    me.calc_loop_triangles()
    n = len(me.loop_triangles)
    loops = np.empty(n * 3, np.int32)
    me.loop_triangles.foreach_get("loops", loops)
    verts = np.empty(n * 3, np.int32)
    me.loop_triangles.foreach_get("vertices", verts)
    uv = np.empty(len(me.loops) * 2, np.float32)
    me.uv_layers[uv_name].uv.foreach_get("vector", uv)
    uv = uv.reshape(-1, 2)[loops].reshape(n, 3, 2)
    co = np.empty(len(me.vertices) * 3, np.float32)
    me.vertices.foreach_get("co", co)
    m = np.array(ob.matrix_world)
    co = co.reshape(-1, 3) @ m[:3, :3].T + m[:3, 3]
    p = co[verts].reshape(n, 3, 3)
    area = 0.5 * np.linalg.norm(np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]), axis=1)
    k = 63  # barycentric grid points (i, j) with i + j <= k, strictly inside the triangle
    bary = np.array([((i + 1 / 3) / (k + 1), (j + 1 / 3) / (k + 1)) for i in range(k + 1) for j in range(k + 1 - i)])
    bary = np.column_stack([bary, 1.0 - bary.sum(axis=1)])
    px = _pixels(img)[..., :3]
    h, w = px.shape[:2]
    uvs = np.einsum("sk,tkc->tsc", bary, uv)  # (T, S, 2)
    xi = np.clip((uvs[..., 0] * w).astype(int), 0, w - 1)
    yi = np.clip((uvs[..., 1] * h).astype(int), 0, h - 1)
    values = px[yi, xi]  # (T, S, 3)
    weights = np.repeat(area[:, None] / len(bary), len(bary), axis=1)
    return (values * weights[..., None]).sum(axis=(0, 1)) / weights.sum()


def snapshot():
    """Everything a bake may change, as plain data (for the cancel check)."""
    import bpy

    obs = {}
    for ob in bpy.data.objects:
        if ob.type != 'MESH':
            continue
        obs[ob.name] = {
            "slots": [[sl.link, sl.material.name if sl.material else None] for sl in ob.material_slots],
            "uv": [l.name for l in ob.data.uv_layers],
            "image": ob.photon_bake.image.name if ob.photon_bake.image else None,
        }
    return {"objects": obs, "materials": sorted(m.name for m in bpy.data.materials),
            "images": sorted(i.name for i in bpy.data.images), "has_stats": bpy.context.scene.photon_bake.has_stats}


def maps_dir(json_path: str) -> str:
    """The folder beside ``json_path`` that ``write_inspection`` puts the maps' pixels in."""
    return os.path.splitext(json_path)[0] + "_maps"


def inspect(pixels_dir: str | None = None):
    """What the bake left in the open file, as plain data; with ``pixels_dir``, each map's RGB pixels also go to
    ``pixels_dir/<object>.f32`` and its raw bake's (``Object.photon_bake.raw_file``, before the post-passes) to
    ``pixels_dir/<object>.raw.f32`` (float32, little-endian), for comparing two bakes texel by texel."""
    import bpy
    import numpy as np

    scene = bpy.context.scene
    s = scene.photon_bake
    uv_name = s.uv_layer
    out = {"file": bpy.data.filepath, "blender": bpy.app.version_string, "has_stats": bool(s.has_stats),
           "last_message": s.last_message, "snapshot": snapshot(), "objects": {}}
    for k in ("photons", "ray_segments", "photons_per_second", "texels", "workers", "objects", "seconds_total",
              "seconds_unwrap", "seconds_trace", "seconds_assign"):
        out["stat_" + k] = float(getattr(s, "stat_" + k))
    for name in BAKED:
        ob = bpy.data.objects.get(name)
        if ob is None:
            out["objects"][name] = None
            continue
        img = ob.photon_bake.image
        entry = {"uv_layers": [l.name for l in ob.data.uv_layers], "image": None}
        if img is not None:
            path = bpy.path.abspath(img.filepath) if img.filepath else ""
            px = _pixels(img)
            rgb = px[..., :3]
            entry["image"] = {
                "name": img.name, "size": list(img.size), "source": img.source, "is_float": img.is_float,
                "colorspace": img.colorspace_settings.name, "filepath": img.filepath,
                "file_exists": bool(path) and os.path.isfile(path), "packed": img.packed_file is not None,
                "finite": bool(np.isfinite(px).all()), "min": float(rgb.min()), "max": float(rgb.max()),
                "mean_rgb": [float(v) for v in rgb.reshape(-1, 3).mean(axis=0)],
                "sum": float(rgb.astype(np.float64).sum()),
            }
            if pixels_dir:
                os.makedirs(pixels_dir, exist_ok=True)
                np.ascontiguousarray(rgb, "<f4").tofile(os.path.join(pixels_dir, f"{name}.f32"))
                raw_path = bpy.path.abspath(ob.photon_bake.raw_file) if ob.photon_bake.raw_file else ""
                if os.path.isfile(raw_path):
                    with np.load(raw_path, allow_pickle=False) as raw:
                        light = raw["indirect"] + (raw["direct"] if "direct" in raw else 0.0)
                        light = np.where(raw["valid"][..., None], light, 0.0)
                    np.ascontiguousarray(light, "<f4").tofile(os.path.join(pixels_dir, f"{name}.raw.f32"))
            if uv_name in ob.data.uv_layers:
                entry["surface_mean_rgb"] = [float(v) for v in surface_mean(ob, img, uv_name)]
        slots = []
        for sl in ob.material_slots:
            mat = sl.material
            info = {"link": sl.link, "material": mat.name if mat else None, "tex_image": None, "uv_map": None}
            if mat is not None and mat.node_tree is not None:
                for node in mat.node_tree.nodes:
                    if node.type == 'TEX_IMAGE' and node.image is not None:
                        info["tex_image"] = node.image.name
                    if node.type == 'UVMAP':
                        info["uv_map"] = node.uv_map
                out_node = mat.node_tree.get_output_node('ALL') or mat.node_tree.get_output_node('EEVEE')
                surf = out_node.inputs["Surface"].links if out_node else []
                info["surface_from"] = surf[0].from_node.type if surf else None
            slots.append(info)
        entry["slots"] = slots
        out["objects"][name] = entry
    return out


def write_inspection(json_path):
    """``inspect()`` of the open file into ``json_path``, the pixels into ``maps_dir(json_path)``."""
    data = inspect(maps_dir(json_path))
    with open(json_path, "w") as f:
        json.dump(data, f, indent=1, sort_keys=True)
    return data


def reference(blend: str, json_path: str):
    """The bpy module: bake ``blend`` with the repository's add-on and write ``inspect()``."""
    import tempfile

    os.environ.setdefault("BLENDER_USER_RESOURCES", tempfile.mkdtemp(prefix="photon_bake_tier_ref_"))
    import bpy  # first: addon_utils comes with it
    import addon_utils

    sys.path.insert(0, REPO)
    addon_utils.enable("photon_bake", default_set=True, handle_error=None)
    bpy.ops.wm.open_mainfile(filepath=blend)
    bpy.ops.photon_bake.bake()
    bpy.ops.wm.save_mainfile()
    data = write_inspection(json_path)
    print(f"TIER reference: {data['last_message']}", flush=True)


STAIRCASE_WALL = "Wallpaper_211"
"""The staircase's wall object whose far face, behind the stairs, faces out of the house."""


def staircase(glb: str, out_dir: str, lit_side: str = "AUTO"):
    """Bake the imported staircase at a low density with ``lit_side`` and render what its camera sees of the
    baked maps; measure the far wall's faces seen from behind: the share of their visible points whose rendered
    pixel holds light (above 2 % of the render's median lit pixel)."""
    import bpy
    import numpy as np
    from bpy_extras.object_utils import world_to_camera_view
    from mathutils import Vector

    os.makedirs(out_dir, exist_ok=True)
    bpy.ops.wm.read_homefile(use_empty=True)
    bpy.ops.import_scene.gltf(filepath=glb)
    scene = bpy.context.scene
    s = scene.photon_bake
    s.texels_per_unit, s.photons, s.direct_samples, s.gather_samples = 4.0, 2_000_000, 8, 32
    s.output_dir = os.path.join(out_dir, "lightmaps") + os.sep
    s.lit_side = lit_side
    bpy.ops.photon_bake.bake()
    scene.camera = sorted((o for o in scene.objects if o.type == 'CAMERA'), key=lambda o: o.name)[0]
    render = scene.render
    render.engine = 'CYCLES'
    render.resolution_x, render.resolution_y, render.resolution_percentage = 480, 300, 100
    scene.cycles.samples, scene.cycles.max_bounces, scene.cycles.use_denoising = 16, 0, False
    scene.view_settings.view_transform = 'Standard'
    render.filepath = os.path.join(out_dir, "staircase.png")
    bpy.ops.render.render(write_still=True)
    image = bpy.data.images.load(render.filepath)
    w, h = image.size
    pixels = np.array(image.pixels[:], np.float32).reshape(h, w, 4)[..., :3].mean(axis=-1)
    lit_level = 0.02 * float(np.median(pixels[pixels > 0]))

    wall = bpy.data.objects[STAIRCASE_WALL]
    camera = scene.camera.matrix_world.translation
    depsgraph = bpy.context.evaluated_depsgraph_get()
    seen, lit = 0, 0
    for poly in wall.data.polygons:
        normal = (wall.matrix_world.to_3x3() @ poly.normal).normalized()
        corners = [wall.matrix_world @ wall.data.vertices[i].co for i in poly.vertices]
        centre = sum(corners, Vector()) / len(corners)
        if normal.dot(camera - centre) >= 0:
            continue  # the camera sees this face's front
        for a in np.linspace(0.05, 0.95, 12):
            for b in np.linspace(0.05, 0.95, 12):
                point = corners[0].lerp(corners[1], a).lerp(corners[-1].lerp(corners[2], a), b) \
                    if len(corners) == 4 else corners[0].lerp(corners[1], a).lerp(corners[2], b * (1 - a))
                direction = point - camera
                hit, where, _, _, ob, _ = scene.ray_cast(depsgraph, camera, direction.normalized())
                if not hit or ob.name != STAIRCASE_WALL or (where - point).length > 1e-3 * direction.length:
                    continue
                view = world_to_camera_view(scene, scene.camera, point)
                if not (0 <= view.x < 1 and 0 <= view.y < 1 and view.z > 0):
                    continue
                seen += 1
                lit += pixels[int(view.y * h), int(view.x * w)] > lit_level
    result = {"seen": seen, "lit": int(lit), "flipped_m2": s.stat_flipped_m2, "message": s.last_message}
    with open(os.path.join(out_dir, "staircase.json"), "w") as f:
        json.dump(result, f)
    print(f"TIER staircase: {result}", flush=True)


def main(argv):
    cmd = argv[0] if argv else ""
    if cmd == "scenes":
        make_scenes(argv[1], int(argv[2]), float(argv[3]))
    elif cmd == "inspect":
        write_inspection(argv[1])
    elif cmd == "reference":
        reference(os.path.abspath(argv[1]), argv[2])
    elif cmd == "staircase":
        staircase(*argv[1:4])
    else:
        raise SystemExit(f"usage: see {__file__}")


if __name__ == "__main__":
    if "--" in sys.argv:
        main(sys.argv[sys.argv.index("--") + 1:])
    else:
        main(sys.argv[1:])
