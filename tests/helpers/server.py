"""A real `sanex serve` on a loopback port, in its own process, and what the tests ask of it.

conftest.py's `serve` fixture is the one way the tests start one."""

from __future__ import annotations

import io
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import httpx
import pyarrow as pa
import pyarrow.parquet as pq

SANEX = str(Path(sys.executable).with_name("sanex"))


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_for(predicate, timeout: float = 120.0, interval: float = 0.2, what: str = "condition"):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(interval)
    raise AssertionError(f"timed out waiting for {what}")


def every_worker_started(health: dict) -> bool:
    """Up once every embedded worker process has started."""
    return all(w["pid"] for w in health["workers"])


class Server:
    def __init__(
        self,
        data_dir: Path,
        workers: int = 2,
        port: int | None = None,
        env: dict | None = None,
        extra_args: list[str] | None = None,
        ready: Callable[[dict], bool] = every_worker_started,
    ) -> None:
        self.data_dir, self.workers = data_dir, workers
        self.port = port or free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.env = {**os.environ, **(env or {})}
        self.extra_args = extra_args or []
        self.ready = ready
        self.proc: subprocess.Popen | None = None
        self.log = data_dir / f"serve-{self.port}.log"

    def start(self, timeout: float = 60.0) -> Server:
        self.data_dir.mkdir(parents=True, exist_ok=True)
        self._log_file = open(self.log, "ab")
        self.proc = subprocess.Popen(
            [
                SANEX,
                "serve",
                "--host",
                "127.0.0.1",
                "--port",
                str(self.port),
                "--data-dir",
                str(self.data_dir),
                "--workers",
                str(self.workers),
                *self.extra_args,
            ],
            stdout=self._log_file,
            stderr=subprocess.STDOUT,
            env=self.env,
        )

        def up() -> bool:
            if self.proc.poll() is not None:
                raise RuntimeError(f"sanex serve exited with {self.proc.returncode}: {self.log.read_text()[-3000:]}")
            try:
                return self.ready(httpx.get(self.url + "/health", timeout=2.0).json())
            except httpx.HTTPError:
                return False

        wait_for(up, timeout, what="sanex serve to come up: " + str(self.log))
        return self

    def stop(self, sig: int = signal.SIGTERM, timeout: float = 30.0) -> int:
        """Stop the service (a no-op once it has exited) and return its exit code."""
        assert self.proc is not None
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(10)
        self._log_file.close()
        return self.proc.returncode

    def client(self) -> httpx.Client:
        """A client of this service, with its token if it was started with one."""
        token = self.env.get("SANEX_TOKEN")
        headers = {"Authorization": f"Bearer {token}"} if token else {}
        return httpx.Client(base_url=self.url, timeout=30.0, headers=headers)


def stored_counts(client: httpx.Client) -> tuple[int, int]:
    """How many experiments and runs the service holds (their lists' X-Total-Count)."""
    return tuple(
        int(client.get(path, params={"limit": 1}).headers["X-Total-Count"]) for path in ("/experiments", "/runs")
    )


DUCKDB_UNITS = {"bytes": 1, "KiB": 2**10, "MiB": 2**20, "GiB": 2**30, "TiB": 2**40, "PiB": 2**50}


def duckdb_bytes(size: str) -> int:
    """A size as DuckDB prints it (and /health shows its memory cap: "512.0 MiB"), in bytes, to
    the one decimal DuckDB prints."""
    number, unit = size.split()
    return round(float(number) * DUCKDB_UNITS[unit])


def wait_experiment(client: httpx.Client, exp_id: str, timeout: float = 180.0) -> dict:
    def done():
        body = client.get(f"/experiments/{exp_id}").json()
        return body if body["status"] not in ("queued", "running") else None

    return wait_for(done, timeout, what=f"experiment {exp_id} to end")


def served_pairs(client: httpx.Client, run_id: str) -> pa.Table:
    response = client.get(f"/runs/{run_id}/pairs", params={"format": "parquet"})
    assert response.status_code == 200
    return pq.read_table(io.BytesIO(response.content)).drop_columns(["run_id"])


def wait_report(
    client: httpx.Client, exp_id: str, params: dict | None = None, timeout: float = 300.0, path: str = "report"
) -> httpx.Response:
    """``GET /experiments/{id}/{path}`` (the report, or ``figures/NAME.FMT``) once it is no longer
    ``202`` (its evaluation jobs still going): the answer, 200 or an error."""

    def ready():
        answer = client.get(f"/experiments/{exp_id}/{path}", params=params)
        return answer if answer.status_code != 202 else None

    return wait_for(ready, timeout, interval=0.5, what=f"the {path} of {exp_id}")
