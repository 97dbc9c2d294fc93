"""Faults lose nothing and leave nothing behind (engine and worker processes): a worker killed in any pass, the
parent killed mid-bake, job folders of dead bakes, memory that runs out, and object names that are not plain
ASCII. Linux only where a test reads /proc."""

from __future__ import annotations

import glob
import os
import pathlib
import signal
import subprocess
import sys
import tempfile
import textwrap
import time

import pytest

from analytic_scenes import box_mesh
from photon_bake.engine import bake as bake_module
from photon_bake.engine import texel_light
from photon_bake.engine import memory, workers
from photon_bake.engine.bake import bake
from photon_bake.engine.errors import BakeError, WorkerError
from photon_bake.engine.scene import PointLight, Scene
from photon_bake.engine.settings import BakeSettings

REPO = pathlib.Path(__file__).resolve().parents[1]
needs_proc = pytest.mark.skipif(not os.path.isdir("/proc/self"), reason="reads processes from /proc")


def small_scene(*names: str) -> Scene:
    boxes = [box_mesh(name, 1.0 + 0.5 * k, albedo=(0.7, 0.6, 0.5), emission=0.0)
             for k, name in enumerate(names or ("box",))]
    return Scene(boxes, [PointLight((0.1, 0.2, 0.3), 20.0)])


def worker_pids(needle: str, parent: int | None = None) -> list[int]:
    """Live (not zombie) worker processes whose command line contains ``needle`` (and whose parent is
    ``parent``, when given)."""
    found = []
    for stat_path in glob.glob("/proc/[0-9]*/stat"):
        folder = os.path.dirname(stat_path)
        try:
            with open(stat_path) as f:
                state, ppid = f.read().rpartition(")")[2].split()[:2]
            with open(os.path.join(folder, "cmdline"), "rb") as f:
                cmdline = f.read().decode(errors="replace")
        except (OSError, ValueError):
            continue
        if ("run_and_exit" in cmdline and needle in cmdline and state != "Z"
                and (parent is None or int(ppid) == parent)):
            found.append(int(os.path.basename(folder)))
    return found


def job_folders(pid: int) -> list[str]:
    """This process's (or ``pid``'s) job folders, wherever the engine puts them."""
    parents = {p for p in (workers.job_folder_parent(), tempfile.gettempdir()) if p}
    return [path for parent in parents for path in glob.glob(os.path.join(parent, f"photon_bake_job_{pid}_*"))]


def killing_boot(target: str, calls: int) -> str:
    """A worker boot that runs the real worker, except that the first worker to make the ``calls``-th call of
    ``target`` ("module:attribute.path") writes a line to stderr and SIGKILLs itself in the middle of it."""
    module, _, attribute = target.partition(":")
    return textwrap.dedent(f"""
        import sys, json, os, signal, importlib
        sys.path[:0] = json.loads(sys.argv[1])
        owner = importlib.import_module({module!r})
        *path, name = {attribute!r}.split(".")
        for part in path:
            owner = getattr(owner, part)
        real, count = getattr(owner, name), [0]
        def killer(*args, **kwargs):
            count[0] += 1
            if count[0] == {calls}:
                try:
                    os.close(os.open("killed", os.O_CREAT | os.O_EXCL))  # in the job folder: one victim only
                except FileExistsError:
                    pass
                else:
                    sys.stderr.write("worker about to be killed\\n")
                    sys.stderr.flush()
                    os.kill(os.getpid(), signal.SIGKILL)
            return real(*args, **kwargs)
        setattr(owner, name, killer)
        from photon_bake.engine.worker import run_and_exit
        run_and_exit(sys.argv[2:])
    """)


PASSES = {  # pass: (what to kill the worker in, at which call, what the message says it was doing)
    "unwrap": ("photon_bake.engine.unwrap:unwrap", 1, "unwrapping"),
    "trace": ("photon_bake.engine.transport:PhotonTracer.trace_batch", 2, "tracing photons"),
    "gather": ("photon_bake.engine.gather:TexelGatherer.run_chunk", 1, "gathering light"),
}


@needs_proc
@pytest.mark.parametrize("task", sorted(PASSES))
def test_a_worker_killed_in_any_pass_fails_the_bake_at_once_and_leaves_nothing(monkeypatch, task):
    target, calls, doing = PASSES[task]
    monkeypatch.setattr(workers, "_BOOT", killing_boot(target, calls))
    started = time.monotonic()
    with pytest.raises(WorkerError) as caught:
        bake(small_scene("a", "b"), BakeSettings(photons=200_000, workers=2, texels_per_unit=4,
                                                 batch_photons=16384, direct_samples=4, gather_samples=8))
    assert time.monotonic() - started < 20
    message = str(caught.value)
    assert f"A worker process died while {doing}" in message
    assert "exit code -9 (killed by signal SIGKILL" in message
    assert message.endswith("worker about to be killed")  # the last line of its stderr
    assert caught.value.exit_code == -signal.SIGKILL
    assert worker_pids("", parent=os.getpid()) == []
    assert job_folders(os.getpid()) == []


_PARENT_SCRIPT = """
import sys
sys.path[:0] = {paths!r}
from analytic_scenes import box_mesh
from photon_bake.engine import workers
from photon_bake.engine.bake import bake
from photon_bake.engine.scene import PointLight, Scene
from photon_bake.engine.settings import BakeSettings
workers.job_folder_parent = lambda: {jobs!r}  # a folder that no other bake on this machine cleans
if {stall_unwrap!r}:  # the unwrap worker sleeps inside the unwrap (after saying so): busy when the parent dies
    workers._BOOT = workers._BOOT.replace(
        "from photon_bake", "import time, photon_bake.engine.unwrap as u; "
        "u.unwrap = lambda *a: (open('stalling', 'w').close(), time.sleep(60)); from photon_bake", 1)
def progress(fraction, message):
    print(message, flush=True)
scene = Scene([box_mesh("box", 1.0, albedo=0.7, emission=0.0)], [PointLight((0.1, 0.2, 0.3), 20.0)])
bake(scene, BakeSettings(photons=500_000_000, workers=2, texels_per_unit=4, gather="NONE"), progress)
"""


@needs_proc
@pytest.mark.parametrize("during", ["trace", "unwrap"])
def test_workers_exit_when_the_parent_is_killed_and_the_next_bake_removes_its_job_folder(during, tmp_path,
                                                                                          monkeypatch):
    """Killed while tracing, the workers see their input end (and on Linux get the parent-death signal); killed
    while a worker is busy unwrapping, only the signal (or the watchdog, between objects) can end it."""
    monkeypatch.setattr(workers, "job_folder_parent", lambda: str(tmp_path))
    script = _PARENT_SCRIPT.format(paths=[str(REPO / "tests"), str(REPO)], stall_unwrap=during == "unwrap",
                                   jobs=str(tmp_path))
    parent = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True, cwd=REPO)
    try:
        needle = f"photon_bake_job_{parent.pid}_"
        deadline = time.monotonic() + 60
        if during == "trace":
            for line in parent.stdout:  # photons have been traced: the workers are at work
                if line.startswith("Tracing photons: ") and not line.startswith("Tracing photons: 0 ") \
                        or time.monotonic() > deadline:
                    break
        else:
            while not glob.glob(str(tmp_path / f"{needle}*" / "stalling")) and time.monotonic() < deadline:
                time.sleep(0.05)
        assert worker_pids(needle), "no workers found"
    finally:
        parent.kill()
        parent.wait()
    gone_by = time.monotonic() + 5
    while worker_pids(needle) and time.monotonic() < gone_by:
        time.sleep(0.05)
    assert worker_pids(needle) == []
    left = glob.glob(str(tmp_path / f"photon_bake_job_{parent.pid}_*"))
    assert len(left) == 1, "a killed bake leaves its job folder (nobody is left to remove it)"
    assert left[0] in workers.remove_stale_job_folders()
    assert list(tmp_path.iterdir()) == []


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


def test_not_enough_memory_is_refused_before_the_tracing_starts(monkeypatch):
    def must_not_run(*args, **kwargs):
        raise AssertionError("the tracing started")

    monkeypatch.setattr(workers, "trace_in_workers", must_not_run)
    monkeypatch.setattr(workers, "gather_in_workers", must_not_run)
    monkeypatch.setattr(memory, "FREE_FRACTION", 1e-9)  # a bake may use ~20 bytes
    with pytest.raises(BakeError, match=r"The lightmaps need [\d,]+ texels \(about [\d.]+ GiB\).*largest is "
                                        r"object 'box' at \d+×\d+ texels\. Lower Texels per Metre"):
        bake(small_scene(), BakeSettings(photons=10_000, workers=1, texels_per_unit=4))
    assert job_folders(os.getpid()) == []


@needs_proc
def test_workers_that_outgrow_their_estimate_are_stopped(monkeypatch):
    monkeypatch.setattr(workers.MemoryWatch, "POLL_S", 0.05)
    monkeypatch.setattr(workers.MemoryWatch, "SLACK_BYTES", 0)
    monkeypatch.setattr(workers.MemoryWatch, "BASE_BYTES", 0)
    monkeypatch.setattr(workers, "_tally_bytes", lambda *args: 1024)  # the photon workers are "expected" at 1 KiB
    started = time.monotonic()
    with pytest.raises(BakeError, match=r"stopped while tracing photons: its worker processes use [\d.]+ GiB of "
                                        r"memory, far more than .*Lower Texels per Metre") as caught:
        bake(small_scene(), BakeSettings(photons=500_000_000, workers=2, texels_per_unit=4, gather="NONE"))
    assert not isinstance(caught.value, WorkerError)
    assert time.monotonic() - started < 20
    assert worker_pids("", parent=os.getpid()) == []
    assert job_folders(os.getpid()) == []


def test_a_bake_stops_when_the_computer_runs_out_of_memory(monkeypatch):
    monkeypatch.setattr(memory, "available_memory_bytes", lambda: 100 * 2**20)
    with pytest.raises(BakeError, match=r"stopped while unwrapping: the computer has only 100 MiB of memory left "
                                        r"\(the bake stops below 256 MiB"):
        bake(small_scene(), BakeSettings(photons=10_000, workers=1, texels_per_unit=4))
    assert job_folders(os.getpid()) == []


NAMES = ["with spaces", "Ümlaut Ωmega 名前", "slash/in/name", "back\\slash", "Box", "box", 'quote" \'s', "😀"]


def test_names_travel_through_the_job_files_unchanged(tmp_path, monkeypatch):
    """Every name comes back exactly, each object gets its own map, also with a job folder path of spaces and
    non-ASCII letters."""
    parent = tmp_path / "job parent é ß 名"
    parent.mkdir()
    monkeypatch.setattr(workers, "job_folder_parent", lambda: str(parent))
    result = bake(small_scene(*NAMES), BakeSettings(photons=20_000, workers=2, texels_per_unit=2, gather="NONE"))
    assert [lightmap.name for lightmap in result.lightmaps] == NAMES
    assert all(lightmap.covered.any() for lightmap in result.lightmaps)
    assert list(parent.iterdir()) == []


def test_an_unwrap_of_no_objects_returns_no_maps(tmp_path):
    """A caller that filtered every object out gets an empty list, not an error from the memory estimate."""
    from photon_bake.engine.settings import UnwrapSettings

    assert workers.unwrap_in_workers([], UnwrapSettings(), 2, str(tmp_path)) == []
