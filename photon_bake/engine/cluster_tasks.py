"""The tasks a Dask worker runs for a bake (``cluster_client`` submits them): unwrap one object, trace a range of
photon batches, gather a range of chunks of texel sample points, post-process one map.

A task's inputs are references ``(name, path, data)``: ``name`` is the content's hash, ``path`` the file in the
bake's job folder and ``data`` its bytes where the workers cannot read that folder (None where they can). Where
they can also write there, a task writes its result's arrays into the file it is given (``out``) rather than
send them through Dask: the client then reads them from the folder (on a LocalCluster, memory in /dev/shm)
without a socket's copies and Dask's framing of some 800 MB a classroom bake. What a worker builds from a plan
(the plan, its Embree scene in a tracer or gatherer) is cached per process by those names, so it is built once
per worker (per task thread) and reused by every task over the same plan. Tasks are idempotent: Dask may run one
twice (after a worker died), and both runs return the same result, since batch and chunk i always draw on random
stream (seed, i), and a result file is written whole under its name.

Imported on the cluster's workers and in the client process, never in Blender's.
"""

from __future__ import annotations

import hashlib
import io
import os
import random
import signal
import sys
import threading
import time
from collections import OrderedDict
from pathlib import Path

import numpy as np

from .plan import TracePlan, batch_sizes
from .tally import FluxTally

Ref = tuple  # (name, path, data | None)

_CACHE_ENTRIES = 8
"""Plans, input arrays and tracers or gatherers kept per task thread (a tracer's or gatherer's buffers serve one
thread at a time), the least recently used dropped first: enough for the sides pass's and the bake's plans with
what every pass builds from them."""
_thread = threading.local()

CANCEL_POLL_S = 0.5
"""How often a long task asks the scheduler whether the bake was cancelled."""


def held(data: bytes) -> bytes:
    """A file's bytes as a task's result, so that the scheduler can make them again (it keeps this task) when
    the worker holding them dies; data scattered to workers would be lost with them."""
    return data


def identity() -> dict:
    """What must match between the client and the workers beyond Dask's own checks: the Python version and the
    engine's source (the hash of its files)."""
    digest = hashlib.sha256()
    root = Path(__file__).resolve().parent
    for path in sorted(root.rglob("*.py")):
        digest.update(str(path.relative_to(root)).encode())
        digest.update(path.read_bytes())
    return {"python": f"{sys.version_info[0]}.{sys.version_info[1]}", "engine": digest.hexdigest()[:16],
            "path": str(root)}


def _let_malloc_keep_memory() -> None:
    """Undo what a Dask nanny does to glibc's malloc: it starts workers with ``MALLOC_TRIM_THRESHOLD_`` set,
    which also fixes the threshold above which malloc maps fresh memory from the system at 128 KiB, so every
    large numpy temporary is mapped, zeroed page by page and unmapped again (a bake's tasks ran 2–3 × slower
    than the same work in the local pool's workers). The thresholds set here are glibc's own dynamic ceiling."""
    if not sys.platform.startswith("linux"):
        return
    try:
        import ctypes

        libc = ctypes.CDLL(None)
        libc.mallopt(-3, 32 << 20)  # M_MMAP_THRESHOLD
        libc.mallopt(-1, 64 << 20)  # M_TRIM_THRESHOLD
    except (OSError, AttributeError):
        pass


_let_malloc_keep_memory()


def _written(path: str, write) -> int:
    """Write a result into the job folder at ``path`` with ``write(file)``, through a temporary file renamed
    into place, so that the client never reads half of one and a task run twice writes it whole again; returns
    its bytes."""
    temporary = f"{path}.{os.getpid()}-{threading.get_ident()}.tmp"
    with open(temporary, "wb") as file:
        write(file)
    os.replace(temporary, path)
    return os.path.getsize(path)


def _part(where, rows: np.ndarray, out: str | None) -> dict:
    """A tally's part (``FluxTally.take_touched``) as a task's result: its arrays ("where", "rows"), or, given
    ``out``, the file holding them one after another ("part", read by ``read_part``) and its "written_bytes"."""
    if out is None:
        return {"where": where, "rows": rows}

    def write(file) -> None:
        np.save(file, np.asarray(where))
        np.save(file, rows)

    return {"part": out, "written_bytes": _written(out, write)}


def read_part(result: dict) -> tuple:
    """The (where, rows) of a result of ``trace_photons`` or ``gather_chunks``; a part's file is removed once
    read."""
    if "part" not in result:
        return result["where"], result["rows"]
    with open(result["part"], "rb") as file:
        where, rows = np.load(file, allow_pickle=False), np.load(file, allow_pickle=False)
    os.remove(result["part"])
    return (where if where.ndim else int(where)), rows


def _cached(key: tuple, make):
    _cache = getattr(_thread, "cache", None)
    if _cache is None:
        _cache = _thread.cache = OrderedDict()
    if key in _cache:
        _cache.move_to_end(key)
        return _cache[key]
    value = make()
    _cache[key] = value
    while len(_cache) > _CACHE_ENTRIES:
        _cache.popitem(last=False)
    return value


def _source(ref: Ref):
    name, path, data = ref
    return io.BytesIO(data) if data is not None else path


def _plan(ref: Ref) -> TracePlan:
    return _cached(("plan", ref[0]), lambda: TracePlan.load(_source(ref)))


def _array(ref: Ref | None) -> np.ndarray | None:
    if ref is None:
        return None
    return _cached(("array", ref[0]), lambda: np.load(_source(ref), allow_pickle=False))


def _name(ref: Ref | None) -> str | None:
    return None if ref is None else ref[0]


class _Cancelled(Exception):
    """The bake was cancelled while this task ran."""


class _CancelCheck:
    """Asks the scheduler, at most every ``CANCEL_POLL_S``, whether the bake's cancel event ``name`` is set."""

    def __init__(self, name: str | None):
        self.name, self._next = name, time.monotonic() + CANCEL_POLL_S

    def __call__(self) -> None:
        if self.name is None or time.monotonic() < self._next:
            return
        self._next = time.monotonic() + CANCEL_POLL_S
        from distributed import Event

        if Event(self.name).is_set():
            raise _Cancelled(self.name)


def _injected_faults(task: str, index: int) -> None:
    """Fault injection for the cluster's tests, from the environment of the workers: ``PHOTON_BAKE_TASK_DELAY_S``
    delays every task by up to that many seconds (random per task), so that tasks finish out of order;
    ``PHOTON_BAKE_FAULT`` = ``TASK:INDEX:always`` kills the worker that runs that task every time, and
    ``TASK:INDEX:once:MARKER`` the first time only (the marker file records it)."""
    delay = float(os.environ.get("PHOTON_BAKE_TASK_DELAY_S") or 0)
    if delay > 0:
        time.sleep(random.Random(f"{task}:{index}:{time.time_ns()}").uniform(0, delay))
    fault = os.environ.get("PHOTON_BAKE_FAULT")
    if not fault:
        return
    name, at, mode, *marker = fault.split(":", 3)
    if name != task or int(at) != index:
        return
    if mode == "once":
        if os.path.exists(marker[0]):
            return
        Path(marker[0]).write_text(str(os.getpid()))
    os.kill(os.getpid(), getattr(signal, "SIGKILL", signal.SIGTERM))




def _tally(rows: int, channels: int, slot: int = 0) -> FluxTally:
    """A tally of ``rows`` texels and ``channels`` for this thread's task, used again by its next tasks of the
    same shape: a fresh one per task would fault in and scan its pages every time (a classroom tally of 3 M
    texels is 400 MB)."""
    key = (rows, channels, slot)
    kept = getattr(_thread, "tallies", None)  # this thread's last tallies, zeroed where they got deposits
    if kept is None or key not in kept:
        kept = {k: v for k, v in (kept or {}).items() if k[0] == rows and k[1] == channels}
        kept[key] = FluxTally(rows, channels, track_touched=True)
        _thread.tallies = kept
    return kept[key]


def trace_photons(plan_ref: Ref, open_ref: Ref | None, photons: int, first: int, last: int, index: int,
                  cancel: str | None, out: str | None = None) -> dict:
    """Trace batches ``first`` … ``last`` − 1 of a pass of ``photons`` photons over the plan; returns their
    tally as a part of ``tally.OrderedSum`` (``_part``: "where", "rows" float32, the halves' channels one after
    another as ``save_tallies`` writes them, or the file ``out`` holding them), their "photons" and "segments",
    and the task's seconds of work ("work_s", what it built from the plan included)."""
    from .transport import PhotonTracer

    _injected_faults("trace", index)
    start_s = time.perf_counter()
    plan, open_fraction = _plan(plan_ref), _array(open_ref)
    tracer = _cached(("tracer", plan_ref[0], _name(open_ref)), lambda: PhotonTracer(plan, open_fraction))
    halves = plan.rules.halves
    sizes = batch_sizes(photons, plan.rules.batch_photons, halves)
    tallies = [_tally(plan.photon_rows, plan.rules.half_channels, h) for h in range(halves)]
    check = _CancelCheck(cancel)
    for batch in range(first, last):
        check()
        tracer.trace_batch(batch, sizes[batch], tallies[batch % halves])
    segments = sum(t.segments for t in tallies)
    parts = [t.take_touched() for t in tallies]
    if len(parts) > 1:  # the halves' channels one after another, over the texels of both
        parts = [_merged_halves(parts, plan.photon_rows + 1)]
    return {**_part(*parts[0], out), "photons": sum(sizes[first:last]), "segments": segments,
            "work_s": time.perf_counter() - start_s}


def _merged_halves(parts: list[tuple], columns: int) -> tuple:
    """The parts of the halves' tallies as one part, their channels one after another."""
    dense = np.zeros((sum(len(rows) for _, rows in parts), columns), np.float32)
    channel = 0
    for where, rows in parts:
        if isinstance(where, np.ndarray):
            dense[channel:channel + len(rows), where] = rows
        else:
            dense[channel:channel + len(rows), where:where + rows.shape[1]] = rows
        channel += len(rows)
    touched = np.flatnonzero(dense.any(axis=0))
    if len(touched) == 0:
        return 0, dense[:, :0]
    first, last = int(touched[0]), int(touched[-1]) + 1
    return first, np.ascontiguousarray(dense[:, first:last])


def gather_chunks(plan_ref: Ref, kind: str, per_texel: int, irradiance_ref: Ref | None, open_ref: Ref | None,
                  first: int, last: int, index: int, cancel: str | None, out: str | None = None) -> dict:
    """Gather chunks ``first`` … ``last`` − 1 of the pass ``kind``; returns their tally as a part of
    ``tally.OrderedSum`` (``_part``), the rays cast ("segments") and its seconds of work ("work_s")."""
    from .gather import TexelGatherer

    _injected_faults("gather", index)
    start_s = time.perf_counter()
    plan = _plan(plan_ref)
    key = ("gatherer", plan_ref[0], kind, per_texel, _name(irradiance_ref), _name(open_ref))
    gatherer = _cached(key, lambda: TexelGatherer(plan, kind, per_texel, _array(irradiance_ref), _array(open_ref)))
    tally = _tally(plan.texel_count, gatherer.channels)
    rays = 0
    check = _CancelCheck(cancel)
    for chunk in range(first, last):
        check()
        rays += gatherer.run_chunk(chunk, tally)
    return {**_part(*tally.take_touched(), out), "segments": rays, "work_s": time.perf_counter() - start_s}


def unwrap_object(meshes_ref: Ref, owner: int, out_dir: str | None = None) -> dict:
    """Unwrap object ``owner`` and lay out the objects that reuse its unwrap; returns "maps" {index: the
    ``ObjectMap``'s .npz bytes, or None where it was written to ``out_dir``/map_{index}.npz}, or "error": the
    message for the user where xatlas cannot unwrap it."""
    from .unwrap_job import load_meshes, save_object_map, unwrap_owner

    _injected_faults("unwrap", owner)
    start_s = time.perf_counter()
    meshes, settings = _cached(("meshes", meshes_ref[0]), lambda: load_meshes(_source(meshes_ref)))
    maps, written = {}, 0
    try:
        for j, entry in unwrap_owner(meshes, settings, owner):
            if out_dir is None:
                file = io.BytesIO()
                save_object_map(file, entry)
                maps[j] = file.getvalue()
            else:
                written += _written(os.path.join(out_dir, f"map_{j}.npz"), lambda file: save_object_map(file, entry))
                maps[j] = None
    except ValueError as error:
        return {"error": str(error)}
    return {"maps": maps, "written_bytes": written, "work_s": time.perf_counter() - start_s}


def post_map(raw_ref: Ref, settings: dict, index: int, out: str | None = None) -> dict:
    """The post-passes of one raw map: "data", the finished map's .npz bytes (``post.finish.write_finished``),
    or, given ``out``, that file written there; and the passes' "seconds"."""
    from .post.finish import write_finished
    from .raw_map import RawMap
    from .settings import PostSettings

    _injected_faults("post", index)
    start_s = time.perf_counter()
    raw, post = RawMap.load(_source(raw_ref)), PostSettings(**settings)
    if out is not None:
        seconds = {}
        written = _written(out, lambda file: seconds.update(write_finished(raw, post, file)))
        return {"written_bytes": written, "seconds": seconds, "work_s": time.perf_counter() - start_s}
    file = io.BytesIO()
    seconds = write_finished(raw, post, file)
    return {"data": file.getvalue(), "seconds": seconds, "work_s": time.perf_counter() - start_s}
