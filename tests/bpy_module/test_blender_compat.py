"""Version differences (``photon_bake.blender.compat``) on whichever bpy runs the suite, and the worker processes'
interpreter. ``make test-matrix`` runs this under bpy 4.2, 4.5 and 5.3 (numpy 1.26 and 2.x)."""

from __future__ import annotations

import importlib.util
import json
import os
import sys
import warnings

import bpy
import numpy as np
import pytest

import pb_scenes as S
from photon_bake.blender import compat
from photon_bake.engine import workers

pytestmark = pytest.mark.blender


@pytest.fixture
def strict():
    """Any DeprecationWarning (Blender's RNA deprecations included) is an error inside the block."""
    with warnings.catch_warnings():
        warnings.simplefilter("error", DeprecationWarning)
        yield


def test_node_trees_without_deprecated_api(empty, strict):
    mat = bpy.data.materials.new("M")
    nt = compat.ensure_nodes(mat)
    assert nt is mat.node_tree and compat.uses_nodes(mat)
    assert {n.type for n in nt.nodes} >= {'BSDF_PRINCIPLED', 'OUTPUT_MATERIAL'}
    world = bpy.data.worlds.new("W")
    assert compat.ensure_nodes(world).nodes.get("Background") is not None and compat.uses_nodes(world)
    for kind in ('POINT', 'SPOT', 'AREA', 'SUN'):
        light = bpy.data.lights.new(kind, kind)
        # 4.x: no node tree until use_nodes is set; 5.x: always one (Emission → Light Output)
        assert compat.uses_nodes(light) == (light.node_tree is not None)


def test_use_nodes_is_still_honoured_where_it_exists(empty, strict):
    mat = bpy.data.materials.new("M")
    compat.ensure_nodes(mat)
    prop = mat.bl_rna.properties.get("use_nodes")
    if prop is None or getattr(prop, "is_deprecated", False):  # 5.x: always used (and never touched: strict)
        assert compat.uses_nodes(mat)
    else:
        mat.use_nodes = False
        assert not compat.uses_nodes(mat)


def test_light_fields_match_the_rna(empty, strict):
    light = bpy.data.lights.new("A", 'AREA')
    props = light.bl_rna.properties
    assert compat.light_exposure(light) == 0.0
    assert compat.light_normalize(light) is True
    np.testing.assert_allclose(compat.light_color(light), light.color[:3])
    if "exposure" in props:
        light.exposure = 1.5
        assert compat.light_exposure(light) == 1.5
    if "normalize" in props:
        light.normalize = False
        assert compat.light_normalize(light) is False
    if "use_temperature" in props:
        light.use_temperature, light.temperature = True, 3000.0
        color = compat.light_color(light)
        assert color[0] > color[2]  # warm: the blackbody colour is applied


def test_path_property_options_register(strict):
    class PHOTONBAKE_PG_compat_probe(bpy.types.PropertyGroup):
        path: bpy.props.StringProperty(subtype='DIR_PATH', **compat.blend_relative_path_options())

    bpy.utils.register_class(PHOTONBAKE_PG_compat_probe)
    try:
        prop = PHOTONBAKE_PG_compat_probe.bl_rna.properties["path"]
        assert getattr(prop, "is_path_supports_blend_relative", True)
    finally:
        bpy.utils.unregister_class(PHOTONBAKE_PG_compat_probe)


def test_principled_sockets_found_by_name(empty):
    nt = compat.ensure_nodes(bpy.data.materials.new("M"))
    bsdf = nt.nodes.get("Principled BSDF")
    for names in (("Base Color",), ("Metallic",), ("Emission Color", "Emission"), ("Emission Strength",),
                  ("Transmission Weight", "Transmission")):
        assert compat.socket(bsdf, *names) is not None, names
    node, fac, a, b, out = compat.mix_rgb_node(nt.nodes)
    assert fac.default_value == 1.0 and a.type == b.type == out.type == 'RGBA'


def test_workers_run_under_the_interpreter_and_numpy_of_blender(empty, tmp_path, monkeypatch):
    """A bake's worker processes (layout and trace) report their interpreter, numpy and extension modules, and
    treat any DeprecationWarning as an error (so deprecated numpy calls in the worker code fail the bake)."""
    report = tmp_path / "workers"
    report.mkdir()
    probe = (
        "import json, os, sys, warnings; warnings.simplefilter('error', DeprecationWarning)\n"
        "sys.path[:0] = json.loads(sys.argv[1])\n"
        "import photon_bake.engine.worker as _worker\n"
        "_task = _worker.main\n"
        "def _report(argv):\n"
        "    code = _task(argv)\n"
        "    mods = {n: getattr(sys.modules.get(n), '__file__', None) for n in ('numpy', 'embreex', 'xatlas')}\n"
        "    np = sys.modules.get('numpy')\n"
        "    env = dict(executable=sys.executable, version=sys.version, prefix=sys.prefix,\n"
        "               numpy=getattr(np, '__version__', None), modules=mods, bpy='bpy' in sys.modules)\n"
        f"    with open(os.path.join({str(report)!r}, '%d.json' % os.getpid()), 'w') as f:\n"
        "        json.dump(env, f)\n"
        "    return code\n"
        "_worker.main = _report\n")
    monkeypatch.setattr(workers, "_BOOT", probe + workers._BOOT)

    S.simple_scene()
    for ob in bpy.data.objects:
        if ob.type == 'MESH':
            ob.photon_bake.resolution = 32
    empty.photon_bake.output_dir = str(tmp_path / "maps")
    empty.photon_bake.workers = 2
    embree_before = "embreex" in sys.modules
    assert bpy.ops.photon_bake.bake() == {'FINISHED'}
    # Blender's process must not load embreex: its Embree and oneTBB would sit beside the ones Cycles uses.
    assert embree_before or "embreex" not in sys.modules

    reports = [json.loads(p.read_text()) for p in sorted(report.glob("*.json"))]
    assert len(reports) >= 2, "expected a layout and a trace worker"
    # Where this process would import them from, without loading a second Embree and oneTBB beside Blender's.
    here = {"numpy": np.__file__, "embreex": importlib.util.find_spec("embreex").origin,
            "xatlas": importlib.util.find_spec("xatlas").origin}
    for env in reports:
        assert os.path.realpath(env["executable"]) == os.path.realpath(sys.executable)
        assert env["version"] == sys.version and env["prefix"] == sys.prefix
        assert env["numpy"] == np.__version__
        assert not env["bpy"]
        for name, path in env["modules"].items():
            if path is not None:
                assert os.path.realpath(path) == os.path.realpath(here[name]), name
    assert any(env["modules"]["embreex"] for env in reports) and any(env["modules"]["xatlas"] for env in reports)


def test_lightmaps_are_tagged_with_the_working_space(empty, tmp_path, rng):
    """5.x files can work in Linear Rec.2020 or ACEScg: a lightmap tagged with that space is saved and read back
    unchanged (tagged Linear Rec.709 there, saving would convert it). 4.x: always Linear Rec.709."""
    from photon_bake.blender.assign import images

    has_spaces = hasattr(bpy.ops.wm, "set_working_color_space") and hasattr(bpy.data, "colorspace")
    spaces = ['Linear Rec.709', 'Linear Rec.2020', 'ACEScg'] if has_spaces else ['Linear Rec.709']
    rgb = rng.uniform(0.0, 5.0, (4, 6, 3)).astype(np.float32)
    try:
        for space in spaces:
            if has_spaces and bpy.data.colorspace.working_space != space:
                assert bpy.ops.wm.set_working_color_space(working_space=space, convert_colors=False) == {'FINISHED'}
            assert compat.scene_linear_colorspace() == space
            img = images.make_image(f"LM {space}", rgb)
            assert img.colorspace_settings.name == space
            path = str(tmp_path / f"{space}.exr")
            images.save_exr_exact(img, path)
            images.use_file(img, path)  # as the assign stage does: the image now shows the saved file
            for im in (img, bpy.data.images.load(path, check_existing=False)):
                px = np.empty(4 * 6 * 4, np.float32)
                im.pixels.foreach_get(px)
                assert np.array_equal(px.reshape(4, 6, 4)[..., :3], rgb), (space, im.name)
    finally:
        if has_spaces and bpy.data.colorspace.working_space != 'Linear Rec.709':
            bpy.ops.wm.set_working_color_space(working_space='Linear Rec.709', convert_colors=False)
