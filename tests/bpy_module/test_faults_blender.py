"""Faults on the Blender side lose nothing and leave nothing behind: a disk that fills up while the EXR files are
written, Esc in every pass of a modal bake, a second bake started while one runs, and object names and output
paths that are not plain ASCII or differ only in case or in characters a file name cannot hold.

The "scene as before" checks compare ``full_snapshot()``: ``pb_helpers.snapshot()`` plus the images' files and
every record on ``Object.photon_bake``. Linux only where a test reads /proc or sets RLIMIT_FSIZE."""

from __future__ import annotations

import glob
import hashlib
import json
import os
import subprocess
import sys
import tempfile
import threading
import time
import types

import bpy
import numpy as np
import pytest

import pb_scenes as S
from pb_helpers import fake_bake, fake_result, snapshot
from photon_bake.blender import operators
from photon_bake.blender.assign import assign
from photon_bake.blender.extract import extract
from photon_bake.blender.records import SOURCE_KEY, AssignError

pytestmark = pytest.mark.blender
HERE = os.path.dirname(os.path.abspath(__file__))
REPO = os.path.dirname(os.path.dirname(HERE))
needs_proc = pytest.mark.skipif(not os.path.isdir("/proc/self"), reason="reads processes from /proc")


def full_snapshot():
    """``snapshot()`` plus each image's file and each object's bake records, as plain data."""
    snap = snapshot()
    snap["image_files"] = sorted((i.name, i.source, i.filepath, str(i.get(SOURCE_KEY))) for i in bpy.data.images)
    records = {}
    for ob in bpy.data.objects:
        if ob.type != 'MESH':
            continue
        pb = ob.photon_bake
        records[ob.name] = {
            "baked": pb.baked, "uv_layer": pb.uv_layer, "added_slots_from": pb.added_slots_from,
            "slots": [(r.index, r.link, *(m.name if m else None for m in (r.object_material, r.original,
                                                                            r.lightmap_material)))
                      for r in pb.slots],
            "mesh_backup": pb.mesh_backup.name if pb.mesh_backup else None,
            "original_mesh": pb.original_mesh.name if pb.original_mesh else None,
            "disabled_modifiers": pb.disabled_modifiers, "lightmap_file": pb.lightmap_file,
            "image": pb.image.name if pb.image else None,
        }
    snap["records"] = records
    return snap


def folder_state(folder) -> dict:
    """Every file in ``folder`` (hidden ones too) → the SHA-256 of its bytes."""
    out = {}
    for name in sorted(os.listdir(folder)):
        with open(os.path.join(folder, name), "rb") as f:
            out[name] = hashlib.sha256(f.read()).hexdigest()
    return out


# -- 1. the output disk fills up while the EXR files are written ------------------------------------------------

DISK_FULL_SCRIPT = r"""
import json, os, resource, signal, sys, tempfile
os.environ["BLENDER_USER_RESOURCES"] = tempfile.mkdtemp(prefix="photon_bake_user_")
sys.path[:0] = [{repo!r}, {here!r}]
import bpy, addon_utils, numpy as np
assert addon_utils.enable("photon_bake", default_set=True, handle_error=None) is not None
import pb_scenes as S
from pb_helpers import fake_result
from test_faults_blender import folder_state, full_snapshot
from photon_bake.blender.assign import assign
from photon_bake.blender.extract import extract
from photon_bake.blender.records import AssignError

bpy.ops.wm.read_homefile(use_empty=True)
S.light("POINT", 10.0)
S.box("A", mat=S.material("MA"))
S.box("B", mat=S.material("MB"), location=(3, 0, 0))
maps = {maps!r}
bpy.context.scene.photon_bake.output_dir = maps

def result(seed):
    extracted = extract(bpy.context)
    res = fake_result(extracted)
    big = res.lightmaps[1]  # B: 256 x 256 noise, far more than the file size limit; A's file is small
    big.pixels = np.random.default_rng(seed).uniform(0, 4, (256, 256, 3)).astype(np.float32)
    big.width = big.height = 256
    big.covered = np.ones((256, 256), bool)
    return extracted, res

def full_disk_bake(seed):
    before, files = full_snapshot(), folder_state(maps) if os.path.isdir(maps) else None
    extracted, res = result(seed)
    hard = resource.getrlimit(resource.RLIMIT_FSIZE)[1]
    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # a write past the limit fails with EFBIG, as on a full disk
    resource.setrlimit(resource.RLIMIT_FSIZE, (200_000, hard))
    try:
        assign(bpy.context, extracted, res)
        message = None
    except AssignError as exc:
        message = str(exc)
    finally:
        resource.setrlimit(resource.RLIMIT_FSIZE, (hard, hard))
    return dict(message=message, scene_same=full_snapshot() == before, files_before=files,
                files_after=folder_state(maps))

first = full_disk_bake(1)  # the first bake of these objects
extracted, res = result(2)
assign(bpy.context, extracted, res)  # a bake that succeeds, then one that fails: the first one's files stay
with open(os.path.join(maps, "notes.txt"), "w") as f:
    f.write("not the bake's")
again = full_disk_bake(3)
print("RESULT " + json.dumps(dict(first=first, again=again)))
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="RLIMIT_FSIZE stands in for a full disk")
def test_disk_full_while_writing_leaves_scene_and_folder_as_they_were(tmp_path):
    """A real failed write (RLIMIT_FSIZE, in a subprocess running the bpy module): B's EXR file cannot be
    written after A's was. The error names the object, the file, what failed and what to do; the scene is as it
    was, and the output folder holds no new or half-written file, also when an earlier bake's files are there."""
    maps = str(tmp_path / "maps")
    script = DISK_FULL_SCRIPT.format(repo=REPO, here=HERE, maps=maps)
    run = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120)
    lines = [line for line in run.stdout.splitlines() if line.startswith("RESULT ")]
    assert run.returncode == 0 and lines, run.stdout[-3000:] + run.stderr[-3000:]
    out = json.loads(lines[0][len("RESULT "):])
    for case in ("first", "again"):
        got = out[case]
        msg = got["message"]
        assert msg is not None, f"{case}: the write past the limit did not fail"
        assert "object 'B'" in msg and os.path.join(maps, "B_PhotonBake.exr") in msg, msg
        assert "disk may be full or read-only" in msg and "choose another Output Folder" in msg, msg
        assert got["scene_same"], f"{case}: the scene changed"
    assert out["first"]["files_after"] == {}, "a new or half-written file was left"
    kept = out["again"]["files_before"]
    assert sorted(kept) == ["A_PhotonBake.exr", "B_PhotonBake.exr", "notes.txt"]
    assert out["again"]["files_after"] == kept, "the earlier bake's files or the user's file changed"


READ_ONLY_SCRIPT = r"""
import ctypes, json, os, sys, tempfile
if os.geteuid() == 0:  # root writes anywhere: drop the capabilities that override file modes (DAC_OVERRIDE 1,
    class Header(ctypes.Structure):  # DAC_READ_SEARCH 2), so a mode 0555 folder is read-only to this process
        _fields_ = [("version", ctypes.c_uint32), ("pid", ctypes.c_int)]
    class Data(ctypes.Structure):
        _fields_ = [("effective", ctypes.c_uint32), ("permitted", ctypes.c_uint32), ("inheritable", ctypes.c_uint32)]
    libc = ctypes.CDLL(None, use_errno=True)
    header, data = Header(0x20080522, 0), (Data * 2)()  # _LINUX_CAPABILITY_VERSION_3
    assert libc.capget(ctypes.byref(header), data) == 0, ctypes.get_errno()
    for field in ("effective", "permitted", "inheritable"):
        setattr(data[0], field, getattr(data[0], field) & ~0b110)
    assert libc.capset(ctypes.byref(header), data) == 0, ctypes.get_errno()
home = tempfile.mkdtemp(prefix="photon_bake_ro_")
os.environ["HOME"] = home
os.environ["BLENDER_USER_RESOURCES"] = os.path.join(home, "blender")
sys.path[:0] = [{repo!r}, {here!r}]
import bpy, addon_utils
assert addon_utils.enable("photon_bake", default_set=True, handle_error=None) is not None
import pb_scenes as S
from pb_helpers import fake_result
from test_faults_blender import folder_state, full_snapshot
from photon_bake.blender.assign import assign
from photon_bake.blender.extract import extract
from photon_bake.blender.records import AssignError

bpy.ops.wm.read_homefile(use_empty=True)
S.light("POINT", 10.0)
S.box("A", mat=S.material("MA"))
maps = os.path.join(home, "maps")
os.makedirs(maps)
with open(os.path.join(maps, "notes.txt"), "w") as f:
    f.write("the user's")
bpy.context.scene.photon_bake.output_dir = maps
out = {{}}

os.chmod(maps, 0o555)  # read-only before the bake: refused before any work
before, files = full_snapshot(), folder_state(maps)
try:
    bpy.ops.photon_bake.bake()
    out["before"] = None
except RuntimeError as exc:
    out["before"] = str(exc)
out["before_same"] = full_snapshot() == before and folder_state(maps) == files

os.chmod(maps, 0o755)  # read-only once the bake has run, when its maps are to be written
extracted = extract(bpy.context)
os.chmod(maps, 0o555)
try:
    assign(bpy.context, extracted, fake_result(extracted))
    out["after"] = None
except AssignError as exc:
    out["after"] = str(exc)
out["after_same"] = full_snapshot() == before and folder_state(maps) == files
out["writable"] = os.access(maps, os.W_OK)
print("RESULT " + json.dumps(out))
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="drops root's file capabilities (Linux capset)")
def test_read_only_output_folder_is_refused_and_changes_nothing():
    """An output folder the user cannot write (mode 0555, in a bpy subprocess without root's override): before
    the bake it is refused with the folder named and what to do, before any work; when it turns read-only after
    the bake ran, writing the maps fails the same way. Either time the scene and the folder are as they were."""
    script = READ_ONLY_SCRIPT.format(repo=REPO, here=HERE)
    run = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120,
                         cwd=tempfile.gettempdir())
    lines = [line for line in run.stdout.splitlines() if line.startswith("RESULT ")]
    assert run.returncode == 0 and lines, run.stdout[-3000:] + run.stderr[-3000:]
    out = json.loads(lines[0][len("RESULT "):])
    assert out["writable"] is False, "the folder was writable after all: the test proves nothing"
    for case in ("before", "after"):
        msg = out[case]
        assert msg is not None, f"{case}: a read-only output folder was not refused"
        assert "cannot be written" in msg and "maps" in msg and "choose another Output Folder" in msg, msg
        assert out[f"{case}_same"], f"{case}: the scene or the folder changed"


def test_failed_write_keeps_an_earlier_bake(empty, tmp_path, monkeypatch):
    """A re-bake whose second file fails to save (monkeypatched, ENOSPC) leaves the earlier bake in the scene,
    its images pointing at its files, and those files as they were."""
    from photon_bake.blender import assign as assign_stage

    S.light("POINT", 10.0)
    S.box("A", mat=S.material("MA"))
    S.box("B", mat=S.material("MB"), location=(3, 0, 0))
    maps = tmp_path / "maps"
    empty.photon_bake.output_dir = str(maps)
    fake_bake(bpy.context)
    before, files = full_snapshot(), folder_state(maps)
    calls, real = [], assign_stage.save_exr_exact

    def fails_second(img, path):
        calls.append(path)
        if len(calls) == 2:
            with open(path, "wb") as f:
                f.write(b"half an EXR")
            raise OSError(28, "No space left on device")
        real(img, path)

    monkeypatch.setattr(assign_stage, "save_exr_exact", fails_second)
    extracted = extract(bpy.context)
    with pytest.raises(AssignError, match=r"object 'B'.*B_PhotonBake\.exr.*No space left on device"):
        assign(bpy.context, extracted, fake_result(extracted, value=(2.0, 2.0, 2.0)))
    assert full_snapshot() == before and folder_state(maps) == files


# -- 2 and 3. Esc in every pass; a second bake while one runs ---------------------------------------------------

@pytest.fixture(autouse=True)
def no_job_left():
    """A test that fails while its bake runs must not leave the bake running for the next test."""
    yield
    if operators._state["running"] is not None:
        operators.shutdown()
        bpy.context.window_manager.photon_bake_running = False


def small_scene():
    S.simple_scene()
    for ob in bpy.data.objects:
        if ob.type == 'MESH':
            ob.photon_bake.resolution = 32


def held_job(pass_prefix: str):
    """A ``BakeJob`` of the current scene that stops in the pass whose progress message starts with
    ``pass_prefix`` until ``release`` is set (so the pass is surely running when the test acts). Returns
    (job, extracted, reached, release)."""
    from photon_bake.engine.bake import BakeJob

    extracted = extract(bpy.context)
    job = BakeJob(extracted.scene, extracted.settings)
    reached, release = threading.Event(), threading.Event()
    report = job._progress

    def hold(fraction, message):
        report(fraction, message)
        if message.startswith(pass_prefix) and not reached.is_set():
            reached.set()
            release.wait(60)

    job._progress = hold  # called on the bake thread by every progress step of the engine
    return job, extracted, reached, release


def wait_until_held(job, reached, timeout=60) -> bool:
    """Wait for ``held_job``'s pass; False when the job ended (failed) or the time ran out before it."""
    deadline = time.time() + timeout
    while not reached.wait(0.05):
        if job.done or time.time() > deadline:
            return False
    return True


class ModalDriver:
    """Runs the bake operator's ``modal()`` the way Blender's event loop does (the bpy module never calls
    ``invoke()``), for a job set up like ``invoke`` does."""

    def __init__(self, job, extracted):
        cls = operators.PHOTONBAKE_OT_bake
        self.cls, self.reports = cls, []
        self.op = types.SimpleNamespace(_job=job, _extracted=extracted, _started=time.perf_counter(), _timer=None)
        self.op._report_warnings = lambda warnings: cls._report_warnings(self.op, warnings)
        self.op.report = lambda kind, msg: self.reports.append((set(kind), msg))
        self.op._end = lambda ctx: cls._end(self.op, ctx)
        operators._state["running"] = job
        bpy.context.window_manager.photon_bake_running = True
        job.start()

    def event(self, kind='TIMER'):
        return self.cls.modal(self.op, bpy.context, types.SimpleNamespace(type=kind))

    def run(self, timeout=120):
        deadline = time.time() + timeout
        while time.time() < deadline:
            res = self.event()
            if res != {'PASS_THROUGH'}:
                return res
            time.sleep(0.02)
        raise AssertionError("the modal bake did not finish")


def worker_processes() -> list[int]:
    """Live child processes of this one that are photon workers."""
    found = []
    for stat_path in glob.glob("/proc/[0-9]*/stat"):
        try:
            with open(stat_path) as f:
                state, ppid = f.read().rpartition(")")[2].split()[:2]
            with open(os.path.join(os.path.dirname(stat_path), "cmdline"), "rb") as f:
                cmdline = f.read()
        except (OSError, ValueError):
            continue
        if int(ppid) == os.getpid() and state != "Z" and b"photon_bake" in cmdline:
            found.append(int(os.path.basename(os.path.dirname(stat_path))))
    return found


def job_folders() -> list[str]:
    from photon_bake.engine import workers

    parents = {p for p in (workers.job_folder_parent(), tempfile.gettempdir()) if p}
    return [p for parent in parents for p in glob.glob(os.path.join(parent, f"photon_bake_job_{os.getpid()}_*"))]


def descendant_processes() -> list[int]:
    """Live processes below this one (children, their children, …), such as a LocalCluster's scheduler and
    workers under the cluster client's process."""
    parent = {}
    for stat_path in glob.glob("/proc/[0-9]*/stat"):
        try:
            with open(stat_path) as f:
                state, ppid = f.read().rpartition(")")[2].split()[:2]
        except (OSError, ValueError):
            continue
        if state != "Z":
            parent[int(os.path.basename(os.path.dirname(stat_path)))] = int(ppid)
    below = []
    for pid in parent:
        up = parent.get(pid)
        while up is not None and up != os.getpid():
            up = parent.get(up)
        if up == os.getpid():
            below.append(pid)
    return below


@needs_proc
@pytest.mark.parametrize("pass_prefix", ["Unwrapping", "Direct light", "Tracing photons", "Final gather"])
def test_esc_in_every_pass_leaves_scene_as_it_was(empty, tmp_path, pass_prefix):
    esc_in_pass(empty, tmp_path, pass_prefix)


@needs_proc
@pytest.mark.slow
@pytest.mark.parametrize("pass_prefix", ["Direct light", "Final gather"])
def test_esc_in_a_cluster_bake_leaves_scene_as_it_was_and_no_process_behind(empty, tmp_path, pass_prefix):
    pytest.importorskip("distributed", reason="the cluster extra (make test's .venv has it)")
    empty.photon_bake.scheduler = "local:2"
    running = []

    def look():
        for pid in descendant_processes():
            with open(f"/proc/{pid}/cmdline", "rb") as f:
                running.append(f.read().replace(b"\0", b" ")[:120])

    esc_in_pass(empty, tmp_path, pass_prefix, while_held=look)
    # the client's process, and under it the LocalCluster's two worker processes (its scheduler and nannies run
    # in the client's)
    assert sum(b"spawn_main" in line for line in running) >= 2, running
    deadline = time.time() + 10  # the client process closes its LocalCluster (5 s at most each) and ends
    while descendant_processes() and time.time() < deadline:
        time.sleep(0.1)
    assert descendant_processes() == []


def esc_in_pass(empty, tmp_path, pass_prefix, while_held=lambda: None):
    """Esc while the bake of a small scene is in ``pass_prefix`` (``while_held()`` is called just before): the
    bake is cancelled, the scene is as it was, no file is written and no worker or job folder is left."""
    small_scene()
    empty.photon_bake.output_dir = str(tmp_path / "maps")
    before = full_snapshot()
    job, extracted, reached, release = held_job(pass_prefix)
    drive = ModalDriver(job, extracted)
    try:
        assert wait_until_held(job, reached), f"the bake never reached '{pass_prefix}' (last: {job.message!r})"
        assert job.message.startswith(pass_prefix)
        while_held()
        assert drive.event('ESC') == {'PASS_THROUGH'}  # Esc while the pass runs
    finally:
        release.set()
    assert drive.run() == {'CANCELLED'}
    assert any("cancelled" in msg for _kind, msg in drive.reports), drive.reports
    assert full_snapshot() == before and not empty.photon_bake.has_stats
    assert not os.path.exists(tmp_path / "maps")  # no file written
    wm = bpy.context.window_manager
    assert operators._state["running"] is None and not wm.photon_bake_running
    assert "Cancelled" in wm.photon_bake_status
    deadline = time.time() + 5
    while worker_processes() and time.time() < deadline:
        time.sleep(0.05)
    assert worker_processes() == [] and job_folders() == []


def test_second_bake_while_one_runs_is_refused(empty, tmp_path):
    small_scene()
    empty.photon_bake.output_dir = str(tmp_path / "maps")
    job, extracted, reached, release = held_job("Tracing photons")
    drive = ModalDriver(job, extracted)
    try:
        assert wait_until_held(job, reached), job.message
        before = full_snapshot()
        with pytest.raises(RuntimeError, match="A bake is already running: wait for it to finish or cancel it"):
            bpy.ops.photon_bake.bake()
        with pytest.raises(RuntimeError, match="poll"):  # nor can Clear pull the scene from under it
            bpy.ops.photon_bake.clear()
        assert full_snapshot() == before and operators._state["running"] is job
    finally:
        release.set()
    assert drive.run() == {'FINISHED'}, drive.reports  # the first bake is unaffected
    floor, cube = bpy.data.objects["Floor"], bpy.data.objects["Cube"]
    assert floor.photon_bake.image is not None and cube.photon_bake.image is not None
    assert empty.photon_bake.has_stats and operators._state["running"] is None
    assert sorted(os.listdir(tmp_path / "maps")) == ["Cube_PhotonBake.exr", "Cube_PhotonBake.photon_bake_raw.npz",
                                                     "Floor_PhotonBake.exr", "Floor_PhotonBake.photon_bake_raw.npz"]


# -- 4. names and paths ------------------------------------------------------------------------------------------

ODD_NAMES = ["Floor", "floor", "a b", "a/b", "a\\b", "a_b", "Café", "Cafè", "Straße", "日本 ü"]


def pixels_of(img) -> np.ndarray:
    px = np.empty(img.size[0] * img.size[1] * 4, np.float32)
    img.pixels.foreach_get(px)
    return px.reshape(img.size[1], img.size[0], 4)[..., :3]


def bake_odd_names(value_of):
    """A hand-made bake of the current scene (see ``pb_helpers.fake_result``) in which each object's map holds
    its own constant ``value_of(object name)``."""
    extracted = extract(bpy.context)
    result = fake_result(extracted, marker=False)
    for lm in result.lightmaps:
        lm.pixels = np.full((8, 8, 3), value_of(lm.name), np.float32)
    assign(bpy.context, extracted, result)


def test_odd_names_each_get_their_own_file_and_overwrite_nothing_else(empty, tmp_path):
    """Names with spaces, non-ASCII letters, '/' and '\\', or differing only in case or in those characters,
    in a folder with spaces and non-ASCII letters: each object gets its own file (also on a case-insensitive
    disk), a file the bake did not write is never overwritten (here: one of a colliding name), and re-bakes,
    also after Clear, reuse each object's own file."""
    S.light("POINT", 10.0)
    for k, name in enumerate(ODD_NAMES):
        S.box(name, mat=S.material(f"M{k}"), location=(2 * k, 0, 0))
    assert sorted(ob.name for ob in bpy.data.objects if ob.type == 'MESH') == sorted(ODD_NAMES)
    folder = tmp_path / "light maps ü é"
    folder.mkdir()
    (folder / "floor_PhotonBake.exr").write_bytes(b"the user's own file")  # collides with both Floor and floor
    (folder / "a_b_PhotonBake.exr").write_bytes(b"another file of the user's")
    empty.photon_bake.output_dir = str(folder)
    users = {name: (folder / name).read_bytes() for name in ("floor_PhotonBake.exr", "a_b_PhotonBake.exr")}

    def check(value_of):
        files = {}
        for name in ODD_NAMES:
            ob = bpy.data.objects[name]
            path = bpy.path.abspath(ob.photon_bake.image.filepath)
            assert os.path.dirname(path) == str(folder) and os.path.isfile(path), (name, path)
            files[name] = os.path.basename(path)
            loaded = bpy.data.images.load(path, check_existing=False)
            assert np.all(pixels_of(loaded) == value_of(name)), name  # its own map, not another's
            bpy.data.images.remove(loaded)
        assert len({f.lower() for f in files.values()}) == len(ODD_NAMES), files
        for name, data in users.items():
            assert (folder / name).read_bytes() == data
        assert not [f for f in os.listdir(folder) if f.startswith(".")]  # no temporary file left
        return files

    bake_odd_names(lambda name: ODD_NAMES.index(name) + 1.0)
    files = check(lambda name: ODD_NAMES.index(name) + 1.0)
    listing = sorted(os.listdir(folder))
    assert len(listing) == len(ODD_NAMES) + len(users)
    bake_odd_names(lambda name: ODD_NAMES.index(name) + 20.0)  # a re-bake overwrites its own files only
    assert check(lambda name: ODD_NAMES.index(name) + 20.0) == files
    assert bpy.ops.photon_bake.clear() == {'FINISHED'}
    bake_odd_names(lambda name: ODD_NAMES.index(name) + 40.0)  # after Clear too (Clear keeps the files)
    assert check(lambda name: ODD_NAMES.index(name) + 40.0) == files
    assert sorted(os.listdir(folder)) == listing


def test_odd_names_bake_through_the_operator(empty, tmp_path):
    """The same kind of names with the photon engine, through the operator, into a folder with spaces and
    non-ASCII letters."""
    S.light("POINT", 200.0, location=(0.5, -0.5, 2.5))
    names = ["Floor ü", "floor ü", "a/b", "a\\b"]
    for k, name in enumerate(names):
        S.plane(name, 1.0, mat=S.material(f"M{k}"), location=(1.2 * k, 0, 0)).photon_bake.resolution = 8
    empty.photon_bake.output_dir = str(tmp_path / "Lightmaps für Café")
    assert bpy.ops.photon_bake.bake() == {'FINISHED'}
    paths = [bpy.path.abspath(bpy.data.objects[n].photon_bake.image.filepath) for n in names]
    assert len({p.lower() for p in paths}) == len(names) and all(os.path.isfile(p) for p in paths)
    for name in names:
        assert pixels_of(bpy.data.objects[name].photon_bake.image).mean() > 0, name


def test_a_moved_project_rebakes_into_its_own_files(empty, tmp_path):
    """The file an object's last bake wrote is remembered relative to the .blend (like the image's path): after
    Clear, and in a copy of the project folder, the re-bake overwrites that file rather than numbering a new
    one."""
    import shutil

    S.light("POINT", 10.0)
    S.box("Box", mat=S.material("M"))
    (tmp_path / "project").mkdir()
    bpy.ops.wm.save_as_mainfile(filepath=str(tmp_path / "project" / "scene.blend"))
    fake_bake(bpy.context)
    assert bpy.ops.photon_bake.clear() == {'FINISHED'}
    bpy.ops.wm.save_mainfile()
    shutil.copytree(tmp_path / "project", tmp_path / "moved")
    bpy.ops.wm.open_mainfile(filepath=str(tmp_path / "moved" / "scene.blend"))
    fake_bake(bpy.context)
    assert bpy.data.objects["Box"].photon_bake.image.filepath == "//lightmaps/Box_PhotonBake.exr"
    assert os.listdir(tmp_path / "moved" / "lightmaps") == ["Box_PhotonBake.exr"]
