"""Where the passes' work runs: an ``Executor`` the bake is given, so that ``bake()`` does not know whether its
work goes to the local worker pool (``workers.LocalPool``, the default) or to a Dask cluster
(``cluster.ClusterExecutor``).

Both split the work the same way, by the bake and never by the workers: unwrap jobs per object, photon batches,
chunks of texel sample points and the post-passes per object, each with its random stream from (seed, index).
The scheduler address picks one (``open_executor``): empty for the local pool, ``local:N`` for a Dask
LocalCluster of N worker processes started for the bake, ``tcp://host:port`` or ``tls://host:port`` for a
running Dask scheduler.
"""

from __future__ import annotations

import contextlib
import re
from typing import Callable, Iterator, Protocol

import numpy as np

from .errors import BakeError
from .object_map import ObjectMap
from .plan import TracePlan
from .scene import MeshObject
from .settings import PostSettings, UnwrapSettings
from .tally import FluxTally

Progress = Callable[[int, int], None] | None
"""``progress(done, total)`` of one pass, or None."""
Cancel = Callable[[], bool] | None
"""``cancel()`` turns true when the bake must stop, or None."""


class Executor(Protocol):
    """The few methods through which the passes hand work to processes. Each raises ``BakeCancelled`` when
    ``cancel()`` turns true, ``WorkerError`` when a worker or task fails, and ``BakeError`` for what the user
    must change.

    ``workers``: the worker processes the work is spread over; ``local_processes``: how many of them run on
    this computer (its memory estimate counts them); ``figures``: a cluster's per kind of request
    (``bake.BakeStats.cluster``)."""

    workers: int
    local_processes: int
    figures: dict

    def unwrap(self, objects: list[MeshObject], settings: UnwrapSettings, progress: Progress,
               cancel: Cancel) -> list[ObjectMap]:
        """One ``ObjectMap`` per object (``unwrap_like`` indexes ``objects``); an object the unwrap rejects raises
        ``BakeError`` with its message."""

    def trace(self, plan: TracePlan, photons: int, progress: Progress, cancel: Cancel,
              open_fraction: np.ndarray | None = None) -> FluxTally:
        """The tally of ``photons`` photons of ``plan`` (``workers.trace_in_workers``)."""

    def gather(self, plan: TracePlan, kind: str, per_texel: int, irradiance: np.ndarray | None,
               open_fraction: np.ndarray | None, progress: Progress, cancel: Cancel) -> tuple[FluxTally, int]:
        """The tally of the gathering pass ``kind`` and the rays it cast (``workers.gather_in_workers``)."""

    def post(self, jobs: list[tuple[str, str]], sizes: list[int], settings: PostSettings, progress: Progress,
             cancel: Cancel) -> dict:
        """The post-passes on raw map files: job k reads ``jobs[k][0]`` and writes ``jobs[k][1]``; returns each
        pass's CPU seconds summed over the jobs (``workers.post_in_workers``)."""


SCHEDULER = re.compile(r"^(local:(?P<local>\d+)|(?P<scheme>tcp|tls)://(?P<host>[^\s/:]+|\[[0-9a-fA-F:]+\]):(?P<port>\d+))$")


def check_scheduler(address: str) -> None:
    """Raise ``BakeError`` for a scheduler address that is neither empty, ``local:N`` (N ≥ 1) nor
    ``tcp://host:port`` / ``tls://host:port``."""
    if not address:
        return
    match = SCHEDULER.match(address)
    if match is None or (match["local"] is not None and int(match["local"]) < 1):
        raise BakeError(f"The scheduler address {address!r} is not one photon_bake can use: leave it empty for "
                        "this computer's worker pool, or give 'local:N' (a Dask cluster of N workers on this "
                        "computer) or the address of a running Dask scheduler, such as 'tcp://10.0.0.5:8786' or "
                        "'tls://farm.example.com:8786'.")


@contextlib.contextmanager
def open_executor(scheduler: str, workers: int, job_dir: str) -> Iterator[Executor]:
    """The executor for ``scheduler`` (see the module's docstring), with files in ``job_dir``; ``workers``: the
    local pool's process count. A cluster's client is closed when the block ends, however it ends."""
    check_scheduler(scheduler)
    if not scheduler:
        from .workers import LocalPool

        yield LocalPool(workers, job_dir)
        return
    from .cluster import ClusterExecutor

    with ClusterExecutor(scheduler, job_dir) as executor:
        yield executor
