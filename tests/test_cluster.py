"""Bakes on a Dask cluster (``scheduler``): a LocalCluster started for the bake, and a scheduler with two workers
started from the command line (``dask scheduler``, ``dask worker``) as a user starts them. The same seed gives
bit-identical maps on 1, 2 and 3 workers whatever order the tasks finish in, and the local pool's maps to float32
rounding; a killed worker's task runs again with the same result; a task that kills every worker, a cancel, a
lost scheduler and mismatched workers end the bake with a clear message within bounded time."""

from __future__ import annotations

import os
import shutil
import signal
import socket
import sys
import threading
import time
from dataclasses import replace
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from photon_bake.engine.bake import bake
from photon_bake.engine.errors import BakeCancelled, BakeError, WorkerError
from photon_bake.engine.settings import BakeSettings
from photon_bake.engine.tally import OrderedSum
from analytic_scenes import turned_blocker_scene
from dask_cluster import CommandLineCluster, self_signed_certificate

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tools"))
from cornell_box import cornell_box_scene  # noqa: E402

pytest.importorskip("distributed", reason="the cluster extra (make test's .venv has it)")
pytestmark = pytest.mark.slow

REPO = Path(__file__).resolve().parents[1]

# 1.5 M photons over about 130 k texels make two photon tasks (``cluster_client.PHOTONS_PER_TASK``); the direct
# pass and the final gather (8 points per texel each, 16 chunks) 8 tasks each (``GATHER_TASKS``)
SETTINGS = BakeSettings(photons=1_500_000, batch_photons=131_072, texels_per_unit=250, direct_samples=32,
                        gather_samples=64, workers=2)


def _maps(result) -> list[np.ndarray]:
    return [lm.pixels for lm in result.lightmaps]


def test_an_ordered_sum_has_the_same_bits_in_any_order(rng):
    """Parts of both forms (a span of consecutive texels, or distinct texel indices) of values 16 orders of
    magnitude apart, so that the order of the additions shows in the bits."""
    parts = []
    for k in range(11):
        rows = rng.normal(size=(3, int(rng.integers(1, 60)))) * 10.0 ** rng.integers(-8, 8)
        where = (int(rng.integers(0, 50)) if k % 2 else
                 np.sort(rng.choice(110, size=rows.shape[1], replace=False)).astype(np.int32))
        parts.append((where, rows.astype(np.float32)))
    sums = []
    for _ in range(20):
        total = OrderedSum(len(parts), 120)
        for k in rng.permutation(len(parts)):
            total.add(int(k), *parts[k])
        sums.append(total.total)
    assert all(np.array_equal(other, sums[0]) for other in sums)
    expected = np.zeros((3, 120))
    for where, rows in parts:
        if isinstance(where, np.ndarray):
            expected[:, where] += rows
        else:
            expected[:, where:where + rows.shape[1]] += rows
    np.testing.assert_allclose(sums[0], expected, rtol=1e-12, atol=1e-12 * 1e8)


def test_a_local_cluster_gives_the_same_bits_on_one_two_and_three_workers(monkeypatch):
    """Tasks are delayed at random by up to 0.3 s each, so that they finish in another order every time."""
    scene = cornell_box_scene()
    local = bake(scene, SETTINGS)
    monkeypatch.setenv("PHOTON_BAKE_TASK_DELAY_S", "0.3")
    results = {n: bake(scene, replace(SETTINGS, scheduler=f"local:{n}")) for n in (1, 2, 3)}
    for n, result in results.items():
        assert result.stats.workers == n
        assert result.stats.photons == local.stats.photons == SETTINGS.photons
        assert result.stats.cluster["trace"]["tasks"] >= 3  # the sides pass's and the photon pass's
        assert result.stats.cluster["direct"]["tasks"] >= 3 and result.stats.cluster["final"]["tasks"] >= 3
        for got, want in zip(_maps(result), _maps(results[1])):
            np.testing.assert_array_equal(got, want)
    # the local pool sums each worker's batches in float64 and hands them over in float32, the cluster each
    # task's: the raw maps agree to float32 rounding (a few units of 6e-8 per summed term), and so do the
    # decisions on them (``gather.is_open``)
    assert [lm.name for lm in results[2].lightmaps] == [lm.name for lm in local.lightmaps]
    for got, want in zip(results[2].raw, local.raw):
        np.testing.assert_array_equal(got.valid, want.valid)
        for a, b in ((got.direct, want.direct), (got.indirect, want.indirect)):
            np.testing.assert_allclose(a, b, rtol=2e-6, atol=2e-6 * float(b.max()))
    for got, want in zip(_maps(results[2]), _maps(local)):
        np.testing.assert_allclose(got, want, rtol=2e-5, atol=2e-5 * float(want.max()))


def test_a_cluster_looks_again_at_shadow_edges_as_the_local_pool_does():
    """A sun over a plane and a blocker turned 30°: the direct pass's second look at the texels its shadow's
    edges cross (``texel_light.direct_pass``) runs on the cluster's workers from the plan file that names those
    texels, and its maps agree with the local pool's to float32 rounding."""
    scene = turned_blocker_scene()
    settings = BakeSettings(denoiser="NONE", photons=20_000, workers=2)
    local = bake(scene, settings)
    cluster = bake(scene, replace(settings, scheduler="local:2"))
    assert cluster.stats.cluster["direct"]["tasks"] >= 2  # the first look and the second
    for got, want in zip(cluster.raw, local.raw):
        np.testing.assert_array_equal(got.valid, want.valid)
        np.testing.assert_allclose(got.direct, want.direct, rtol=2e-6, atol=2e-6 * float(want.direct.max()))
    edge = (local.raw[0].direct[..., 0] > 0) & (np.pi * local.raw[0].direct[..., 0] < 3.0 * (1 - 1e-5))
    assert edge.sum() > 100  # the shadow's edges were there to look at again


def test_a_worker_killed_in_a_task_has_it_run_again_with_the_same_maps(tmp_path):
    """On a scheduler and two workers started from the command line, the first worker to run the direct pass's
    third task is killed in it: the scheduler's transition log shows that task sent to a worker twice (the log
    is made long enough to hold the whole bake), and the maps are those of a bake without the fault."""
    scene = cornell_box_scene()
    wanted = bake(scene, replace(SETTINGS, scheduler="local:2"))
    marker = tmp_path / "killed"
    cluster = CommandLineCluster(env={"PHOTON_BAKE_FAULT": f"gather:2:once:{marker}",
                                      "DASK_DISTRIBUTED__ADMIN__LOW_LEVEL_LOG_LENGTH": "100000"})
    try:
        with cluster.client() as client:
            client.wait_for_workers(2, timeout=30)
            again = bake(scene, replace(SETTINGS, scheduler=cluster.address))
            log = client.run_on_scheduler(
                lambda dask_scheduler: [(str(t.key), t.finish) for t in dask_scheduler.transition_log])
    finally:
        cluster.close()
    assert marker.exists()  # the worker that first ran the task died in it
    sent = [key for key, finish in log if key.startswith("photon_bake-direct-") and finish == "processing"]
    assert len([key for key in sent if key.endswith("-2")]) == 2, sent  # (the tasks queued on the dead worker
    # behind it were sent again too)
    for got, want in zip(_maps(again), _maps(wanted)):
        np.testing.assert_array_equal(got, want)


def test_a_task_that_kills_every_worker_fails_the_bake_with_its_name(monkeypatch):
    monkeypatch.setenv("PHOTON_BAKE_FAULT", "trace:0:always")
    started = time.monotonic()
    with pytest.raises(WorkerError, match=r"The task that traces photon batches 0–\d+ killed every Dask worker "
                                          r"that ran it .*the bake stopped"):
        bake(cornell_box_scene(), replace(SETTINGS, scheduler="local:2"))
    assert time.monotonic() - started < 60


def test_an_address_that_is_not_a_scheduler_is_refused_before_any_work():
    with pytest.raises(BakeError, match="not one photon_bake can use.*'local:N'"):
        bake(cornell_box_scene(), replace(SETTINGS, scheduler="http://farm:8786"))


def test_an_address_where_nothing_listens_is_refused_without_waiting_for_the_connect_timeout():
    """Dask would retry both for its 20 s connect timeout (``cluster_client.CONNECT_S``); the bound leaves room
    for the client process's start and a slow name resolver."""
    for address, message in [("tcp://127.0.0.1:9", "nothing listens on port 9 of 127.0.0.1"),
                             ("tcp://photon-bake-no-such-host.invalid:8786",
                              "the host name photon-bake-no-such-host.invalid is unknown")]:
        started = time.monotonic()
        with pytest.raises(BakeError, match=f"Could not connect to the Dask scheduler at {address}: {message}"):
            bake(cornell_box_scene(), replace(SETTINGS, scheduler=address))
        assert time.monotonic() - started < 15


def test_a_host_that_does_not_answer_is_refused_once_its_connect_times_out(monkeypatch):
    """This machine's network refuses unroutable addresses at once, so the socket stands in for a host that
    drops the connection: the client must not hand it on to Dask's connect, which would wait as long again."""
    from photon_bake.engine import cluster_client

    def silent(address, timeout):
        assert timeout == cluster_client.CONNECT_S
        raise TimeoutError("timed out")

    monkeypatch.setattr(cluster_client, "socket", SimpleNamespace(create_connection=silent, gaierror=socket.gaierror))
    with pytest.raises(cluster_client.UserError, match=r"at tcp://10\.1\.2\.3:8786: 10\.1\.2\.3 did not answer "
                                                        r"within 20 s"):
        cluster_client._check_listening("tcp://10.1.2.3:8786")


def test_a_python_without_dask_gets_a_clear_message(tmp_path, monkeypatch):
    """The client process runs on the bake's Python and its path: a cloudpickle that cannot be imported, first on
    that path, stands for a Python without the cluster extra."""
    (tmp_path / "cloudpickle").mkdir()
    (tmp_path / "cloudpickle" / "__init__.py").write_text("raise ImportError('hidden by the test')\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    with pytest.raises(BakeError, match=r"Baking on a Dask cluster needs Dask distributed, which this Python .* "
                                        r"cannot import \(hidden by the test\)\..*pip install '\.\[cluster\]'"):
        bake(cornell_box_scene(), replace(SETTINGS, scheduler="local:1"))


# -- a scheduler and two workers started from the command line ---------------------------------------------------

@pytest.fixture(scope="module")
def command_line_cluster():
    cluster = CommandLineCluster()
    with cluster.client() as client:
        client.wait_for_workers(2, timeout=30)
    yield cluster
    cluster.close()


def test_a_bake_on_a_scheduler_started_from_the_command_line_matches_the_local_cluster(command_line_cluster):
    scene = cornell_box_scene()
    got = bake(scene, replace(SETTINGS, scheduler=command_line_cluster.address))
    want = bake(scene, replace(SETTINGS, scheduler="local:2"))
    assert got.stats.workers == 2
    for a, b in zip(_maps(got), _maps(want)):
        np.testing.assert_array_equal(a, b)


@pytest.mark.skipif(not shutil.which("openssl"), reason="the test makes its certificate with openssl")
def test_a_bake_over_tls_matches_the_local_cluster_and_needs_the_certificate(tmp_path, monkeypatch):
    """A scheduler and workers started with the README's --tls-* options: a bake against the tls:// address with
    the README's environment variables gives the maps of a LocalCluster; without them, or against its tcp://
    address, it fails with a message that says what to do, before any work."""
    scene = cornell_box_scene()
    want = bake(scene, replace(SETTINGS, scheduler="local:2"))
    cluster = CommandLineCluster(workers=2, tls=self_signed_certificate(tmp_path))
    try:
        with cluster.client() as client:
            client.wait_for_workers(2, timeout=30)
        settings = replace(SETTINGS, scheduler=cluster.address)
        with pytest.raises(BakeError, match="takes TLS connections, but no DASK_DISTRIBUTED__COMM__TLS__CA_FILE"):
            bake(scene, settings)
        with pytest.raises(BakeError, match="A scheduler started with TLS takes only its tls:// address"):
            bake(scene, replace(settings, scheduler=cluster.address.replace("tls://", "tcp://")))
        for name, value in cluster.client_environment().items():
            monkeypatch.setenv(name, value)
        got = bake(scene, settings)
    finally:
        cluster.close()
    assert got.stats.workers == 2
    for a, b in zip(_maps(got), _maps(want)):
        np.testing.assert_array_equal(a, b)


@pytest.mark.skipif(os.geteuid() != 0 or not shutil.which("unshare"), reason="a mount namespace needs root")
def test_workers_that_cannot_read_the_job_folder_get_its_files_sent_once():
    """Workers with their own /dev/shm and /tmp, as on other machines: the plans and arrays go to them as
    bytes through Dask, each once, and the maps are those of workers that read the job folder."""
    scene = cornell_box_scene()
    want = bake(scene, replace(SETTINGS, scheduler="local:2"))
    cluster = CommandLineCluster(workers=2, private_tmp=True)
    try:
        with cluster.client() as client:
            client.wait_for_workers(2, timeout=30)
        got = bake(scene, replace(SETTINGS, scheduler=cluster.address))
    finally:
        cluster.close()
    figures = got.stats.cluster
    assert want.stats.cluster["trace"]["bytes_sent"] == 0
    for kind in ("unwrap", "trace", "direct", "final", "post"):
        assert figures[kind]["bytes_sent"] == figures[kind]["bytes_inputs"] > 0, (kind, figures[kind])
    for a, b in zip(_maps(got), _maps(want)):
        np.testing.assert_array_equal(a, b)


def test_a_cancel_stops_the_cluster_tasks_and_keeps_its_workers(command_line_cluster):
    cancelled, cancel_at = threading.Event(), [0.0]

    def cancel() -> None:  # in the middle of the bake's passes
        cancel_at[0] = time.monotonic()
        cancelled.set()

    threading.Timer(4.0, cancel).start()
    settings = replace(SETTINGS, photons=40_000_000, scheduler=command_line_cluster.address)
    with pytest.raises(BakeCancelled):
        bake(cornell_box_scene(), settings, cancel=cancelled.is_set)
    stopped = time.monotonic()
    assert stopped - cancel_at[0] < 5

    def left(client) -> list:  # the bake's tasks and data still on the scheduler
        return [key for keys in [*client.processing().values(), *client.has_what().values()] for key in keys
                if "photon_bake" in str(key)]

    with command_line_cluster.client() as client:
        while left(client) and time.monotonic() < stopped + 5:
            time.sleep(0.1)
        assert left(client) == []
        assert len(client.scheduler_info(n_workers=-1)["workers"]) == 2


def test_workers_that_run_another_engine_are_refused_before_any_work(tmp_path):
    other = tmp_path / "other"
    shutil.copytree(REPO / "photon_bake", other / "photon_bake", ignore=shutil.ignore_patterns("__pycache__"))
    with open(other / "photon_bake" / "engine" / "gather.py", "a") as file:
        file.write("\n# another version\n")
    cluster = CommandLineCluster(workers=1, env={"PYTHONPATH": str(other)})
    try:
        with pytest.raises(BakeError, match=r"runs another version of photon_bake's engine \(.*other"):
            bake(cornell_box_scene(), replace(SETTINGS, scheduler=cluster.address))
    finally:
        cluster.close()


def test_workers_with_other_package_versions_are_refused_before_any_work(tmp_path):
    """A worker whose xatlas says it is 0.0.1 (a distribution record first on its path)."""
    record = tmp_path / "xatlas-0.0.1.dist-info"
    record.mkdir()
    (record / "METADATA").write_text("Metadata-Version: 2.1\nName: xatlas\nVersion: 0.0.1\n")
    cluster = CommandLineCluster(workers=1, env={"PYTHONPATH": str(tmp_path)})
    try:
        with pytest.raises(BakeError, match=r"does not run the versions this computer runs: xatlas 0\.0\.1 on "
                                            r"worker tcp://127\.0\.0\.1:\d+\. Install dask 2026"):
            bake(cornell_box_scene(), replace(SETTINGS, scheduler=cluster.address))
    finally:
        cluster.close()


def test_a_lost_scheduler_fails_the_bake_with_a_clear_error():
    cluster = CommandLineCluster(workers=2)
    killer = threading.Timer(5.0, lambda: os.killpg(cluster.processes[0].pid, signal.SIGKILL))
    try:
        killer.start()
        started = time.monotonic()
        with pytest.raises(WorkerError, match="(connection to the Dask scheduler at .* was lost|dropped the task)"):
            bake(cornell_box_scene(), replace(SETTINGS, photons=40_000_000, scheduler=cluster.address))
        assert time.monotonic() - started < 60
    finally:
        killer.cancel()
        cluster.close()
