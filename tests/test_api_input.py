"""Bad input against a real `sanex serve`: 422 naming the field, 404 for unknown ids, nothing
written; and a property-based fuzz of the whole OpenAPI document (schemathesis)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import httpx
import pytest

from engine.variants import DEAREST_FIRST, VARIANTS

CAP = 2000  # decision steps per experiment on this server


@pytest.fixture(scope="module")
def server(serve):
    # No embedded workers: what is accepted stays queued, so the fuzz never waits on a job.
    return serve(workers=0, env={"SANEX_MAX_DECISION_STEPS": str(CAP)})


def count(client: httpx.Client) -> tuple[int, int]:
    return len(client.get("/experiments", params={"limit": 1000}).json()), len(client.get("/runs").json())


GOOD = {"variants": ["baseline"], "seeds": [0], "config": {"episodes": 2, "steps_per_episode": 2}}


@pytest.mark.parametrize(
    "body, loc",
    [
        ({**GOOD, "variants": ["baseline", "nope"]}, ["body", "variants", 1]),
        ({**GOOD, "variants": []}, ["body", "variants"]),
        ({**GOOD, "variants": ["pca", "pca"]}, ["body", "variants"]),
        ({**GOOD, "seeds": [-1]}, ["body", "seeds", 0]),
        ({**GOOD, "seeds": [True]}, ["body", "seeds", 0]),
        ({**GOOD, "config": {"episodes": 0}}, ["body", "config", "episodes"]),
        ({**GOOD, "config": {"steps_per_episode": -5}}, ["body", "config", "steps_per_episode"]),
        ({**GOOD, "config": {"velocity_limit_deg_s": 0}}, ["body", "config", "velocity_limit_deg_s"]),
        ({**GOOD, "config": {"kde_bandwidth": "1e999"}}, ["body", "config", "kde_bandwidth"]),
        ({**GOOD, "config": {"no_such_field": 1}}, ["body", "config", "no_such_field"]),
        ({**GOOD, "config": {"seed": True}}, ["body", "config", "seed"]),
        ({**GOOD, "config": {"seed": 3}}, ["body", "config", "seed"]),
        ({**GOOD, "config": {"cma_popsize": True}}, ["body", "config", "cma_popsize"]),
        ({**GOOD, "config": {"noise_beta": 3.5}}, ["body", "config", "noise_beta"]),
        ({**GOOD, "config": {"noise_beta": -0.1}}, ["body", "config", "noise_beta"]),
        ({**GOOD, "config": {"noise_beta": "pink"}}, ["body", "config", "noise_beta"]),
        ({**GOOD, "config": {"ou_theta": "fast"}}, ["body", "config", "ou_theta"]),
        ({**GOOD, "config": {"ou_theta": 0}}, ["body", "config", "ou_theta"]),
        ({**GOOD, "config": {"ou_dt": True}}, ["body", "config", "ou_dt"]),
        ({**GOOD, "config": {"ou_dt": [1.0]}}, ["body", "config", "ou_dt"]),
        (
            {**GOOD, "config": {"initial_joint_positions": [0, 3, 0, 0, 0, 0, 0]}},
            ["body", "config", "initial_joint_positions", 1],
        ),
        ({**GOOD, "unknown": 1}, ["body", "unknown"]),
        ({"seeds": [0]}, ["body", "variants"]),
        (
            {**GOOD, "seeds": list(range(10)), "config": {"episodes": 20, "steps_per_episode": 20}},
            ["body", "config", "episodes"],
        ),
    ],
)
def test_bad_experiments_are_refused_naming_the_field_and_nothing_is_written(client, body, loc):
    before = count(client)
    text = json.dumps(body).replace('"1e999"', "1e999")  # a non-finite number, as JSON can carry it
    response = client.post("/experiments", content=text, headers={"content-type": "application/json"})
    assert response.status_code == 422, response.text
    assert loc in [item["loc"] for item in response.json()["detail"]], response.json()
    assert count(client) == before


def test_one_experiment_takes_every_variant_queued_dearest_first(client):
    response = client.post("/experiments", json={**GOOD, "name": "every variant", "variants": list(VARIANTS)})
    assert response.status_code == 201, response.text
    assert [run["variant"] for run in response.json()["runs"]] == list(DEAREST_FIRST)


@pytest.mark.parametrize("content", [b"{not json", b"\xff\xfe\x00garbage", b"[]", b'"text"', b""])
def test_a_malformed_body_is_a_422(client, content):
    before = count(client)
    response = client.post("/experiments", content=content, headers={"content-type": "application/json"})
    assert response.status_code == 422 and response.json()["detail"][0]["loc"][0] == "body"
    assert count(client) == before


@pytest.mark.parametrize(
    "method, path",
    [
        ("GET", "/runs/run_nope"),
        ("GET", "/experiments/exp_nope"),
        ("POST", "/runs/run_nope/cancel"),
        ("POST", "/experiments/exp_nope/cancel"),
        ("GET", "/runs/run_nope/pairs"),
        ("GET", "/runs/run_nope/control_steps"),
        ("GET", "/runs/run_nope/events"),
        ("GET", "/runs/run_nope/episodes"),
    ],
)
def test_unknown_ids_are_404(client, method, path):
    response = client.request(method, path)
    assert response.status_code == 404 and "nope" in response.json()["detail"]


@pytest.mark.parametrize("rows", ["pairs", "control_steps"])
def test_bad_pairs_queries_are_422(client, rows):
    run_id = client.post("/experiments", json={**GOOD, "name": "pairs-query"}).json()["runs"][0]["id"]
    for params, field in [
        ({"format": "xml"}, "format"),
        ({"episode_from": -1}, "episode_from"),
        ({"episode_from": 3, "episode_to": 1}, "episode_to"),
        ({"episode_to": "x"}, "episode_to"),
    ]:
        response = client.get(f"/runs/{run_id}/{rows}", params=params)
        assert response.status_code == 422 and field in str(response.json()["detail"]), (params, response.text)


def test_the_service_binds_to_loopback_by_default():
    from service.settings import Settings

    assert Settings().host == "127.0.0.1"


def test_booleans_are_not_integers_in_query_parameters(client):
    assert client.get("/experiments", params={"limit": "true"}).status_code == 422


@pytest.mark.parametrize(
    "route, body, field",
    [
        ("heartbeat", {"attempt": True}, "attempt"),
        ("finish", {"attempt": True, "outcome": "succeeded"}, "attempt"),
        ("episodes", {"attempt": 1, "episode": False, "pairs": "", "control_steps": "", "checkpoint": ""}, "episode"),
        (
            "episodes",
            {
                "attempt": 1,
                "episode": 0,
                "pairs": "",
                "control_steps": "",
                "checkpoint": "",
                "timings": {"physics_s": True},
            },
            "physics_s",
        ),
    ],
)
def test_booleans_are_not_numbers_in_a_workers_requests(client, route, body, field):
    """Found by schemathesis: a heartbeat with "attempt": true was taken for attempt 1."""
    exp = client.post("/experiments", json={**GOOD, "name": f"strict {route} {field}"}).json()
    run_id = exp["runs"][0]["id"]
    response = client.post(f"/worker/runs/{run_id}/{route}", json=body)
    assert response.status_code == 422, response.text
    assert field in response.json()["detail"][0]["loc"]
    assert client.get(f"/runs/{run_id}").json()["status"] == "queued"  # nothing changed


@pytest.mark.slow
def test_schemathesis_finds_no_server_error_and_no_response_contradicting_the_schema(server):
    """Every check but positive_data_acceptance: this server's cap on experiment size (and the
    uniqueness of an idempotent submission) refuse some schema-valid bodies by design."""
    cli = Path(sys.executable).with_name("schemathesis")
    proc = subprocess.run(
        [
            str(cli),
            "run",
            f"{server.url}/openapi.json",
            "--checks",
            "all",
            "--exclude-checks",
            "positive_data_acceptance",
            "-n",
            "30",
            "--seed",
            "1",
            "--request-timeout",
            "20",
        ],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stdout[-6000:]
    assert "passed" in proc.stdout and " 5xx" not in proc.stdout
    assert " 500 " not in server.log.read_text()


@pytest.mark.parametrize(
    "path",
    [
        "/runs/{run}/recording.rrd",
        "/runs/{run}/metrics",
        "/runs/{run}/control_steps",
        "/experiments/{exp}/report",
        "/experiments/{exp}/recording.rrd",
        "/experiments/{exp}/figures/end_effector.png",
    ],
)
def test_results_of_a_run_with_no_stored_episode_are_409(client, path):
    exp = client.post("/experiments", json={**GOOD, "name": "nothing stored"}).json()
    response = client.get(path.format(run=exp["runs"][0]["id"], exp=exp["id"]))
    assert response.status_code == 409 and "no" in response.json()["detail"]


def test_a_queued_run_is_cancelled_at_once_and_stays_cancelled(client):
    exp = client.post("/experiments", json={**GOOD, "name": "cancel queued", "seeds": [0, 1]}).json()
    first, second = (r["id"] for r in exp["runs"])
    run = client.post(f"/runs/{first}/cancel").json()
    assert run["status"] == "cancelled" and not run["partial"] and run["finished_at"]
    result = client.post(f"/experiments/{exp['id']}/cancel").json()
    assert result == {"cancelled": [second], "stopping": []}
    assert client.get(f"/experiments/{exp['id']}").json()["status"] == "cancelled"
    assert client.post(f"/runs/{first}/cancel").json()["status"] == "cancelled"
