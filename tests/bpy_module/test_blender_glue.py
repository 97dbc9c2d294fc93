"""The Blender glue without running the photon engine: registration, extraction, validation, assignment, clear.

Assignment is fed a hand-made result (per-loop UVs and known pixels) so these tests run in seconds.
"""

from __future__ import annotations

import dataclasses
import math
import os
import types

import bpy
import numpy as np
import pytest

import pb_scenes as S
import photon_bake.blender.assign as assign_stage
from pb_helpers import fake_bake, fake_result, snapshot
from photon_bake.blender import cli, compat, operators
from photon_bake.blender.assign import assign
from photon_bake.blender.assign.clear import clear
from photon_bake.blender.assign.stats import store_stats
from photon_bake.blender.extract import extract
from photon_bake.blender.properties import bake_settings
from photon_bake.blender.records import AssignError, ExtractError
from photon_bake.engine.bake import BakeStats
from photon_bake.engine.settings import BakeSettings

pytestmark = pytest.mark.blender


# ------------------------------------------------------------------------------------------- registration

def test_registered(empty):
    assert hasattr(bpy.ops.photon_bake, "bake") and hasattr(bpy.ops.photon_bake, "clear")
    s = empty.photon_bake
    assert (s.uv_layer, s.output_dir, s.unwrap, s.method) == ("PhotonBake", "//lightmaps/", "XATLAS", "PHYSICAL")
    assert bpy.types.PHOTONBAKE_PT_panel.bl_context == "render"
    assert cli._handle is not None
    ob = S.plane("P")
    assert ob.photon_bake.include and ob.photon_bake.resolution == 0 and ob.photon_bake.image is None


def test_scene_settings_default_to_the_engines(empty):
    """Every BakeSettings field is a scene property of the same name with the engine's default (batch_photons,
    an engine detail, aside), so a scene that was never touched bakes as the engine would."""
    rna = empty.photon_bake.bl_rna.properties
    for f in dataclasses.fields(BakeSettings):
        if f.name == "batch_photons":
            continue
        assert f.name in rna, f.name
        assert rna[f.name].default == pytest.approx(f.default), f.name
    assert [item.identifier for item in rna["gather"].enum_items] == ["FULL", "DIRECT", "NONE"]


def test_gather_settings_reach_bake_settings(empty):
    S.light("POINT", 10.0)
    S.plane("Floor")
    s = empty.photon_bake
    s.gather, s.direct_samples, s.gather_samples = 'DIRECT', 5, 33
    got = extract(bpy.context).settings
    assert (got.gather, got.direct_samples, got.gather_samples) == ("DIRECT", 5, 33)
    assert got.gathers_direct and not got.gathers_final
    s.gather = 'NONE'
    assert not extract(bpy.context).settings.gathers_direct
    s.gather, s.method = 'FULL', 'PAPER'  # kept in the settings, ignored by the engine for PAPER
    got = extract(bpy.context).settings
    assert got.gather == "FULL" and not got.gathers_direct
    s.direct_samples = s.gather_samples = 0  # the hard minimum is 1
    assert (s.direct_samples, s.gather_samples) == (1, 1)


# ------------------------------------------------------------------------------------------- extraction

def test_light_conversion(empty):
    S.plane("Floor")
    pt = S.light("POINT", 100.0, location=(1, 2, 3), shadow_soft_size=0.2, color=(1, 0.5, 0.25))
    if hasattr(pt.data, "exposure"):
        pt.data.exposure = 1.0
    spot = S.light("SPOT", 50.0, rotation=(math.radians(90), 0, 0), spot_size=1.0, spot_blend=0.3)
    area = S.light("AREA", 40.0, shape='RECTANGLE', size=2.0, size_y=0.5)
    area.scale = (2.0, 1.0, 1.0)
    sun = S.light("SUN", 3.0, rotation=(math.radians(60), 0, 0), angle=0.1)
    p = extract(bpy.context)
    lights = {type(l).__name__: l for l in p.scene.lights}
    exp = 2.0 if hasattr(pt.data, "exposure") else 1.0
    assert lights["PointLight"].power_w == pytest.approx(100.0 * exp)
    assert lights["PointLight"].radius_m == pytest.approx(0.2)
    assert np.allclose(lights["PointLight"].color, (1, 0.5, 0.25))
    assert np.allclose(lights["PointLight"].position, (1, 2, 3))
    sp = lights["SpotLight"]
    assert np.allclose(sp.direction, (0, 1, 0), atol=1e-6)  # -Z rotated 90° about X
    assert (sp.cone_angle_rad, sp.blend) == (pytest.approx(1.0), pytest.approx(0.3))
    ar = lights["AreaLight"]
    assert (ar.size_x_m, ar.size_y_m, ar.shape) == (pytest.approx(4.0), pytest.approx(0.5), "RECTANGLE")
    assert np.allclose(ar.normal, (0, 0, -1))
    assert ar.power_w == pytest.approx(40.0)
    if hasattr(area.data, "normalize"):
        area.data.normalize = False
        p = extract(bpy.context)
        ar2 = [l for l in p.scene.lights if type(l).__name__ == "AreaLight"][0]
        assert ar2.power_w == pytest.approx(40.0 * 4.0 * 0.5)  # L = P/π: flux scales with the area
    su = lights["SunLight"]
    assert su.irradiance_w_m2 == pytest.approx(3.0) and su.angle_rad == pytest.approx(0.1)
    assert np.allclose(su.direction, (0, math.sin(math.radians(60)), -math.cos(math.radians(60))), atol=1e-6)


def test_unsupported_lights_warn(empty):
    S.plane("Floor")
    S.light("SPOT", 50.0, use_square=True)
    S.light("AREA", 50.0, spread=math.radians(90))
    p = extract(bpy.context)
    text = " | ".join(p.warnings)
    assert "square spots" in text and "spread 90°" in text and "spot_light" in text


def test_world(empty):
    S.plane("Floor")
    world = bpy.data.worlds.new("W")
    empty.world = world
    compat.ensure_nodes(world)
    bg = world.node_tree.nodes["Background"]
    bg.inputs["Color"].default_value = (0.5, 0.25, 1.0, 1.0)
    bg.inputs["Strength"].default_value = 2.0
    p = extract(bpy.context)  # the world is the only light: no error
    assert np.allclose(p.scene.world_radiance, (1.0, 0.5, 2.0))
    sky = world.node_tree.nodes.new("ShaderNodeTexSky")
    world.node_tree.links.new(sky.outputs[0], bg.inputs["Color"])
    S.light("POINT", 10.0)
    p = extract(bpy.context)
    assert np.allclose(p.scene.world_radiance, 0) and any("World 'W'" in w for w in p.warnings)


def test_materials(empty):
    S.light("POINT", 10.0)
    a = S.plane("A", mat=S.material("Principled", (0.2, 0.4, 0.6), emission=(1, 0.5, 0), strength=3.0))
    b = S.plane("B", mat=S.material("Diffuse", (0.3, 0.3, 0.1), shader="DIFFUSE"), location=(3, 0, 0))
    c = S.plane("C", mat=S.material("Lamp", emission=(1, 1, 1), strength=5.0, shader="EMISSION"),
                location=(6, 0, 0))
    d = S.plane("D", location=(9, 0, 0))  # no material: Blender's grey
    img = bpy.data.images.new("tex", 2, 2)
    img.pixels.foreach_set(np.array([1, 0, 0, 1] * 4, np.float32))
    tmat = S.material("Textured")
    tex = tmat.node_tree.nodes.new("ShaderNodeTexImage")
    tex.image = img
    tmat.node_tree.links.new(tex.outputs["Color"], tmat.node_tree.nodes["Principled BSDF"].inputs["Base Color"])
    S.plane("E", mat=tmat, location=(12, 0, 0))
    p = extract(bpy.context)
    objs = {o.name: o for o in p.scene.objects}
    assert np.allclose(objs["A"].albedo, (0.2, 0.4, 0.6)) and np.allclose(objs["A"].emission, (3, 1.5, 0))
    assert np.allclose(objs["B"].albedo, (0.3, 0.3, 0.1)) and np.allclose(objs["B"].emission, 0)
    assert np.allclose(objs["C"].albedo, 0) and np.allclose(objs["C"].emission, 5)
    assert np.allclose(objs["D"].albedo, 0.8)
    assert np.allclose(objs["E"].albedo[0], (1, 0, 0), atol=1e-3)
    assert any("Material 'Textured'" in w and "'tex'" in w for w in p.warnings)


def test_material_per_triangle(empty):
    S.light("POINT", 10.0)
    ob = S.plane("Two", subdiv=1, mat=S.material("Red", (1, 0, 0)))
    ob.data.materials.append(S.material("Blue", (0, 0, 1)))
    ob.data.polygons[1].material_index = 1
    p = extract(bpy.context)
    alb = p.scene.objects[0].albedo
    assert np.allclose(alb[0], (1, 0, 0)) and np.allclose(alb[1], (0, 0, 1))


def test_hidden_and_selection(empty):
    S.light("POINT", 10.0)
    a, b = S.plane("A"), S.plane("B", location=(3, 0, 0))
    hidden = S.plane("Hidden", location=(6, 0, 0))
    hidden.hide_render = True
    b.photon_bake.include = False
    p = extract(bpy.context)
    assert [(o.name, o.bake) for o in p.scene.objects] == [("A", True), ("B", False)]
    off = S.box("Disabled", location=(9, 0, 0))
    off.hide_viewport = True  # not evaluated: its transform and modifiers are unknown, so it is left out
    coll = bpy.data.collections.new("Props")
    inst = bpy.data.objects.new("Instancer", None)
    inst.instance_type = 'COLLECTION'
    inst.instance_collection = coll
    empty.collection.objects.link(inst)
    eye = S.box("EyeHidden", location=(0, 6, 0))
    eye.hide_set(True)  # hidden in the viewport only: still renders, still baked
    p = extract(bpy.context)
    assert [o.name for o in p.scene.objects] == ["A", "EyeHidden", "B"]  # baked ones first
    assert np.allclose(p.scene.objects[1].positions.mean(axis=0), (0, 6, 0))
    assert any("'Disabled' is disabled in viewports" in w for w in p.warnings)
    assert any("'Instancer' instances collection 'Props'" in w for w in p.warnings)
    for ob in (off, inst, eye):
        bpy.data.objects.remove(ob)
    empty.photon_bake.selection = 'SELECTED'
    b.photon_bake.include = True
    a.select_set(False)
    b.select_set(True)
    p = extract(bpy.context)
    assert {o.name: o.bake for o in p.scene.objects} == {"A": False, "B": True}


# ------------------------------------------------------------------------------------------- bad input

def expect_error(match):
    before = snapshot()
    with pytest.raises(ExtractError, match=match):
        extract(bpy.context)
    assert snapshot() == before


def test_no_meshes(empty):
    S.light("POINT", 10.0)
    expect_error("No mesh objects to bake")


def test_no_lights(empty):
    S.plane("Floor")
    expect_error("no light")


def test_nan_faces(empty):
    S.light("POINT", 10.0)
    ob = S.plane("Broken")
    ob.data.vertices[0].co = (float("nan"), 0, 0)
    expect_error("Object 'Broken' has vertices with NaN")


def test_zero_area_faces_are_reported_once(empty):
    """Zero-area faces are baked around, reported in one warning for the whole bake, worst objects first; an
    object with only zero-area faces, and one with no faces, get no map and one warning line each."""
    S.light("POINT", 10.0)
    flat = [(0, 0, 0), (1, 0, 0), (2, 0, 0), (0, 1, 0), (3, 0, 0)]
    S.mesh_object("Flat", flat, [(0, 1, 2), (0, 1, 3), (1, 2, 4)])  # two collinear triangles
    S.mesh_object("Sliver", flat, [(0, 1, 2), (0, 1, 3)], location=(0, 3, 0))
    S.mesh_object("Dust", flat, [(0, 1, 2)], location=(0, 6, 0))
    S.mesh_object("Empty", flat, [], location=(0, 9, 0))
    before = snapshot()
    extracted, _result, _w = fake_bake(bpy.context)
    assert [t.object_name for t in extracted.targets] == ["Flat", "Sliver"]
    flat_ob = extracted.scene.objects[extracted.targets[0].index]
    assert len(flat_ob.triangles) == 3  # kept: their corners need UVs, the engine gives them no texels
    skipped = [w for w in extracted.warnings if "zero-area faces" in w]
    assert skipped == ["3 zero-area faces in 2 objects were skipped: they get no texels and take their "
                       "neighbours' lightmap UVs (most in 'Flat' (2), 'Sliver' (1))"]
    assert sum("'Dust'" in w for w in extracted.warnings) == 1
    assert any("'Dust': every face has zero area, so it gets no lightmap" in w for w in extracted.warnings)
    assert any("'Empty' has no faces and gets no lightmap" in w for w in extracted.warnings)
    assert bpy.data.objects["Dust"].photon_bake.image is None
    clear()
    assert snapshot() == before


def test_mirrored_object_keeps_its_rendered_front_face(empty):
    """A negative scale reverses the world-space winding; the corners are reversed so that the engine's front
    face (counter-clockwise) is the face Blender renders as the front, and the loops follow the corners."""
    S.light("POINT", 10.0)
    plain = S.plane("Plain", subdiv=2)
    mirrored = S.plane("Mirrored", subdiv=2, location=(3, 0, 0))
    mirrored.scale = (-1.0, 1.0, 1.0)
    extracted = extract(bpy.context)
    for target in extracted.targets:
        obj = extracted.scene.objects[target.index]
        c = obj.corners
        normals = np.cross(c[:, 1] - c[:, 0], c[:, 2] - c[:, 0])
        assert np.all(normals[:, 2] > 0), target.object_name  # both planes face up, as Blender renders them
        me = bpy.data.objects[target.object_name].data
        loop_vert = np.array([loop.vertex_index for loop in me.loops])
        assert np.array_equal(loop_vert[target.tri_loops], obj.triangles)  # each corner's loop is its vertex
    assert [o.name for o in extracted.scene.objects] == [plain.name, mirrored.name]
    assert np.allclose(extracted.scene.objects[1].positions.mean(axis=0), (3, 0, 0))


def test_smooth_normals_reach_the_engine_in_world_space(empty):
    """A smooth UV sphere squashed, stretched, mirrored and turned: every corner's shading normal is the
    ellipsoid's normal there (the inverse transpose of the object's matrix applied to the radial direction, which
    the sphere's vertex normals follow to within a few degrees), on the side of the engine's front face. The
    object's matrix itself in place of the inverse transpose tilts them by over 60° here, and a sign lost to the
    mirroring turns them inward."""
    S.light("SUN", 2.0)
    ob = S.uv_sphere("Ball", radius=1.0, segments=16, rings=8, location=(1.0, 2.0, 3.0))
    ob.scale = (-2.0, 1.0, 0.5)
    ob.rotation_euler = (0.3, 0.2, 0.1)
    bpy.context.view_layer.update()
    obj = extracted_object(extract(bpy.context), "Ball")
    m = np.array(ob.matrix_world)
    local = (obj.positions.astype(np.float64) - m[:3, 3]) @ np.linalg.inv(m[:3, :3]).T  # on the unit sphere
    expected = local @ np.linalg.inv(m[:3, :3])  # (M⁻ᵀ p)ᵀ = pᵀ M⁻¹
    expected /= np.linalg.norm(expected, axis=1, keepdims=True)
    normals = obj.corner_normals / np.linalg.norm(obj.corner_normals, axis=2, keepdims=True)
    cos = (normals * expected[obj.triangles]).sum(axis=2)
    assert cos.min() > math.cos(math.radians(5)), math.degrees(math.acos(cos.min()))
    c = obj.corners
    front = np.cross(c[:, 1] - c[:, 0], c[:, 2] - c[:, 0])
    assert ((normals * front[:, None]).sum(axis=2) > 0).all()


def extracted_object(extracted, name):
    return next(o for o in extracted.scene.objects if o.name == name)


def test_shape_key_moves_the_baked_face(empty):
    """The evaluated mesh is baked: a shape key that lifts one face is where the bake sees that face, and the
    lightmap UVs still go to the object's own mesh (same topology)."""
    S.light("POINT", 10.0)
    ob = S.plane("Keyed", subdiv=2)
    ob.shape_key_add(name="Basis")
    lift = ob.shape_key_add(name="Lift")
    for v in (0, 1, 3, 4):  # the corners of the first quad
        lift.data[v].co.z = 0.5
    lift.value = 1.0
    extracted = extract(bpy.context)
    obj, target = extracted.scene.objects[0], extracted.targets[0]
    assert not target.evaluated
    assert sorted(np.round(obj.positions[:, 2], 6)) == [0.0] * 5 + [0.5] * 4
    before = snapshot()
    fake_bake(bpy.context)
    assert "PhotonBake" in ob.data.uv_layers and ob.data.shape_keys is not None
    clear()
    assert snapshot() == before


@pytest.mark.parametrize("kind", ["SUBSURF", "MIRROR"])
def test_topology_modifiers_bake_into_a_restorable_copy(empty, kind):
    """A modifier that changes the topology: the evaluated mesh is baked into a copy that replaces the object's
    mesh with the modifiers turned off (they would apply twice), with a warning; Clear restores the mesh and the
    modifier stack exactly. As an occluder the object is traced with its evaluated geometry."""
    S.light("POINT", 10.0)
    ob = S.box("Modelled", mat=S.material("M"))
    md = ob.modifiers.new("Change", kind)
    if kind == 'MIRROR':
        md.use_mirror_merge = False  # keep the mirrored half's vertices: the topology doubles
    me = ob.data
    before = snapshot()
    extracted = extract(bpy.context)
    target = extracted.targets[0]
    assert target.evaluated and target.modifiers == ("Change",)
    assert target.bake_topology != target.topology
    assert len(extracted.scene.objects[0].triangles) > 12
    assert any("'Modelled': its modifiers (Change) change the mesh topology" in w for w in extracted.warnings)
    result = fake_result(extracted)
    assign(bpy.context, extracted, result)
    assert ob.data is not me and ob.data.name == "Modelled [PhotonBake Modelled]"
    assert len(ob.data.polygons) == target.bake_topology[2] and len(me.polygons) == 12
    assert not md.show_viewport and not md.show_render
    got = np.empty(len(ob.data.loops) * 2, np.float32)
    ob.data.uv_layers["PhotonBake"].uv.foreach_get("vector", got)
    assert np.allclose(got.reshape(-1, 2)[target.tri_loops], result.lightmaps[0].uv)
    assert "PhotonBake" not in me.uv_layers  # the user's mesh is untouched
    fake_bake(bpy.context)  # a re-bake sees the copy (modifiers off) and keeps the original's records
    assert ob.data.name == "Modelled [PhotonBake Modelled]" and ob.photon_bake.original_mesh == me
    clear()
    assert snapshot() == before and ob.data == me and md.show_viewport and md.show_render
    ob.photon_bake.include = False
    S.plane("Floor", location=(0, 0, -1))
    occluder = extract(bpy.context).scene.objects[1]
    assert occluder.name == "Modelled" and len(occluder.triangles) > 12


def test_existing_uv_missing(empty):
    S.light("POINT", 10.0)
    S.plane("NoUV")
    empty.photon_bake.unwrap = 'EXISTING'
    expect_error("Object 'NoUV' has no UV map 'PhotonBake'")


def test_existing_uv_used(empty):
    S.light("POINT", 10.0)
    ob = S.plane("WithUV")
    layer = ob.data.uv_layers.new(name="PhotonBake")
    uv = np.array([(0, 0), (1, 0), (1, 1), (0, 1), (0.5, 0.5), (0.25, 0.75)], np.float32)[: len(ob.data.loops)]
    layer.uv.foreach_set("vector", uv.ravel())
    empty.photon_bake.unwrap = 'EXISTING'
    p = extract(bpy.context)
    mo = p.scene.objects[0]
    tl = p.targets[0].tri_loops
    assert np.allclose(mo.lightmap_uv, uv[tl])


def test_output_dir_unwritable(empty, tmp_path):
    S.light("POINT", 10.0)
    S.plane("Floor")
    blocker = tmp_path / "file.txt"
    blocker.write_text("x")
    empty.photon_bake.output_dir = str(blocker / "sub")
    expect_error("cannot be written")


def test_relative_output_unsaved(empty):
    S.light("POINT", 10.0)
    S.plane("Floor")
    empty.photon_bake.output_dir = "lightmaps"
    expect_error("relative but the .blend file is unsaved")
    empty.photon_bake.output_dir = "//lightmaps/"  # '//' in an unsaved file: packed, with a message
    p = extract(bpy.context)
    assert p.output_dir is None and any("packed" in w for w in p.warnings)


def test_resolution_too_large(empty, monkeypatch):
    S.light("POINT", 10.0)
    ob = S.plane("Huge")
    ob.photon_bake.resolution = 16384
    from photon_bake.engine import memory

    monkeypatch.setattr(memory, "available_memory_bytes", lambda: 4 * 2**30)
    expect_error("largest is object 'Huge' at 16384×16384")


def test_memory_estimate_counts_the_gathering_passes_only_when_they_run(empty, monkeypatch):
    """With free memory between the bake's need without and with the gathering passes, PHYSICAL with a gather
    is refused before it starts, while gather NONE and PAPER (which gather nothing) go ahead."""
    from photon_bake.engine import memory

    S.light("POINT", 10.0)
    S.plane("Floor").photon_bake.resolution = 1024
    texels = 1024 * 1024
    between = (memory.bytes_needed(texels, 1, gathered=False) + memory.bytes_needed(texels, 1, gathered=True)) / 2
    monkeypatch.setattr(memory, "available_memory_bytes", lambda: between / memory.FREE_FRACTION)
    s = empty.photon_bake
    for method, gather, refused in (("PHYSICAL", "FULL", True), ("PHYSICAL", "DIRECT", True),
                                    ("PHYSICAL", "NONE", False), ("PAPER", "FULL", False)):
        s.method, s.gather = method, gather
        if refused:
            expect_error("more memory")
        else:
            extract(bpy.context)


# ------------------------------------------------------------------------------------------- assignment

def test_assign_and_clear(empty):
    S.light("POINT", 10.0)
    shared_mat = S.material("Shared", (0.5, 0.5, 0.5))
    a = S.box("A", mat=shared_mat)
    b = S.box("B", mat=shared_mat, location=(3, 0, 0))
    c = bpy.data.objects.new("C", a.data)  # shares A's mesh
    c.location = (0, 3, 0)
    empty.collection.objects.link(c)
    for ob in (a, b):  # the user's own UV maps must stay active
        ob.data.uv_layers.new(name="UVMap")
    before = snapshot()
    extracted, result, _w = fake_bake(bpy.context)
    # images: one per object, float, Linear Rec.709, packed (unsaved file)
    imgs = [ob.photon_bake.image for ob in (a, b, c)]
    assert len({i.name for i in imgs}) == 3
    for img in imgs:
        assert img.is_float and img.colorspace_settings.name == 'Linear Rec.709' and img.packed_file
    # UVs by loop index; the user's UV map stays active and active for render
    for t, lm in zip(extracted.targets, result.lightmaps):
        me = bpy.data.objects[t.object_name].data
        layer = me.uv_layers["PhotonBake"]
        got = np.empty(len(me.loops) * 2, np.float32)
        layer.uv.foreach_get("vector", got)
        assert np.allclose(got.reshape(-1, 2)[t.tri_loops], lm.uv)
        assert me.uv_layers.active.name == "UVMap" and me.uv_layers["UVMap"].active_render
    # materials: object-linked copies, each with its own image, the shared material untouched
    for ob in (a, b, c):
        slot = ob.material_slots[0]
        assert slot.link == 'OBJECT' and slot.material.get("photon_bake_source") == "Shared"
        tex = [n for n in slot.material.node_tree.nodes if n.type == 'TEX_IMAGE']
        assert [n.image for n in tex] == [ob.photon_bake.image]
        uvn = [n for n in slot.material.node_tree.nodes if n.type == 'UVMAP']
        assert uvn[0].uv_map == "PhotonBake"
    assert len(shared_mat.node_tree.nodes) == before["materials"]["Shared"]
    assert empty.photon_bake.has_stats and empty.photon_bake.stat_photons == 1000
    assert empty.photon_bake.stat_seconds_trace == pytest.approx(0.5)  # the photon pass is part of trace
    # the extension's own nodes are never read back as emission: a re-bake sees the original material
    p2 = extract(bpy.context)
    assert all(np.allclose(o.emission, 0) and np.allclose(o.albedo, 0.5) for o in p2.scene.objects)
    # re-bake replaces cleanly (no leftover images or material copies)
    fake_bake(bpy.context, value=(1, 1, 1))
    after_rebake = snapshot()
    assert len(after_rebake["images"]) == 3 and len(after_rebake["materials"]) == 1 + 3
    # clear restores everything exactly
    assert bpy.ops.photon_bake.clear() == {'FINISHED'}
    assert snapshot() == before


def test_clear_restores_object_links(empty):
    S.light("POINT", 10.0)
    data_mat, obj_mat = S.material("DataMat"), S.material("ObjMat", (0.1, 0.9, 0.1))
    ob = S.box("Linked", mat=data_mat)
    ob.material_slots[0].link = 'OBJECT'
    ob.material_slots[0].material = obj_mat
    bare = S.box("Bare", location=(3, 0, 0))  # no material slots at all
    before = snapshot()
    p = extract(bpy.context)
    assert np.allclose(p.scene.objects[0].albedo, (0.1, 0.9, 0.1))
    fake_bake(bpy.context)
    assert len(bare.material_slots) == 1 and bare.material_slots[0].material is not None
    clear()
    assert snapshot() == before


def test_exr_exact(empty, tmp_path):
    S.light("POINT", 10.0)
    ob = S.plane("Floor")
    path = tmp_path / "scene.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(path))
    extracted, result, _w = fake_bake(bpy.context)
    img = bpy.data.objects["Floor"].photon_bake.image
    expect = np.asarray(result.lightmaps[0].pixels)
    assert img.source == 'FILE' and img.filepath.startswith("//lightmaps/")
    file = bpy.path.abspath(img.filepath)
    assert os.path.isfile(file) and file.endswith(".exr")
    loaded = bpy.data.images.load(file, check_existing=False)
    px = np.empty(loaded.size[0] * loaded.size[1] * 4, np.float32)
    loaded.pixels.foreach_get(px)
    assert np.array_equal(px.reshape(8, 8, 4)[..., :3], expect)
    assert loaded.colorspace_settings.name == 'Linear Rec.709'
    # survives save and reload of the .blend
    bpy.ops.wm.save_mainfile()
    bpy.ops.wm.open_mainfile(filepath=str(path))
    img = bpy.data.objects["Floor"].photon_bake.image
    px = np.empty(8 * 8 * 4, np.float32)
    img.pixels.foreach_get(px)
    assert np.array_equal(px.reshape(8, 8, 4)[..., :3], expect)


def test_ngon_split_is_triangulated_and_restored(empty):
    S.light("POINT", 10.0)
    mat_a, mat_b = S.material("QA"), S.material("QB")
    ob = S.mesh_object("Quads", [(0, 0, 0), (1, 0, 0), (1, 1, 0), (0, 1, 0), (2, 0, 0), (2, 1, 0)],
                       [(0, 1, 2, 3), (1, 4, 5, 2)], mat_a)
    ob.data.materials.append(mat_b)
    ob.data.polygons[1].material_index = 1
    user_uv = ob.data.uv_layers.new(name="UVMap")
    user_uv.uv.foreach_set("vector", np.arange(len(ob.data.loops) * 2, dtype=np.float32) / 16)
    before = snapshot()
    extracted = extract(bpy.context)
    result = fake_result(extracted)
    t = extracted.targets[0]
    cut = int(np.nonzero(t.tri_poly == 1)[0][0])
    result.lightmaps[0].uv[cut] += 0.125  # one triangle of polygon 1 in a chart of its own: a diagonal cut
    warnings = assign(bpy.context, extracted, result)
    assert any("1 n-gon(s)" in w and "'Quads'" in w for w in warnings)
    me = ob.data
    assert me.name == "Quads" and len(me.polygons) == 3  # polygon 1 split in two triangles, polygon 0 kept
    assert sorted(p.material_index for p in me.polygons) == [0, 1, 1]
    # every baked corner now reads its own UV from the layer: each engine triangle lies in a polygon whose
    # loops at its three vertices hold its three UVs
    loop_uv = np.empty(len(me.loops) * 2, np.float32)
    me.uv_layers["PhotonBake"].uv.foreach_get("vector", loop_uv)
    loop_uv = loop_uv.reshape(-1, 2)
    tri_verts = extracted.scene.objects[0].triangles
    for verts, uv in zip(tri_verts, result.lightmaps[0].uv):
        found = False
        for poly in me.polygons:
            by_vert = {me.loops[i].vertex_index: i for i in poly.loop_indices}
            if all(int(v) in by_vert for v in verts):
                found |= np.allclose(loop_uv[[by_vert[int(v)] for v in verts]], uv)
        assert found, (verts, uv)
    # the user's UVs travelled with the corners
    user = np.empty(len(me.loops) * 2, np.float32)
    me.uv_layers["UVMap"].uv.foreach_get("vector", user)
    assert set(np.round(user, 5)) <= set(np.round(np.arange(8 * 2, dtype=np.float32) / 16, 5))
    # a re-bake on the split mesh keeps the backup; clear restores the original quads
    fake_bake(bpy.context)
    clear()
    assert snapshot() == before and len(bpy.data.objects["Quads"].data.polygons) == 2
    got = np.empty(8 * 2, np.float32)
    bpy.data.objects["Quads"].data.uv_layers["UVMap"].uv.foreach_get("vector", got)
    assert np.allclose(got, np.arange(16, dtype=np.float32) / 16)


# ------------------------------------------------------------------------------------------- panels

class FakeLayout:
    """Records what a panel's ``draw`` puts in its layout: every ``prop`` with whether it is drawn enabled and
    active (its own flags and all its parents'), and every label."""

    def __init__(self, parent=None):
        self.parent, self.enabled, self.active = parent, True, True
        self.props = parent.props if parent else []
        self.labels = parent.labels if parent else []

    def _child(self, *args, **kw):
        return FakeLayout(self)

    row = column = box = split = _child

    def _flags(self):
        node, enabled, active = self, True, True
        while node is not None:
            enabled, active = enabled and node.enabled, active and node.active
            node = node.parent
        return enabled, active

    def prop(self, owner, name, **kw):
        self.props.append((name, *self._flags()))

    def label(self, text="", **kw):
        self.labels.append(text)

    def operator(self, *args, **kw):
        return types.SimpleNamespace()

    def progress(self, **kw):
        pass


def draw_panel(panel_class, obj=None):
    """(props, labels) of ``panel_class.draw`` in the current scene."""
    layout = FakeLayout()
    context = types.SimpleNamespace(scene=bpy.context.scene, window_manager=bpy.context.window_manager,
                                    object=obj)
    panel_class.draw(types.SimpleNamespace(layout=layout), context)
    return {name: (enabled, active) for name, enabled, active in layout.props}, layout.labels


@pytest.mark.parametrize("panel", ["PHOTONBAKE_PT_panel", "PHOTONBAKE_PT_view3d"])
def test_panel_greys_out_gather_settings_for_paper(empty, panel):
    cls = getattr(bpy.types, panel)
    gather = {"gather", "direct_samples", "gather_samples"}
    for method in ("PHYSICAL", "PAPER"):
        empty.photon_bake.method = method
        props, _labels = draw_panel(cls)
        shown = gather & set(props)
        assert "gather" in shown and (panel == "PHOTONBAKE_PT_view3d" or shown == gather), props
        for name in shown:
            assert props[name] == (True, method == "PHYSICAL"), (method, name)
        assert props["photons"] == props["method"] == (True, True)  # the rest stays as it was
    bpy.context.window_manager.photon_bake_running = True  # everything is disabled while a bake runs
    try:
        props, _labels = draw_panel(cls)
        assert not any(enabled for enabled, _active in props.values())
    finally:
        bpy.context.window_manager.photon_bake_running = False


def test_last_bake_shows_each_pass(empty):
    seconds = {"unwrap": 0.5, "direct": 1.25, "photons": 2.0, "final": 4.5, "normalize": 0.125, "post": 0.25}
    rays = {"direct": 160_000, "final": 1_280_000}
    stats = BakeStats(photons=1000, ray_segments=2500, seconds=seconds, rays=rays, photons_per_second=500.0,
                      texels=10_000, workers=2, noise=0.0625,
                      post_seconds={"denoise": 0.375, "dilate": 0.0625, "stitch": 0.125})
    store_stats(empty, stats, 0.75, 3)
    s = empty.photon_bake
    s.last_message = "Baked 3 lightmap(s)"
    for name, value in seconds.items():
        assert getattr(s, f"stat_seconds_{name}") == pytest.approx(value), name
    assert (s.stat_rays_direct, s.stat_rays_final) == (160_000, 1_280_000)
    assert s.stat_seconds_trace == pytest.approx(1.25 + 2.0 + 4.5)
    assert s.stat_seconds_total == pytest.approx(sum(seconds.values()) + 0.75)
    _props, labels = draw_panel(bpy.types.PHOTONBAKE_PT_stats)
    assert labels[0] == s.last_message
    rows = dict(zip(labels[1::2], labels[2::2]))  # the message, then label/value pairs
    assert rows["Direct light s"] == "1.25  (160,000 rays)"
    assert rows["Final gather s"] == "4.50  (1,280,000 rays)"
    assert (rows["Unwrap s"], rows["Photons s"], rows["Normalize s"], rows["Denoise + seams s"]) == (
        "0.50", "2.00", "0.12", "0.25")
    assert rows["Noise (before denoising)"] == "6.2 %"
    assert (s.stat_seconds_denoise, s.stat_seconds_dilate, s.stat_seconds_stitch) == (0.375, 0.0625, 0.125)
    assert rows["Assign s"] == "0.75" and rows["Total s"] == "9.38"
    # a bake without the gathering passes (PAPER, or gather NONE) shows them as 0
    store_stats(empty, BakeStats(photons=1000, seconds={"unwrap": 0.5, "photons": 2.0}), 0.75, 3)
    assert (s.stat_seconds_direct, s.stat_rays_direct, s.stat_seconds_final, s.stat_rays_final) == (0, 0, 0, 0)
    _props, labels = draw_panel(bpy.types.PHOTONBAKE_PT_stats)
    assert dict(zip(labels[1::2], labels[2::2]))["Final gather s"] == "0.00  (0 rays)"


# ------------------------------------------------------------------------------------------- CLI

def test_cli_help_and_errors(empty, capsys):
    assert cli.main(["--help"]) == 0
    assert "--photons" in capsys.readouterr().out
    assert cli.main([]) == 2
    assert cli.main(["/nonexistent/file.blend"]) == 1
    assert "no such .blend file" in capsys.readouterr().err
    assert cli.main(["x.blend", "--method", "BOGUS"]) == 2
    for flag in ("--gather", "--direct-samples", "--gather-samples"):
        assert cli.main(["--help"]) == 0 and flag in capsys.readouterr().out
    assert cli.main(["x.blend", "--gather", "BOGUS"]) == 2
    for bad in ("0", "-3", "many"):
        assert cli.main(["x.blend", "--direct-samples", bad]) == 2
        assert cli.main(["x.blend", "--gather-samples", bad]) == 2
    assert "must be at least 1" in capsys.readouterr().err


def test_cli_gather_flags_reach_bake_settings(empty, tmp_path, monkeypatch, capsys):
    """The flags override the file's settings, and what the bake is then handed is those settings."""
    S.light("POINT", 10.0)
    S.plane("Floor")
    empty.photon_bake.gather_samples = 40
    blend = tmp_path / "scene.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(blend))
    baked = []

    def run_bake(context, progress=None):
        baked.append(bake_settings(context.scene.photon_bake))
        return "Baked", []

    monkeypatch.setattr(operators, "run_bake", run_bake)
    assert cli.main([str(blend), "--gather", "direct", "--direct-samples", "7"]) == 0, capsys.readouterr().err
    assert (baked[-1].gather, baked[-1].direct_samples, baked[-1].gather_samples) == ("DIRECT", 7, 40)
    assert cli.main([str(blend), "--gather", "NONE", "--gather-samples", "9", "--method", "paper"]) == 0
    assert (baked[-1].gather, baked[-1].gather_samples, baked[-1].method) == ("NONE", 9, "PAPER")
    assert cli.main([str(blend)]) == 0  # nothing given: the file's own settings
    default = BakeSettings().direct_samples
    assert (baked[-1].gather, baked[-1].direct_samples, baked[-1].gather_samples) == ("FULL", default, 40)


def test_ui_features_detected(empty):
    from photon_bake.blender import compat

    assert compat.has_layout_progress(bpy)  # 4.0+: the panel draws a real progress bar
    assert compat.has_cli_commands(bpy)


def test_failed_write_is_undone(empty, tmp_path, monkeypatch):
    S.light("POINT", 10.0)
    S.box("A", mat=S.material("MA"))
    S.box("B", mat=S.material("MB"), location=(3, 0, 0))
    empty.photon_bake.output_dir = str(tmp_path / "maps")
    before = snapshot()
    extracted = extract(bpy.context)
    result = fake_result(extracted)
    calls = []
    real = assign_stage.save_exr_exact

    def flaky(img, path):
        calls.append(path)
        if len(calls) == 2:
            raise OSError(28, "No space left on device")
        real(img, path)

    monkeypatch.setattr(assign_stage, "save_exr_exact", flaky)
    with pytest.raises(AssignError, match="No space left on device"):
        assign(bpy.context, extracted, result)
    assert snapshot() == before


def test_partial_clear_keeps_shared_uv_layer(empty):
    S.light("POINT", 10.0)
    a = S.box("A")
    b = bpy.data.objects.new("B", a.data)
    b.location = (3, 0, 0)
    empty.collection.objects.link(b)
    before = snapshot()
    fake_bake(bpy.context)
    clear([a])
    assert "PhotonBake" in a.data.uv_layers and b.photon_bake.baked and b.photon_bake.image is not None
    clear([b])
    assert snapshot() == before


# ------------------------------------------------------------------------------------------- shown radiance

def render_centre(tmp_path, name):
    """Linear RGB at the centre of a 4×4 Cycles render of the scene from straight above (emission only)."""
    scene = bpy.context.scene
    cam = bpy.data.objects.new("Cam", bpy.data.cameras.new("Cam"))
    cam.data.type = 'ORTHO'
    cam.data.ortho_scale = 1.0
    cam.location = (0, 0, 5)
    scene.collection.objects.link(cam)
    scene.camera = cam
    scene.world = None
    scene.render.engine = 'CYCLES'
    scene.cycles.device = 'CPU'
    scene.cycles.samples = 1
    scene.render.resolution_x = scene.render.resolution_y = 4
    scene.render.resolution_percentage = 100
    scene.view_settings.view_transform = 'Standard'
    scene.render.image_settings.file_format = 'OPEN_EXR'
    scene.render.image_settings.color_depth = '32'
    scene.render.filepath = str(tmp_path / f"{name}.exr")
    bpy.ops.render.render(write_still=True)
    img = bpy.data.images.load(scene.render.filepath, check_existing=False)
    px = np.empty(4 * 4 * 4, np.float32)
    img.pixels.foreach_get(px)
    bpy.data.objects.remove(cam)
    return px.reshape(4, 4, 4)[1:3, 1:3, :3].mean(axis=(0, 1))


@pytest.mark.parametrize("method", ["PHYSICAL", "PAPER"])
def test_shown_radiance_per_method(empty, tmp_path, method):
    """PHYSICAL maps hold incident light (E/π), shown as albedo × map; PAPER maps hold reflected light already
    (each deposit is light colour × surface colour), shown as the map itself."""
    S.light("POINT", 10.0)
    albedo, value = np.array([0.5, 0.25, 1.0]), np.array([0.4, 0.6, 0.8])
    ob = S.plane("Floor", 4.0, mat=S.material("Albedo", tuple(albedo)))
    empty.photon_bake.method = method
    extracted = extract(bpy.context)
    result = fake_result(extracted, value=tuple(value), marker=False)
    assign(bpy.context, extracted, result)
    nodes = ob.material_slots[0].material.node_tree.nodes
    multiply = nodes.get("PhotonBake Albedo")
    tex, em = nodes["PhotonBake Lightmap"], nodes["PhotonBake Shader"]
    source = em.inputs["Color"].links[0].from_node
    if method == "PHYSICAL":
        assert multiply is not None and multiply.blend_type == 'MULTIPLY' and source == multiply
        assert any(l.from_node == tex for s in multiply.inputs for l in s.links)
    else:
        assert multiply is None and source == tex
    shown = render_centre(tmp_path, method)
    # the same render of a plain emission of the expected colour (the film path scales channels slightly)
    expect = albedo * value if method == "PHYSICAL" else value
    wrong = value if method == "PHYSICAL" else albedo * value
    ob.material_slots[0].material = S.material("Expected", emission=tuple(expect), strength=1.0, shader="EMISSION")
    reference = render_centre(tmp_path, "reference")
    assert np.allclose(shown, reference, rtol=1e-4), (shown, reference)
    assert not np.allclose(shown, reference * wrong / expect, rtol=0.05)
