"""Evaluation as jobs, through a real `sanex serve`: the report is computed by evaluation jobs on
the worker processes as the runs store their checkpoints, never inside a request; it equals the
synchronous evaluation of the same stored data, number for number; each job is computed once,
whatever the requests; a worker killed during a job, and the service killed during the
evaluation, leave a report equal to an uninterrupted one."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import threading

import httpx
import pytest

from engine.config import ExperimentConfig
from engine.runner import JobSpec, run_job
from evaluation.report import METRICS_VERSION, evaluate_experiment
from service.jobs import evaluations
from service.jobs.evaluation_tasks import MalformedResult, check_experiment_result, check_figures_result
from service.jobs.manager import JobManager
from service.jobs.scheduling import Evaluate
from service.jobs.stored_evaluation import default_checkpoints, load_run, sweep_spec
from storage.catalog import Catalog, ExperimentActive, StaleAttempt
from storage.evaluation_queue import MetricRow
from storage.queue import NewRun
from storage.states import Outcome
from tests.helpers.server import wait_experiment, wait_for, wait_report
from workers.executors import InProcessExecutor, JobHandle, Returned

BODY = {
    "name": "staged",
    "variants": ["baseline", "pca", "autoencoder", "uniform"],
    "seeds": [0, 1],
    "config": {"episodes": 4, "steps_per_episode": 20},
}
SERVED_ONLY = ("experiment_id", "partial", "header")  # what the service adds to the evaluation's report


def synchronous_report(database, experiment_id: str) -> dict:
    """The report of the stored data computed in one call, as before evaluation jobs existed."""
    catalog = Catalog(database)
    try:
        experiment = catalog.get_experiment(experiment_id)
        runs = [r for r in catalog.list_runs(experiment_id) if r.episodes_done > 0]
        cps = default_checkpoints(min(r.episodes_done for r in runs))
        data = [load_run(catalog, r) for r in runs]
        report = evaluate_experiment(data, cps, sweep=sweep_spec(experiment.spec, runs)).report
        return json.loads(json.dumps(report.model_dump(mode="json"), allow_nan=False))
    finally:
        catalog.close()


def evaluation_jobs(database, experiment_id: str) -> list:
    catalog = Catalog(database)
    try:
        return [(job, catalog.evaluation_attempts(job.id)) for job in catalog.evaluation_jobs(experiment_id)]
    finally:
        catalog.close()


def served(report: dict) -> dict:
    return {k: v for k, v in report.items() if k not in SERVED_ONLY}


def test_the_report_is_ready_when_the_runs_end_and_equals_the_synchronous_one(serve):
    server = serve(workers=2)
    with server.client() as client:
        exp = client.post("/experiments", json=BODY).json()
        wait_experiment(client, exp["id"])
        report = wait_report(client, exp["id"])
        assert report.status_code == 200, report.text
        evaluation = client.get(f"/experiments/{exp['id']}/evaluation").json()
        assert evaluation["status"] == "succeeded"
        assert evaluation["jobs_done"] == evaluation["jobs_total"] > 1 + 8  # every stage, the report
        # Stored: the HTML, a figure in both formats and a second JSON come without a new job.
        html = client.get(f"/experiments/{exp['id']}/report", params={"format": "html"})
        png = client.get(f"/experiments/{exp['id']}/figures/coverage.png")
        svg = client.get(f"/experiments/{exp['id']}/figures/coverage.svg")
        assert (html.status_code, png.status_code, svg.status_code) == (200, 200, 200)
        assert png.content.startswith(b"\x89PNG") and b"<svg" in svg.content[:400]
        assert client.get(f"/experiments/{exp['id']}/report").json() == report.json()
    server.stop()
    database = server.data_dir / "sanex.duckdb"
    assert served(report.json()) == synchronous_report(database, exp["id"])
    jobs = evaluation_jobs(database, exp["id"])
    assert {job.stage for job, _ in jobs} == {"run", "seed", "shared", "figures", "experiment"}
    # Each stage was computed once: one job per stage, one attempt each.
    assert all(job.status == "succeeded" and len(attempts) == 1 for job, attempts in jobs)
    assert len({job.id for job, _ in jobs}) == len(jobs)
    assert all(a["node"] for _, attempts in jobs for a in attempts)  # each attempt records where it ran


def test_concurrent_first_requests_queue_one_evaluation_and_none_computes_in_the_request(serve):
    """A service started on stored runs whose evaluation was never computed: four requests at
    once are each answered 202 at once, and every stage is computed once."""
    server = serve(workers=2)
    with server.client() as client:
        exp = client.post("/experiments", json={**BODY, "name": "flight", "seeds": [0]}).json()
        wait_experiment(client, exp["id"])
        wait_report(client, exp["id"])
    server.stop()
    database = server.data_dir / "sanex.duckdb"
    reference = synchronous_report(database, exp["id"])
    catalog = Catalog(database)
    catalog.forget_results(exp["id"])  # as if no evaluation had run (benchmarks/bench_report.py's cold start)
    catalog.close()
    again = serve(server.data_dir, workers=2)
    answers = []
    with again.client() as client:

        def ask():
            answers.append(client.get(f"/experiments/{exp['id']}/report"))

        threads = [threading.Thread(target=ask) for _ in range(4)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        assert [a.status_code for a in answers] == [202] * 4
        assert all(a.headers["retry-after"] for a in answers)
        assert all(a.json()["jobs_done"] < a.json()["jobs_total"] for a in answers)
        report = wait_report(client, exp["id"])
        assert report.status_code == 200
    again.stop()
    assert served(report.json()) == reference
    jobs = evaluation_jobs(database, exp["id"])
    assert len({job.id for job, _ in jobs}) == len(jobs)
    assert all(len(attempts) == 1 for _, attempts in jobs)


def test_without_embedded_workers_the_service_evaluates_in_a_thread_of_its_own(serve, sanex_cmd):
    """Standalone `sanex worker`s take runs only; the service (--workers 0) still computes the
    report, in the background, and every stage once."""
    server = serve(workers=0, ready=lambda health: True)
    worker = subprocess.Popen([sanex_cmd, "worker", "--url", server.url], env={**os.environ})
    try:
        with server.client() as client:
            exp = client.post("/experiments", json={**BODY, "name": "standalone", "seeds": [0]}).json()
            wait_experiment(client, exp["id"])
            report = wait_report(client, exp["id"])
            assert report.status_code == 200, report.text
    finally:
        worker.terminate()
        worker.wait(30)
    server.stop()
    database = server.data_dir / "sanex.duckdb"
    assert served(report.json()) == synchronous_report(database, exp["id"])
    jobs = evaluation_jobs(database, exp["id"])
    assert jobs and all(attempts[0]["worker"] == "service" and len(attempts) == 1 for _, attempts in jobs)


def _running_evaluation(client: httpx.Client, exp_id: str) -> dict | None:
    evaluation = client.get(f"/experiments/{exp_id}/evaluation").json()
    return evaluation if evaluation["jobs_running"] else None


@pytest.mark.slow
def test_a_worker_killed_during_an_evaluation_job_and_the_service_killed_leave_the_same_report(serve):
    server = serve(workers=2)
    with server.client() as client:
        exp = client.post("/experiments", json={**BODY, "name": "faults"}).json()
        wait_experiment(client, exp["id"])
        # Kill both workers while an evaluation job runs (the figures stage renders every figure).
        wait_for(lambda: _running_evaluation(client, exp["id"]), 120, what="the evaluation to run")
        pids = [w["pid"] for w in client.get("/health").json()["workers"]]
        for pid in pids:
            os.kill(pid, signal.SIGKILL)
        wait_for(
            lambda: all(w["pid"] not in pids for w in client.get("/health").json()["workers"]),
            60,
            what="fresh worker processes",
        )
    # Then kill the service itself before the evaluation is done, and start it again.
    assert server.stop(signal.SIGKILL) != 0
    again = serve(server.data_dir, workers=2)
    with again.client() as client:
        report = wait_report(client, exp["id"])
        assert report.status_code == 200, report.text
    again.stop()
    database = server.data_dir / "sanex.duckdb"
    assert served(report.json()) == synchronous_report(database, exp["id"])
    attempts = [a for _, job_attempts in evaluation_jobs(database, exp["id"]) for a in job_attempts]
    assert any(a["outcome"] in ("error", "lost") for a in attempts)  # something was interrupted and retried
    assert all(job.status == "succeeded" for job, _ in evaluation_jobs(database, exp["id"]))


# -- in one process, on a real catalog: what a bad answer, a failed job and a delete do --------


class _TamperedHandle(JobHandle):
    """What a worker that answers garbage would hand back (no such worker exists to run)."""

    worker, node = "tampered:0", "tampered"

    def next_event(self, timeout: float):
        return Returned({"entries": "not a stage's result"})

    def reply(self, go_on: bool) -> None:
        pass

    def abort(self) -> None:
        pass


class _TamperingExecutor(InProcessExecutor):
    def submit_call(self, call):
        return _TamperedHandle()


def _stored_experiment(catalog: Catalog, variants=("pca", "baseline")) -> str:
    config = ExperimentConfig(episodes=2, steps_per_episode=8)
    experiment, _ = catalog.create_experiment(
        "bad answers",
        {},
        "hash",
        [NewRun(v, 0, config.model_dump(mode="json"), config.config_hash(), 2) for v in variants],
        code_version="x",
        package_versions={},
        max_attempts=1,
    )
    while (claim := catalog.claim_next("test", 600.0)) is not None:
        for result in run_job(JobSpec(claim.run.id, claim.run.variant, config)):
            catalog.store_episode(claim.run.id, claim.attempt, result)
        catalog.finish_attempt(claim.run.id, claim.attempt, Outcome.SUCCEEDED)
    return experiment.id


def _execute_all(catalog: Catalog, manager: JobManager) -> int:
    """What a slot does with the queued evaluation jobs: each executed, then what it made ready queued."""
    done = 0
    while (claim := catalog.claim_evaluation("test", 600.0)) is not None:
        manager.execute_evaluation(claim)
        manager.advance(claim.job.experiment_id)
        done += 1
    return done


def test_a_malformed_answer_fails_the_job_with_its_reason_and_stores_nothing(tmp_path):
    catalog = Catalog(tmp_path / "sanex.duckdb")
    try:
        experiment_id = _stored_experiment(catalog)
        manager = JobManager(catalog, _TamperingExecutor("test"), 600.0, evaluation_attempts=2)
        assert manager.advance(experiment_id)  # the run stages are ready: every run has ended
        assert _execute_all(catalog, manager) > 0
        jobs = catalog.evaluation_jobs(experiment_id)
        assert jobs and all(j.status == "failed" and "a malformed result" in j.error for j in jobs)
        assert all(len(catalog.evaluation_attempts(j.id)) == 2 for j in jobs)  # retried, then failed
        run_ids = [r.id for r in catalog.list_runs(experiment_id)]
        assert all(catalog.get_metrics(r, 2, "coverage", METRICS_VERSION, "c2") is None for r in run_ids)
        target = evaluations.target(catalog, experiment_id)
        progress = evaluations.progress(catalog, target)
        assert (progress.status, progress.jobs_failed) == ("failed", len(jobs))
        assert progress.failed_job in {j.id for j in jobs} and "malformed" in progress.error
        # A retry queues them again; with a sound worker they succeed and the report is stored.
        assert sorted(manager.retry_evaluation(experiment_id)) == sorted(j.id for j in jobs)
        manager.executor = InProcessExecutor("test")
        while _execute_all(catalog, manager):
            pass
        assert evaluations.stored_report(catalog, evaluations.target(catalog, experiment_id)) is not None
    finally:
        catalog.close()


def test_on_request_an_ended_experiment_is_evaluated_only_once_its_report_is_asked_for(tmp_path):
    catalog = Catalog(tmp_path / "sanex.duckdb")
    try:
        experiment_id = _stored_experiment(catalog)
        manager = JobManager(catalog, InProcessExecutor("test"), 600.0, evaluate=Evaluate.ON_REQUEST)
        assert manager.advance(experiment_id) == [] and catalog.evaluation_jobs(experiment_id) == []
        target = evaluations.target(catalog, experiment_id)
        assert manager.request_report(target).status == "pending"
        assert catalog.evaluation_jobs(experiment_id)  # the ask queued what is ready; the rest follows
        while _execute_all(catalog, manager):
            pass
        stored = catalog.get_report(experiment_id, target.report_key(), METRICS_VERSION, target.data_key)
        data = [load_run(catalog, r) for r in catalog.list_runs(experiment_id)]
        expected = evaluate_experiment(data, target.checkpoints).report
        assert json.loads(stored) == json.loads(json.dumps(expected.model_dump(mode="json"), allow_nan=False))
        stages = {j.stage for j in catalog.evaluation_jobs(experiment_id)}
        assert stages == {"run", "seed", "shared", "figures", "experiment"}
    finally:
        catalog.close()


def test_a_figures_or_report_answer_that_is_not_one_is_refused_naming_what_is_wrong():
    good = {"coverage.png": b"png", "coverage.svg": b"svg"}
    assert check_figures_result(good, ["coverage"]) == good
    for bad, reason in (
        (b"coverage", "not figures"),
        ({"coverage.png": b"png"}, "figures missing: coverage.svg"),
        ({**good, "other.png": b"png"}, "not asked for: other.png"),
        ({**good, "coverage.svg": ""}, "not bytes"),
    ):
        with pytest.raises(MalformedResult, match=reason):
            check_figures_result(bad, ["coverage"])
    with pytest.raises(MalformedResult, match="not a report"):
        check_experiment_result({"report": b"{}"})
    with pytest.raises(MalformedResult, match="does not parse"):
        check_experiment_result(b"{}")


def test_an_experiment_being_evaluated_cannot_be_deleted_and_nothing_of_it_is_removed(tmp_path):
    catalog = Catalog(tmp_path / "sanex.duckdb")
    try:
        experiment_id = _stored_experiment(catalog)
        JobManager(catalog, InProcessExecutor("test"), 600.0).advance(experiment_id)
        claim = catalog.claim_evaluation("test", 600.0)
        assert claim is not None
        with pytest.raises(ExperimentActive, match="evaluation jobs running"):
            catalog.delete_experiment(experiment_id)
        assert catalog.get_experiment(experiment_id) is not None
        assert catalog.get_evaluation(claim.job.id).status == "running"
        catalog.finish_evaluation(claim.job.id, claim.attempt, error="given up")
        assert catalog.delete_experiment(experiment_id)
        assert catalog.evaluation_jobs(experiment_id) == []
    finally:
        catalog.close()


def test_a_stale_attempt_cannot_store_its_result(tmp_path):
    catalog = Catalog(tmp_path / "sanex.duckdb")
    try:
        experiment_id = _stored_experiment(catalog)
        JobManager(catalog, InProcessExecutor("test"), 600.0).advance(experiment_id)
        first = catalog.claim_evaluation("lost", 600.0)
        assert catalog.requeue_orphan_evaluations("the service restarted") == [first.job.id]
        second = catalog.claim_evaluation("fresh", 600.0)
        assert (second.job.id, second.attempt) == (first.job.id, 2)
        row = MetricRow("r", 1, "coverage", METRICS_VERSION, "c1", {"n_pairs": 1})
        with pytest.raises(StaleAttempt):
            catalog.finish_evaluation(first.job.id, first.attempt, metrics=[row])
        assert catalog.get_metrics("r", 1, "coverage", METRICS_VERSION, "c1") is None
    finally:
        catalog.close()
