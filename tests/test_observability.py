"""GET /metrics in Prometheus' format and `sanex serve --log-format json`, on a real service
with real worker processes."""

from __future__ import annotations

import json

import pytest
from prometheus_client.parser import text_string_to_metric_families

from tests.helpers.server import wait_experiment

SMALL = {"variants": ["baseline", "uniform"], "seeds": [0], "config": {"episodes": 3, "steps_per_episode": 2}}


@pytest.fixture(scope="module")
def server(serve):
    return serve(workers=2, extra_args=["--log-format", "json"])


def scrape(client) -> dict[str, dict[tuple, float]]:
    """Each sample's value by name and labels."""
    response = client.get("/metrics")
    assert response.status_code == 200 and response.headers["content-type"].startswith("text/plain")
    samples: dict[str, dict[tuple, float]] = {}
    for family in text_string_to_metric_families(response.text):
        for sample in family.samples:
            samples.setdefault(sample.name, {})[tuple(sorted(sample.labels.items()))] = sample.value
    return samples


def test_metrics_count_runs_episodes_workers_and_requests(server, client):
    before = scrape(client)
    assert before["sanex_worker_processes_alive"][()] == 2
    exp = client.post("/experiments", json=SMALL).json()
    assert wait_experiment(client, exp["id"])["status"] == "succeeded"
    client.get(f"/experiments/{exp['id']}")
    after = scrape(client)
    runs = after["sanex_runs"]
    assert runs[(("status", "succeeded"),)] == before["sanex_runs"][(("status", "succeeded"),)] + 2
    assert runs[(("status", "queued"),)] == after["sanex_queue_depth"][()] == 0
    assert set(dict(k)["status"] for k in runs) == {"queued", "running", "succeeded", "failed", "cancelled"}
    stored = sum(len(client.get(f"/runs/{r['id']}/episodes").json()) for r in client.get("/runs").json())
    assert after["sanex_episodes_stored"][()] == stored == 6
    assert after["sanex_episode_duration_seconds_count"][()] == stored
    assert after["sanex_episode_duration_seconds_bucket"][(("le", "+Inf"),)] == stored
    assert after["sanex_episode_duration_seconds_sum"][()] > 0
    buckets = sorted((float(dict(k)["le"]), v) for k, v in after["sanex_episode_duration_seconds_bucket"].items())
    assert [v for _, v in buckets] == sorted(v for _, v in buckets)  # cumulative
    by_route = after["sanex_request_duration_seconds_count"]
    labels = (("method", "GET"), ("route", "/experiments/{experiment_id}"), ("status", "200"))
    assert by_route[labels] >= 1  # the route's template, never an id
    assert not any(exp["id"] in dict(k)["route"] for k in by_route)
    posted = (("method", "POST"), ("route", "/experiments"), ("status", "201"))
    assert by_route[posted] == 1


def test_the_json_log_has_one_object_per_line_with_the_access_log(server, client):
    client.get("/health")
    lines = [line for line in server.log.read_text().splitlines() if line.startswith("{")]
    entries = [json.loads(line) for line in lines]
    assert entries and all({"time", "level", "logger", "message"} <= e.keys() for e in entries)
    assert any(e["logger"] == "uvicorn.access" and "/health" in e["message"] for e in entries)
    assert any(e["logger"] == "sanex.serve" and "serving on" in e["message"] for e in entries)
    assert any(e["logger"] == "uvicorn.error" and "startup complete" in e["message"] for e in entries)
