"""The three real scenes of ``../shared/scenes`` bake end to end through the add-on, as a user would bake them:
a fresh empty scene, Blender's glTF importer, an output folder, ``bpy.ops.photon_bake.bake()`` and no hand repair.

Checked per scene: the bake finishes; every mesh object that renders has a lightmap wired into its materials (an
EXR on disk, the lightmap UV map, object-linked material copies that show the image) or is named in a warning;
every map is finite and non-negative; no object's map is all black unless a warning names it as unlit on both
sides, or as too thinly hit by the photons to tell which side is lit; and what each scene is known to hold
(``EXPECTED``): faces seen from behind that Lit Side Auto must bake from behind, and maps Max Resolution caps.

The scenes are read where they lie, from ``$PHOTON_BAKE_SCENES`` or else ``<repo>/../shared/scenes``; they are
never copied into the repository. A missing folder or file is a skip that names the path.

Settings: the classroom bakes with the defaults (the scene issue 10 measured). The staircase and Sponza bake
with the defaults but for a lower ``texels_per_unit`` (8 and 6 instead of 20): at the defaults the three bakes
took 188, 111 and 428 CPU seconds (486 s, 230 s and 1642 s on 2 cores at load 7-16), over 6 minutes on 2 idle
cores. CI runs these tests in the default suite (bpy 4.5) and leaves them out of the other bpy versions' runs
(``-m "not real_scenes"``): they test the scenes' content, which does not change with the bpy version. The bake's time follows the texel
count (direct and final-gather rays per texel); the photon count stays at its default. Each test prints its
wall and CPU seconds, the pass times and what it baked (``pytest -s``).
"""

from __future__ import annotations

import os
import resource
import time
from pathlib import Path

import bpy
import numpy as np
import pytest

pytestmark = [pytest.mark.blender, pytest.mark.slow, pytest.mark.real_scenes]

REPO = Path(__file__).resolve().parents[2]
WARNING_PREFIX = "Photon Bake: warning: "

SCENES = {
    # name: (file under the scenes folder, settings that differ from the defaults)
    "classroom": ("japanese-classroom/japanese_classroom.glb", {}),
    "staircase": ("wooden-staircase/wooden_staircase.glb", {"texels_per_unit": 8.0}),
    "sponza": ("sponza-dabrovic/sponza_dabrovic.glb", {"texels_per_unit": 6.0}),
}

EXPECTED = {
    # name: (objects that must be lit and named as baked from behind, objects that must be named as capped)
    # the whiteboard faces the wall 1.9 cm behind it; the panel by the projector and its shell face inwards
    "classroom": (("Whiteboard_017", "Walls_011", "Projector_009"), ("Floor_035",)),
    "staircase": (("Wallpaper_211",), ()),  # one face of it, the far stairwell wall, faces out of the house
    "sponza": ((), ()),
}
"""What a user of each scene would check first; see ``../shared/notes/lightmap-quality-facts.md``."""

DARK_REASONS = ("on either side of their faces", "too little light reached their back")
"""The warnings that may name a black map: the object is unlit on both sides, or too small for the photons to
tell which side is lit."""


def scenes_dir() -> Path:
    return Path(os.environ.get("PHOTON_BAKE_SCENES") or REPO.parent / "shared" / "scenes")


def rendered_meshes(scene) -> list:
    """The mesh objects a render shows: in the view layer and not disabled in renders."""
    view_layer = bpy.context.view_layer
    return [ob for ob in scene.objects
            if ob.type == 'MESH' and not ob.hide_render and view_layer.objects.get(ob.name) is not None]


def wiring_problem(ob, uv_name: str, out_dir: Path) -> str | None:
    """Why ``ob``'s lightmap is not wired as a bake leaves it, or None."""
    img = ob.photon_bake.image
    if not img.is_float or img.source != 'FILE' or not img.filepath.endswith(".exr"):
        return f"image {img.name!r} is not a float EXR file ({img.source}, {img.filepath!r})"
    path = Path(bpy.path.abspath(img.filepath))
    if not path.is_file() or out_dir.resolve() not in path.resolve().parents:
        return f"its EXR {path} is not in the output folder {out_dir}"
    if uv_name not in ob.data.uv_layers:
        return f"its mesh has no UV map {uv_name!r}"
    if not ob.material_slots:
        return "it has no material slot"
    for slot in ob.material_slots:
        mat = slot.material
        if slot.link != 'OBJECT' or mat is None or mat.node_tree is None:
            return f"slot {slot.name!r} is not an object-linked material copy"
        nodes = mat.node_tree.nodes
        if not any(n.type == 'TEX_IMAGE' and n.image == img for n in nodes):
            return f"material {mat.name!r} does not show its lightmap"
        if not any(n.type == 'UVMAP' and n.uv_map == uv_name for n in nodes):
            return f"material {mat.name!r} does not read the lightmap through UV map {uv_name!r}"
    return None


def rgb_pixels(img) -> np.ndarray:
    w, h = img.size
    px = np.empty(w * h * 4, np.float32)
    img.pixels.foreach_get(px)
    return px.reshape(-1, 4)[:, :3]


def cpu_seconds() -> float:
    """User + system CPU seconds of this process and its finished children (the bake's workers)."""
    own, children = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + children.ru_utime + children.ru_stime


def named_in(name: str, warnings: list[str]) -> bool:
    return any(f"'{name}'" in w for w in warnings)


@pytest.mark.parametrize("name", list(SCENES))
def test_real_scene_bakes_with_the_defaults(addon, tmp_path, capsys, name):
    rel, overrides = SCENES[name]
    folder = scenes_dir()
    if not folder.is_dir():
        pytest.skip(f"the scenes folder {folder} is missing (set PHOTON_BAKE_SCENES to where the scenes are)")
    path = folder / rel
    if not path.is_file():
        pytest.skip(f"the scene file {path} is missing")

    bpy.ops.wm.read_homefile(use_empty=True)
    try:
        assert bpy.ops.import_scene.gltf(filepath=str(path)) == {'FINISHED'}
        scene = bpy.context.scene
        s = scene.photon_bake
        out_dir = tmp_path / "lightmaps"
        s.output_dir = str(out_dir) + os.sep
        for key, value in overrides.items():
            setattr(s, key, value)
        meshes = rendered_meshes(scene)
        assert meshes, f"{path} imported no mesh objects"
        capsys.readouterr()

        started, cpu_started = time.perf_counter(), cpu_seconds()
        result = bpy.ops.photon_bake.bake()  # raises RuntimeError with the message when the bake fails
        seconds, cpu = time.perf_counter() - started, cpu_seconds() - cpu_started
        out = capsys.readouterr().out
        warnings = [line[len(WARNING_PREFIX):] for line in out.splitlines() if line.startswith(WARNING_PREFIX)]
        assert result == {'FINISHED'}, out[-2000:]

        baked = [ob for ob in meshes if ob.photon_bake.image is not None]
        skipped = [ob.name for ob in meshes if ob.photon_bake.image is None]
        silent = [n for n in skipped if not named_in(n, warnings)]
        assert not silent, f"{len(silent)} rendered mesh objects got no lightmap and no warning: {silent[:20]}"
        assert s.stat_objects == len(baked)

        unwired = {ob.name: why for ob in baked if (why := wiring_problem(ob, s.uv_layer, out_dir)) is not None}
        assert not unwired, f"{len(unwired)} lightmaps are not wired: {dict(list(unwired.items())[:10])}"

        means, bad = {}, []
        for ob in baked:
            rgb = rgb_pixels(ob.photon_bake.image)
            if not np.isfinite(rgb).all() or (rgb < 0).any():
                bad.append(ob.name)
            means[ob.name] = float(rgb.mean())
        assert not bad, f"maps with non-finite or negative texels: {bad[:20]}"
        lit = [n for n, m in means.items() if m > 0]
        black = sorted(n for n, m in means.items() if m == 0 and not named_in(n, warnings))
        passes = ", ".join(f"{p} {getattr(s, 'stat_seconds_' + p):.0f}"
                           for p in ("unwrap", "direct", "photons", "final", "assign"))
        print(f"\n{name}: bake {seconds:.1f} s, {cpu:.0f} CPU s (load {os.getloadavg()[0]:.1f} on "
              f"{os.cpu_count()} CPUs; passes {passes} s), "
              f"{len(meshes)} rendered meshes: {len(baked)} baked ({len(lit)} lit), {len(skipped)} warned "
              f"without a map; {len(warnings)} warnings; {int(s.stat_texels):,} texels; "
              f"settings {overrides or 'defaults'}")
        assert len(lit) > len(baked) / 2, f"most maps are black: only {len(lit)} of {len(baked)} have light"
        assert not black, f"{len(black)} of {len(baked)} objects baked black without a warning: {black[:12]}"
        dark_lines = [w for w in warnings if any(reason in w for reason in DARK_REASONS)]
        unexplained = sorted(n for n, m in means.items() if m == 0 and not named_in(n, dark_lines))
        assert not unexplained, f"black maps not named as unlit or undecided: {unexplained[:12]}"
        behind, capped = EXPECTED[name]
        behind_line = [w for w in warnings if "back of some faces" in w]
        for n in behind:
            assert means[n] > 0 and named_in(n, behind_line), (n, means[n], behind_line)
        assert (s.stat_flipped_m2 > 0) == bool(behind_line)
        capped_line = [w for w in warnings if "Max Resolution" in w]
        for n in capped:
            assert named_in(n, capped_line) and n in s.stat_capped, (n, capped_line, s.stat_capped)
        assert bool(capped) == bool(capped_line), capped_line
    finally:
        bpy.ops.wm.read_homefile(use_empty=True)
