"""Faults lose nothing and leave nothing behind (engine and worker processes): a worker killed in any pass, the
parent killed mid-bake, job folders of dead bakes, memory that runs out, and object names that are not plain
ASCII. Linux only where a test reads /proc."""

from __future__ import annotations

import glob
import os
import subprocess
import sys
import tempfile

from analytic_scenes import box_mesh
from photon_bake.engine import workers
from photon_bake.engine.bake import bake
from photon_bake.engine.scene import PointLight, Scene
from photon_bake.engine.settings import BakeSettings


def small_scene(*names: str) -> Scene:
    boxes = [box_mesh(name, 1.0 + 0.5 * k, albedo=(0.7, 0.6, 0.5), emission=0.0)
             for k, name in enumerate(names or ("box",))]
    return Scene(boxes, [PointLight((0.1, 0.2, 0.3), 20.0)])


def job_folders(pid: int) -> list[str]:
    """This process's (or ``pid``'s) job folders, wherever the engine puts them."""
    parents = {p for p in (workers.job_folder_parent(), tempfile.gettempdir()) if p}
    return [path for parent in parents for path in glob.glob(os.path.join(parent, f"photon_bake_job_{pid}_*"))]


def test_a_bake_removes_only_the_job_folders_of_dead_bakes(tmp_path, monkeypatch):
    monkeypatch.setattr(workers, "job_folder_parent", lambda: str(tmp_path))
    ended = subprocess.Popen([sys.executable, "-c", "pass"])
    ended.wait()  # a PID that no longer runs
    dead = tmp_path / f"photon_bake_job_{ended.pid}_abc"
    alive = tmp_path / f"photon_bake_job_{os.getppid()}_def"  # a running bake's
    other = tmp_path / "photon_bake_job_xyz"  # not named by the engine
    for folder in (dead, alive, other):
        folder.mkdir()
        (folder / "plan.npz").write_bytes(b"0")
    target = tmp_path / "elsewhere"
    target.mkdir()
    (target / "keep").write_bytes(b"1")
    (tmp_path / f"photon_bake_job_{ended.pid}_link").symlink_to(target)  # a link is never followed
    bake(small_scene(), BakeSettings(photons=10_000, workers=1, texels_per_unit=2, gather="NONE"))
    assert not dead.exists()
    assert alive.exists() and other.exists() and (target / "keep").exists()
    assert job_folders(os.getpid()) == []
