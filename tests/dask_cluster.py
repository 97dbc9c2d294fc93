"""A Dask scheduler and workers started from the command line (``dask scheduler``, ``dask worker ADDR``) on
127.0.0.1, as the README starts them, for the cluster tests; ``.venv`` has the ``dask`` command (the engine's
cluster extra)."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

DASK = Path(sys.executable).with_name("dask")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class CommandLineCluster:
    """``dask scheduler`` and ``dask worker ADDR`` processes on 127.0.0.1, as the README starts them."""

    def __init__(self, workers: int = 2, env: dict | None = None, private_tmp: bool = False):
        """``env``: added to the scheduler's and the workers' environment. ``private_tmp``: each worker gets its
        own empty /dev/shm and /tmp (a mount namespace, ``unshare``; needs root), so that it cannot read the
        bake's job folder, as a worker on another machine cannot."""
        self.address = f"tcp://127.0.0.1:{_free_port()}"
        port = self.address.rsplit(":", 1)[1]
        self.processes = [self._start(["scheduler", "--host", "127.0.0.1", "--port", port,
                                       "--dashboard-address", ":0"], env)]
        self._wait_for_port(int(port))
        self.workers = [self._start(["worker", self.address, "--nthreads", "1", "--nworkers", "1",
                                     "--no-dashboard"], env, private_tmp) for _ in range(workers)]
        self.processes += self.workers

    @staticmethod
    def _start(args: list[str], env: dict | None, private_tmp: bool = False) -> subprocess.Popen:
        command = [str(DASK), *args]
        if private_tmp:
            command = ["unshare", "--mount", "sh", "-c",
                       'mount -t tmpfs none /dev/shm && mount -t tmpfs none /tmp && exec "$0" "$@"', *command]
        return subprocess.Popen(command, env={**os.environ, **(env or {})}, stdout=subprocess.DEVNULL,
                                stderr=subprocess.DEVNULL, start_new_session=True)

    @staticmethod
    def _wait_for_port(port: int) -> None:
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline:
            with socket.socket() as s:
                if s.connect_ex(("127.0.0.1", port)) == 0:
                    return
            time.sleep(0.1)
        raise AssertionError("the scheduler did not start")

    def client(self):
        from distributed import Client

        return Client(self.address, timeout=20)

    def close(self) -> None:
        for process in reversed(self.processes):
            if process.poll() is None:
                os.killpg(process.pid, signal.SIGTERM)
        for process in self.processes:
            try:
                process.wait(timeout=10)
            except subprocess.TimeoutExpired:
                os.killpg(process.pid, signal.SIGKILL)
                process.wait()


