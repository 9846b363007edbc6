"""Bad input against a real `sanex serve`: 422 naming the field, 404 for unknown ids, nothing
written; and a property-based fuzz of the whole OpenAPI document (schemathesis)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import httpx
import pytest

from engine.variants import VARIANTS, dearest_first
from tests.helpers.server import stored_counts

CAP = 2000  # decision steps per experiment on this server


@pytest.fixture(scope="module")
def server(serve):
    # No embedded workers: what is accepted stays queued, so the fuzz never waits on a job.
    return serve(workers=0, env={"SANEX_MAX_DECISION_STEPS": str(CAP)})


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
        # Strict: a string is never a number, a number never a boolean, in the body and its config.
        ({**GOOD, "config": {"episodes": "3"}}, ["body", "config", "episodes"]),
        ({**GOOD, "config": {"episodes": 2.5}}, ["body", "config", "episodes"]),
        ({**GOOD, "config": {"kde_bandwidth": "0.5"}}, ["body", "config", "kde_bandwidth"]),
        ({**GOOD, "config": {"standardize": 1}}, ["body", "config", "standardize"]),
        ({**GOOD, "config": {"standardize": "true"}}, ["body", "config", "standardize"]),
        ({**GOOD, "config": {"search": 1}}, ["body", "config", "search"]),
        (
            {**GOOD, "config": {"initial_joint_positions": [0, "0.1", 0, 0, 0, 0, 0]}},
            ["body", "config", "initial_joint_positions", 1],
        ),
        ({**GOOD, "seeds": ["1"]}, ["body", "seeds", 0]),
        ({**GOOD, "seeds": [1.5]}, ["body", "seeds", 0]),
        ({**GOOD, "name": 5}, ["body", "name"]),
        ({**GOOD, "force": 1}, ["body", "force"]),
        ({**GOOD, "force": "true"}, ["body", "force"]),
        ({**GOOD, "force": None}, ["body", "force"]),
        (
            {**GOOD, "seeds": list(range(10)), "config": {"episodes": 20, "steps_per_episode": 20}},
            ["body", "config", "episodes"],
        ),
    ],
)
def test_bad_experiments_are_refused_naming_the_field_and_nothing_is_written(client, body, loc):
    before = stored_counts(client)
    text = json.dumps(body).replace('"1e999"', "1e999")  # a non-finite number, as JSON can carry it
    response = client.post("/experiments", content=text, headers={"content-type": "application/json"})
    assert response.status_code == 422, response.text
    assert loc in [item["loc"] for item in response.json()["detail"]], response.json()
    assert stored_counts(client) == before


def test_one_experiment_takes_every_variant_queued_dearest_first(client):
    response = client.post("/experiments", json={**GOOD, "name": "every variant", "variants": list(VARIANTS)})
    assert response.status_code == 201, response.text
    assert [run["variant"] for run in response.json()["runs"]] == dearest_first(VARIANTS)


def test_strict_bodies_take_what_json_can_say(client):
    """Arrays for the joint positions' tuple, strings for the choices, integers for decimals and
    integral numbers for integers (JSON Schema's reading of 2.0)."""
    positions = [0, 0.5, 0, -0.25, 0, 0, 1]
    config = {
        "initial_joint_positions": positions,
        "search": "lean",
        "kde_bandwidth": 1,
        "standardize": True,
        "episodes": 2.0,
    }
    body = {**GOOD, "name": "strict but json", "config": {**GOOD["config"], **config}, "force": True}
    response = client.post("/experiments", json=body)
    assert response.status_code == 201, response.text
    stored = response.json()["runs"][0]["config"]
    assert stored["initial_joint_positions"] == positions and stored["search"] == "lean"
    assert stored["kde_bandwidth"] == 1.0 and stored["standardize"] is True
    assert stored["episodes"] == 2 and isinstance(stored["episodes"], int)


@pytest.mark.parametrize(
    "path, params, name",
    [
        ("/runs", {"statu": "queued"}, "statu"),
        ("/runs", {"status": "queued", "limt": 1}, "limt"),
        ("/experiments", {"tags": "x"}, "tags"),
        ("/experiments/exp_nope", {"verbose": 1}, "verbose"),
        ("/runs/run_nope/pairs", {"episode": 1}, "episode"),
        ("/health", {"x": ""}, "x"),
        ("/", {"stauts": "running"}, "stauts"),
    ],
)
def test_an_unknown_query_parameter_is_a_422_naming_it(client, path, params, name):
    response = client.get(path, params=params)
    assert response.status_code == 422, response.text
    assert [item["loc"] for item in response.json()["detail"]] == [["query", name]]


@pytest.mark.parametrize("content", [b"{not json", b"\xff\xfe\x00garbage", b"[]", b'"text"', b""])
def test_a_malformed_body_is_a_422(client, content):
    before = stored_counts(client)
    response = client.post("/experiments", content=content, headers={"content-type": "application/json"})
    assert response.status_code == 422 and response.json()["detail"][0]["loc"][0] == "body"
    assert stored_counts(client) == before


@pytest.mark.parametrize(
    "method, path",
    [
        ("GET", "/runs/run_nope"),
        ("GET", "/experiments/exp_nope"),
        ("POST", "/runs/run_nope/cancel"),
        ("POST", "/experiments/exp_nope/cancel"),
        ("GET", "/runs/run_nope/pairs"),
        ("GET", "/runs/run_nope/control_steps"),
        ("GET", "/runs/run_nope/dataset?format=hf"),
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
    from service.api.settings import Settings

    assert Settings().host == "127.0.0.1"


def test_booleans_are_not_integers_in_query_parameters(client):
    assert client.get("/experiments", params={"limit": "true"}).status_code == 422


def test_an_integral_number_is_an_attempt_number(client):
    """Found by schemathesis: {"attempt": 20841.0} is an integer to JSON Schema."""
    run_id = client.post("/experiments", json={**GOOD, "name": "integral attempt"}).json()["runs"][0]["id"]
    response = client.post(f"/worker/runs/{run_id}/heartbeat", json={"attempt": 2.0})
    assert response.status_code == 409, response.text  # read as attempt 2: not the running attempt
    response = client.post(f"/worker/runs/{run_id}/heartbeat", json={"attempt": 2.5})
    assert response.status_code == 422 and response.json()["detail"][0]["loc"] == ["body", "attempt"]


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
    """Every check, positive and negative data; tests/schemathesis.toml names the three operations
    whose schema-valid requests may still be refused by rules JSON Schema cannot state."""
    cli = Path(sys.executable).with_name("schemathesis")
    proc = subprocess.run(
        [
            str(cli),
            "--config-file",
            str(Path(__file__).with_name("schemathesis.toml")),
            "run",
            f"{server.url}/openapi.json",
            "--checks",
            "all",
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
        "/runs/{run}/dataset?format=minari",
        "/experiments/{exp}/report",
        "/experiments/{exp}/recording.rrd",
        "/experiments/{exp}/figures/end_effector.png",
        "/experiments/{exp}/figures/end_effector.svg",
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


def test_cancelling_what_has_ended_is_a_409_naming_its_status(client):
    exp = client.post("/experiments", json={**GOOD, "name": "cancel ended"}).json()
    run_id = exp["runs"][0]["id"]
    assert client.post(f"/runs/{run_id}/cancel").json()["status"] == "cancelled"
    for path in (f"/runs/{run_id}/cancel", f"/experiments/{exp['id']}/cancel"):
        response = client.post(path)
        assert response.status_code == 409 and "ended: cancelled" in response.json()["detail"], response.text
    assert client.get(f"/runs/{run_id}").json()["status"] == "cancelled"


# -- organising experiments: tags and notes, filters and pages, delete ---------------------------------
def submit(client: httpx.Client, name: str, seeds: list[int] = [0], variants: list[str] = ["baseline"]) -> dict:  # noqa: B006
    response = client.post(
        "/experiments", json={**GOOD, "name": name, "seeds": seeds, "variants": variants, "force": True}
    )
    assert response.status_code == 201, response.text
    return response.json()


def test_tags_and_notes_are_set_apart_or_together_and_listed(client):
    exp = submit(client, "tagged")
    assert (exp["tags"], exp["notes"]) == ([], "")
    url = f"/experiments/{exp['id']}"
    assert client.patch(url, json={"tags": ["a", "b c"]}).json()["tags"] == ["a", "b c"]
    both = client.patch(url, json={"notes": "why we ran it"}).json()
    assert (both["tags"], both["notes"]) == (["a", "b c"], "why we ran it")
    assert client.patch(url, json={"tags": []}).json()["tags"] == []
    assert client.get(url).json()["notes"] == "why we ran it"
    assert client.patch("/experiments/exp_nope", json={"tags": ["a"]}).status_code == 404


@pytest.mark.parametrize(
    "body, loc",
    [
        ({"tags": "a"}, ["body", "tags"]),
        ({"tags": ["a", "a"]}, ["body", "tags"]),
        ({"tags": [""]}, ["body", "tags", 0]),
        ({"tags": ["x" * 41]}, ["body", "tags", 0]),
        ({"tags": [f"t{i}" for i in range(21)]}, ["body", "tags"]),
        ({"tags": [1]}, ["body", "tags", 0]),
        ({"tags": None}, ["body", "tags"]),
        ({"notes": 3}, ["body", "notes"]),
        ({"notes": "n" * 10_001}, ["body", "notes"]),
        ({"tags": ["ok"], "colour": "red"}, ["body", "colour"]),
    ],
)
def test_bad_tags_and_notes_are_refused_naming_the_field_and_nothing_is_written(client, body, loc):
    exp = submit(client, f"bad patch {loc}")
    url = f"/experiments/{exp['id']}"
    client.patch(url, json={"tags": ["before"], "notes": "before"})
    response = client.patch(url, json=body)
    assert response.status_code == 422, response.text
    assert loc in [item["loc"] for item in response.json()["detail"]], response.json()
    after = client.get(url).json()
    assert (after["tags"], after["notes"]) == (["before"], "before")


def test_experiments_and_runs_are_filtered_and_paged_with_their_total(client):
    tag = "filters-and-pages"
    made = [submit(client, f"Filter {i}", seeds=[0, 1], variants=["baseline", "uniform"]) for i in range(3)]
    for exp in made:
        client.patch(f"/experiments/{exp['id']}", json={"tags": [tag]})
    client.post(f"/experiments/{made[0]['id']}/cancel")

    def listed(path, **params):
        response = client.get(path, params=params)
        assert response.status_code == 200, response.text
        return response.json(), int(response.headers["X-Total-Count"])

    newest_first = [e["id"] for e in reversed(made)]
    assert [e["id"] for e in listed("/experiments", tag=tag)[0]] == newest_first
    page, total = listed("/experiments", tag=tag, limit=1, offset=1)
    assert [e["id"] for e in page] == newest_first[1:2] and total == 3
    assert listed("/experiments", tag=tag, offset=3) == ([], 3)
    assert [e["id"] for e in listed("/experiments", tag=tag, status="cancelled")[0]] == [made[0]["id"]]
    assert listed("/experiments", tag=tag, status="queued")[1] == 2
    assert [e["id"] for e in listed("/experiments", name="filter 2")[0]] == [made[2]["id"]]  # any case

    exp_id = made[1]["id"]
    runs, total = listed("/runs", experiment_id=exp_id)
    assert total == 4 and [r["id"] for r in runs] == [r["id"] for r in made[1]["runs"]]
    picked, total = listed("/runs", experiment_id=exp_id, variant="uniform", seed=1)
    assert total == 1 and (picked[0]["variant"], picked[0]["seed"]) == ("uniform", 1)
    page, total = listed("/runs", experiment_id=exp_id, limit=2, offset=1)
    assert total == 4 and [r["id"] for r in page] == [r["id"] for r in runs[1:3]]
    assert listed("/runs", experiment_id=made[0]["id"], status="cancelled")[1] == 4
    assert listed("/runs", experiment_id=exp_id, status="cancelled")[1] == 0


def test_a_list_of_runs_is_paged_by_default_as_experiments_are(client):
    many = submit(client, "Many runs", seeds=list(range(101)))
    response = client.get("/runs", params={"experiment_id": many["id"]})
    assert response.status_code == 200 and int(response.headers["X-Total-Count"]) == 101
    assert [r["id"] for r in response.json()] == [r["id"] for r in many["runs"][:100]]


@pytest.mark.parametrize(
    "path, params, field",
    [
        ("/experiments", {"limit": 0}, "limit"),
        ("/experiments", {"limit": 1001}, "limit"),
        ("/experiments", {"offset": -1}, "offset"),
        ("/experiments", {"status": "done"}, "status"),
        ("/experiments", {"tag": ""}, "tag"),
        ("/runs", {"limit": 10_001}, "limit"),
        ("/runs", {"seed": -1}, "seed"),
        ("/runs", {"seed": "x"}, "seed"),
        ("/runs", {"variant": "nope"}, "variant"),
        ("/runs", {"status": "true"}, "status"),
        # Strict: an integer is written in decimal digits.
        ("/runs", {"seed": "1.0"}, "seed"),
        ("/runs", {"seed": "true"}, "seed"),
        ("/experiments", {"limit": "1_0"}, "limit"),
        ("/experiments", {"offset": " 1"}, "offset"),
        ("/experiments", {"limit": "+5"}, "limit"),
    ],
)
def test_bad_filters_and_pages_are_422_naming_the_parameter(client, path, params, field):
    response = client.get(path, params=params)
    assert response.status_code == 422 and ["query", field] in [i["loc"] for i in response.json()["detail"]]


def test_an_experiment_is_deleted_once_ended_and_only_it(client):
    gone, kept = submit(client, "to delete", seeds=[0, 1]), submit(client, "to keep")
    before = stored_counts(client)
    response = client.delete(f"/experiments/{gone['id']}")
    assert response.status_code == 409 and "2 queued" in response.json()["detail"], response.text
    assert stored_counts(client) == before  # nothing removed
    client.post(f"/experiments/{gone['id']}/cancel")
    assert client.delete(f"/experiments/{gone['id']}").status_code == 204
    assert stored_counts(client) == (before[0] - 1, before[1] - 2)
    for path in (f"/experiments/{gone['id']}", f"/runs/{gone['runs'][0]['id']}", f"/experiments/{gone['id']}/events"):
        assert client.get(path).status_code == 404, path
    assert int(client.get("/runs", params={"experiment_id": gone["id"]}).headers["X-Total-Count"]) == 0
    assert client.get(f"/experiments/{kept['id']}").json()["runs"] == kept["runs"]
    assert client.delete(f"/experiments/{gone['id']}").status_code == 404
