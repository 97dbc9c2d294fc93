"""The client of a Dask cluster, in a process of its own (the worker task ``cluster``, which ``cluster`` starts):
it connects, checks the workers, and serves the bake's requests, one per pass, from stdin.

Each pass is split by the bake, never by the cluster: unwrap tasks per object, photon tasks of whole batches
and gather tasks of whole chunks (their sizes come from the photon, texel and point counts only), post tasks per
map. Partial tallies are summed in float64 in the order of their task indices (``tally.OrderedSum``), not in the
order they finish, so a seed gives bit-identical maps on 1, 2 or 3 workers.

Inputs reach the workers by their path in the job folder where every worker can read and write it (a
LocalCluster, or a job folder on shared storage: checked at the start), and the tasks write their results there;
else inputs go as bytes held by a task (``cluster_tasks.held``): Dask sends them once to each worker that needs
them and makes them again if the worker holding them dies, and the results come back through Dask.

Lines on stdout, one JSON object each: ``ready`` (with the worker count), ``progress`` [done, total],
``finished`` (the pass's figures) and ``error`` (``user``: a message for the user, else a failure). SIGTERM
stops it: it sets the bake's cancel event (running tasks stop at their next check), cancels its tasks and
closes its connection, so that nothing of the bake is left on the scheduler.
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import os
import signal
import socket
import sys
import time
import uuid
from concurrent.futures import CancelledError
from pathlib import Path

import numpy as np

from . import cluster_tasks
from .tally import OrderedSum

CONNECT_S = 20.0
"""How long connecting to a scheduler may take."""
WORKERS_WAIT_S = 20.0
"""How long a scheduler without workers is waited for one."""
LOST_S = 10.0
"""How long the scheduler may be unreachable in the middle of a pass before the bake fails."""

PHOTONS_PER_TASK = 1 << 20
"""A photon pass has as many tasks as tasks of this many photons (about 0.6 s of work on one core) ..."""
PHOTONS_PER_ROW = 2
"""... and of this many per tally row would make, so that a task's result (4 bytes per row and channel) stays
small beside its work, rounded up, with the batches shared out evenly."""
POINTS_PER_TASK = 1 << 19
"""A gather pass has as many tasks as it has this many sample points (tasks of whole chunks of
``texel_samples.POINTS_PER_CHUNK``, shared out evenly: the classroom's direct pass 58 tasks of about 0.65 s,
its final gather 29 of about 1.8 s), ... Each task ends by handing over its texels' sums (about 10 % of a
direct task at half this size: flushing its deposits, gathering and zeroing its texels), and neighbouring
tasks share texels, so fewer tasks cost less: at half this size the classroom's cluster bake took ×1.08 the
local pool's time (five alternated pairs) and sent 565 MB of gather results, at this size ×1.035 (three pairs)
and 408 MB; the last task of a pass running alone costs more the larger the tasks."""
GATHER_TASKS = 8
"""... except in a pass of fewer points, which is split into this many tasks where its chunks allow, so that a
small pass is shared by the workers too (the classroom's sides probe: two requests of 2 chunks each, which
were one task each)."""
LOCAL_WORKER_CONFIG = {"distributed.worker.profile.enabled": False, "distributed.admin.tick.interval": "1s"}
"""Dask settings for a ``local:N`` cluster, whose workers share this machine's cores with the bake: no statistical
profiler (it walks the task thread's stack every 10 ms) and the event loop's health tick once a second instead of
every 20 ms. Both wake a worker's event loop, which then takes the GIL from the task: on 20 chunks of the
classroom's direct pass in two workers the tasks' wall clock exceeded their CPU time by 6.5 % with Dask's
defaults and by 2.5 % with these (plain processes: about 1 %). The README gives the same settings for
``dask worker``."""


class UserError(Exception):
    """A message for the user: what is wrong with the cluster or the input, and what to do."""


class TaskError(Exception):
    """A task failed, or the cluster lost it."""


class _Stopped(BaseException):
    """SIGTERM: the bake was cancelled, failed or interrupted."""


def _emit(event: dict) -> None:
    sys.stdout.write(json.dumps(event) + "\n")
    sys.stdout.flush()


def _on_sigterm(signum, frame) -> None:
    raise _Stopped()


def _worker_identity() -> dict:
    """Run on each worker (sent by value: it needs nothing of ours to arrive): its ``cluster_tasks.identity``,
    or why it has none."""
    try:
        from photon_bake.engine import cluster_tasks as tasks
    except ImportError as error:
        return {"missing": str(error)}
    return tasks.identity()


def _answer(path: str) -> str | None:
    """Run on each worker (sent by value): the text of ``path``, written back beside it (to ``path`` and this
    process's id), where this worker can read and write there; else None."""
    try:
        text = Path(path).read_text()
        Path(f"{path}.{os.getpid()}").write_text(text)
        return f"{path}.{os.getpid()}"
    except OSError:
        return None


def serve(address: str, job_dir: str) -> None:
    """Connect to ``address`` (``local:N``: start a LocalCluster of N worker processes), check its workers and
    serve requests from stdin until it closes."""
    try:
        import cloudpickle
        import distributed  # noqa: F401 - its absence is reported here, before anything starts
    except ImportError as error:
        _emit({"error": f"Baking on a Dask cluster needs Dask distributed, which this Python ({sys.executable}) "
                        f"cannot import ({error}). The extension bundles it; for the engine on a Python of your "
                        "own, install photon_bake's cluster extra: pip install '.[cluster]'.", "user": True})
        return

    signal.signal(signal.SIGTERM, _on_sigterm)
    cloudpickle.register_pickle_by_value(sys.modules[__name__])  # ``_worker_identity`` and ``_answer``
    logging.getLogger("distributed").setLevel(logging.ERROR)
    client = cluster = session = None
    try:
        try:
            client, cluster = _connect(address)
            _check_workers(client, address)
            session = _Session(client, address, job_dir)
        except UserError as error:
            _emit({"error": str(error), "user": True})
            return
        _emit({"ready": True, "workers": len(client.scheduler_info(n_workers=-1)["workers"]),
               "local_processes": len(cluster.workers) if cluster is not None else 0, "shared": session.shared})
        for line in sys.stdin:
            try:
                _emit({"finished": session.run(json.loads(line))})
            except UserError as error:
                _emit({"error": str(error), "user": True})
            except TaskError as error:
                _emit({"error": str(error)})
    finally:
        if session is not None:
            session.stop()
        if client is not None:
            client.close(timeout=5)
        if cluster is not None:
            cluster.close(timeout=5)


def _connect(address: str):
    """(client, the LocalCluster or None)."""
    import dask
    from distributed import Client, LocalCluster

    if address.startswith("local:"):
        with dask.config.set(LOCAL_WORKER_CONFIG):  # the nannies hand it to their workers
            cluster = LocalCluster(n_workers=int(address[len("local:"):]), threads_per_worker=1, processes=True,
                                   dashboard_address=None, scheduler_port=0, silence_logs=logging.ERROR)
        return Client(cluster), cluster
    _check_listening(address)
    _check_tls_files(address)
    try:
        client = Client(address, timeout=CONNECT_S)
    except (OSError, TimeoutError) as error:  # ssl.SSLError is an OSError
        hint = " A scheduler started with TLS takes only its tls:// address." if address.startswith("tcp://") else ""
        raise UserError(f"Could not connect to the Dask scheduler at {address} ({error}). Check that it runs "
                        f"(`dask scheduler`) and that this computer can reach it.{hint}") from None
    try:
        client.wait_for_workers(1, timeout=WORKERS_WAIT_S)
    except TimeoutError:
        client.close()
        raise UserError(f"The Dask scheduler at {address} has no workers: start one on each machine with "
                        f"`dask worker {address}`.") from None
    return client, None


def _check_listening(address: str) -> None:
    """Raise ``UserError`` where the address's host and port take no TCP connection: at once where nothing
    listens there (refused) or the host name is unknown, which Dask would retry until its connect timeout,
    and after ``CONNECT_S`` where the host does not answer, so that Dask's own connect does not wait that
    long again."""
    host, port = address.split("://", 1)[1].rsplit(":", 1)
    try:
        socket.create_connection((host.strip("[]"), int(port)), timeout=CONNECT_S).close()
    except ConnectionRefusedError:
        raise UserError(f"Could not connect to the Dask scheduler at {address}: nothing listens on port {port} of "
                        f"{host}. Check that the scheduler runs there (`dask scheduler`) and the address's "
                        "port.") from None
    except socket.gaierror as error:
        raise UserError(f"Could not connect to the Dask scheduler at {address}: the host name {host} is unknown "
                        f"({error.strerror}).") from None
    except TimeoutError:
        raise UserError(f"Could not connect to the Dask scheduler at {address}: {host} did not answer within "
                        f"{CONNECT_S:.0f} s. Check the address and that this computer can reach it.") from None
    except OSError as error:
        raise UserError(f"Could not connect to the Dask scheduler at {address} ({error.strerror or error}).") \
            from None


TLS_FILES = (("distributed.comm.tls.ca-file", "DASK_DISTRIBUTED__COMM__TLS__CA_FILE"),
             ("distributed.comm.tls.client.cert", "DASK_DISTRIBUTED__COMM__TLS__CLIENT__CERT"))
"""The Dask settings a client needs for a tls:// scheduler, with the environment variables that set them (the key
may sit in the certificate's file, else in DASK_DISTRIBUTED__COMM__TLS__CLIENT__KEY)."""


def _check_tls_files(address: str) -> None:
    """Raise ``UserError`` where ``address`` is tls:// but this process has no CA file or certificate set: Dask
    would fail with a TypeError about a missing SSL context."""
    if not address.startswith("tls://"):
        return
    import dask

    missing = [variable for key, variable in TLS_FILES if not dask.config.get(key, None)]
    if missing:
        raise UserError(f"The Dask scheduler at {address} takes TLS connections, but no {' and no '.join(missing)} "
                        "is set: set them (and DASK_DISTRIBUTED__COMM__TLS__CLIENT__KEY, unless the key is in the "
                        "certificate's file) in the environment Blender or the command line starts with.")


MATCHED = ("dask", "distributed", "msgpack", "cloudpickle", "tornado", "toolz", "numpy", "embreex", "xatlas")
"""Packages whose versions the workers must share with the client: Dask's own list (``distributed.versions``),
which Dask itself only warns about, and what the tasks compute with. The scheduler needs only Dask's."""
SCHEDULER_MATCHED = MATCHED[:6]


def _check_workers(client, address: str) -> None:
    """Raise ``UserError`` before any work when the scheduler or a worker does not run the same Dask, the workers
    the same numpy, embreex and xatlas, the same Python (major.minor) and the same engine."""
    versions = client.get_versions(packages=["numpy", "embreex", "xatlas"])
    mine = versions["client"]["packages"]
    differ = []
    for where, info, names in [("the scheduler", versions["scheduler"], SCHEDULER_MATCHED),
                               *[(f"worker {w}", info, MATCHED) for w, info in versions["workers"].items()]]:
        theirs = (info or {}).get("packages") or {}
        differ += [f"{name} {theirs.get(name) or 'missing'} on {where}" for name in names
                   if theirs.get(name) != mine.get(name)]
    if differ:
        wanted = ", ".join(f"{name} {mine.get(name)}" for name in MATCHED)
        raise UserError(f"The Dask cluster at {address} does not run the versions this computer runs: "
                        f"{'; '.join(differ[:6])}{' …' if len(differ) > 6 else ''}. Install {wanted} there "
                        "(`pip install '.[cluster]'` from photon_bake's repository pins them; numpy as this "
                        "Blender ships it).")
    mine = cluster_tasks.identity()
    for worker, theirs in client.run(_worker_identity).items():
        if "missing" in theirs:
            raise UserError(f"The Dask worker {worker} cannot import photon_bake's engine ({theirs['missing']}): "
                            "install it there with `pip install '.[cluster]'` from photon_bake's repository.")
        if theirs["python"] != mine["python"]:
            raise UserError(f"The Dask worker {worker} runs Python {theirs['python']}, this computer Python "
                            f"{mine['python']}: they must be the same (Blender 4.2–5.0 runs 3.11, 5.1 and later "
                            "3.13).")
        if theirs["engine"] != mine["engine"]:
            raise UserError(f"The Dask worker {worker} runs another version of photon_bake's engine "
                            f"({theirs['path']}): install the one this computer runs there.")


def _even_ranges(count: int, parts: int) -> list[tuple[int, int]]:
    """``count`` items (batches, chunks) as ``parts`` consecutive ranges whose sizes differ by at most one (fewer
    where there are fewer items); the split depends on the counts only, never on the workers."""
    parts = max(1, min(parts, count))
    bounds = [count * k // parts for k in range(parts + 1)]
    return list(zip(bounds[:-1], bounds[1:]))


def _read(path: str) -> str | None:
    try:
        return Path(path).read_text()
    except OSError:
        return None


def _digest(path: str) -> str:
    with open(path, "rb") as file:
        return hashlib.file_digest(file, "sha256").hexdigest()[:32]


class _Session:
    """One bake's requests on one client: its inputs held for the workers, its tasks and its cancel event."""

    def __init__(self, client, address: str, job_dir: str):
        self.client, self.address, self.job_dir = client, address, job_dir
        self.token = uuid.uuid4().hex[:12]
        self.cancel_event = f"photon_bake-cancel-{self.token}"
        self._held: dict[str, object] = {}
        self._inputs: set[str] = set()  # the names of the inputs referenced so far
        self.bytes_inputs = 0  # their bytes, sent or read from the shared job folder
        self._futures: list = []
        self._requests = 0
        self.bytes_sent = 0
        marker = os.path.join(job_dir, "shared_check.txt")
        Path(marker).write_text(self.token)
        answers = client.run(_answer, marker).values()
        self.shared = all(answer is not None and _read(answer) == self.token for answer in answers)

    def run(self, request: dict) -> dict:
        self._requests += 1
        start, sent, inputs = time.perf_counter(), self.bytes_sent, self.bytes_inputs
        figures = getattr(self, "_" + request["pass"])(request)
        return {**figures, "seconds_total": time.perf_counter() - start, "bytes_sent": self.bytes_sent - sent,
                "bytes_inputs": self.bytes_inputs - inputs}

    def stop(self) -> None:
        """Stop the running tasks at their next check and drop every task of the bake from the scheduler."""
        from distributed import Event

        try:
            if self._futures:
                Event(self.cancel_event, client=self.client).set()
            self.client.cancel(self._futures + list(self._held.values()), force=True)
        except Exception:  # noqa: BLE001 - a lost scheduler has nothing left to cancel
            pass

    def _ref(self, path: str) -> tuple | None:
        """The reference to a job file that ``cluster_tasks`` reads (see its docstring); "-" for none."""
        if path == "-":
            return None
        base = os.path.basename(path)
        name = base[len("plan_"):-len(".npz")] if base.startswith("plan_") else _digest(path)
        if name not in self._inputs:
            self._inputs.add(name)
            self.bytes_inputs += os.path.getsize(path)
        if self.shared and os.path.dirname(os.path.abspath(path)) == os.path.abspath(self.job_dir):
            return name, path, None
        if name not in self._held:
            data = Path(path).read_bytes()
            self.bytes_sent += len(data)
            self._held[name] = self.client.submit(cluster_tasks.held, data, key=f"photon_bake-data-{name}",
                                                  pure=False)
        return name, path, self._held[name]

    def _out(self, name: str) -> str | None:
        """Where a task writes its result ``name`` in the job folder, or None where the workers share no
        folder with this process (the result comes through Dask)."""
        return os.path.join(self.job_dir, f"result_{self._requests}_{name}") if self.shared else None

    def _run(self, label: str, function, calls: list[tuple], doing, on_result) -> dict:
        """Submit ``function(*args)`` for each of ``calls`` (earlier ones first) and hand each result to
        ``on_result(index, result)`` as it arrives; ``doing(index)`` says what a task does, for its errors.
        Returns the tasks' count, the bytes of their results ("bytes_received", through Dask or the job folder:
        ``_out``), their seconds of work summed ("work_s") and the seconds this process spent on their results
        ("reduce_s": summing, writing)."""
        from distributed import wait

        futures = [self.client.submit(function, *args, key=f"photon_bake-{label}-{self.token}-{self._requests}-{k}",
                                      priority=len(calls) - k, pure=False) for k, args in enumerate(calls)]
        self._futures = futures
        index = {future.key: k for k, future in enumerate(futures)}
        pending, received, unreachable = set(futures), 0, None
        work_s = reduce_s = 0.0
        while pending:
            try:
                done, pending = wait(pending, timeout=0.5, return_when="FIRST_COMPLETED")
            except TimeoutError:
                done = set()
            except CancelledError:  # the client lost the scheduler: it cancels every future
                raise TaskError(f"The connection to the Dask scheduler at {self.address} was lost during the "
                                f"{label} pass; the bake stopped.") from None
            if self.client.status != "running":
                unreachable = unreachable or time.monotonic()
                if time.monotonic() - unreachable > LOST_S:
                    raise TaskError(f"The connection to the Dask scheduler at {self.address} was lost during the "
                                    f"{label} pass; the bake stopped.")
            else:
                unreachable = None
            for future in done:
                k = index[future.key]
                result = self._result(future, doing(k))
                received += sum(v.nbytes if isinstance(v, np.ndarray) else len(v) if isinstance(v, bytes) else 0
                                for v in result.values())
                received += sum(len(data) for data in result.get("maps", {}).values() if data is not None)
                received += result.get("written_bytes", 0)
                work_s += result.get("work_s", 0.0)
                future.release()
                start = time.perf_counter()
                on_result(k, result)
                reduce_s += time.perf_counter() - start
        self._futures = []
        return {"tasks": len(calls), "bytes_received": received, "work_s": work_s, "reduce_s": reduce_s}

    def _result(self, future, doing: str):
        from distributed.comm import CommClosedError
        from distributed.scheduler import KilledWorker

        if future.status == "cancelled":
            raise TaskError(f"The Dask scheduler at {self.address} dropped the task that {doing} (the connection "
                            "to it was lost, or it restarted); the bake stopped.")
        try:
            return future.result()
        except KilledWorker as error:
            raise TaskError(f"The task that {doing} killed every Dask worker that ran it ({error}); the bake "
                            "stopped. The workers' logs say how they died.") from None
        except CommClosedError:  # its result's transfer broke off: the scheduler or that worker went away
            raise TaskError(f"The connection to the Dask scheduler at {self.address} was lost while the task that "
                            f"{doing} handed back its result; the bake stopped.") from None
        except Exception as error:  # noqa: BLE001 - reported with its type and message
            raise TaskError(f"The task that {doing} failed on the cluster: {type(error).__name__}: {error}") \
                from None

    # -- the passes ----------------------------------------------------------------------------------------------

    def _unwrap(self, request: dict) -> dict:
        meshes, names, owners = self._ref(request["meshes"]), request["names"], request["owners"]
        written = [0]

        def on_result(k: int, result: dict) -> None:
            if "error" in result:
                raise UserError(result["error"])
            for j, data in result["maps"].items():
                if data is not None:  # else the task wrote it
                    Path(self.job_dir, f"map_{j}.npz").write_bytes(data)
                written[0] += 1
            _emit({"progress": [written[0], request["objects"]]})

        def doing(k: int) -> str:
            return f"unwraps object '{names[owners[k]]}'"

        try:
            return self._run("unwrap", cluster_tasks.unwrap_object,
                             [(meshes, i, self.job_dir if self.shared else None) for i in owners], doing, on_result)
        except TaskError as error:
            if "killed every Dask worker" not in str(error):
                raise
            raise UserError(f"{str(error).split(';')[0]}: xatlas crashed on it. Give it a lightmap UV map of your "
                            "own and bake with Unwrap = Existing, or change its mesh slightly.") from None

    def _trace(self, request: dict) -> dict:
        photons, batches, rows = request["photons"], request["batches"], request["rows"]
        ranges = _even_ranges(batches, math.ceil(photons / max(PHOTONS_PER_TASK, PHOTONS_PER_ROW * rows)))
        plan, open_fraction = self._ref(request["plan"]), self._ref(request["open"])
        total, counts = OrderedSum(len(ranges), rows + 1), [0, 0]

        def on_result(k: int, result: dict) -> None:
            total.add(k, *cluster_tasks.read_part(result))
            counts[0] += result["photons"]
            counts[1] += result["segments"]
            _emit({"progress": [counts[0], photons]})

        calls = [(plan, open_fraction, photons, a, b, k, self.cancel_event, self._out(f"trace_{k}.npy"))
                 for k, (a, b) in enumerate(ranges)]
        figures = self._run("trace", cluster_tasks.trace_photons, calls,
                            lambda k: f"traces photon batches {ranges[k][0]}–{ranges[k][1] - 1}", on_result)
        total.save(request["out"])
        return {**figures, "photons": counts[0], "segments": counts[1]}

    def _gather(self, request: dict) -> dict:
        points = request["points"]
        ranges = _even_ranges(len(points), max(GATHER_TASKS, sum(points) // POINTS_PER_TASK))
        plan = self._ref(request["plan"])
        irradiance, open_fraction = self._ref(request["irradiance"]), self._ref(request["open"])
        total, counts = OrderedSum(len(ranges), request["rows"] + 1), [0, 0]
        all_points = sum(points)

        def on_result(k: int, result: dict) -> None:
            total.add(k, *cluster_tasks.read_part(result))
            counts[0] += sum(points[ranges[k][0]:ranges[k][1]])
            counts[1] += result["segments"]
            _emit({"progress": [counts[0], all_points]})

        kind = request["kind"]
        calls = [(plan, kind, request["per_texel"], irradiance, open_fraction, a, b, k, self.cancel_event,
                  self._out(f"{kind}_{k}.npy")) for k, (a, b) in enumerate(ranges)]
        figures = self._run(kind, cluster_tasks.gather_chunks, calls,
                            lambda k: f"gathers chunks {ranges[k][0]}–{ranges[k][1] - 1} of the {kind} pass",
                            on_result)
        total.save(request["out"])
        return {**figures, "segments": counts[1]}

    def _post(self, request: dict) -> dict:
        jobs, order = request["jobs"], request["order"]
        seconds, done = {}, [0]

        def on_result(k: int, result: dict) -> None:
            if "data" in result:  # else the task wrote it
                Path(jobs[order[k]][1]).write_bytes(result["data"])
            for name, value in result["seconds"].items():
                seconds[name] = seconds.get(name, 0.0) + value
            done[0] += 1
            _emit({"progress": [done[0], len(jobs)]})

        calls = [(self._ref(jobs[j][0]), request["settings"], j, jobs[j][1] if self.shared else None) for j in order]
        figures = self._run("post", cluster_tasks.post_map, calls,
                            lambda k: f"post-processes map {order[k]}", on_result)
        return {**figures, "seconds": seconds}
