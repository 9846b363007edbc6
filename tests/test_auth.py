"""A service you can bind beyond loopback: a bearer token on every route but /health (the
dashboard logs in with it), refused start-up without one, and a cap on request bodies. Real
`sanex serve` processes, real standalone workers, real HTTP."""

from __future__ import annotations

import json
import os
import subprocess
from urllib.parse import urlsplit

import httpx
import pytest

from tests.helpers.server import SANEX, free_port, wait_experiment, wait_for

TOKEN = "a-test-token-0123456789abcdef"
TINY = {"variants": ["baseline"], "seeds": [0], "config": {"episodes": 1, "steps_per_episode": 8}}
BODY_CAP = 4096


@pytest.fixture(scope="module")
def server(serve):
    return serve(workers=0, env={"SANEX_TOKEN": TOKEN})


@pytest.fixture(scope="module")
def beyond(serve):
    """A service bound beyond loopback, as compose runs it, with a token and one worker."""
    return serve(workers=1, env={"SANEX_TOKEN": TOKEN}, extra_args=["--host", "0.0.0.0"])


@pytest.fixture(scope="module")
def capped(serve):
    """A service with a small body cap (too small for a worker's episode upload)."""
    return serve(workers=0, env={"SANEX_MAX_BODY_BYTES": str(BODY_CAP)})


def anonymous(server, **headers) -> httpx.Client:
    return httpx.Client(base_url=server.url, timeout=30.0, headers=headers)


@pytest.mark.parametrize("headers", [{}, {"Authorization": "Bearer wrong-token-0123456789"}, {"Authorization": TOKEN}])
def test_without_the_token_every_route_but_health_is_401_and_writes_nothing(server, client, headers):
    with anonymous(server, **headers) as other:
        assert other.get("/health").status_code == 200
        for method, path in [("GET", "/experiments"), ("GET", "/runs"), ("GET", "/openapi.json"), ("GET", "/docs")]:
            response = other.request(method, path)
            assert response.status_code == 401, path
            assert response.headers["www-authenticate"] == "Bearer"
            assert "SANEX_TOKEN" in response.json()["detail"]
        assert other.post("/experiments", json={**TINY, "name": "refused"}).status_code == 401
        assert other.post("/worker/claim", json={"worker": "intruder"}).status_code == 401
    assert all(e["name"] != "refused" for e in client.get("/experiments").json())


def test_with_the_token_the_api_works_and_a_standalone_worker_runs_the_job(server, client, tmp_path):
    exp = client.post("/experiments", json={**TINY, "name": "with a token"}).json()
    env = {**server.env, "SANEX_URL": server.url}
    subprocess.run([SANEX, "worker", "--max-jobs", "1"], env=env, check=True, timeout=300, capture_output=True)
    assert wait_experiment(client, exp["id"])["status"] == "succeeded"
    without = {k: v for k, v in env.items() if k != "SANEX_TOKEN"}
    refused = subprocess.run([SANEX, "report", exp["id"]], env=without, capture_output=True, text=True, timeout=120)
    assert refused.returncode == 1 and "401" in refused.stderr
    # With no embedded worker the service evaluates in a thread of its own: with the token the report comes.
    asked = [SANEX, "report", exp["id"], "--format", "json", "--timeout", "300"]
    report = subprocess.run(asked, env=env, capture_output=True, text=True, timeout=360)
    assert report.returncode == 0, report.stderr
    assert json.loads(report.stdout)["experiment_id"] == exp["id"]


def test_the_dashboard_sends_a_browser_to_log_in_and_back(server):
    html = {"Accept": "text/html"}
    with anonymous(server) as browser:
        first = browser.get("/ui/compare?measure=x", headers=html)
        assert first.status_code == 303 and first.headers["location"] == "/ui/login?next=%2Fui%2Fcompare%3Fmeasure%3Dx"
        page = browser.get(first.headers["location"], headers=html)
        assert page.status_code == 200 and 'name="token"' in page.text
        assert browser.get("/ui/static/dashboard.css").status_code == 200  # the login page's own style
        wrong = browser.post("/ui/login", data={"token": "nope", "next": "/"})
        assert wrong.status_code == 401 and "not the service's token" in wrong.text
        assert browser.get("/", headers=html).status_code == 303
        elsewhere = browser.post("/ui/login", data={"token": TOKEN, "next": "https://elsewhere.example/"})
        assert elsewhere.status_code == 303 and elsewhere.headers["location"] == "/"
        cookie = elsewhere.headers["set-cookie"]
        assert "HttpOnly" in cookie and "SameSite=strict" in cookie
        assert browser.get("/", headers=html).status_code == 200  # the cookie from now on
        assert browser.get("/experiments").status_code == 200


def test_a_body_above_the_cap_is_413_and_writes_nothing(capped):
    client = capped.client()
    big = {**TINY, "name": "x" * BODY_CAP}
    assert client.post("/experiments", json=big).status_code == 413

    def chunks():  # no Content-Length: the cap counts the chunks as they come
        yield b'{"variants": ["baseline"], "seeds": [0], "name": "'
        for _ in range(8):
            yield b"y" * 1024
        yield b'"}'

    response = client.post("/experiments", content=chunks(), headers={"Content-Type": "application/json"})
    assert response.status_code == 413 and "SANEX_MAX_BODY_BYTES" in response.json()["detail"]
    names = [e["name"] for e in client.get("/experiments").json()]
    assert not any(n.startswith(("x", "y")) for n in names)

    def small():  # a chunked body under the cap goes through whole
        yield b'{"variants": ["baseline"], "seeds": [1], '
        yield b'"config": {"episodes": 1, "steps_per_episode": 2}, "name": "chunked"}'

    accepted = client.post("/experiments", content=small(), headers={"Content-Type": "application/json"})
    assert accepted.status_code == 201, accepted.text


@pytest.mark.parametrize("host", ["0.0.0.0", "::", "sanex.example"])
def test_serve_beyond_loopback_without_a_token_refuses_to_start(host, tmp_path):
    proc = subprocess.run(
        [SANEX, "serve", "--host", host, "--port", str(free_port()), "--data-dir", str(tmp_path), "--workers", "0"],
        capture_output=True,
        text=True,
        timeout=60,
        env={k: v for k, v in os.environ.items() if k != "SANEX_TOKEN"},
    )
    assert proc.returncode == 2 and "SANEX_TOKEN" in proc.stderr
    assert not (tmp_path / "sanex.duckdb").exists()


def test_a_short_token_is_refused_naming_the_field(tmp_path):
    proc = subprocess.run(
        [SANEX, "serve", "--port", str(free_port()), "--data-dir", str(tmp_path), "--workers", "0"],
        capture_output=True,
        text=True,
        timeout=60,
        env={**os.environ, "SANEX_TOKEN": "short"},
    )
    assert proc.returncode == 2 and "token" in proc.stderr


def test_beyond_loopback_a_live_stream_listens_on_loopback_only(beyond):
    """The live Rerun server of a running run cannot check the token, so it never listens where
    the service does: its URL and its listening socket are 127.0.0.1's."""
    import psutil

    config = {"episodes": 30, "steps_per_episode": 15}
    with beyond.client() as client:
        body = {"name": "live beyond", "variants": ["pca"], "seeds": [0], "config": config}
        run_id = client.post("/experiments", json=body).json()["runs"][0]["id"]
        wait_for(lambda: client.get(f"/runs/{run_id}").json()["episodes_done"] >= 1, what="a first episode")
        url = urlsplit(client.get(f"/runs/{run_id}/live").json()["url"])
        listening = [
            c.laddr.ip for c in psutil.net_connections(kind="tcp") if c.status == "LISTEN" and c.laddr.port == url.port
        ]
        client.post(f"/runs/{run_id}/cancel")
    assert url.hostname == "127.0.0.1" and listening and set(listening) == {"127.0.0.1"}
