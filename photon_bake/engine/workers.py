"""The passes in parallel OS processes: start workers, feed them work, stream their progress, cancel, and merge
their tallies.

Cores are used through processes, each with its own Embree scene: embreex's ``run`` releases the GIL, but the numpy
work between its calls is many short GIL-holding operations, so two tracer threads in one process gave only ×1.15
(Cornell box) and ×1.17 (classroom) on two cores, where two processes give ×1.5–1.9 (depending on the host's
load).

A worker is started with the interpreter running this code (``sys.executable``: Blender's bundled Python inside
Blender) in isolated mode (``-I``), and is handed the parent's ``sys.path`` explicitly so it finds numpy, embreex
and xatlas exactly where the parent did. Batch ``i`` always gets random stream (seed, i), whichever worker traces
it, so the result does not depend on the number of workers beyond float summation order. Batches are handed out
as workers finish their previous ones, so a core that runs slower (another program, a busy neighbour VM) gets
fewer.

Faults: a worker that dies (a signal, the out-of-memory killer, a crash in native code) fails the bake at once
with a ``WorkerError`` that says how it died and ends with its last lines of stderr; the other workers are
stopped and the job folder is removed. Workers end themselves when the parent dies (see ``worker``), and a job
folder a dead parent left behind (its name carries the owner's PID) is removed by the next bake. While a pass
runs, ``MemoryWatch`` stops the bake with a ``BakeError`` when the workers grow well past their estimate or the
computer's free memory runs low, before the system starts swapping. Job files are read without pickle and the
job folder is private to the user (0700).
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import queue
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
import weakref
from collections import deque
from dataclasses import asdict
from typing import Callable, Iterator

import numpy as np

from . import memory
from .errors import BakeCancelled, BakeError, WorkerError
from .plan import TracePlan, batch_sizes
from .object_map import ObjectMap
from .scene import MeshObject
from .settings import PostSettings, UnwrapSettings
from .tally import FluxTally
from .unwrap_job import load_object_map, save_meshes
from .worker import PARENT_ENV, pid_alive

_BOOT = ("import sys, json; sys.path[:0] = json.loads(sys.argv[1]); "
         "from photon_bake.engine.worker import run_and_exit; run_and_exit(sys.argv[2:])")

# Folder holding the ``photon_bake`` package (the repository, or Blender's extension repository folder).
_PACKAGE_PARENT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def job_folder_parent() -> str | None:
    """Where job folders go: /dev/shm (memory) where it exists, since tallies of millions of texels cross
    between processes through these files; else the system's temporary folder."""
    shm = "/dev/shm"
    return shm if os.path.isdir(shm) and os.access(shm, os.W_OK | os.X_OK) else None


JOB_PREFIX = "photon_bake_job_"
_JOB_NAME = re.compile(re.escape(JOB_PREFIX) + r"(\d+)_")  # photon_bake_job_<owner pid>_<random>


def remove_stale_job_folders() -> list[str]:
    """Remove the job folders of bakes whose process is gone (Blender killed or crashed mid-bake), in the job
    folder parent and the temporary folder; returns their paths. Only real folders (no links) owned by this user
    whose owner PID no longer runs are touched; the folders of running bakes, of other users and folders named
    otherwise are left alone."""
    removed = []
    for parent in dict.fromkeys(p for p in (job_folder_parent(), tempfile.gettempdir()) if p):
        try:
            entries = list(os.scandir(parent))
        except OSError:
            continue
        for entry in entries:
            match = _JOB_NAME.match(entry.name)
            try:
                if (match is None or not entry.is_dir(follow_symlinks=False)
                        or (hasattr(os, "getuid") and entry.stat(follow_symlinks=False).st_uid != os.getuid())
                        or pid_alive(int(match.group(1)))):
                    continue
            except OSError:
                continue
            shutil.rmtree(entry.path, ignore_errors=True)
            removed.append(entry.path)
    return removed


@contextlib.contextmanager
def job_folder() -> Iterator[str]:
    """A new job folder, ``photon_bake_job_<this PID>_<random>``, readable by this user only (0700), in
    ``job_folder_parent()`` (else the temporary folder), removed with everything in it when the block ends,
    however it ends. Stale folders of dead bakes are removed first."""
    remove_stale_job_folders()
    path = tempfile.mkdtemp(prefix=f"{JOB_PREFIX}{os.getpid()}_", dir=job_folder_parent())
    try:
        os.chmod(path, 0o700)
        yield path
    finally:
        shutil.rmtree(path, ignore_errors=True)


_saved_plans: dict[tuple[int, str], str] = {}  # (id of a live plan, job folder) → its file


def input_file(job_dir: str, name: str, values: np.ndarray | None) -> str:
    """``values`` written to ``job_dir``/``name``.npy in float32 for a pass's workers to read, or "-" for None."""
    if values is None:
        return "-"
    path = os.path.join(job_dir, f"{name}.npy")
    np.save(path, np.asarray(values, np.float32))
    return path


def plan_file(plan: TracePlan, job_dir: str) -> str:
    """The file of ``plan`` in ``job_dir``, ``plan_<content hash>.npz``, written on the plan's first use there:
    every pass over one plan reads one file, and a task that names the file names the plan (the cluster's
    workers cache what they built from it by that name)."""
    key = (id(plan), job_dir)
    path = _saved_plans.get(key)
    if path is not None and os.path.exists(path):
        return path
    writing = os.path.join(job_dir, "plan_writing.npz")
    plan.save(writing)
    with open(writing, "rb") as file:
        digest = hashlib.file_digest(file, "sha256").hexdigest()[:32]
    path = os.path.join(job_dir, f"plan_{digest}.npz")
    os.replace(writing, path)
    _saved_plans[key] = path
    weakref.finalize(plan, _saved_plans.pop, key, None)  # a later plan may get the same id
    return path


class LocalPool:
    """The ``Executor`` of this computer's worker processes (``workers`` of them, files in ``job_dir``)."""

    def __init__(self, workers: int, job_dir: str):
        self.workers = self.local_processes = max(1, int(workers))
        self.job_dir = job_dir
        self.figures = {}

    def unwrap(self, objects, settings, progress=None, cancel=None):
        return unwrap_in_workers(objects, settings, self.workers, self.job_dir, progress, cancel)

    def trace(self, plan, photons, progress=None, cancel=None, open_fraction=None):
        return trace_in_workers(plan, photons, self.workers, self.job_dir, progress, cancel, open_fraction)

    def gather(self, plan, kind, per_texel, irradiance, open_fraction, progress=None, cancel=None):
        return gather_in_workers(plan, kind, per_texel, irradiance, open_fraction, self.workers, self.job_dir,
                                 progress, cancel)

    def post(self, jobs, sizes, settings, progress=None, cancel=None):
        return post_in_workers(jobs, sizes, settings, self.workers, self.job_dir, progress, cancel)


def default_worker_count() -> int:
    """All cores this process may use."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # macOS, Windows
        return max(1, os.cpu_count() or 1)


def worker_command(args: list[str], python: str | None = None) -> list[str]:
    """The command line that starts a worker with ``args`` under ``python`` (default: this interpreter)."""
    paths = [_PACKAGE_PARENT] + [p for p in sys.path if p]
    return [python or sys.executable, "-I", "-c", _BOOT, json.dumps(paths), *map(str, args)]


class _Worker:
    """One worker process, with threads that read its stdout (progress) and stderr (errors)."""

    EXIT_GRACE_S = 30.0

    def __init__(self, index: int, args: list[str], job_dir: str, events: queue.Queue, fed: bool):
        """``fed``: the worker reads its work items from stdin (see ``send``)."""
        self.index = index
        self.task = str(args[0]) if args else ""
        self.said_done = False
        self.stderr_tail: deque[str] = deque(maxlen=40)
        self.process = subprocess.Popen(worker_command(args), cwd=job_dir,
                                        env={**os.environ, PARENT_ENV: str(os.getpid())},
                                        stdin=subprocess.PIPE if fed else subprocess.DEVNULL,
                                        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, bufsize=1)
        self._threads = [threading.Thread(target=self._read_stdout, args=(events,), daemon=True),
                         threading.Thread(target=self._read_stderr, daemon=True)]
        for thread in self._threads:
            thread.start()

    def _read_stdout(self, events: queue.Queue) -> None:
        for line in self.process.stdout:
            try:
                event = json.loads(line)
            except json.JSONDecodeError:
                self.stderr_tail.append(line.rstrip())
                continue
            self.said_done = self.said_done or bool(event.get("done"))
            events.put((self.index, event))
        events.put((self.index, None))  # end of output

    def send(self, item: str | None) -> None:
        """Give the worker one more work item, or (``None``) tell it there are no more by closing its stdin. A
        worker that has already exited is not written to: its exit code and output tell what happened."""
        stdin = self.process.stdin
        if stdin is None or stdin.closed:
            return
        try:
            if item is None:
                stdin.close()
            else:
                stdin.write(item + "\n")
                stdin.flush()
        except (BrokenPipeError, OSError):
            pass

    def finished(self) -> bool:
        """Once its output has ended: whether the worker completed its task. A worker that said it was done but
        has not exited after ``EXIT_GRACE_S`` is stopped and counts as finished; its files are complete."""
        try:
            self.process.wait(timeout=self.EXIT_GRACE_S)
        except subprocess.TimeoutExpired:
            self.stop()
            return self.said_done
        return self.process.returncode == 0

    def _read_stderr(self) -> None:
        for line in self.process.stderr:
            self.stderr_tail.append(line.rstrip())

    def stop(self) -> None:
        if self.process.poll() is None:
            self.process.terminate()
            try:
                self.process.wait(timeout=5)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait()
        for thread in self._threads:
            thread.join(timeout=5)

    STDERR_LINES = 20  # the end of a failed worker's stderr that its error shows

    def failure(self) -> WorkerError:
        """The error for a worker that exited non-zero: which task it ran, how it ended (its exit code, and the
        signal by name when one killed it) and the last lines of its stderr (read to the end first)."""
        self._threads[1].join(timeout=5)
        code = self.process.returncode
        tail = "\n".join(list(self.stderr_tail)[-self.STDERR_LINES:]) or "(no error output)"
        how = ""
        if code is not None and code < 0:
            how = f" (killed by signal {signal_name(-code)}"
            if -code == getattr(signal, "SIGKILL", None):
                how += ": another program or the system's out-of-memory killer stopped it"
            how += ")"
        doing = _DOING.get(self.task, f"running task '{self.task}'")
        error = WorkerError(f"A worker process died while {doing}: photon worker {self.index} failed with exit "
                            f"code {code}{how}:\n{tail}")
        error.worker, error.exit_code = self.index, code
        return error


_DOING = {"unwrap": "unwrapping", "trace": "tracing photons", "gather": "gathering light",
          "post": "post-processing the maps", "cluster": "running the Dask client"}


def signal_name(number: int) -> str:
    """'SIGKILL' for 9, and so on; 'signal N' for a number the platform does not name."""
    try:
        return signal.Signals(number).name
    except ValueError:
        return f"signal {number}"


class MemoryWatch:
    """Stops a pass whose workers grow past their memory estimate, before the computer starts swapping.

    ``check(pids)``, called every ``POLL_S`` while a pass runs, raises ``BakeError`` when the workers' resident
    memory (Linux: /proc/<pid>/statm) exceeds ``MARGIN`` × the estimate plus ``SLACK_BYTES``, or when the
    memory the system has left (``memory.available_memory_bytes``) falls below ``FLOOR_BYTES``. Where neither is
    known (no /proc, no figure of free memory) it checks nothing."""

    POLL_S = 0.5
    BASE_BYTES = 160 * 2**20
    """A worker's resident memory besides its data: the interpreter, numpy, Embree or xatlas (two workers
    tracing a 261 k-texel box measured 131 MB together, Linux, Python 3.11)."""
    MARGIN = 2.0
    SLACK_BYTES = 512 * 2**20
    FLOOR_BYTES = 256 * 2**20

    def __init__(self, doing: str, per_worker_bytes: int, workers: int):
        """``per_worker_bytes``: the estimate of one worker's data (``BASE_BYTES`` is added)."""
        self.doing = doing
        self.estimate = workers * (self.BASE_BYTES + int(per_worker_bytes))
        self.limit = self.MARGIN * self.estimate + self.SLACK_BYTES
        self._next = 0.0

    def due(self) -> bool:
        now = time.monotonic()
        if now < self._next:
            return False
        self._next = now + self.POLL_S
        return True

    def check(self, pids: list[int]) -> None:
        used = sum(resident_bytes(pid) for pid in pids)
        advice = ("Lower Texels per Metre, Max Resolution or the objects' own resolution (Object ▸ Photon Bake), "
                  "or use fewer workers.")
        if used > self.limit:
            raise BakeError(f"The bake was stopped while {self.doing}: its worker processes use "
                            f"{used / 2**30:.2f} GiB of memory, far more than the {self.estimate / 2**30:.2f} "
                            f"GiB expected (the limit is {self.limit / 2**30:.2f} GiB). {advice}")
        available = memory.available_memory_bytes()
        if available is not None and available < self.FLOOR_BYTES:
            raise BakeError(f"The bake was stopped while {self.doing}: the computer has only "
                            f"{available / 2**20:.0f} MiB of memory left (the bake stops below "
                            f"{self.FLOOR_BYTES / 2**20:.0f} MiB rather than make it swap; its workers use "
                            f"{used / 2**30:.2f} GiB). Close other programs, or: {advice}")


def resident_bytes(pid: int) -> int:
    """Resident memory of process ``pid`` in bytes (Linux /proc/<pid>/statm); 0 where it is not known."""
    try:
        with open(f"/proc/{pid}/statm") as statm:
            return int(statm.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
    except (OSError, ValueError, IndexError, AttributeError):
        return 0


_ITEMS_AHEAD = 2  # work items a fed worker holds: it starts the next one while the parent answers


def _run_pool(worker_args: list[list[str]], job_dir: str, on_event: Callable[[int, dict], None],
              cancel: Callable[[], bool] | None, next_item: Callable[[], str | None] | None = None,
              watch: MemoryWatch | None = None) -> None:
    """Run one worker per argument list until all have finished; ``on_event(worker, event)`` gets each JSON
    line they print. With ``next_item``, workers are fed work items on stdin: ``_ITEMS_AHEAD`` each at the start
    and one more after each event they print, until ``next_item()`` returns None. Raises ``BakeCancelled`` when
    ``cancel()`` turns true, ``WorkerError`` when a worker fails and ``watch``'s ``BakeError`` when the workers
    use too much memory; in every case all workers are stopped before it returns."""
    events: queue.Queue = queue.Queue()
    pool = []
    try:
        for k, args in enumerate(worker_args):
            pool.append(_Worker(k, args, job_dir, events, fed=next_item is not None))
        if next_item is not None:
            for _ in range(_ITEMS_AHEAD):
                for worker in pool:
                    worker.send(next_item())
        finished = set()
        while len(finished) < len(pool):
            if cancel is not None and cancel():
                raise BakeCancelled("bake cancelled")
            if watch is not None and watch.due():
                watch.check([worker.process.pid for worker in pool])
            try:
                index, event = events.get(timeout=0.05)
            except queue.Empty:
                continue
            if event is None:
                worker = pool[index]
                if not worker.finished():
                    raise worker.failure()
                finished.add(index)
            elif event.get("bpy_loaded"):
                raise WorkerError(f"photon worker {index} imported bpy; the engine must stay bpy-free")
            elif not event.get("done"):
                on_event(index, event)
                if next_item is not None:
                    pool[index].send(next_item())
    finally:
        for worker in pool:
            worker.stop()


def unwrap_in_workers(objects: list[MeshObject], settings: UnwrapSettings, workers: int, job_dir: str,
                      progress: Callable[[int, int], None] | None = None,
                      cancel: Callable[[], bool] | None = None) -> list[ObjectMap]:
    """Unwrap and rasterize every ``MeshObject`` of ``objects`` in up to ``workers`` processes; an object's
    ``unwrap_like`` is an index into ``objects``. Returns one ``ObjectMap`` per object. An object the unwrap
    rejects raises ``BakeError`` with its message."""
    meshes_path = os.path.join(job_dir, "meshes.npz")
    save_meshes(meshes_path, objects, settings)
    owners = [i for i, o in enumerate(objects) if o.unwrap_like is None]  # the others come with their owner
    workers = max(1, min(workers, len(owners)))
    done, working_on = [], {}

    def on_event(worker: int, event: dict) -> None:
        if "error" in event:
            raise BakeError(event["error"])
        if "start" in event:
            working_on[worker] = event["start"]
            return
        done.append(event["object"])
        if progress is not None:
            progress(len(done), len(objects))

    shares = [[owners[k] for k in range(w, len(owners), workers)] for w in range(workers)]
    largest = max((_unwrap_bytes(objects[i], settings) for i in owners), default=0)
    watch = MemoryWatch("unwrapping", largest, workers)
    try:
        _run_pool([["unwrap", meshes_path, job_dir, ",".join(map(str, share))] for share in shares], job_dir,
                  on_event, cancel, watch=watch)
    except WorkerError as error:  # xatlas can crash the process (segfault) on some meshes
        name = objects[working_on[error.worker]].name if error.worker in working_on else None
        if name is None or -(error.exit_code or 0) not in _CRASH_SIGNALS:
            raise
        raise BakeError(f"Unwrapping object '{name}' crashed xatlas (worker exit code {error.exit_code}, "
                        f"{signal_name(-error.exit_code)}). Give it a lightmap UV map of your own and bake with "
                        "Unwrap = Existing, or change its mesh slightly.") from error
    return [load_object_map(os.path.join(job_dir, f"map_{i}.npz")) for i in range(len(objects))]


_CRASH_SIGNALS = {getattr(signal, name) for name in ("SIGSEGV", "SIGBUS", "SIGILL", "SIGFPE", "SIGABRT")
                  if hasattr(signal, name)}
"""Signals that mean the process crashed by itself (not killed by someone else)."""

_UNWRAP_BYTES_PER_TRIANGLE = 2048
_UNWRAP_BYTES_PER_TEXEL = 64


def _unwrap_bytes(obj: MeshObject, settings: UnwrapSettings) -> int:
    """Estimate of an unwrap worker's data while it unwraps ``obj``: xatlas's charts and the rasterized map (at
    most ``max_resolution``² texels unless the object has its own resolution)."""
    side = obj.resolution or settings.max_resolution
    return len(obj.triangles) * _UNWRAP_BYTES_PER_TRIANGLE + side * side * _UNWRAP_BYTES_PER_TEXEL


def _tally_bytes(plan_path: str, texels: int, channels: int) -> int:
    """Estimate of a trace or gather worker's data: the plan as loaded, with Embree's copy of the geometry and its
    BVH (3 × the file), the irradiance map a final gather reads (float32 RGB per texel), its own float64 tally and
    its deposit buffer."""
    try:
        plan_bytes = os.path.getsize(plan_path)
    except OSError:
        plan_bytes = 0
    return 3 * plan_bytes + (texels + 1) * (12 + 8 * channels) + (8 * channels + 8) * FluxTally._BUFFER_DEPOSITS


def _tally_pass(worker_args: list[list[str]], job_dir: str, items: int, texels: int, channels: int,
                on_event: Callable[[int, dict], None], cancel: Callable[[], bool] | None) -> tuple[FluxTally, list]:
    """Run workers that take item indices 0 … ``items`` − 1 from stdin as they finish the previous ones and end
    by writing a tally to the path that ends their argument list; returns the merged tally and each worker's
    counts (its events' "photons" and "segments" summed)."""
    counted = [[0, 0] for _ in worker_args]

    def counting(worker: int, event: dict) -> None:
        counted[worker][0] += event.get("photons", 0)
        counted[worker][1] += event.get("segments", 0)
        on_event(worker, event)

    queue_ = iter(range(items))

    def next_item() -> str | None:
        item = next(queue_, None)
        return None if item is None else str(item)

    doing = _DOING.get(str(worker_args[0][0]), "running") if worker_args else "running"
    watch = MemoryWatch(doing, _tally_bytes(str(worker_args[0][1]), texels, channels), len(worker_args))
    _run_pool(worker_args, job_dir, counting, cancel, next_item, watch)
    tally = FluxTally(texels, channels)
    for k, args in enumerate(worker_args):
        try:
            tally.merge_saved(args[-1], *counted[k])
        except (OSError, ValueError) as error:
            raise WorkerError(f"photon worker {k} ended without writing its result: {error}") from error
    return tally, counted


def trace_in_workers(plan: TracePlan, photons: int, workers: int, job_dir: str,
                     progress: Callable[[int, int], None] | None = None,
                     cancel: Callable[[], bool] | None = None, open_fraction: np.ndarray | None = None) -> FluxTally:
    """Trace ``photons`` photons of ``plan`` in ``workers`` processes (working files in ``job_dir``);
    ``open_fraction`` (texel_count + 1,): the direct pass's, whose partly excluded texels keep only the deposits
    on their centre's side of a wall (``PhotonTracer``), or None.

    ``progress(photons_done, photons)`` is called as batches finish; when ``cancel()`` turns true the workers are
    terminated and ``BakeCancelled`` is raised. A worker that fails raises ``WorkerError``."""
    sizes = batch_sizes(photons, plan.rules.batch_photons, plan.rules.halves)
    workers = max(1, min(workers, len(sizes)))
    plan_path = plan_file(plan, job_dir)
    done = [0]

    def on_event(worker: int, event: dict) -> None:
        done[0] += event["photons"]
        if progress is not None:
            progress(done[0], photons)

    open_path = input_file(job_dir, "open_fraction", open_fraction)
    args = [["trace", plan_path, photons, open_path, os.path.join(job_dir, f"tally_{k}.npy")]
            for k in range(workers)]
    return _tally_pass(args, job_dir, len(sizes), plan.photon_rows, plan.rules.tally_channels, on_event, cancel)[0]


def gather_in_workers(plan: TracePlan, kind: str, per_texel: int, irradiance, open_fraction, workers: int,
                      job_dir: str, progress: Callable[[int, int], None] | None = None,
                      cancel: Callable[[], bool] | None = None) -> tuple[FluxTally, int]:
    """Run the gathering pass ``kind`` (``gather.PASSES``) with ``per_texel`` points per texel in ``workers``
    processes; ``irradiance`` (texel_count + 1, 3) W/m² is what the final gather looks up, and ``open_fraction``
    (texel_count + 1,) each texel's open share from the direct pass (both None for it). Returns the tally
    (``gather.CHANNELS[kind]``) and the number of rays cast."""
    from .gather import CHANNELS, points_per_texel
    from .texel_samples import sample_bounds

    bounds = sample_bounds(plan, points_per_texel(kind, per_texel, plan.lights))
    chunks = len(bounds) - 1
    total = int(bounds[-1])
    workers = max(1, min(workers, chunks))
    plan_path = plan_file(plan, job_dir)
    inputs = [input_file(job_dir, "irradiance", irradiance), input_file(job_dir, "open_fraction", open_fraction)]
    done = [0]

    def on_event(worker: int, event: dict) -> None:
        done[0] += event["points"]
        if progress is not None:
            progress(done[0], total)

    args = [["gather", plan_path, kind, per_texel, *inputs, os.path.join(job_dir, f"{kind}_{k}.npy")]
            for k in range(workers)]
    tally, counted = _tally_pass(args, job_dir, chunks, plan.texel_count, CHANNELS[kind], on_event,
                                  cancel)
    return tally, sum(c[1] for c in counted)


def post_in_workers(jobs: list[tuple[str, str]], sizes: list[int], settings: PostSettings, workers: int,
                    job_dir: str, progress: Callable[[int, int], None] | None = None,
                    cancel: Callable[[], bool] | None = None) -> dict:
    """Run the post-passes with ``settings`` on raw maps in ``workers`` processes: job k reads the ``RawMap`` file
    ``jobs[k][0]`` and writes its finished map to ``jobs[k][1]`` (``worker.post_task``); ``sizes[k]`` (the raw
    file's bytes) orders the work, largest first, so the last one to finish is small. Returns the passes' seconds summed over
    the jobs (CPU seconds in the workers)."""
    if not jobs:
        return {}
    jobs_path = os.path.join(job_dir, "post_jobs.json")
    with open(jobs_path, "w") as file:
        json.dump([list(job) for job in jobs], file)
    order = iter(sorted(range(len(jobs)), key=lambda k: -sizes[k]))
    workers = max(1, min(workers, len(jobs)))
    seconds, done = {}, [0]

    def on_event(worker: int, event: dict) -> None:
        for name, value in event["seconds"].items():
            seconds[name] = seconds.get(name, 0.0) + value
        done[0] += 1
        if progress is not None:
            progress(done[0], len(jobs))

    def next_item() -> str | None:
        item = next(order, None)
        return None if item is None else str(item)

    watch = MemoryWatch("post-processing", max(sizes) * _POST_BYTES_PER_RAW_BYTE, workers)
    _run_pool([["post", json.dumps(asdict(settings)), jobs_path] for _ in range(workers)], job_dir, on_event,
              cancel, next_item, watch)
    return seconds


_POST_BYTES_PER_RAW_BYTE = 4
"""Estimate of a post worker's memory per byte of its largest raw map's file (about 80 bytes a texel): the raw
map itself, the NLM filter's padded float32 planes and temporaries (about 120 bytes a texel), the other pass's
result and the finished map (36 bytes a texel each)."""
