"""The ``Executor`` of a Dask cluster, as the bake's process sees it: a client process that it starts like a
worker and talks to in JSON lines, so that the process that bakes (Blender's, whose UI must stay responsive)
never imports Dask.

The client process (``cluster_client``, started as the worker task ``cluster``) connects to the scheduler (or
starts a LocalCluster for ``local:N``), checks that the workers run the same Python, packages and engine, and
then serves one request per pass: this side writes the pass's inputs to the job folder, sends the request and
reads progress lines until the pass's result is written. Closing the client's stdin ends it; stopping it
(SIGTERM: a cancel, an error, an interrupt) makes it cancel its tasks on the scheduler before it exits.
"""

from __future__ import annotations

import json
import os
import queue
import time

import numpy as np

from .errors import BakeCancelled, BakeError, WorkerError
from .object_map import ObjectMap
from .plan import batch_sizes
from .tally import FluxTally
from .unwrap_job import load_object_map, save_meshes

CONNECT_S = 30.0
"""How long the client process may take to reach the scheduler and check its workers."""


class ClusterExecutor:
    """The passes' work as tasks on the Dask cluster at ``address`` (``executor.open_executor``), files in
    ``job_dir``. Use it as a context manager: the client is closed when the block ends."""

    def __init__(self, address: str, job_dir: str):
        from .workers import _Worker  # one process, run as the local pool runs its workers

        self.address = address
        self.job_dir = job_dir
        self._events: queue.Queue = queue.Queue()
        self._client = _Worker(0, ["cluster", address, job_dir], job_dir, self._events, fed=True)
        try:
            ready = self._reply(None, None, deadline=time.monotonic() + CONNECT_S)
        except BaseException:
            self._client.stop()
            raise
        self.figures: dict[str, dict] = {}
        self.workers = int(ready["workers"])
        self.local_processes = int(ready["local_processes"]) + 1  # the workers here and the client

    def __enter__(self) -> "ClusterExecutor":
        return self

    def __exit__(self, kind, error, trace) -> None:
        if kind is None:  # the bake is done: the client closes its connection and ends by itself
            self._client.send(None)
            try:
                self._client.process.wait(timeout=10)
            except Exception:  # noqa: BLE001 - stopped below either way
                pass
        self._client.stop()  # SIGTERM: it cancels its tasks and ends

    def _reply(self, progress, cancel, deadline: float | None = None) -> dict:
        """Read the client's lines until the reply to the last request (or its 'ready' line); ``progress``
        gets its progress lines. Raises what the client reports and ``BakeCancelled`` on ``cancel()``."""
        while True:
            if cancel is not None and cancel():
                raise BakeCancelled("bake cancelled")
            if deadline is not None and time.monotonic() > deadline:
                raise BakeError(f"The Dask scheduler at {self.address} did not answer within {CONNECT_S:.0f} s. "
                                "Check that it runs (`dask scheduler`) and that this computer can reach it.")
            try:
                _, event = self._events.get(timeout=0.05)
            except queue.Empty:
                continue
            if event is None:  # its output ended: it died
                self._client.process.wait(timeout=5)
                raise self._client.failure()
            if "error" in event:
                raise (BakeError if event.get("user") else WorkerError)(event["error"])
            if "progress" in event:
                if progress is not None:
                    progress(*event["progress"])
                continue
            if "ready" in event or "finished" in event:
                return event

    def _request(self, request: dict, progress, cancel) -> dict:
        self._client.send(json.dumps(request))
        done = self._reply(progress, cancel)["finished"]
        kept = self.figures.setdefault(request.get("kind", request["pass"]), {})
        for name in ("tasks", "bytes_inputs", "bytes_sent", "bytes_received", "seconds_total", "work_s",
                     "reduce_s"):
            kept[name] = kept.get(name, 0) + done[name]
        return done

    def unwrap(self, objects, settings, progress=None, cancel=None) -> list[ObjectMap]:
        meshes = os.path.join(self.job_dir, "meshes.npz")
        save_meshes(meshes, objects, settings)
        owners = [i for i, o in enumerate(objects) if o.unwrap_like is None]
        self._request({"pass": "unwrap", "meshes": meshes, "owners": owners, "objects": len(objects),
                       "names": [o.name for o in objects]}, progress, cancel)
        return [load_object_map(os.path.join(self.job_dir, f"map_{i}.npz")) for i in range(len(objects))]

    def trace(self, plan, photons, progress=None, cancel=None, open_fraction=None) -> FluxTally:
        from .workers import input_file, plan_file

        rules = plan.rules
        out = os.path.join(self.job_dir, "tally_photons.npy")
        done = self._request({"pass": "trace", "plan": plan_file(plan, self.job_dir), "photons": int(photons),
                              "batches": len(batch_sizes(photons, rules.batch_photons, rules.halves)),
                              "rows": plan.photon_rows,
                              "open": input_file(self.job_dir, "open_fraction", open_fraction), "out": out},
                             progress, cancel)
        tally = FluxTally(plan.photon_rows, rules.tally_channels)
        tally.merge_saved(out, done["photons"], done["segments"])
        return tally

    def gather(self, plan, kind, per_texel, irradiance, open_fraction, progress=None, cancel=None):
        from .gather import CHANNELS, points_per_texel
        from .texel_samples import sample_bounds
        from .workers import input_file, plan_file

        bounds = sample_bounds(plan, points_per_texel(kind, per_texel, plan.lights))
        out = os.path.join(self.job_dir, f"tally_{kind}.npy")
        done = self._request({"pass": "gather", "plan": plan_file(plan, self.job_dir), "kind": kind,
                              "per_texel": int(per_texel), "points": np.diff(bounds).tolist(),
                              "rows": plan.texel_count,
                              "irradiance": input_file(self.job_dir, "irradiance", irradiance),
                              "open": input_file(self.job_dir, "open_fraction", open_fraction), "out": out},
                             progress, cancel)
        tally = FluxTally(plan.texel_count, CHANNELS[kind])
        tally.merge_saved(out, 0, done["segments"])
        return tally, done["segments"]

    def post(self, jobs, sizes, settings, progress=None, cancel=None) -> dict:
        from dataclasses import asdict

        if not jobs:
            return {}
        order = sorted(range(len(jobs)), key=lambda k: -sizes[k])  # largest first, so the last one is small
        done = self._request({"pass": "post", "settings": asdict(settings), "jobs": [list(j) for j in jobs],
                              "order": order}, progress, cancel)
        return done["seconds"]
