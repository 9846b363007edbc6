"""`sanex worker`: standalone worker processes that take jobs over HTTP (compose replicas)."""

from __future__ import annotations

import os
import signal
import subprocess

import pyarrow as pa
import pytest

from engine.config import ExperimentConfig
from engine.runner import JobSpec, run_job
from tests.helpers.pairs import reference_pairs
from tests.helpers.server import SANEX, served_pairs, wait_experiment, wait_for
from workers.protocol import EpisodeUpload, arrow_to_b64

pytestmark = pytest.mark.slow  # a service and its workers per test, jobs run to the end


def start_worker(url: str, log) -> subprocess.Popen:
    return subprocess.Popen([SANEX, "worker", "--url", url], stdout=log, stderr=subprocess.STDOUT)


@pytest.fixture
def server(serve, tmp_path):
    s = serve(tmp_path, workers=0, env={"SANEX_LEASE_SECONDS": "4"})
    yield s
    s.stop()


def test_standalone_workers_run_jobs_and_a_killed_one_is_replaced(server, tmp_path):
    config = {"episodes": 5, "steps_per_episode": 6}
    log = open(tmp_path / "workers.log", "ab")
    first = start_worker(server.url, log)
    try:
        with server.client() as c:
            exp = c.post(
                "/experiments", json={"variants": ["autoencoder", "uniform"], "seeds": [3], "config": config}
            ).json()
            runs = {r["variant"]: r["id"] for r in exp["runs"]}
            run_id = runs["autoencoder"]
            wait_for(
                lambda: c.get(f"/runs/{run_id}").json()["episodes_done"] >= 2, what="progress on a standalone worker"
            )
            assert c.get(f"/runs/{run_id}").json()["worker"].endswith(f":{first.pid}")
            os.kill(first.pid, signal.SIGKILL)
            first.wait(10)
            second = start_worker(server.url, log)
            try:
                exp = wait_experiment(c, exp["id"], timeout=240)
                assert exp["status"] == "succeeded"
                run = c.get(f"/runs/{run_id}").json()
                assert run["attempt_history"][0]["outcome"] == "lost" and "lease" in run["attempt_history"][0]["error"]
                assert run["attempt_history"][-1]["first_episode"] >= 2
                for variant, rid in runs.items():
                    assert served_pairs(c, rid).equals(reference_pairs(variant, config, 3))
            finally:
                second.send_signal(signal.SIGTERM)
                second.wait(30)
    finally:
        if first.poll() is None:
            first.kill()
        log.close()


def test_an_upload_that_is_not_an_episode_of_the_run_is_refused(server):
    with server.client() as c:
        exp = c.post(
            "/experiments",
            json={"variants": ["baseline"], "seeds": [0], "config": {"episodes": 1, "steps_per_episode": 2}},
        ).json()
        run_id = exp["runs"][0]["id"]
        claim = c.post("/worker/claim", json={"worker": "test"}).json()
        assert claim["run_id"] == run_id and claim["attempt"] == 1 and claim["next_episode"] == 0
        bad = {"attempt": 1, "episode": 0, "pairs": "not base64!", "control_steps": "", "checkpoint": ""}
        response = c.post(f"/worker/runs/{run_id}/episodes", json=bad)
        assert response.status_code == 422 and response.json()["detail"][0]["loc"] == ["body", "pairs"]
        (episode,) = run_job(JobSpec(run_id, "baseline", ExperimentConfig(episodes=1, steps_per_episode=2)))
        upload = EpisodeUpload.of(1, episode).model_dump(mode="json")
        for field in ("pairs", "control_steps"):
            table = getattr(episode, field)
            n = table.num_rows
            for column, value in (("run_id", pa.array(["run_other"] * n)), ("episode", pa.array([1] * n, pa.int32()))):
                other = table.set_column(table.schema.get_field_index(column), column, value)
                response = c.post(f"/worker/runs/{run_id}/episodes", json={**upload, field: arrow_to_b64(other)})
                assert response.status_code == 422 and response.json()["detail"][0]["loc"] == ["body", field]
                assert "another run or episode" in response.json()["detail"][0]["msg"]
        stale = c.post(f"/worker/runs/{run_id}/heartbeat", json={"attempt": 7})
        assert stale.status_code == 409
        assert c.get(f"/runs/{run_id}").json()["episodes_done"] == 0
        assert c.post("/worker/claim", json={"worker": "test"}).status_code == 204  # nothing else queued
        stored = c.post(f"/worker/runs/{run_id}/episodes", json=upload)  # the episode as it is
        assert stored.status_code == 200 and c.get(f"/runs/{run_id}").json()["episodes_done"] == 1
