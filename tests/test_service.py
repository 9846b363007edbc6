"""The experiment service against a real `sanex serve`: real uvicorn on a loopback port,
real spawned worker processes, a real DuckDB file, real PyBullet."""

from __future__ import annotations

import io
import json
import os
import random
import signal
import sqlite3
import subprocess
import threading

import duckdb
import pyarrow.csv as pacsv
import pyarrow.parquet as pq
import pytest

from tests.helpers.pairs import reference_pairs
from tests.helpers.server import duckdb_bytes, free_port, served_pairs, wait_experiment, wait_for, wait_report

SMALL = {"episodes": 3, "steps_per_episode": 4}


@pytest.fixture(scope="module")
def server(serve):
    return serve(workers=2)


@pytest.mark.slow
def test_a_small_experiment_runs_to_succeeded_and_its_pairs_download_in_three_formats(client):
    body = {"name": "small", "variants": ["baseline", "pca", "autoencoder"], "seeds": [0, 1], "config": SMALL}
    response = client.post("/experiments", json=body)
    assert response.status_code == 201, response.text
    exp = response.json()
    assert len(exp["runs"]) == 6 and {r["status"] for r in exp["runs"]} == {"queued"}
    assert {(r["variant"], r["seed"]) for r in exp["runs"]} == {(v, s) for v in body["variants"] for s in (0, 1)}
    # Queued dearest variant first (longest-processing-time-first), the seeds in the order given.
    assert [(r["variant"], r["seed"]) for r in exp["runs"]] == [
        (v, s) for v in ("autoencoder", "pca", "baseline") for s in (0, 1)
    ]

    # Progress moves: follow one run's server-sent events to its end.
    first = exp["runs"][0]["id"]
    seen = []
    with client.stream("GET", f"/runs/{first}/events", timeout=120.0) as stream:
        assert stream.headers["content-type"].startswith("text/event-stream")
        event = None
        for line in stream.iter_lines():
            if line.startswith("event: "):
                event = line[7:]
            elif line.startswith("data: ") and event == "progress":
                seen.append(json.loads(line[6:])["episodes_done"])
            elif event == "end":
                break
    assert seen == sorted(seen) and seen[-1] == 3 and len(set(seen)) >= 2

    exp = wait_experiment(client, exp["id"])
    assert exp["status"] == "succeeded" and exp["episodes_done"] == exp["episodes_total"] == 18
    for run in exp["runs"]:
        detail = client.get(f"/runs/{run['id']}").json()
        assert detail["status"] == "succeeded" and detail["progress"] == 1.0 and detail["attempts"] == 1
        assert detail["config"]["seed"] == run["seed"] and len(detail["config_hash"]) == 64
        assert detail["code_version"] and "torch" in detail["package_versions"]
        assert detail["duration_s"] > 0 and detail["attempt_history"][0]["outcome"] == "succeeded"
        peaks = [e["peak_rss_mb"] for e in client.get(f"/runs/{run['id']}/episodes").json()]
        assert len(peaks) == 3 and peaks == sorted(peaks) and detail["peak_rss_mb"] == peaks[-1] > 100
        parquet = client.get(f"/runs/{run['id']}/pairs", params={"format": "parquet"})
        csv = client.get(f"/runs/{run['id']}/pairs", params={"format": "csv"})
        rows = client.get(f"/runs/{run['id']}/pairs", params={"format": "json"}).json()
        assert pq.read_table(io.BytesIO(parquet.content)).num_rows == 12
        assert pacsv.read_csv(io.BytesIO(csv.content)).num_rows == 12
        assert len(rows) == 12 and {"q1", "dq7", "a3", "ee_z", "episode", "step"} <= rows[0].keys()
    one = client.get(f"/runs/{first}/pairs", params={"format": "json", "episode_from": 1, "episode_to": 1}).json()
    assert [r["episode"] for r in one] == [1] * 4


@pytest.mark.slow
def test_the_service_computes_what_sanex_run_computes(client):
    exp = client.post("/experiments", json={"variants": ["autoencoder"], "seeds": [5], "config": SMALL}).json()
    exp = wait_experiment(client, exp["id"])
    assert served_pairs(client, exp["runs"][0]["id"]).equals(reference_pairs("autoencoder", SMALL, 5))


def test_resubmitting_the_same_specification_returns_the_existing_experiment(client):
    body = {"name": "idem", "variants": ["uniform"], "seeds": [3], "config": {"episodes": 1, "steps_per_episode": 2}}
    first = client.post("/experiments", json=body)
    again = client.post("/experiments", json=body)
    forced = client.post("/experiments", json={**body, "force": True})
    assert (first.status_code, again.status_code, forced.status_code) == (201, 200, 201)
    assert again.json()["id"] == first.json()["id"] and forced.json()["id"] != first.json()["id"]
    assert [r["id"] for r in again.json()["runs"]] == [r["id"] for r in first.json()["runs"]]


def test_cancel_stops_a_running_run_within_an_episode_and_keeps_what_it_stored(client):
    config = {"episodes": 200, "steps_per_episode": 10}
    exp = client.post(
        "/experiments",
        json={"name": "cancel", "variants": ["baseline", "uniform", "max_speed"], "seeds": [0], "config": config},
    ).json()
    running = wait_for(
        lambda: next(
            (
                r
                for r in client.get(f"/experiments/{exp['id']}").json()["runs"]
                if r["status"] == "running" and r["episodes_done"] >= 1
            ),
            None,
        ),
        what="a run with an episode",
    )
    stopped = client.post(f"/runs/{running['id']}/cancel")
    assert stopped.status_code == 200 and stopped.json()["cancel_requested"]
    result = client.post(f"/experiments/{exp['id']}/cancel").json()
    # The other runs are cancelled at once if still queued, or stop after an episode if a freed
    # worker took one up meanwhile; the run already stopping stays stopping, unless its episode
    # ended between the two requests (a 10-step episode takes tens of ms): then it has stopped.
    others = {r["id"] for r in exp["runs"]} - {running["id"]}
    first = client.get(f"/runs/{running['id']}").json()
    assert running["id"] in result["stopping"] or first["status"] == "cancelled", (result, first["status"])
    assert set(result["cancelled"]) | set(result["stopping"]) >= others
    exp = wait_experiment(client, exp["id"])
    assert exp["status"] == "cancelled" and {r["status"] for r in exp["runs"]} == {"cancelled"}
    run = client.get(f"/runs/{running['id']}").json()
    assert run["status"] == "cancelled" and run["partial"]
    # Stopped within one episode: at most the episode in flight when the cancel landed is stored.
    assert 1 <= run["episodes_done"] <= stopped.json()["episodes_done"] + 1
    stored = client.get(f"/runs/{running['id']}/pairs", params={"format": "json"}).json()
    assert len(stored) == run["episodes_done"] * 10
    again = client.post(f"/runs/{running['id']}/cancel")  # final: a cancel now is refused, naming its status
    assert again.status_code == 409 and "ended: cancelled" in again.json()["detail"]
    assert client.get(f"/runs/{running['id']}").json() == run  # unchanged


@pytest.mark.slow
def test_twenty_concurrent_submissions_and_reads_lose_nothing_and_duplicate_nothing(client, server):
    results: list[tuple[int, dict]] = []
    errors: list[BaseException] = []

    def submit(i: int) -> None:
        try:
            with server.client() as c:
                body = {
                    "name": f"concurrent-{i % 10}",
                    "variants": ["baseline"],
                    "seeds": [i % 10],
                    "config": {"episodes": 1, "steps_per_episode": 1},
                }
                r = c.post("/experiments", json=body)
                results.append((r.status_code, r.json()))
                for _ in range(3):
                    assert c.get(f"/experiments/{r.json()['id']}").status_code == 200
                    assert c.get("/experiments").status_code == 200
        except BaseException as exc:  # noqa: BLE001 - reported below
            errors.append(exc)

    threads = [threading.Thread(target=submit, args=(i,)) for i in range(20)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(120)
    assert not errors, errors
    assert sorted(code for code, _ in results) == [200] * 10 + [201] * 10  # each spec twice: one creates
    ids = {body["name"]: set() for _, body in results}
    for _, body in results:
        ids[body["name"]].add(body["id"])
    assert all(len(v) == 1 for v in ids.values()) and len(ids) == 10
    listed = {e["id"] for e in client.get("/experiments", params={"limit": 1000}).json()}
    assert {next(iter(v)) for v in ids.values()} <= listed


def test_health_lists_the_worker_processes(client):
    health = client.get("/health").json()
    assert health["status"] == "ok" and len(health["workers"]) == 2
    assert all(w["alive"] and w["pid"] != os.getpid() for w in health["workers"])


@pytest.mark.slow
def test_a_worker_killed_mid_run_is_replaced_and_the_run_resumes_bit_identically(client):
    config = {"episodes": 6, "steps_per_episode": 8}
    exp = client.post("/experiments", json={"name": "kill", "variants": ["pca"], "seeds": [2], "config": config}).json()
    run_id = exp["runs"][0]["id"]
    wait_for(lambda: client.get(f"/runs/{run_id}").json()["episodes_done"] >= 2, what="two stored episodes")
    worker = next(w for w in client.get("/health").json()["workers"] if w["run_id"] == run_id)
    os.kill(worker["pid"], signal.SIGKILL)
    exp = wait_experiment(client, exp["id"])
    run = client.get(f"/runs/{run_id}").json()
    assert run["status"] == "succeeded" and run["attempts"] == 2
    history = run["attempt_history"]
    assert history[0]["outcome"] == "lost" and history[1]["first_episode"] >= 2  # resumed, not restarted
    assert served_pairs(client, run_id).equals(reference_pairs("pca", config, 2))
    assert all(w["alive"] for w in client.get("/health").json()["workers"])


@pytest.mark.slow
def test_restarting_the_service_mid_experiment_completes_the_experiment(serve, tmp_path):
    config = {"episodes": 8, "steps_per_episode": 8}
    server = serve(tmp_path / "restart", workers=1)
    with server.client() as c:
        exp = c.post(
            "/experiments", json={"variants": ["autoencoder", "baseline"], "seeds": [1], "config": config}
        ).json()
        wait_for(lambda: c.get(f"/experiments/{exp['id']}").json()["episodes_done"] >= 2, what="progress")
    assert server.stop(signal.SIGTERM) in (0, -signal.SIGTERM)  # uvicorn re-raises the signal once shut down
    assert "Application shutdown complete" in server.log.read_text()
    server = serve(tmp_path / "restart", workers=1, port=server.port)
    try:
        with server.client() as c:
            before = c.get(f"/experiments/{exp['id']}").json()
            assert before["episodes_done"] >= 2 and before["status"] in ("queued", "running")
            done = wait_experiment(c, exp["id"])
            assert done["status"] == "succeeded"
            for run in done["runs"]:
                assert served_pairs(c, run["id"]).equals(reference_pairs(run["variant"], config, 1))
    finally:
        server.stop()


@pytest.mark.slow
def test_a_sigkilled_service_loses_no_stored_episode(serve, tmp_path):
    config = {"episodes": 30, "steps_per_episode": 8}
    server = serve(tmp_path / "crash", workers=1)
    with server.client() as c:
        exp = c.post("/experiments", json={"variants": ["baseline"], "seeds": [4], "config": config}).json()
        run_id = exp["runs"][0]["id"]
        wait_for(lambda: c.get(f"/runs/{run_id}").json()["episodes_done"] >= 3, what="progress")
        stored = c.get(f"/runs/{run_id}").json()["episodes_done"]
    server.stop(signal.SIGKILL)
    server = serve(tmp_path / "crash", workers=1, port=server.port)
    try:
        with server.client() as c:
            assert c.get(f"/runs/{run_id}").json()["episodes_done"] >= stored
            wait_experiment(c, exp["id"])
            run = c.get(f"/runs/{run_id}").json()
            assert run["status"] == "succeeded" and run["attempt_history"][0]["outcome"] == "lost"
            assert served_pairs(c, run_id).equals(reference_pairs("baseline", config, 4))
    finally:
        server.stop()


def test_the_catalogs_duckdb_memory_cap_defaults_to_512_mib_not_duckdbs_share_of_the_ram(client):
    cap = duckdb_bytes(client.get("/health").json()["duckdb_memory_limit"])  # in force on the catalog's connection
    own = duckdb_bytes(duckdb.connect().execute("SELECT current_setting('memory_limit')").fetchone()[0])
    assert cap == 512 * 2**20 < own  # DuckDB's own default: 80 % of the machine's RAM


@pytest.mark.slow
def test_the_catalogs_duckdb_memory_cap_is_a_setting_and_the_service_runs_under_it(serve, tmp_path):
    """SANEX_DUCKDB_MEMORY_LIMIT (or --duckdb-memory-limit) caps DuckDB's buffer pool; /health
    shows the cap in force, and an experiment runs to the same pairs under the smallest one
    allowed."""
    server = serve(tmp_path / "capped", workers=1, env={"SANEX_DUCKDB_MEMORY_LIMIT": "64MiB"})
    try:
        with server.client() as c:
            assert duckdb_bytes(c.get("/health").json()["duckdb_memory_limit"]) == 64 * 2**20
            exp = c.post("/experiments", json={"variants": ["pca"], "seeds": [2], "config": SMALL}).json()
            done = wait_experiment(c, exp["id"])
            assert done["status"] == "succeeded"
            assert served_pairs(c, done["runs"][0]["id"]).equals(reference_pairs("pca", SMALL, 2))
    finally:
        server.stop()


@pytest.mark.slow
@pytest.mark.parametrize(
    "value, message", [("lots", "a size such as 512MiB"), ("1MiB", "at least 64MiB"), ("2 PB", "a size such as")]
)
def test_a_bad_duckdb_memory_cap_exits_2_naming_the_setting_and_writes_nothing(tmp_path, sanex_cmd, value, message):
    proc = subprocess.run(
        [
            sanex_cmd,
            "serve",
            "--port",
            str(free_port()),
            "--data-dir",
            str(tmp_path / "d"),
            "--workers",
            "0",
            "--duckdb-memory-limit",
            value,
        ],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == 2 and "duckdb_memory_limit" in proc.stderr and message in proc.stderr, proc.stderr
    assert not (tmp_path / "d").exists()


def _sqlite_file(path):
    con = sqlite3.connect(path)
    con.execute("CREATE TABLE runs (id TEXT)")
    con.commit()
    con.close()


@pytest.mark.parametrize(
    "write",
    [lambda path: path.write_bytes(random.Random(0).randbytes(64 * 1024)), _sqlite_file],
    ids=["garbage", "sqlite"],
)
def test_a_catalog_file_duckdb_cannot_open_stops_serve_with_one_line_and_exit_2_and_stays_as_it_was(
    tmp_path, sanex_cmd, write
):
    """A corrupt or foreign sanex.duckdb: one line naming the file and why, not the app's start-up
    traceback; nothing written, not even a write-ahead log beside it."""
    db = tmp_path / "sanex.duckdb"
    write(db)
    before = db.read_bytes()
    proc = subprocess.run(
        [sanex_cmd, "serve", "--port", str(free_port()), "--data-dir", str(tmp_path), "--workers", "0"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == 2, proc.stderr
    assert proc.stderr.splitlines() == [
        f'sanex: error: cannot open the catalog {db}: IO Error: The file "{db}" exists, but it is not a valid '
        "DuckDB database file!"
    ]
    assert db.read_bytes() == before and [p.name for p in tmp_path.iterdir()] == ["sanex.duckdb"]


def test_an_experiment_too_small_for_an_encoder_gets_a_report_without_encoder_tables(client):
    """1 episode of 3 steps holds no more than latent_dim = 5 pairs: no encoder can be fitted, so
    the report has coverage only, in all three formats, and says why; a run's encoder metrics
    at such a checkpoint are the request's to change (a later checkpoint): a 422 naming it."""
    body = {
        "name": "too small",
        "variants": ["pca", "baseline"],
        "seeds": [0],
        "config": {"episodes": 1, "steps_per_episode": 3},
    }
    exp = wait_experiment(client, client.post("/experiments", json=body).json()["id"])
    assert exp["status"] == "succeeded"
    url = f"/experiments/{exp['id']}/report"
    report = wait_report(client, exp["id"])
    assert report.status_code == 200, report.text
    report = report.json()
    assert report["checkpoints"] == [1] and report["encoder_checkpoints"] == []
    assert report["table_5_2"]["rows"] == [] and report["shared_encoder"]["rows"] == []
    assert [row["checkpoint"] for row in report["coverage"]["rows"]] == [1]
    (note,) = report["notes"]
    assert "no encoder tables" in note and "latent_dim=5" in note
    for format, heading in (("markdown", "\n## {}"), ("html", "<h2>{}")):
        page = client.get(url, params={"format": format})
        assert page.status_code == 200, page.text
        assert heading.format("Coverage after 1 episode") in page.text and "no encoder tables" in page.text
        assert heading.format("Table 5.2") not in page.text and heading.format("Shared encoder") not in page.text
    pca = next(r["id"] for r in exp["runs"] if r["variant"] == "pca")
    early = client.get(f"/runs/{pca}/metrics", params={"checkpoints": "1"})
    assert early.status_code == 422, early.text
    (detail,) = early.json()["detail"]
    assert detail["loc"] == ["query", "checkpoints"] and "latent_dim=5" in detail["msg"]
