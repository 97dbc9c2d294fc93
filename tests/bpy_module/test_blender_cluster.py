"""Bakes through the bpy module on a Dask LocalCluster and on a scheduler with two workers started from the
command line (``Scene.photon_bake.scheduler``): the maps are written and assigned as with the local pool, the same
on both, and Blender's process never imports Dask (nor embreex or xatlas): the cluster's client runs in a process
of its own."""

from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
import pytest

from dask_cluster import CommandLineCluster

pytest.importorskip("distributed", reason="the cluster extra (make test's .venv has it)")
pytestmark = [pytest.mark.blender, pytest.mark.slow]
HERE = os.path.dirname(os.path.abspath(__file__))
REPO = os.path.dirname(os.path.dirname(HERE))

SCRIPT = r"""
import os, sys, tempfile
os.environ["BLENDER_USER_RESOURCES"] = tempfile.mkdtemp(prefix="photon_bake_cluster_")
sys.path[:0] = [{repo!r}, {here!r}]
import bpy, addon_utils
assert addon_utils.enable("photon_bake", default_set=True, handle_error=None) is not None
import pb_scenes as S
bpy.ops.wm.read_homefile(use_empty=True)
floor = S.plane("Floor", size=2.0)
sun = bpy.data.objects.new("Sun", bpy.data.lights.new("Sun", 'SUN'))
bpy.context.collection.objects.link(sun)
s = bpy.context.scene.photon_bake
s.photons, s.texels_per_unit, s.output_dir, s.scheduler = 200_000, 16.0, {out!r}, {scheduler!r}
assert bpy.ops.photon_bake.bake() == {{'FINISHED'}}
print("WORKERS", s.stat_workers, "PHOTONS", int(s.stat_photons))
print("FILES", sorted(os.listdir({out!r})))
print("IMPORTED", sorted(m for m in ("distributed", "dask", "embreex", "xatlas") if m in sys.modules))
import numpy as np
pixels = np.empty(len(floor.photon_bake.image.pixels), np.float32)
floor.photon_bake.image.pixels.foreach_get(pixels)
np.save({out!r} + "floor.npy", pixels)
"""


def cluster_bake(tmp_path, scheduler: str) -> np.ndarray:
    """Bake the floor on ``scheduler`` through the bpy module; its map's pixels."""
    out = str(tmp_path / scheduler.replace(":", "_").replace("/", "")) + os.sep
    done = subprocess.run([sys.executable, "-c", SCRIPT.format(repo=REPO, here=HERE, out=out,
                                                                scheduler=scheduler)],
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
    lines = {line.split(" ", 1)[0]: line.split(" ", 1)[1] for line in done.stdout.splitlines() if " " in line}
    assert lines["WORKERS"].startswith("2 PHOTONS 200000"), done.stdout
    assert "Floor" in lines["FILES"] and ".exr" in lines["FILES"], done.stdout
    assert lines["IMPORTED"] == "[]", done.stdout
    return np.load(out + "floor.npy")


def test_cluster_bakes_through_the_bpy_module_never_import_dask_in_blender(tmp_path):
    local = cluster_bake(tmp_path, "local:2")
    cluster = CommandLineCluster(workers=2)
    try:
        with cluster.client() as client:
            client.wait_for_workers(2, timeout=30)
        command_line = cluster_bake(tmp_path, cluster.address)
    finally:
        cluster.close()
    assert local.max() > 0
    np.testing.assert_array_equal(command_line, local)
