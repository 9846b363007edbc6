"""`sanex serve --executor ray` against a real Ray cluster: one head started here with `ray start
--head --block` on loopback (2 CPUs), a real service driving it, real worker processes killed.

Everything stays on 127.0.0.1 (RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0 makes Ray use the loopback
address as the node's), every port is a free one, the session directory is a fresh temporary one,
and the token Ray requires is made here and handed over in RAY_AUTH_TOKEN, so nothing clashes
with another Ray on the machine and nothing is written to ~/.ray. Teardown stops exactly the
processes this module started (by pid), never `ray stop`, which kills every Ray on the machine.
"""

from __future__ import annotations

import os
import secrets
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import psutil
import pytest

from tests.helpers.pairs import reference_pairs
from tests.helpers.server import SANEX, free_port, served_pairs, wait_experiment, wait_for

# Ray itself is imported only by the processes started here, never by pytest's.
pytestmark = [pytest.mark.slow, pytest.mark.ray]  # a Ray head, a service on it and jobs run to the end

RAY = str(Path(sys.executable).with_name("ray"))
SMALL = {"episodes": 3, "steps_per_episode": 4}


class RayHead:
    def __init__(self, root: Path) -> None:
        self.root = root
        self.port = free_port()
        self.address = f"127.0.0.1:{self.port}"
        self.env = {
            **os.environ,
            "RAY_AUTH_TOKEN": secrets.token_hex(32),
            "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER": "0",
            "RAY_USAGE_STATS_ENABLED": "0",
        }
        self.env.pop("RAY_ADDRESS", None)
        self.log = root / "ray-head.log"
        self.proc: subprocess.Popen | None = None

    def start(self, timeout: float = 90.0) -> RayHead:
        self._log = open(self.log, "ab")
        self.proc = subprocess.Popen(
            [
                RAY,
                "start",
                "--head",
                "--block",
                f"--port={self.port}",
                "--node-ip-address=127.0.0.1",
                "--num-cpus=2",
                "--include-dashboard=false",
                f"--dashboard-port={free_port()}",
                f"--dashboard-agent-listen-port={free_port()}",
                f"--temp-dir={self.root}",
                "--disable-usage-stats",
            ],
            stdout=self._log,
            stderr=subprocess.STDOUT,
            env=self.env,
            start_new_session=True,
        )
        wait_for(
            lambda: self.proc.poll() is not None or "Ray runtime started" in self.log.read_text(errors="replace"),
            timeout,
            interval=0.3,
            what="the Ray head to start",
        )
        if self.proc.poll() is not None:
            raise RuntimeError(f"ray start exited with {self.proc.returncode}: {self.log.read_text()[-3000:]}")
        return self

    def stop(self) -> None:
        try:
            started = psutil.Process(self.proc.pid).children(recursive=True)  # the node's processes and its workers
        except psutil.NoSuchProcess:
            started = []
        self.proc.send_signal(signal.SIGTERM)  # `ray start --block` drains the node and stops what it started
        try:
            self.proc.wait(60)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(10)
        for p in started:
            try:
                p.wait(10)
            except psutil.TimeoutExpired:
                p.kill()
            except psutil.NoSuchProcess:
                pass
        self._log.close()


def ray_node_listed(health: dict) -> bool:
    """A `sanex serve --executor ray` is up once /health lists a live Ray node (whose pid is None:
    a node is not one process, so the default wait for every worker's pid does not fit)."""
    return health["executor"] == "ray" and any(
        w["alive"] and w["name"].startswith("ray-node:") for w in health["workers"]
    )


@pytest.fixture(scope="module")
def ray_head():
    root = Path(tempfile.mkdtemp(prefix="sxray-", dir="/tmp"))  # short: Ray's socket paths must fit 107 bytes
    head = RayHead(root)
    try:
        yield head.start()
    finally:
        if head.proc is not None:
            head.stop()
        shutil.rmtree(root, ignore_errors=True)


@pytest.fixture(scope="module")
def server(ray_head, serve):
    s = serve(
        workers=2,
        env=ray_head.env,
        extra_args=["--executor", "ray", "--ray-address", ray_head.address],
        ready=ray_node_listed,
        timeout=90.0,
    )
    yield s
    code = s.stop()
    assert code in (0, -signal.SIGTERM), s.log.read_text()[-3000:]  # a clean shutdown, Ray and all


def test_health_shows_the_ray_node(client):
    health = client.get("/health").json()
    assert health["executor"] == "ray"
    nodes = [w for w in health["workers"] if w["name"].startswith("ray-node:")]
    assert len(nodes) == 1 and nodes[0]["alive"] and "2 CPU" in nodes[0]["name"]


def test_an_experiment_on_ray_computes_what_the_local_pool_computes(client):
    body = {"name": "on-ray", "variants": ["baseline", "pca"], "seeds": [0, 1], "config": SMALL}
    exp = client.post("/experiments", json=body)
    assert exp.status_code == 201, exp.text
    exp = wait_experiment(client, exp.json()["id"])
    assert exp["status"] == "succeeded" and exp["episodes_done"] == exp["episodes_total"] == 12
    for run in exp["runs"]:
        detail = client.get(f"/runs/{run['id']}").json()
        assert detail["status"] == "succeeded" and detail["attempts"] == 1
        worker = detail["attempt_history"][0]["worker"]
        assert worker.rpartition(":")[2].isdigit(), worker  # host:pid of the Ray worker process that ran it
        assert served_pairs(client, run["id"]).equals(reference_pairs(run["variant"], SMALL, run["seed"]))


def test_cancel_stops_a_running_ray_job_and_keeps_what_it_stored(client):
    config = {"episodes": 200, "steps_per_episode": 10}
    exp = client.post(
        "/experiments", json={"name": "ray-cancel", "variants": ["baseline"], "seeds": [0], "config": config}
    ).json()
    run_id = exp["runs"][0]["id"]
    running = wait_for(
        lambda: (r := client.get(f"/runs/{run_id}").json())["status"] == "running" and r["episodes_done"] >= 1 and r,
        what="a stored episode",
    )
    stopped = client.post(f"/runs/{run_id}/cancel").json()
    assert stopped["cancel_requested"]
    exp = wait_experiment(client, exp["id"])
    run = client.get(f"/runs/{run_id}").json()
    assert exp["status"] == "cancelled" and run["status"] == "cancelled" and run["partial"]
    assert running["episodes_done"] <= stopped["episodes_done"]
    assert 1 <= run["episodes_done"] <= stopped["episodes_done"] + 1  # at most the episode in flight
    assert len(client.get(f"/runs/{run_id}/pairs", params={"format": "json"}).json()) == run["episodes_done"] * 10
    # the task is gone: no job of this run is listed any more
    assert not [w for w in client.get("/health").json()["workers"] if w["run_id"] == run_id]


def test_a_ray_worker_killed_mid_run_is_requeued_and_the_run_resumes_bit_identically(client):
    config = {"episodes": 10, "steps_per_episode": 8}
    exp = client.post(
        "/experiments", json={"name": "ray-kill", "variants": ["pca"], "seeds": [2], "config": config}
    ).json()
    run_id = exp["runs"][0]["id"]
    wait_for(lambda: client.get(f"/runs/{run_id}").json()["episodes_done"] >= 2, what="two stored episodes")
    worker = next(w for w in client.get("/health").json()["workers"] if w["run_id"] == run_id)
    assert worker["pid"] and psutil.Process(worker["pid"]).name().startswith("ray::")  # the Ray worker process
    os.kill(worker["pid"], signal.SIGKILL)
    exp = wait_experiment(client, exp["id"])
    run = client.get(f"/runs/{run_id}").json()
    assert run["status"] == "succeeded" and run["attempts"] == 2
    history = run["attempt_history"]
    assert history[0]["outcome"] == "lost" and "WorkerCrashedError" in history[0]["error"], history[0]
    assert history[1]["first_episode"] >= 2  # resumed from the stored checkpoint, not restarted
    assert served_pairs(client, run_id).equals(reference_pairs("pca", config, 2))


DRIVE = """
import sys
from engine.config import ExperimentConfig
from workers.executors import Episode
from workers.ray_executor import RayExecutor
from engine.runner import JobSpec

executor = RayExecutor(sys.argv[1], 1)
executor.start()
config = ExperimentConfig(episodes=50, steps_per_episode=2)
for variant, stop_after in (("no-such-variant", None), ("baseline", 2)):
    handle, episodes = executor.submit(JobSpec("r-" + variant, variant, config), None), 0
    while (event := handle.next_event(1.0)) is None or isinstance(event, Episode):
        if event is not None:
            episodes += 1
            handle.reply(episodes < stop_after)
    print(variant, type(event).__name__, getattr(event, "stopped", None), getattr(event, "lost", None), episodes,
          repr(getattr(event, "error", ""))[:2000], flush=True)
executor.shutdown()
"""


def test_the_executor_reports_a_job_that_raised_as_not_lost_and_a_stop_as_stopped(ray_head):
    """RayExecutor driven directly (no service): a job raising in the task is Failed(lost=False) with the
    remote traceback; reply(go_on=False) cancels the task and ends it as Finished(stopped=True)."""
    proc = subprocess.run(
        [sys.executable, "-c", DRIVE, ray_head.address],
        capture_output=True,
        text=True,
        env=ray_head.env,
        timeout=120,
        cwd=Path(__file__).resolve().parent.parent,
    )
    lines = [line for line in proc.stdout.splitlines() if line.startswith(("no-such-variant ", "baseline "))]
    assert proc.returncode == 0 and len(lines) == 2, proc.stdout[-2000:] + proc.stderr[-3000:]
    failed, stopped = lines
    assert failed.startswith("no-such-variant Failed None False 0 ") and "ValueError: unknown variant" in failed
    assert stopped.startswith("baseline Finished True None 2 ")


@pytest.mark.parametrize("address, reason", [(None, "Connection refused"), ("ray://127.0.0.1:10001", "Ray Client")])
def test_an_unreachable_ray_cluster_stops_the_service_from_starting(tmp_path, address, reason):
    address = address or f"127.0.0.1:{free_port()}"  # nothing listens there
    started = time.monotonic()
    proc = subprocess.run(
        [
            SANEX,
            "serve",
            "--port",
            str(free_port()),
            "--data-dir",
            str(tmp_path),
            "--workers",
            "1",
            "--executor",
            "ray",
            "--ray-address",
            address,
        ],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode != 0
    assert f"cannot reach the Ray cluster at {address}" in proc.stderr + proc.stdout and reason in proc.stderr
    assert time.monotonic() - started < 30
