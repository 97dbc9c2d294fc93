"""End to end with the photon engine: the demo's Cornell box, re-bake, cancel, headless script and CLI."""

from __future__ import annotations

import importlib.util
import os
import runpy
import sys

import bpy
import numpy as np
import pytest

import pb_scenes as S
from pb_helpers import flux, snapshot
from photon_bake.blender import cli, operators
from photon_bake.blender.extract import extract

pytestmark = pytest.mark.blender
REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def load_demo():
    spec = importlib.util.spec_from_file_location("photon_bake_demo", os.path.join(REPO, "tools", "demo.py"))
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def small_scene():
    S.simple_scene()
    for ob in bpy.data.objects:
        if ob.type == 'MESH':
            ob.photon_bake.resolution = 32


def test_demo_cornell_box(empty, tmp_path):
    """``make demo`` at toy settings: images saved as EXR, UVs written, materials wired, stats filled, PNG."""
    demo = load_demo()
    out = tmp_path / "out"
    assert demo.main(["--out", str(out), "--photons", "100000", "--texels-per-unit", "32", "--workers", "1",
                      "--size", "48", "--samples", "1"]) == 0
    assert (out / "cornell_box.blend").is_file() and (out / "cornell_box.png").is_file()
    bpy.ops.wm.open_mainfile(filepath=str(out / "cornell_box.blend"))
    s = bpy.context.scene.photon_bake
    assert s.has_stats and s.stat_photons >= 100000 and s.stat_ray_segments > s.stat_photons
    assert s.stat_objects == 7 and s.stat_texels > 0 and s.stat_seconds_trace > 0
    # PHYSICAL with the default FULL gather: each pass timed, the gathering passes' rays counted
    assert s.method == 'PHYSICAL' and s.gather == 'FULL'
    assert all(getattr(s, f"stat_seconds_{name}") > 0 for name in ("unwrap", "direct", "photons", "final"))
    assert s.stat_rays_direct >= s.stat_texels and s.stat_rays_final >= s.stat_texels
    for name in ("floor", "ceiling", "back_wall", "left_wall", "right_wall", "short_block", "tall_block"):
        ob = bpy.data.objects[name]
        img = ob.photon_bake.image
        assert img is not None and img.source == 'FILE' and img.is_float
        assert os.path.isfile(bpy.path.abspath(img.filepath)) and img.filepath.endswith(".exr")
        assert [l.name for l in ob.data.uv_layers] == ["PhotonBake"]  # the box has no other UV maps
        mat = ob.material_slots[0].material
        assert ob.material_slots[0].link == 'OBJECT' and mat.get("photon_bake_source") == name
        assert any(n.type == 'TEX_IMAGE' and n.image == img for n in mat.node_tree.nodes)
        px = np.empty(img.size[0] * img.size[1] * 4, np.float32)
        img.pixels.foreach_get(px)
        assert px.reshape(-1, 4)[:, :3].mean() > 0
    assert bpy.data.objects["light"].photon_bake.image is None


def test_rebake_and_clear(empty):
    small_scene()
    before = snapshot()
    assert bpy.ops.photon_bake.bake() == {'FINISHED'}
    first = snapshot()
    assert bpy.ops.photon_bake.bake() == {'FINISHED'}
    assert snapshot() == first  # the re-bake replaced everything, nothing duplicated
    assert bpy.ops.photon_bake.clear() == {'FINISHED'}
    assert snapshot() == before


def test_cancel_leaves_scene_unchanged(empty):
    small_scene()
    before = snapshot()
    from photon_bake.engine.errors import BakeCancelled

    calls = []

    def cancel():
        calls.append(1)
        return len(calls) > 3  # after the bake has started tracing

    with pytest.raises(BakeCancelled):
        operators.run_bake(bpy.context, cancel=cancel)
    assert snapshot() == before and not bpy.context.scene.photon_bake.has_stats


def test_operator_error_is_clear(empty):
    S.plane("Floor")
    with pytest.raises(RuntimeError, match="no light"):
        bpy.ops.photon_bake.bake()


def test_headless_script_and_cli(empty, tmp_path, monkeypatch, capsys):
    small_scene()
    blend = tmp_path / "scene.blend"
    bpy.context.scene.photon_bake.photons = 20000
    bpy.ops.wm.save_as_mainfile(filepath=str(blend))

    # blender -b scene.blend --python bake.py -- --photons 30000
    script = tmp_path / "bake.py"
    script.write_text(
        "import sys, bpy\n"
        "args = sys.argv[sys.argv.index('--') + 1:]\n"
        "bpy.context.scene.photon_bake.photons = int(args[args.index('--photons') + 1])\n"
        "bpy.ops.photon_bake.bake()\n"
        "bpy.ops.wm.save_mainfile()\n")
    bpy.ops.wm.open_mainfile(filepath=str(blend))
    monkeypatch.setattr(sys, "argv", ["blender", "-b", str(blend), "--python", str(script), "--",
                                      "--photons", "30000"])
    runpy.run_path(str(script), run_name="__main__")
    bpy.ops.wm.open_mainfile(filepath=str(blend))
    assert bpy.context.scene.photon_bake.stat_photons >= 30000
    assert bpy.data.objects["Floor"].photon_bake.image is not None
    assert (tmp_path / "lightmaps").is_dir()

    # blender --command photon_bake scene.blend --photons 40000 --seed 3 --output maps --save
    monkeypatch.chdir(tmp_path)
    capsys.readouterr()
    rc = cli.main([str(blend), "--photons", "40000", "--seed", "3", "--method", "physical", "--output", "maps",
                   "--lit-side", "front", "--save"])
    out = capsys.readouterr()
    assert rc == 0, out.err
    assert "Photon Bake:" in out.out and "%" in out.out
    bpy.ops.wm.open_mainfile(filepath=str(blend))
    s = bpy.context.scene.photon_bake
    assert s.stat_photons >= 40000 and s.seed == 3 and s.lit_side == 'FRONT' and s.stat_seconds_sides == 0
    img = bpy.data.objects["Floor"].photon_bake.image
    assert os.path.dirname(bpy.path.abspath(img.filepath)) == str(tmp_path / "maps")

    # --refine with other post-pass settings re-runs only them on the saved file's bake
    before = np.array(img.pixels[:])
    capsys.readouterr()
    rc = cli.main([str(blend), "--refine", "--denoiser", "none", "--no-stitch", "--save"])
    out = capsys.readouterr()
    assert rc == 0 and "Refined" in out.out, out.err
    bpy.ops.wm.open_mainfile(filepath=str(blend))
    s = bpy.context.scene.photon_bake
    assert (s.denoiser, s.stitch_seams) == ('NONE', False) and s.stat_photons >= 40000
    assert not np.array_equal(np.array(bpy.data.objects["Floor"].photon_bake.image.pixels[:]), before)

    # a failing bake: exit code 1, message on stderr
    for ob in [o for o in bpy.data.objects if o.type == 'LIGHT']:
        bpy.data.objects.remove(ob)
    bpy.ops.wm.save_mainfile()
    rc = cli.main([str(blend)])
    assert rc == 1 and "no light" in capsys.readouterr().err


def test_packed_when_unsaved(empty):
    small_scene()
    assert bpy.ops.photon_bake.bake() == {'FINISHED'}
    for ob in bpy.data.objects:
        if ob.type == 'MESH':
            assert ob.photon_bake.image.packed_file is not None


def test_shared_mesh_and_material(empty):
    S.light("POINT", 300.0, location=(0, 0, 3))
    mat = S.material("Shared", (0.6, 0.6, 0.6))
    a = S.box("A", mat=mat, location=(-1, 0, 0.5))
    b = bpy.data.objects.new("B", a.data)
    b.location = (1, 0, 0.5)
    b.rotation_euler = (0.3, 0.7, 1.1)  # xatlas alone would chart a rotated, scaled instance differently
    b.scale = (1.5, 1.0, 0.8)
    bpy.context.scene.collection.objects.link(b)
    S.plane("Floor", 6.0, mat=S.material("FloorMat"))
    for ob in (a, b):
        ob.photon_bake.resolution = 32
    assert bpy.ops.photon_bake.bake() == {'FINISHED'}
    assert a.photon_bake.image != b.photon_bake.image
    assert a.material_slots[0].material != b.material_slots[0].material
    assert [l.name for l in a.data.uv_layers] == ["PhotonBake"]
    pa, pb = (np.empty(32 * 32 * 4, np.float32) for _ in range(2))
    a.photon_bake.image.pixels.foreach_get(pa)
    b.photon_bake.image.pixels.foreach_get(pb)
    assert not np.array_equal(pa, pb)  # each instance got its own lighting
    before = snapshot()
    assert bpy.ops.photon_bake.clear() == {'FINISHED'}
    assert "PhotonBake" not in a.data.uv_layers and snapshot() != before


def _drive_modal(job, extracted, first_event):
    """Run the operator's modal() the way Blender's event loop would (the bpy module never calls invoke())."""
    import time
    import types

    op_cls = operators.PHOTONBAKE_OT_bake
    fake = types.SimpleNamespace(_job=job, _extracted=extracted, _started=time.perf_counter(), _timer=None,
                                 reports=[])
    fake._report_warnings = lambda warnings: op_cls._report_warnings(fake, warnings)
    fake.report = lambda kind, msg: fake.reports.append((set(kind), msg))
    fake._end = lambda ctx: op_cls._end(fake, ctx)
    operators._state["running"] = job
    job.start()
    event = types.SimpleNamespace(type=first_event)
    deadline = time.time() + 120
    while time.time() < deadline:
        res = op_cls.modal(fake, bpy.context, event)
        if res != {'PASS_THROUGH'}:
            return res, fake.reports
        event = types.SimpleNamespace(type='TIMER')
        time.sleep(0.05)
    raise AssertionError("modal bake did not finish")


def test_modal_progress_cancel_and_finish(empty):
    from photon_bake.engine.bake import BakeJob

    small_scene()
    bpy.context.scene.photon_bake.photons = 400_000
    before = snapshot()
    extracted = extract(bpy.context)
    job = BakeJob(extracted.scene, extracted.settings)
    res, reports = _drive_modal(job, extracted, 'ESC')
    assert res == {'CANCELLED'} and any("cancelled" in m for _k, m in reports)
    assert snapshot() == before and operators._state["running"] is None
    wm = bpy.context.window_manager
    assert not wm.photon_bake_running and "Cancelled" in wm.photon_bake_status

    extracted = extract(bpy.context)
    job = BakeJob(extracted.scene, extracted.settings)
    res, reports = _drive_modal(job, extracted, 'TIMER')
    assert res == {'FINISHED'}, reports
    assert wm.photon_bake_progress == 1.0 and "Baked 2 lightmap(s)" in wm.photon_bake_status
    assert bpy.data.objects["Floor"].photon_bake.image is not None


def test_suzanne_ngons_split_and_restored(empty):
    """xatlas cuts some of Suzanne's quads along a diagonal: those are split so every corner keeps its UV."""
    S.light("POINT", 300.0, location=(0, -2, 2))
    bpy.ops.mesh.primitive_monkey_add()
    ob = bpy.context.object
    ob.photon_bake.resolution = 64
    before = snapshot()
    polys = len(ob.data.polygons)
    msg, warnings = operators.run_bake(bpy.context)
    assert any("Suzanne" in w and "n-gon(s)" in w for w in warnings), warnings
    assert len(ob.data.polygons) > polys
    assert bpy.ops.photon_bake.clear() == {'FINISHED'}
    assert snapshot() == before and len(ob.data.polygons) == polys


def test_paper_method(empty):
    small_scene()
    s = bpy.context.scene.photon_bake
    s.method, s.gather = 'PAPER', 'FULL'  # PAPER ignores gather: the paper's pure histogram, no gathering pass
    assert bpy.ops.photon_bake.bake() == {'FINISHED'}
    assert s.stat_seconds_photons > 0 and (s.stat_seconds_direct, s.stat_seconds_final) == (0, 0)
    assert (s.stat_rays_direct, s.stat_rays_final) == (0, 0)
    peak = []
    for ob in bpy.data.objects:
        if ob.type == 'MESH':
            img = ob.photon_bake.image
            px = np.empty(img.size[0] * img.size[1] * 4, np.float32)
            img.pixels.foreach_get(px)
            peak.append(px.reshape(-1, 4)[:, :3].max(axis=0))
    assert np.allclose(np.max(peak, axis=0), 1.0, atol=1e-5)  # brightest texel = 1 per channel, over all maps


def test_mirrored_plane_bakes_like_its_twin(empty):
    """A plane with scale (−1, 1, 1) gets the light its unmirrored twin gets (it baked black when the reversed
    winding made its lit side the back face). The planes only receive direct photons (they face up and are
    coplanar), so each holds n_i = F_i·N/Φ photons and its flux F_i has the binomial noise F_i/√n_i."""
    from photon_bake.engine.bake import bake

    lamp_w = 100.0
    S.light("POINT", lamp_w, location=(0, 0, 1.5))
    plain = S.plane("Plain", 1.0, location=(-0.75, 0, 0), subdiv=2)
    mirrored = S.plane("Mirrored", 1.0, location=(0.75, 0, 0), subdiv=2)
    mirrored.scale = (-1.0, 1.0, 1.0)
    for ob in (plain, mirrored):
        ob.photon_bake.resolution = 16
    bpy.context.scene.photon_bake.photons = photons = 200_000
    extracted = extract(bpy.context)
    result = bake(extracted.scene, extracted.settings)
    f = {lm.name: flux(lm)[0] for lm in result.lightmaps}
    hits = {name: value * photons / lamp_w for name, value in f.items()}
    assert min(hits.values()) > 1000, f
    band = 4 * np.sqrt(sum(f[n] ** 2 / hits[n] for n in f))
    assert abs(f["Plain"] - f["Mirrored"]) <= band, (f, band)


def test_degenerate_faces_modifiers_and_empty_meshes_bake(empty):
    """What real scenes hold bakes as it is: a floor with a zero-area face, a subdivided cube (its evaluated mesh
    baked into a copy) and an empty mesh object; Clear puts everything back."""
    S.light("POINT", 200.0, location=(0.5, -0.5, 2.5))
    floor = S.mesh_object("Floor", [(-2, -2, 0), (2, -2, 0), (2, 2, 0), (-2, 2, 0), (0, -2, 0)],
                          [(0, 1, 2), (0, 2, 3), (0, 4, 1)], S.material("FloorMat", (0.7, 0.7, 0.7)))
    cube = S.box("Cube", 1.0, mat=S.material("CubeMat", (0.8, 0.2, 0.2)), location=(0, 0, 0.5))
    cube.modifiers.new("Subdivision", 'SUBSURF')
    S.mesh_object("Nothing", [(0, 0, 0)], [])
    for ob in (floor, cube):
        ob.photon_bake.resolution = 32
    before = snapshot()
    msg, warnings = operators.run_bake(bpy.context)
    assert any("1 zero-area faces in 1 object were skipped" in w for w in warnings), warnings
    assert any("'Nothing' has no faces" in w for w in warnings), warnings
    assert any("'Cube': its modifiers (Subdivision)" in w for w in warnings), warnings
    for ob in (floor, cube):
        img = ob.photon_bake.image
        px = np.empty(img.size[0] * img.size[1] * 4, np.float32)
        img.pixels.foreach_get(px)
        assert np.isfinite(px).all() and px.reshape(-1, 4)[:, :3].mean() > 0, ob.name
    assert len(cube.data.polygons) > 12 and not cube.modifiers["Subdivision"].show_render
    assert bpy.ops.photon_bake.clear() == {'FINISHED'}
    assert snapshot() == before


def test_an_object_lit_from_behind_is_baked_from_behind_and_reported(empty):
    """A plane whose normals point away from the sun: with Lit Side Auto (the default) it is baked on its back,
    as brightly as the plane facing the sun, and the warnings and Last Bake say so; with Front it bakes black and
    the warnings name it as dark."""
    import photon_bake.blender.operators as operators

    S.plane("Lit")
    S.plane("Flipped", flip=True, location=(4, 0, 0))  # its front faces the ground
    sun = bpy.data.objects.new("Sun", bpy.data.lights.new("Sun", 'SUN'))
    bpy.context.collection.objects.link(sun)
    s = bpy.context.scene.photon_bake
    s.photons, s.texels_per_unit, s.output_dir = 20_000, 4.0, "//maps/"
    assert s.lit_side == 'AUTO'
    _, warnings = operators.run_bake(bpy.context)
    behind = [w for w in warnings if "back of some faces" in w]
    assert len(behind) == 1 and "'Flipped' (100% of its area)" in behind[0] and "'Lit'" not in behind[0], warnings
    assert not any("almost no light" in w for w in warnings), warnings
    assert s.stat_flipped_m2 == pytest.approx(4.0) and s.stat_seconds_sides > 0
    lit, flipped = (np.array(bpy.data.objects[n].photon_bake.image.pixels[:]).reshape(-1, 4)[:, 0]
                    for n in ("Lit", "Flipped"))
    assert flipped.mean() == pytest.approx(lit.mean(), rel=1e-3)  # a sun of no angle: exact direct light

    s.lit_side = 'FRONT'
    _, warnings = operators.run_bake(bpy.context)
    named = [w for w in warnings if "almost no light" in w]
    assert len(named) == 1 and "'Flipped'" in named[0] and "'Lit'" not in named[0], warnings
    assert s.stat_flipped_m2 == 0.0


def test_refine_reruns_the_post_passes_on_the_kept_raw_bake(empty, tmp_path):
    """Refine with another strength gives the maps of a bake with it; Clear removes the raw files; a Refine of
    a moved object asks for a bake."""
    small_scene()
    s = bpy.context.scene.photon_bake
    s.photons, s.workers, s.output_dir = 20_000, 2, str(tmp_path / "maps") + os.sep
    s.direct_samples, s.gather_samples = 8, 16
    s.denoise_strength = 3.0
    assert bpy.ops.photon_bake.bake() == {'FINISHED'}
    wanted = {ob.name: np.array(ob.photon_bake.image.pixels[:]) for ob in bpy.data.objects if ob.type == 'MESH'}
    s.denoise_strength = 1.0
    assert bpy.ops.photon_bake.bake() == {'FINISHED'}
    raws = sorted(p.name for p in (tmp_path / "maps").iterdir() if p.name.endswith(".photon_bake_raw.npz"))
    assert raws == ["Cube_PhotonBake.photon_bake_raw.npz", "Floor_PhotonBake.photon_bake_raw.npz"]
    s.denoise_strength = 3.0
    assert bpy.ops.photon_bake.refine() == {'FINISHED'}
    assert s.last_message.startswith("Refined 2 lightmap(s)")
    for ob in (o for o in bpy.data.objects if o.type == 'MESH'):
        np.testing.assert_array_equal(np.array(ob.photon_bake.image.pixels[:]), wanted[ob.name])
        ob.photon_bake.image.reload()  # the EXR file holds the refined map too
        np.testing.assert_array_equal(np.array(ob.photon_bake.image.pixels[:]), wanted[ob.name])
    raw = tmp_path / "maps" / "Floor_PhotonBake.photon_bake_raw.npz"
    kept = raw.read_bytes()
    raw.write_bytes(b"not a raw bake")
    with pytest.raises(RuntimeError, match="Object 'Floor': its raw bake .* cannot be read"):
        bpy.ops.photon_bake.refine()
    raw.write_bytes(kept)
    bpy.data.objects["Cube"].location.x += 0.5
    bpy.context.view_layer.update()
    with pytest.raises(RuntimeError, match="Object 'Cube' changed since it was baked"):
        bpy.ops.photon_bake.refine()
    assert bpy.ops.photon_bake.clear() == {'FINISHED'}
    assert not [p for p in (tmp_path / "maps").iterdir() if p.name.endswith(".photon_bake_raw.npz")]
    with pytest.raises(RuntimeError, match="There is no bake to refine"):
        bpy.ops.photon_bake.refine()
    # a re-bake into packed images (a '//' folder of an unsaved file) replaces the raw bake of the one before
    assert bpy.ops.photon_bake.bake() == {'FINISHED'}
    s.output_dir = "//lightmaps/"
    assert bpy.ops.photon_bake.bake() == {'FINISHED'}
    assert not [p for p in (tmp_path / "maps").iterdir() if p.name.endswith(".photon_bake_raw.npz")]
    with pytest.raises(RuntimeError, match="Object '.*' has no raw bake to refine"):
        bpy.ops.photon_bake.refine()
