"""service.client.http_client.Client and the CLI commands on top of it, against a real `sanex serve`:
SANEX_URL and SANEX_TOKEN as a user sets them, one error type carrying the service's status."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import time
import zipfile
from importlib import metadata
from pathlib import Path

import pyarrow.parquet as pq
import pytest

from service.client.http_client import Client, EvaluationFailed, NotReady, ServiceError
from tests.helpers.server import SANEX, served_pairs, wait_experiment, wait_for, wait_report

ROOT = Path(__file__).resolve().parent.parent
TOKEN = "client-test-token-0123456789"
SMALL = {"variants": ["baseline"], "seeds": [0, 1], "config": {"episodes": 2, "steps_per_episode": 8}}


@pytest.fixture(scope="module")
def server(serve):
    return serve(workers=1, env={"SANEX_TOKEN": TOKEN})


@pytest.fixture(scope="module")
def idle(serve):
    """No worker: what is submitted stays queued."""
    return serve(workers=0)


@pytest.fixture(scope="module")
def finished(server):
    with Client(server.url, token=TOKEN) as sanex:
        exp = sanex.submit({**SMALL, "name": "client"})
        return sanex.wait(exp["id"], progress=False)


def cli(server, *args, token=TOKEN):
    env = {**server.env, "SANEX_URL": server.url, "SANEX_TOKEN": token}
    return subprocess.run([SANEX, *args], env=env, capture_output=True, text=True, timeout=300)


def test_the_client_submits_waits_and_reads_back_what_the_service_stored(server, finished, client, tmp_path):
    assert finished["status"] == "succeeded"
    with Client(server.url, token=TOKEN) as sanex:
        assert sanex.submit({**SMALL, "name": "client"})["id"] == finished["id"]  # idempotent
        assert finished["id"] in [e["id"] for e in sanex.experiments()]
        run_id = finished["runs"][0]["id"]
        assert sanex.status(run_id)["status"] == sanex.run(run_id)["status"] == "succeeded"
        assert sanex.status(finished["id"])["id"] == finished["id"]
        assert {r["id"] for r in finished["runs"]} <= {r["id"] for r in sanex.runs()}
        assert sanex.pairs(run_id).equals(
            served_pairs(client, run_id).add_column(0, "run_id", sanex.pairs(run_id)["run_id"])
        )
        assert sanex.pairs(run_id, episode_from=1, episode_to=1).num_rows == 8
        report = sanex.report(finished["id"], checkpoints=[2])
        assert report["checkpoints"] == [2]
        assert "# " in sanex.report(finished["id"], format="markdown")
        path = sanex.recording(run_id, tmp_path / "run.rrd")
        assert path.read_bytes()[:3] == b"RRF"
        with zipfile.ZipFile(sanex.dataset(run_id, "hf", tmp_path / "run.zip")) as dataset:
            assert f"{run_id}/README.md" in dataset.namelist()
        with pytest.raises(ServiceError) as missing:
            sanex.run("run_missing")
        assert missing.value.status == 404 and "run_missing" in str(missing.value)


def test_the_client_reads_its_url_and_token_from_the_environment(server, finished, monkeypatch):
    monkeypatch.setenv("SANEX_URL", server.url)
    monkeypatch.setenv("SANEX_TOKEN", TOKEN)
    with Client() as sanex:
        assert sanex.url == server.url and sanex.experiment(finished["id"])["status"] == "succeeded"
    monkeypatch.setenv("SANEX_TOKEN", "not-the-token-0123456789")
    with Client() as sanex, pytest.raises(ServiceError) as refused:
        sanex.experiments()
    assert refused.value.status == 401


def test_the_client_cancels_a_queued_run_and_an_experiment(idle):
    with Client(idle.url) as sanex:
        exp = sanex.submit({**SMALL, "name": "to cancel"})
        first, second = (r["id"] for r in exp["runs"])
        assert sanex.cancel(first)["status"] == "cancelled"
        assert sanex.cancel(exp["id"])["cancelled"] == [second]
        assert sanex.experiment(exp["id"])["status"] == "cancelled"


def test_the_cli_lists_shows_and_exports(server, finished, tmp_path):
    listed = cli(server, "ls")
    assert listed.returncode == 0 and finished["id"] in listed.stdout and "succeeded" in listed.stdout
    shown = cli(server, "status", finished["id"])
    assert shown.returncode == 0 and json.loads(shown.stdout)["status"] == "succeeded"
    run_id = finished["runs"][1]["id"]
    out = tmp_path / "pairs.parquet"
    exported = cli(server, "pairs", run_id, "-o", str(out), "--episode-from", "0", "--episode-to", "0")
    assert exported.returncode == 0, exported.stderr
    with Client(server.url, token=TOKEN) as sanex:
        assert pq.read_table(out).equals(sanex.pairs(run_id, episode_from=0, episode_to=0))
    missing = cli(server, "status", "exp_missing")
    assert missing.returncode == 2 and "exp_missing" in missing.stderr
    refused = cli(server, "ls", token="not-the-token-0123456789")
    assert refused.returncode == 1 and "401" in refused.stderr


def test_the_cli_version_names_the_installed_release_and_the_commit_the_service_records(server, finished, client):
    """`sanex --version`: the installed distribution's version and the git commit of the code
    (``+dirty`` with uncommitted changes), the code version /health reports and every run records."""
    out = subprocess.run([SANEX, "--version"], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    release, code = re.fullmatch(r"sanex (\S+) \((\S+)\)\n", out.stdout).groups()
    assert release == metadata.version("sanex")

    def git(*args: str) -> str:
        return subprocess.run(["git", *args], cwd=ROOT, capture_output=True, text=True, check=True).stdout.strip()

    dirty = git("status", "--porcelain", "--untracked-files=no") != ""
    assert code == git("rev-parse", "HEAD") + ("+dirty" if dirty else "")
    assert code == client.get("/health").json()["version"]
    assert {run["code_version"] for run in finished["runs"]} == {code}


def test_the_client_and_the_cli_delete_an_experiment_that_has_ended(idle):
    with Client(idle.url) as sanex:
        by_cli, by_client = (sanex.submit({**SMALL, "name": name}) for name in ("rm by cli", "delete by client"))
        for exp in (by_cli, by_client):
            sanex.cancel(exp["id"])
        removed = cli(idle, "rm", by_cli["id"], token="")
        assert removed.returncode == 0, removed.stderr
        sanex.delete(by_client["id"])
        for exp in (by_cli, by_client):
            with pytest.raises(ServiceError) as gone:
                sanex.experiment(exp["id"])
            assert gone.value.status == 404
        assert cli(idle, "rm", by_cli["id"], token="").returncode == 2  # no such experiment any more


def test_the_client_waits_for_the_evaluation_jobs_that_compute_the_report(serve, tmp_path):
    """A standalone worker ran the run; the service (no embedded worker) evaluates it in a thread
    of its own: the report is not stored at once, nor within a short timeout, then it is."""
    queued = serve(tmp_path / "data", workers=0)
    with Client(queued.url) as sanex:
        exp = sanex.submit({**SMALL, "seeds": [0], "name": "evaluated later"})
        env = {**queued.env, "SANEX_URL": queued.url}
        subprocess.run([SANEX, "worker", "--max-jobs", "1"], env=env, check=True, timeout=300, capture_output=True)
        assert sanex.experiment(exp["id"])["status"] == "succeeded"
        with pytest.raises(NotReady) as at_once:
            sanex.report(exp["id"], wait=False)
        evaluation = at_once.value.evaluation
        assert evaluation["status"] in ("pending", "running") and evaluation["jobs_total"] > evaluation["jobs_done"]
        assert at_once.value.retry_after == 5  # the service's Retry-After
        seen, start = [], time.monotonic()
        with pytest.raises(NotReady):
            sanex.figure(exp["id"], "coverage", "png", tmp_path / "coverage.png", timeout=1.0, progress=seen.append)
        assert seen and all(s["jobs_done"] < s["jobs_total"] for s in seen) and 1.0 <= time.monotonic() - start < 5
        assert not (tmp_path / "coverage.png").exists()
        assert sanex.report(exp["id"], timeout=300)["checkpoints"] == [1, 2]
        assert sanex.evaluation(exp["id"])["status"] == "succeeded"
        path = sanex.figure(exp["id"], "coverage", "png", tmp_path / "coverage.png", wait=False)
        assert path.read_bytes().startswith(b"\x89PNG")


@pytest.mark.slow
def test_a_failed_evaluation_is_named_and_the_cli_retries_it(serve):
    """One attempt per job: killing the worker processes during the figures stage fails it.
    The client raises EvaluationFailed with the job, `sanex report` exits 1 naming it and saying
    how to retry, and `sanex report --retry` queues it again and prints the report."""
    server = serve(workers=2, env={"SANEX_MAX_ATTEMPTS": "1"})
    with Client(server.url) as sanex:
        exp = wait_experiment(sanex.http, sanex.submit({**SMALL, "name": "fails"})["id"])
        assert wait_report(sanex.http, exp["id"]).status_code == 200
        # A report no one asked for yet: only its figures and then its report are left to compute.
        with pytest.raises(NotReady):
            sanex.report(exp["id"], checkpoints=[1], wait=False)

        def failed() -> dict | None:
            for worker in sanex.http.get("/health").json()["workers"]:
                if worker["pid"]:
                    try:
                        os.kill(worker["pid"], signal.SIGKILL)
                    except ProcessLookupError:
                        pass
            evaluation = sanex.evaluation(exp["id"], [1])
            return evaluation if evaluation["status"] == "failed" else None

        evaluation = wait_for(failed, 120, interval=0.3, what="the evaluation to fail")
        assert evaluation["jobs_failed"] == 1 and "/figures/" in evaluation["failed_job"]
        with pytest.raises(EvaluationFailed) as refused:
            sanex.report(exp["id"], checkpoints=[1])
        assert refused.value.status == 409 and refused.value.evaluation == evaluation
        assert evaluation["failed_job"] in str(refused.value)
    env = {**server.env, "SANEX_URL": server.url}
    command = [SANEX, "report", exp["id"], "--checkpoints", "1"]
    proc = subprocess.run(command, env=env, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 1 and evaluation["failed_job"] in proc.stderr
    assert f"sanex report {exp['id']} --retry" in proc.stderr
    proc = subprocess.run([*command, "--retry"], env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert "## Coverage after 1 episode" in proc.stdout
