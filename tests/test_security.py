"""Security of the engine and its worker processes: job files are read without pickle, the job folder is private
to the user, nothing opens a network connection, and the manifest asks for the files permission only."""

from __future__ import annotations

import ast
import os
import pathlib
import socket
import stat
import tomllib

import numpy as np
import pytest

from analytic_scenes import box_mesh
from photon_bake.engine import bake as bake_module
from photon_bake.engine import workers
from photon_bake.engine.bake import bake
from photon_bake.engine.errors import WorkerError
from photon_bake.engine.plan import TracePlan
from photon_bake.engine.scene import PointLight, Scene
from photon_bake.engine.settings import BakeSettings
from photon_bake.engine.tally import FluxTally
from photon_bake.engine.unwrap_job import load_meshes, load_object_map

REPO = pathlib.Path(__file__).resolve().parents[1]
SOURCES = sorted((REPO / "photon_bake").rglob("*.py"))


def small_scene() -> Scene:
    return Scene([box_mesh("box", 1.0, albedo=0.7, emission=0.0)], [PointLight((0.1, 0.2, 0.3), 20.0)])


def calls_to(tree: ast.AST, attribute: str) -> list[ast.Call]:
    return [node for node in ast.walk(tree) if isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute)
            and node.func.attr == attribute and isinstance(node.func.value, ast.Name)
            and node.func.value.id in ("np", "numpy")]


def test_every_np_load_in_the_add_on_refuses_pickles():
    loads, unsafe = 0, []
    for path in SOURCES:
        for call in calls_to(ast.parse(path.read_text(), str(path)), "load"):
            loads += 1
            flag = [k.value for k in call.keywords if k.arg == "allow_pickle"]
            if not (len(flag) == 1 and isinstance(flag[0], ast.Constant) and flag[0].value is False):
                unsafe.append(f"{path.relative_to(REPO)}:{call.lineno}")
    assert loads >= 5  # meshes, object maps, plan, tallies, irradiance
    assert unsafe == []


class Trap:
    """Unpickling this creates ``path``: a stand-in for code that a pickled job file would run."""

    def __init__(self, path: pathlib.Path):
        self.path = str(path)

    def __reduce__(self):
        return open, (self.path, "w")


def test_job_files_holding_object_arrays_are_refused(tmp_path):
    marker = tmp_path / "pickle ran"
    trap = np.array([Trap(marker)], dtype=object)
    npz, npy = tmp_path / "job.npz", tmp_path / "tally.npy"
    np.savez(npz, meta=trap, width=trap, corners=trap)  # every loader's first key
    np.save(npy, trap, allow_pickle=True)
    for load in (load_meshes, load_object_map, TracePlan.load, lambda p: FluxTally(3).merge_saved(p, 1, 1)):
        with pytest.raises(ValueError, match="allow_pickle|Python objects"):  # (memory-mapped: the latter)
            load(str(npy if load.__name__ == "<lambda>" else npz))
    # a worker handed such a plan fails with that error, and runs nothing
    with pytest.raises(WorkerError, match="Object arrays cannot be loaded when allow_pickle=False"):
        workers._run_pool([["trace", str(npz), "10", "-", str(tmp_path / "out.npy")]], str(tmp_path),
                          lambda worker, event: None, None, lambda: None)
    assert not marker.exists()


def test_the_job_folder_is_private_to_the_user(monkeypatch):
    modes = []
    unwrap = workers.unwrap_in_workers

    def recording(objects, settings, count, job_dir, *args):
        modes.append(stat.S_IMODE(os.stat(job_dir).st_mode))
        return unwrap(objects, settings, count, job_dir, *args)

    monkeypatch.setattr(workers, "unwrap_in_workers", recording)
    umask = os.umask(0)  # even a permissive umask does not open it
    try:
        bake(small_scene(), BakeSettings(photons=10_000, workers=1, texels_per_unit=2, gather="NONE"))
    finally:
        os.umask(umask)
    assert modes == [0o700]


NETWORK_MODULES = {"socket", "ssl", "http", "urllib", "urllib3", "requests", "httpx", "aiohttp", "ftplib",
                   "smtplib", "poplib", "imaplib", "telnetlib", "xmlrpc", "socketserver", "websocket", "asyncio"}


CLUSTER_SOURCES = {REPO / "photon_bake" / "engine" / name for name in ("cluster_client.py", "cluster_tasks.py")}
"""What talks to a Dask cluster: run only in the cluster's client process and on its workers, and only for a bake
whose scheduler the user set."""


def test_the_add_on_imports_no_network_module():
    """The whole package, the worker's source (``engine/worker.py``, what the worker processes run) among it, but
    the cluster's client and tasks; and only those import Dask."""
    assert REPO / "photon_bake" / "engine" / "worker.py" in SOURCES
    assert CLUSTER_SOURCES <= set(SOURCES)
    found, dask = [], set()
    for path in SOURCES:
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            names = ([a.name for a in node.names] if isinstance(node, ast.Import) else
                     [node.module or ""] if isinstance(node, ast.ImportFrom) and node.level == 0 else
                     [node.value] if isinstance(node, ast.Constant) and isinstance(node.value, str) else [])
            if isinstance(node, (ast.Import, ast.ImportFrom)):
                dask |= {path for n in names if n.split(".")[0] in ("dask", "distributed", "cloudpickle")}
            # a module name alone in a string: importlib.import_module("socket") and the like
            found += [f"{path.relative_to(REPO)}:{node.lineno}: {n}" for n in names
                      if n.split(".")[0] in NETWORK_MODULES and path not in CLUSTER_SOURCES]
    assert found == []
    assert dask == CLUSTER_SOURCES


_NO_SOCKETS = ("import socket\n"
               "def _refuse(*args, **kwargs):\n"
               "    raise RuntimeError('a worker opened a socket')\n"
               "socket.socket = socket.create_connection = socket.socketpair = _refuse\n")


def test_a_bake_opens_no_socket_in_the_parent_or_its_workers(monkeypatch):
    def refuse(*args, **kwargs):
        raise AssertionError("the bake opened a socket")

    for name in ("socket", "create_connection", "socketpair"):
        monkeypatch.setattr(socket, name, refuse)
    monkeypatch.setattr(workers, "_BOOT", _NO_SOCKETS + workers._BOOT)
    result = bake(small_scene(), BakeSettings(photons=20_000, workers=2, texels_per_unit=2, direct_samples=2,
                                              gather_samples=2))
    assert result.lightmaps[0].covered.any()
    # the workers' ban is in force: a worker that does open one fails
    monkeypatch.setattr(workers, "_BOOT", _NO_SOCKETS + "import socket; socket.socket()")
    with pytest.raises(WorkerError, match="a worker opened a socket"):
        workers._run_pool([["x"]], str(REPO), lambda worker, event: None, None)


def test_the_manifest_asks_for_the_files_permission_only():
    with open(REPO / "blender_manifest.toml", "rb") as f:
        manifest = tomllib.load(f)
    assert list(manifest["permissions"]) == ["files"]
    assert manifest["permissions"]["files"].strip()
