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


def self_signed_certificate(folder: Path) -> Path:
    """A key and a self-signed certificate for 127.0.0.1 in one PEM file in ``folder`` (``openssl``), which serves
    as the certificate authority, the certificate and the key of every process of a TLS cluster."""
    path = folder / "tls.pem"
    subprocess.run(["openssl", "req", "-x509", "-newkey", "rsa:2048", "-nodes", "-days", "1", "-subj",
                    "/CN=127.0.0.1", "-addext", "subjectAltName=IP:127.0.0.1", "-keyout", str(path),
                    "-out", str(folder / "cert.pem")], check=True, capture_output=True)
    path.write_text(path.read_text() + (folder / "cert.pem").read_text())
    return path


class CommandLineCluster:
    """``dask scheduler`` and ``dask worker ADDR`` processes on 127.0.0.1, as the README starts them."""

    def __init__(self, workers: int = 2, env: dict | None = None, private_tmp: bool = False,
                 tls: Path | None = None):
        """``env``: added to the scheduler's and the workers' environment. ``private_tmp``: each worker gets its
        own empty /dev/shm and /tmp (a mount namespace, ``unshare``; needs root), so that it cannot read the
        bake's job folder, as a worker on another machine cannot. ``tls``: a PEM file
        (``self_signed_certificate``) that every process uses as its CA file, certificate and key, the scheduler
        listening on ``tls://``."""
        self.tls = tls
        self.address = f"{'tls' if tls else 'tcp'}://127.0.0.1:{_free_port()}"
        port = self.address.rsplit(":", 1)[1]
        secure = [] if tls is None else ["--tls-ca-file", str(tls), "--tls-cert", str(tls), "--tls-key", str(tls)]
        self.processes = [self._start(["scheduler", "--host", "127.0.0.1", "--port", port,
                                       "--dashboard-address", ":0", *secure], env)]
        self._wait_for_port(int(port))
        self.workers = [self._start(["worker", self.address, "--nthreads", "1", "--nworkers", "1",
                                     "--no-dashboard", *secure], env, private_tmp) for _ in range(workers)]
        self.processes += self.workers

    def client_environment(self) -> dict:
        """The environment variables that give a Dask client this cluster's TLS files, as the README lists them
        (none without TLS)."""
        if self.tls is None:
            return {}
        return {"DASK_DISTRIBUTED__COMM__TLS__CA_FILE": str(self.tls),
                "DASK_DISTRIBUTED__COMM__TLS__CLIENT__CERT": str(self.tls),
                "DASK_DISTRIBUTED__COMM__TLS__CLIENT__KEY": str(self.tls)}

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
        from distributed.security import Security

        if self.tls is None:
            return Client(self.address, timeout=20)
        security = Security(tls_ca_file=str(self.tls), tls_client_cert=str(self.tls), tls_client_key=str(self.tls),
                            require_encryption=True)
        return Client(self.address, timeout=20, security=security)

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


