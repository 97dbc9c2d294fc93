"""Install the built extension zip with Blender's own installer and bake with the installed copy.

Runs in a separate interpreter named by ``PHOTON_BAKE_INSTALL_TEST_PYTHON`` (bpy + pytest only, no embreex or
xatlas: ``make test`` passes ``.venv-install/bin/python``), so the wheels bundled in the zip are what the
installed add-on and its worker processes import; a second bake on a Dask LocalCluster (``scheduler``) runs on the
bundled Dask, which Blender's process never imports. The zip comes from ``make extension`` (``dist/``).
"""

from __future__ import annotations

import glob
import os
import subprocess
import sys
import textwrap

import pytest

pytestmark = [pytest.mark.blender, pytest.mark.slow]
REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

SCRIPT = textwrap.dedent('''
    import importlib.util, os, sys
    zip_path, user = sys.argv[1], sys.argv[2]
    os.environ["BLENDER_USER_RESOURCES"] = user
    for name in ("embreex", "xatlas", "photon_bake", "distributed"):
        assert importlib.util.find_spec(name) is None, f"{name} must not be importable before the install"
    import bpy
    res = bpy.ops.extensions.package_install_files(filepath=zip_path, repo="user_default",
                                                   enable_on_install=True)
    assert res == {"FINISHED"}, res
    mod = "bl_ext.user_default.photon_bake"
    assert mod in bpy.context.preferences.addons, list(bpy.context.preferences.addons.keys())
    bpy.ops.wm.read_homefile(use_empty=True)
    me = bpy.data.meshes.new("Floor")
    me.from_pydata([(-1, -1, 0), (1, -1, 0), (1, 1, 0), (-1, 1, 0)], [], [(0, 1, 2), (0, 2, 3)])
    ob = bpy.data.objects.new("Floor", me)
    bpy.context.scene.collection.objects.link(ob)
    light = bpy.data.objects.new("Lamp", bpy.data.lights.new("Lamp", "POINT"))
    light.location = (0, 0, 1)
    light.data.energy = 100
    bpy.context.scene.collection.objects.link(light)
    s = bpy.context.scene.photon_bake
    s.photons, s.workers, ob.photon_bake.resolution = 20000, 1, 16
    assert bpy.ops.photon_bake.bake() == {"FINISHED"}
    img = ob.photon_bake.image
    assert img is not None and img.size[0] == 16, img
    import numpy as np
    px = np.empty(16 * 16 * 4, np.float32)
    img.pixels.foreach_get(px)
    assert px.reshape(-1, 4)[:, :3].max() > 0
    s.scheduler = "local:1"
    assert bpy.ops.photon_bake.bake() == {"FINISHED"}
    clustered = np.empty_like(px)
    ob.photon_bake.image.pixels.foreach_get(clustered)
    np.testing.assert_allclose(clustered, px, rtol=1e-4, atol=1e-4 * float(px.max()))
    assert s.stat_workers == 1 and "distributed" not in sys.modules
    for name in ("xatlas", "embreex"):
        m = sys.modules.get(name)
        if m is not None:
            assert os.path.realpath(m.__file__).startswith(os.path.realpath(user)), (name, m.__file__)
    code = sys.modules[mod].__file__
    assert os.path.realpath(code).startswith(os.path.realpath(user)), code
    print("INSTALL-TEST-OK", code)
''')


def test_install_zip_and_bake(tmp_path):
    python = os.environ.get("PHOTON_BAKE_INSTALL_TEST_PYTHON")
    if not python:
        pytest.fail("PHOTON_BAKE_INSTALL_TEST_PYTHON is not set: it must name a Python with only bpy and pytest "
                    "(make test sets it to .venv-install/bin/python; or run "
                    "`make venv-install` and export PHOTON_BAKE_INSTALL_TEST_PYTHON=$PWD/.venv-install/bin/python)")
    zips = sorted(glob.glob(os.path.join(REPO, "dist", "photon_bake-*-linux_x64.zip")))
    if not zips:
        pytest.fail("No dist/photon_bake-*-linux_x64.zip: build it first with `make extension`")
    script = tmp_path / "install_and_bake.py"
    script.write_text(SCRIPT)
    env = {k: v for k, v in os.environ.items() if not k.startswith(("PYTHON", "BLENDER_"))}
    proc = subprocess.run([python, str(script), zips[-1], str(tmp_path / "user")], cwd=tmp_path, env=env,
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0 and "INSTALL-TEST-OK" in proc.stdout, (
        f"rc {proc.returncode}\nstdout:\n{proc.stdout[-3000:]}\nstderr:\n{proc.stderr[-3000:]}")
