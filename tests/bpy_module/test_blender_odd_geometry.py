"""Odd geometry bakes through the add-on as it renders: duplicate vertices, loose edges and vertices, non-manifold
edges, overlapping coplanar faces, sliver and zero-area triangles, an armature-posed mesh, and the same room at
1 km and at 1 cm across.

Each odd object is baked beside a clean twin of the same surface, the twins mirror images of each other in x
about a point light on the mirror plane, so both get the same irradiance. A map's mean is the area-weighted mean
of its valid texels (Σ value·area / Σ area: the average of E/π over the surface). The band is derived from two
seeds: the texel-by-texel difference between the seeds gives each texel's variance, and the mean's variance is
their area-weighted sum (texels gather their own points and rays, so their noise is independent where the light
is direct, as here: planes facing empty space).

N-gons that xatlas cuts along a diagonal are covered by ``test_blender_glue.py``
(``test_ngon_split_is_triangulated_and_restored``) and ``test_blender_bake.py``
(``test_suzanne_ngons_split_and_restored``).
"""

from __future__ import annotations

import math

import bpy
import numpy as np
import pytest

import pb_scenes as S
from analytic_scenes import normal_bound
from photon_bake.blender import operators
from photon_bake.blender.extract import extract
from photon_bake.engine import bake as bake_module
from photon_bake.engine.lights import SceneLights

pytestmark = pytest.mark.blender

LAMP_W = 100.0
APART = 1.2
"""The odd object stands at x = −APART, its twin at +APART; the lamp is above x = 0."""


def bake_capturing(monkeypatch, context, seed=0):
    """Bake through the add-on (``run_bake``: extract, engine, assign) with ``seed``; returns (warnings,
    {object name: the engine's Lightmap}) — the engine's result as assign received it."""
    captured = {}
    engine_bake = bake_module.bake

    def capture(scene, settings, **kw):
        result = engine_bake(scene, settings, **kw)
        captured["result"] = result
        return result

    monkeypatch.setattr(bake_module, "bake", capture)
    context.scene.photon_bake.seed = seed
    _msg, warnings = operators.run_bake(context)
    return warnings, {lm.name: lm for lm in captured["result"].lightmaps}


def image_pixels(ob) -> np.ndarray:
    """(H, W, 3) the object's baked lightmap image as Blender holds it."""
    img = ob.photon_bake.image
    px = np.empty(img.size[0] * img.size[1] * 4, np.float32)
    img.pixels.foreach_get(px)
    return px.reshape(img.size[1], img.size[0], 4)[..., :3]


def mean_and_variance(first, second) -> tuple[float, float]:
    """Area-weighted mean of E/π (grey: the mean of RGB) over the valid texels of ``first``, and the variance of
    that mean estimated from the same map baked with another seed (``second``, the same layout)."""
    valid = first.valid & second.valid
    w = np.where(valid, first.texel_area_m2, 0.0)
    a, b = first.pixels.mean(axis=2), second.pixels.mean(axis=2)
    mean = float((w * a).sum() / w.sum())
    texel_variance = 0.5 * (a - b) ** 2
    return mean, float((w * w * texel_variance).sum() / w.sum() ** 2)


def assert_twins_agree(maps0, maps1, odd, clean, tests=1, layout=0.0):
    """The odd object's mean equals its clean twin's within the two-seed band, widened by ``layout`` of the
    clean one's mean where their unwraps cut the light differently; both are lit and finite."""
    for name in (odd, clean):
        assert np.isfinite(maps0[name].pixels).all() and np.isfinite(maps1[name].pixels).all(), name
    m_odd, v_odd = mean_and_variance(maps0[odd], maps1[odd])
    m_clean, v_clean = mean_and_variance(maps0[clean], maps1[clean])
    assert m_clean > 0.1 * LAMP_W / (4 * math.pi * 4.0) / math.pi, m_clean  # really lit (E ~ I/d² at d ≤ 2 m)
    band = normal_bound(tests) * math.sqrt(v_odd + v_clean) + layout * m_clean
    assert abs(m_odd - m_clean) <= band, (odd, m_odd, m_clean, band)
    return m_odd, m_clean, band


def twin_scene(context, build, resolution=32):
    """A point light at height 2 above x = 0 and ``build(name, x)`` called for "Odd" at −APART and "Clean" at
    +APART; small FULL-gather settings."""
    S.light("POINT", LAMP_W, location=(0, 0, 2.0), shadow_soft_size=0.0)
    odd, clean = build("Odd", -APART), build("Clean", APART)
    for ob in (odd, clean):
        ob.photon_bake.resolution = resolution
    s = context.scene.photon_bake
    s.photons, s.direct_samples, s.gather_samples = 20_000, 8, 16
    return odd, clean


def square(x, half=0.5):
    """The four corners of an upward square centred at (x, 0, 0), counter-clockwise from above."""
    return [(x - half, -half, 0.0), (x + half, -half, 0.0), (x + half, half, 0.0), (x - half, half, 0.0)]


def grid(x, cells=4, half=0.5):
    """Vertices and triangles of an upward square of ``cells``² quads (two triangles each) centred at (x, 0, 0)."""
    c = np.linspace(-half, half, cells + 1)
    verts = [(x + u, v, 0.0) for v in c for u in c]
    faces = []
    n = cells + 1
    for j in range(cells):
        for i in range(cells):
            a = j * n + i
            faces += [(a, a + 1, a + n + 1), (a, a + n + 1, a + n)]
    return verts, faces


def clean_grid(name, x):
    verts, faces = grid(x)
    return S.mesh_object(name, verts, faces)


def bake_twice(monkeypatch, context):
    warnings, maps0 = bake_capturing(monkeypatch, context, seed=0)
    _w, maps1 = bake_capturing(monkeypatch, context, seed=1)
    return warnings, maps0, maps1


# ------------------------------------------------------------------------------------------- odd meshes

def test_duplicate_vertices_bake_like_a_welded_mesh(empty, monkeypatch):
    """Faces that share no vertices (as an importer splits them) bake like the welded mesh."""

    def build(name, x):
        if name == "Clean":
            return clean_grid(name, x)
        verts, faces = grid(x)
        split = [verts[i] for f in faces for i in f]
        return S.mesh_object(name, split, [(3 * k, 3 * k + 1, 3 * k + 2) for k in range(len(faces))])

    odd, clean = twin_scene(bpy.context, build)
    assert len(odd.data.vertices) == 3 * len(odd.data.polygons) and len(clean.data.vertices) == 25
    _warnings, maps0, maps1 = bake_twice(monkeypatch, bpy.context)
    assert_twins_agree(maps0, maps1, "Odd", "Clean")
    assert np.isfinite(image_pixels(odd)).all() and image_pixels(odd).max() > 0


def test_loose_edges_and_vertices_are_ignored(empty, monkeypatch):
    """Loose edges and loose vertices (in the mesh, in no face) neither break the bake nor change the light; a
    loose vertex far away (a stray point of an import) does not widen the surface offset into a leak."""

    def build(name, x):
        if name == "Clean":
            return clean_grid(name, x)
        verts, faces = grid(x)
        first = len(verts)
        verts += [(x, 0.0, 0.4), (x + 0.3, 0.0, 0.4), (x - 0.3, 0.2, 0.1), (x, 0.0, -0.3), (x - 1e4, 0, 0)]
        me = bpy.data.meshes.new(name)
        me.from_pydata(verts, [(first, first + 1), (first + 1, first + 2)], faces)
        me.update()
        ob = bpy.data.objects.new(name, me)
        bpy.context.scene.collection.objects.link(ob)
        return ob

    odd, clean = twin_scene(bpy.context, build)
    me = odd.data
    assert len(me.vertices) == 30 and len(me.edges) > len(clean.data.edges)
    # the scene's size, of which the surface offset is a fraction, is that of the faces (a few metres)
    assert SceneLights.from_scene(extract(bpy.context).scene).radius_m < 10.0
    _warnings, maps0, maps1 = bake_twice(monkeypatch, bpy.context)
    assert_twins_agree(maps0, maps1, "Odd", "Clean")


def test_non_manifold_edge_bakes(empty, monkeypatch):
    """Three faces on one edge: a square with a fin standing on its middle line, the fin's faces sharing the
    square's vertices; the twin has the same surfaces (mirrored) with the fin's vertices apart."""

    def build(name, x):
        verts = [(x - 0.5, -0.5, 0), (x, -0.5, 0), (x + 0.5, -0.5, 0), (x + 0.5, 0.5, 0), (x, 0.5, 0),
                 (x - 0.5, 0.5, 0), (x, -0.5, 0.3), (x, 0.5, 0.3)]
        faces = [(0, 1, 4, 5), (1, 2, 3, 4), (1, 4, 7, 6)]  # edge 1–4 holds three faces
        if name == "Clean":
            verts += [(x, -0.5, 0), (x, 0.5, 0)]
            faces[2] = (6, 7, 9, 8)  # the mirror image: its front faces x = 0, as the odd one's does
        return S.mesh_object(name, verts, faces)

    odd, clean = twin_scene(bpy.context, build)
    bm_edges = {tuple(sorted(e.vertices)): 0 for e in odd.data.edges}
    for poly in odd.data.polygons:
        for key in poly.edge_keys:
            bm_edges[tuple(sorted(key))] += 1
    assert max(bm_edges.values()) == 3
    _warnings, maps0, maps1 = bake_twice(monkeypatch, bpy.context)
    # xatlas lays the two out apart, and their texels along the fin's foot, partly buried and in its shadow,
    # differ: the odd one's mean is 0.41 % below its twin's (0.29 % before the direct pass looked
    # again at shadow edges and buried texels, whose noise hid it in the band); 1 % holds that
    assert_twins_agree(maps0, maps1, "Odd", "Clean", layout=0.01)


def test_overlapping_coplanar_faces_bake(empty, monkeypatch):
    """Two quads in the same plane, one on top of the other (a doubled face): both get the light of one."""

    def build(name, x):
        verts = square(x)
        if name == "Clean":
            return S.mesh_object(name, verts, [(0, 1, 2, 3)])
        return S.mesh_object(name, verts + square(x), [(0, 1, 2, 3), (4, 5, 6, 7)])

    twin_scene(bpy.context, build)
    _warnings, maps0, maps1 = bake_twice(monkeypatch, bpy.context)
    assert_twins_agree(maps0, maps1, "Odd", "Clean")


def covered_at(lightmap, uv) -> np.ndarray:
    """Whether each UV point (n, 2) lies in a covered texel of ``lightmap``, and that texel's flat index."""
    x = np.minimum((uv[:, 0] * lightmap.width).astype(int), lightmap.width - 1)
    y = np.minimum((uv[:, 1] * lightmap.height).astype(int), lightmap.height - 1)
    return lightmap.covered[y, x], y * lightmap.width + x


def test_sliver_and_zero_area_triangles_keep_a_covered_uv(empty, monkeypatch):
    """A square fanned from a point 1e-5 m inside one edge: slivers (not zero area: 4e-5 of a typical triangle)
    and, with three vertices on one line, a zero-area triangle. The object bakes like its clean twin, and the
    lightmap UVs the add-on writes for the slivers and the zero-area triangle (their centroids, where a lookup of
    any point of them lands) fall on covered texels that hold light, not on black ones."""
    eps = 1e-5

    def build(name, x):
        if name == "Clean":
            return clean_grid(name, x)
        verts, faces = grid(x)
        # split the bottom-left quad's bottom edge (0–1) at a point eps inside it and fan from there
        verts += [(x - 0.5 + eps, -0.5, 0.0), (x - 0.5 + 2 * eps, -0.5, 0.0)]
        quad = faces[:2]
        a, b, c, d = quad[0][0], quad[0][1], quad[0][2], quad[1][2]  # 0, 1, 6, 5
        p, q = len(verts) - 2, len(verts) - 1
        faces = [(a, p, d), (p, q, d), (q, b, c), (q, c, d), (a, p, q)] + faces[2:]  # (a, p, q): collinear
        return S.mesh_object(name, verts, faces)

    odd, clean = twin_scene(bpy.context, build)
    warnings, maps0 = bake_capturing(monkeypatch, bpy.context, seed=0)
    _w, maps1 = bake_capturing(monkeypatch, bpy.context, seed=1)
    assert any("1 zero-area faces in 1 object were skipped" in w for w in warnings), warnings
    assert_twins_agree(maps0, maps1, "Odd", "Clean")

    me = odd.data
    areas = np.array([p.area for p in me.polygons])
    typical = np.median(areas)
    slivers = np.flatnonzero((areas > 0) & (areas < 1e-3 * typical))
    zero = np.flatnonzero(areas == 0)
    assert len(slivers) == 2 and len(zero) == 1, areas
    loop_uv = np.empty(len(me.loops) * 2, np.float32)
    me.uv_layers["PhotonBake"].uv.foreach_get("vector", loop_uv)
    loop_uv = loop_uv.reshape(-1, 2)
    lm = maps0["Odd"]
    px = image_pixels(odd).mean(axis=2).ravel()
    mean, _v = mean_and_variance(maps0["Odd"], maps1["Odd"])
    for poly in np.concatenate([slivers, zero]):
        corners = loop_uv[list(me.polygons[poly].loop_indices)]
        ok, texel = covered_at(lm, corners.mean(axis=0, keepdims=True))
        assert ok.all(), (poly, corners)
        # the texel's value in the image is a baked one near the object's mean (the light varies ±20 % over it)
        assert 0.5 * mean < px[texel[0]] < 2.0 * mean, (poly, px[texel[0]], mean)


# ------------------------------------------------------------------------------------------- armature

def test_armature_posed_mesh_is_baked_where_the_bone_put_it(empty, monkeypatch):
    """A square that faces down at rest, turned face up by a posed bone (180° about the bone, which runs along
    its middle): the evaluated mesh is baked, so it is lit like its twin that faces up; the rest mesh would get a
    black map (back faces receive nothing)."""

    def build(name, x):
        verts, faces = grid(x)
        if name == "Clean":
            return S.mesh_object(name, verts, faces)
        ob = S.mesh_object(name, verts, [f[::-1] for f in faces])  # faces down
        arm_data = bpy.data.armatures.new("Rig")
        rig = bpy.data.objects.new("Rig", arm_data)
        bpy.context.scene.collection.objects.link(rig)
        bpy.context.view_layer.objects.active = rig
        bpy.ops.object.mode_set(mode='EDIT')
        bone = arm_data.edit_bones.new("Hinge")
        bone.head, bone.tail = (x, -0.5, 0.0), (x, 0.5, 0.0)
        bpy.ops.object.mode_set(mode='OBJECT')
        group = ob.vertex_groups.new(name="Hinge")
        group.add(list(range(len(verts))), 1.0, 'REPLACE')
        md = ob.modifiers.new("Armature", 'ARMATURE')
        md.object = rig
        pose = rig.pose.bones["Hinge"]
        pose.rotation_mode = 'XYZ'
        pose.rotation_euler = (0.0, math.pi, 0.0)  # about the bone's own axis (its local y)
        return ob

    odd, clean = twin_scene(bpy.context, build)
    bpy.context.view_layer.update()
    me = odd.data
    rest_normal = np.array(me.polygons[0].normal)
    assert rest_normal[2] < -0.99  # the rest mesh faces down
    warnings, maps0, maps1 = bake_twice(monkeypatch, bpy.context)
    assert not any("topology" in w for w in warnings), warnings  # deformed only: its own mesh gets the UVs
    assert "PhotonBake" in odd.data.uv_layers and odd.data is me
    assert_twins_agree(maps0, maps1, "Odd", "Clean")


# ------------------------------------------------------------------------------------------- scene scale

ROOM_M = 4.0
"""The unit room: 4 m across, 4 m high."""


def scaled_room(scale: float):
    """The room at ``scale``: walls and ceiling (one inward object), a floor with a hole where the blocker's
    shadow falls, that hole filled by a patch of its own ("Umbra", touching the blocker), and a 1 m cube on the
    floor ("Blocker"), lit by a point light of 100 W × scale² (the same irradiance at scaled distances), with
    Texels per Metre ∝ 1 / scale (the same texel counts)."""
    h = ROOM_M / 2
    k = scale
    room = [(-h, -h, 0), (h, -h, 0), (h, h, 0), (-h, h, 0), (-h, -h, 2 * h), (h, -h, 2 * h), (h, h, 2 * h),
            (-h, h, 2 * h)]
    walls = [(0, 4, 5, 1), (1, 5, 6, 2), (2, 6, 7, 3), (3, 7, 4, 0), (4, 7, 6, 5)]  # inward, no bottom
    hole = [(0.5, -0.35, 0), (1.05, -0.35, 0), (1.05, 0.35, 0), (0.5, 0.35, 0)]
    outer = room[:4]
    floor_faces = [(0, 1, 5, 4), (1, 2, 6, 5), (2, 3, 7, 6), (3, 0, 4, 7)]
    cube = [(x, y, z) for z in (0, 1) for y in (-0.5, 0.5) for x in (-0.5, 0.5)]
    cube_faces = [(0, 2, 3, 1), (4, 5, 7, 6), (0, 1, 5, 4), (1, 3, 7, 5), (3, 2, 6, 7), (2, 0, 4, 6)]

    def put(points):
        return [tuple(k * c for c in p) for p in points]

    grey = S.material("Grey", (0.25, 0.25, 0.25))  # dark: the umbra's light is mostly the blocker's shadow
    obs = [S.mesh_object("Room", put(room), walls, grey), S.mesh_object("Floor", put(outer + hole), floor_faces, grey),
           S.mesh_object("Umbra", put(hole), [(0, 1, 2, 3)], grey), S.mesh_object("Blocker", put(cube), cube_faces, grey)]
    obs[2].photon_bake.resolution = 8  # too small for the room's density
    S.light("POINT", 100.0 * k * k, location=put([(-1.2, 0.0, 3.2)])[0], shadow_soft_size=0.0)
    s = bpy.context.scene.photon_bake
    s.photons, s.direct_samples, s.gather_samples = 40_000, 8, 16
    s.texels_per_unit, s.max_resolution = 4.0 / k, 64
    return obs


_unit_room = {}


def unit_room_bakes(monkeypatch):
    """The unit room baked with seeds 0 and 1 (once per session: every scale compares with it)."""
    if not _unit_room:
        scaled_room(1.0)
        _w, maps0 = bake_capturing(monkeypatch, bpy.context, seed=0)
        _w, maps1 = bake_capturing(monkeypatch, bpy.context, seed=1)
        _unit_room.update(maps0=maps0, maps1=maps1)
        bpy.ops.wm.read_homefile(use_empty=True)
        s = bpy.context.scene.photon_bake
        s.workers = 1
    return _unit_room["maps0"], _unit_room["maps1"]


@pytest.mark.parametrize("scale", [250.0, 0.0025], ids=["1km", "1cm"])
def test_scene_scale_keeps_light_shadows_and_texel_density(empty, monkeypatch, scale):
    """The same room 1 km and 1 cm across (light power ∝ scale², Texels per Metre ∝ 1 / scale): every object's
    map has the unit room's size, its mean E/π agrees with the unit room's within the two-seed band (the
    surface offset, a fraction of the scene's size, neither leaks light through the room's corners nor lifts the
    blocker's shadow off the floor), and the patch in the blocker's shadow stays dark."""
    unit0, unit1 = unit_room_bakes(monkeypatch)
    scaled_room(scale)
    _w, maps = bake_capturing(monkeypatch, bpy.context, seed=0)
    names = ("Room", "Floor", "Umbra", "Blocker")
    z = normal_bound(len(names))
    for name in names:
        got, ref = maps[name], unit0[name]
        # xatlas packs at the density: the same size up to a texel of rounding, the same area per texel
        assert abs(got.width - ref.width) <= 1 and abs(got.height - ref.height) <= 1, (name, got.width, ref.width)
        np.testing.assert_allclose(got.texel_area_m2.sum() / scale**2, ref.texel_area_m2.sum(), rtol=1e-4)
        if name != "Umbra":  # the umbra has a fixed resolution
            per_texel = got.texel_area_m2.sum() / got.covered.sum() / scale**2
            assert per_texel == pytest.approx(ref.texel_area_m2.sum() / ref.covered.sum(), rel=0.15), name
        assert np.isfinite(got.pixels).all(), name
        m_ref, v_ref = mean_and_variance(ref, unit1[name])
        m_other, _v = mean_and_variance(unit1[name], ref)
        m_got = float((np.where(got.valid, got.texel_area_m2, 0) * got.pixels.mean(axis=2)).sum()
                      / np.where(got.valid, got.texel_area_m2, 0).sum())
        band = z * math.sqrt(2 * v_ref + (m_ref - m_other) ** 2)
        if name == "Blocker":
            # its map at 1 km is laid out a texel apart by rounding, and the texels along its foot, partly
            # buried in the floor, with it: its mean reads 1.2 % above the unit room's (1.5 % since the direct
            # pass looks again at partly buried texels, whose noise had held the band wide); 2 % holds that
            band += 0.02 * m_ref
        assert abs(m_got - m_ref) <= band, (name, m_got, m_ref, band)
    umbra = mean_and_variance(maps["Umbra"], maps["Umbra"])[0]
    floor = mean_and_variance(maps["Floor"], maps["Floor"])[0]
    assert umbra < 0.3 * floor, (umbra, floor)  # only indirect light reaches it (0.22 × the floor at 1 m)
