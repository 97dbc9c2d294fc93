"""Entry point of a worker process (no bpy): one task of a bake, on files in a job folder.

Started by ``workers`` as ``python -I -c <boot> <paths> TASK ARGS...``:

* ``unwrap meshes.npz OUT_DIR i,j,...``: unwrap and rasterize objects i, j, ... (``unwrap_job.save_meshes``
  wrote the file), writing ``OUT_DIR/map_<i>.npz`` each;
* ``trace plan.npz PHOTONS tally.npy``: trace the batches of a saved ``TracePlan`` whose indices arrive on stdin,
  one per line, until stdin closes; then write the tally;
* ``gather plan.npz KIND PER_TEXEL irradiance.npy|- open.npy|- tally.npy``: run the gathering pass KIND
  (``gather.PASSES``), with the final gather's lookups and the texels' open fractions, on the chunks of texel
  sample points whose indices arrive on stdin; then write its tally;
* ``post settings.json jobs.json``: the post-passes of the raw maps whose indices arrive on stdin;
* ``cluster ADDRESS JOB_DIR``: the client of a Dask cluster (``cluster_client``), serving one pass per request.

Progress goes to stdout as one JSON object per line; any failure ends the process with a non-zero exit code and a
traceback on stderr.

A worker ends itself when its parent (Blender) dies, so a killed Blender leaves no process behind: on Linux the
kernel kills it (``prctl(PR_SET_PDEATHSIG, SIGKILL)``, set at start); everywhere a watchdog thread ends it within
``PARENT_POLL_S`` once the parent is gone (its parent PID changes; on Windows, the parent's process has exited),
and a worker fed on stdin that sees its input end while the parent is gone exits without writing its result.
The watchdog needs the GIL, which xatlas holds for a whole unwrap, so there the kernel's signal is what acts.
Linux sends that signal when the parent *thread* that started the worker ends; the bake's thread outlives its
workers (``workers._run_pool`` stops them before it returns).
The parent's PID comes in the ``PHOTON_BAKE_PARENT`` environment variable.
"""

from __future__ import annotations

import faulthandler
import json
import os
import signal
import sys
import threading
import time
import traceback

from .plan import TracePlan, batch_sizes
from .tally import FluxTally, save_tallies
from .unwrap_job import load_meshes, save_object_map, unwrap_owner


PARENT_ENV = "PHOTON_BAKE_PARENT"
PARENT_POLL_S = 0.25
PARENT_GONE_EXIT = 75  # the exit code of a worker that ended because its parent died


def pid_alive(pid: int) -> bool:
    """Whether a process ``pid`` exists and has not ended (a zombie, which has, counts as gone on Linux)."""
    if pid <= 0:
        return False
    if os.name == "nt":  # os.kill(pid, 0) would stop the process there
        import ctypes

        kernel32 = ctypes.WinDLL("kernel32", use_last_error=True)
        kernel32.OpenProcess.restype = ctypes.c_void_p  # a HANDLE is pointer-sized
        kernel32.GetExitCodeProcess.argtypes = [ctypes.c_void_p, ctypes.POINTER(ctypes.c_ulong)]
        kernel32.CloseHandle.argtypes = [ctypes.c_void_p]
        handle = kernel32.OpenProcess(0x1000, False, pid)  # PROCESS_QUERY_LIMITED_INFORMATION
        if not handle:
            return ctypes.get_last_error() == 5  # ERROR_ACCESS_DENIED: it exists
        try:
            code = ctypes.c_ulong()
            return not kernel32.GetExitCodeProcess(handle, ctypes.byref(code)) or code.value == 259  # STILL_ACTIVE
        finally:
            kernel32.CloseHandle(handle)
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's process
        return True
    try:
        with open(f"/proc/{pid}/stat") as stat:
            return stat.read().rpartition(")")[2].split()[0] != "Z"
    except (OSError, IndexError):
        return True


def _parent_gone(parent: int) -> bool:
    return not pid_alive(parent) if os.name == "nt" else os.getppid() != parent


def _die_with_parent(parent: int) -> None:
    """Make this process end when ``parent`` does: the kernel's parent-death signal on Linux, and a watchdog
    thread everywhere. Exits at once if the parent is already gone."""
    if sys.platform.startswith("linux"):
        try:
            import ctypes

            libc = ctypes.CDLL(None, use_errno=True)
            libc.prctl(1, signal.SIGKILL, 0, 0, 0)  # PR_SET_PDEATHSIG
        except (OSError, AttributeError):
            pass

    def watch() -> None:
        while True:
            if _parent_gone(parent):
                sys.stderr.write(f"photon worker: parent process {parent} is gone; exiting\n")
                sys.stderr.flush()
                os._exit(PARENT_GONE_EXIT)
            time.sleep(PARENT_POLL_S)

    if _parent_gone(parent):  # it died before the signal was set
        os._exit(PARENT_GONE_EXIT)
    threading.Thread(target=watch, name="photon_bake_parent_watch", daemon=True).start()


_parent: int | None = None  # the parent's PID, once ``run_and_exit`` has read it


def _work_items():
    """The work item indices the parent sends on stdin, one per line, until it closes stdin. Input that ends
    because the parent died ends the process instead: nobody is left to read its result."""
    for line in sys.stdin:
        yield int(line)
    if _parent is not None and _parent_gone(_parent):
        os._exit(PARENT_GONE_EXIT)


def _indices(text: str) -> list[int]:
    return [int(i) for i in text.split(",") if i]


def unwrap_task(meshes_path: str, out_dir: str, objects: str) -> None:
    """Unwrap objects i, j, ... and lay out the objects that reuse their unwraps (``unwrap_like``) too."""
    meshes, settings = load_meshes(meshes_path)
    for i in _indices(objects):
        print(json.dumps({"start": i}), flush=True)
        try:
            for j, entry in unwrap_owner(meshes, settings, i):
                save_object_map(f"{out_dir}/map_{j}.npz", entry)
                print(json.dumps({"object": j}), flush=True)
        except ValueError as error:  # bad input: the message is for the user
            print(json.dumps({"object": i, "error": str(error)}), flush=True)
            return


def trace_task(plan_path: str, photons: str, open_path: str, tally_path: str) -> None:
    """Trace the batches named on stdin (the parent hands them out as workers finish their previous ones, so a
    slower core gets fewer) and write the sum of their tallies; ``open_path``: the direct pass's open fractions
    (.npy), or "-"."""
    import numpy as np

    from .transport import PhotonTracer

    plan = TracePlan.load(plan_path)
    open_fraction = None if open_path == "-" else np.load(open_path, mmap_mode="r", allow_pickle=False)
    tracer = PhotonTracer(plan, open_fraction)
    halves = plan.rules.halves
    sizes = batch_sizes(int(photons), plan.rules.batch_photons, halves)
    tallies = [FluxTally(plan.photon_rows, plan.rules.half_channels) for _ in range(halves)]
    for batch in _work_items():
        tally = tallies[batch % halves]
        before = tally.segments
        tracer.trace_batch(batch, sizes[batch], tally)
        print(json.dumps({"batch": batch, "photons": sizes[batch], "segments": tally.segments - before}),
              flush=True)
    save_tallies(tallies, tally_path)


def gather_task(plan_path: str, kind: str, per_texel: str, irradiance_path: str, open_path: str,
                tally_path: str) -> None:
    """Gather the chunks of texel sample points named on stdin and write the sum of their tallies."""
    import numpy as np

    from .gather import TexelGatherer

    def array(path: str):
        return None if path == "-" else np.load(path, mmap_mode="r", allow_pickle=False)

    plan = TracePlan.load(plan_path)
    gatherer = TexelGatherer(plan, kind, int(per_texel), array(irradiance_path), array(open_path))
    tally = FluxTally(plan.texel_count, gatherer.channels)
    for chunk in _work_items():
        rays = gatherer.run_chunk(chunk, tally)
        points = int(gatherer.sampler.bounds[chunk + 1] - gatherer.sampler.bounds[chunk])
        print(json.dumps({"chunk": chunk, "points": points, "segments": rays}), flush=True)
    tally.save(tally_path)


def post_task(settings_json: str, jobs_path: str) -> None:
    """Run the post-passes (``post.finish``) on the raw maps named on stdin (indices into the JSON list of [raw
    path, finished path] pairs at ``jobs_path``) and write each finished map."""
    from .post.finish import write_finished
    from .raw_map import RawMap
    from .settings import PostSettings

    settings = PostSettings(**json.loads(settings_json))
    with open(jobs_path) as file:
        jobs = json.load(file)
    for item in _work_items():
        raw_path, out_path = jobs[item]
        seconds = write_finished(RawMap.load(raw_path), settings, out_path)
        print(json.dumps({"item": item, "seconds": seconds}), flush=True)


def cluster_task(address: str, job_dir: str) -> None:
    """The client of a Dask cluster (``cluster_client.serve``), serving the requests that arrive on stdin."""
    from .cluster_client import serve

    serve(address, job_dir)


TASKS = {"unwrap": unwrap_task, "trace": trace_task, "gather": gather_task, "post": post_task,
         "cluster": cluster_task}


def main(argv: list[str]) -> int:
    """Run one task; the last line on stdout says it finished (and whether bpy was ever imported)."""
    task, *args = argv
    TASKS[task](*args)
    print(json.dumps({"done": True, "bpy_loaded": "bpy" in sys.modules}), flush=True)
    return 0


def run_and_exit(argv: list[str]) -> None:
    """Run ``main`` and end the process at once with its exit code (1 and a traceback on stderr if it raised).

    ``os._exit`` skips the interpreter's teardown: everything the parent needs is already written and flushed,
    and tearing down Embree's task threads (oneTBB) at exit is where a short-lived process can hang. A crash in
    native code (xatlas, Embree) prints the Python stack to stderr, which the parent shows in its error. First
    it ties the process's life to its parent's (``_die_with_parent``)."""
    global _parent
    faulthandler.enable()
    # the terminal's Ctrl-C reaches the whole process group: the parent decides (it stops the workers itself)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        _parent = int(os.environ.get(PARENT_ENV) or os.getppid())
        _die_with_parent(_parent)
        code = main(argv)
    except BaseException:  # noqa: BLE001 - every failure must become an exit code, never a hang
        traceback.print_exc()
        code = 1
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)
