"""The durable queue of evaluation jobs: the stages of an experiment's evaluation
(evaluation/stages.py), queued, claimed, leased and ended like runs, and their results stored
with the job's end.

* **Which status changes are legal**: ``storage.states.EVALUATION_TRANSITIONS``. A job is
  enqueued once under its id (an experiment, a stage and what it is of): enqueueing it again
  changes nothing, so whoever schedules may do it as often as it likes.
* **Fencing.** Each claim opens a numbered attempt; only the current attempt of a running job
  may renew its lease or end it. ``finish_evaluation`` stores the job's results (metric entries
  into ``metrics``, a report and its figures into ``reports``) and marks it succeeded in ONE
  transaction, so a retried or duplicated job cannot store twice, and a result is stored whole
  or not at all.
* **Leases and restarts.** A job whose holder goes silent is queued again (``expire``); the jobs
  left running by a service that is gone are queued again at its start, without counting as a
  failure. A job that failed ``max_attempts`` times is failed, with its error, until
  ``retry_failed_evaluations`` queues it again.

Only the job manager (service/jobs/manager.py) claims, leases and ends evaluation jobs.
"""

from __future__ import annotations

import datetime as dt
import json
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import duckdb

from storage.database import Database, first, now
from storage.queue import StaleAttempt
from storage.states import EvaluationStatus, check_evaluation_transition

JOB_COLUMNS = (
    "id, experiment_id, stage, spec, status, attempts, max_attempts, error, worker, node, created_at, "
    "started_at, finished_at"
)


@dataclass(frozen=True)
class EvaluationJob:
    id: str
    experiment_id: str
    stage: str  # "run", "seed", "shared", "figures" or "experiment" (service/jobs/evaluations.py)
    spec: dict[str, Any]  # what the stage is of: a run and checkpoint, a seed and checkpoint, the checkpoints
    status: EvaluationStatus
    attempts: int
    max_attempts: int
    error: str | None
    worker: str | None
    node: str | None
    created_at: dt.datetime
    started_at: dt.datetime | None
    finished_at: dt.datetime | None


@dataclass(frozen=True)
class MetricRow:
    """One metric entry or coverage of a run, as the ``metrics`` table keys it."""

    run_id: str
    checkpoint: int
    encoder: str
    version: str
    data_key: str
    values: dict[str, Any]


@dataclass(frozen=True)
class ReportRow:
    """A report's JSON or a figure, as the ``reports`` table keys it."""

    key: str
    version: str
    data_key: str
    body: bytes


@dataclass(frozen=True)
class EvaluationClaim:
    job: EvaluationJob
    attempt: int


def _job(row: tuple) -> EvaluationJob:
    values = list(row)
    values[3] = json.loads(values[3])
    values[4] = EvaluationStatus(values[4])
    return EvaluationJob(*values)


class EvaluationQueue(Database):
    def enqueue_evaluation(
        self, job_id: str, experiment_id: str, stage: str, spec: dict[str, Any], max_attempts: int
    ) -> bool:
        """Queue the job unless it exists (in any status); True if it was queued now."""
        with self._transaction() as cur:
            if first(cur.execute("SELECT 1 FROM evaluation_jobs WHERE id = ?", [job_id]).fetchall()):
                return False
            cur.execute(
                "INSERT INTO evaluation_jobs (id, experiment_id, stage, spec, status, attempts, max_attempts, "
                "created_at, updated_at) VALUES (?, ?, ?, ?, ?, 0, ?, ?, ?)",
                [job_id, experiment_id, stage, json.dumps(spec), EvaluationStatus.QUEUED, max_attempts, now(), now()],
            )
            return True

    def evaluation_jobs(self, experiment_id: str) -> list[EvaluationJob]:
        rows = (
            self._cursor()
            .execute(
                f"SELECT {JOB_COLUMNS} FROM evaluation_jobs WHERE experiment_id = ? ORDER BY queue_order",
                [experiment_id],
            )
            .fetchall()
        )
        return [_job(r) for r in rows]

    def get_evaluation(self, job_id: str) -> EvaluationJob | None:
        row = first(
            self._cursor().execute(f"SELECT {JOB_COLUMNS} FROM evaluation_jobs WHERE id = ?", [job_id]).fetchall()
        )
        return None if row is None else _job(row)

    def evaluation_attempts(self, job_id: str) -> list[dict[str, Any]]:
        rows = (
            self._cursor()
            .execute(
                "SELECT attempt, worker, node, started_at, finished_at, outcome, error FROM evaluation_attempts "
                "WHERE job_id = ? ORDER BY attempt",
                [job_id],
            )
            .fetchall()
        )
        keys = ("attempt", "worker", "node", "started_at", "finished_at", "outcome", "error")
        return [dict(zip(keys, r, strict=True)) for r in rows]

    def claim_evaluation(self, worker: str, lease_seconds: float) -> EvaluationClaim | None:
        """The oldest queued evaluation job, as a new attempt held by ``worker`` for one lease."""
        with self._transaction() as cur:
            row = first(
                cur.execute(
                    f"SELECT {JOB_COLUMNS} FROM evaluation_jobs WHERE status = ? ORDER BY queue_order LIMIT 1",
                    [EvaluationStatus.QUEUED],
                ).fetchall()
            )
            if row is None:
                return None
            job = _job(row)
            check_evaluation_transition(job.status, EvaluationStatus.RUNNING)
            attempt, at = job.attempts + 1, now()
            cur.execute(
                "UPDATE evaluation_jobs SET status = ?, attempts = ?, worker = ?, node = NULL, "
                "lease_expires_at = ?, started_at = ?, updated_at = ? WHERE id = ?",
                [EvaluationStatus.RUNNING, attempt, worker, at + dt.timedelta(seconds=lease_seconds), at, at, job.id],
            )
            cur.execute(
                "INSERT INTO evaluation_attempts (job_id, attempt, worker, started_at) VALUES (?, ?, ?, ?)",
                [job.id, attempt, worker, at],
            )
        claimed = self.get_evaluation(job.id)
        assert claimed is not None
        return EvaluationClaim(claimed, attempt)

    def _current_evaluation(self, cur: duckdb.DuckDBPyConnection, job_id: str, attempt: int) -> None:
        row = first(cur.execute("SELECT status, attempts FROM evaluation_jobs WHERE id = ?", [job_id]).fetchall())
        if row is None or row[0] != EvaluationStatus.RUNNING or row[1] != attempt:
            raise StaleAttempt(f"evaluation job {job_id}: attempt {attempt} is not its running attempt")

    def set_evaluation_worker(self, job_id: str, attempt: int, worker: str, node: str | None) -> None:
        """Who runs the attempt, and on which node (a Ray node id; the host for the local pool)."""
        with self._transaction() as cur:
            self._current_evaluation(cur, job_id, attempt)
            cur.execute("UPDATE evaluation_jobs SET worker = ?, node = ? WHERE id = ?", [worker, node, job_id])
            cur.execute(
                "UPDATE evaluation_attempts SET worker = ?, node = ? WHERE job_id = ? AND attempt = ?",
                [worker, node, job_id, attempt],
            )

    def renew_evaluation_lease(self, job_id: str, attempt: int, lease_seconds: float) -> None:
        with self._transaction() as cur:
            self._current_evaluation(cur, job_id, attempt)
            cur.execute(
                "UPDATE evaluation_jobs SET lease_expires_at = ? WHERE id = ?",
                [now() + dt.timedelta(seconds=lease_seconds), job_id],
            )

    def finish_evaluation(
        self,
        job_id: str,
        attempt: int,
        *,
        metrics: Sequence[MetricRow] = (),
        reports: Sequence[ReportRow] = (),
        error: str | None = None,
        counts: bool = True,
    ) -> EvaluationJob:
        """End the running attempt: without ``error``, store its results and mark the job
        succeeded, in one transaction; with one, queue it again (failed once ``max_attempts``
        counted failures are used up; ``counts=False``: an interruption, not a failure)."""
        with self._transaction() as cur:
            self._current_evaluation(cur, job_id, attempt)
            job = _job(
                first(cur.execute(f"SELECT {JOB_COLUMNS} FROM evaluation_jobs WHERE id = ?", [job_id]).fetchall())
            )
            at = now()
            if error is None:
                status, outcome = EvaluationStatus.SUCCEEDED, "succeeded"
                for m in metrics:
                    cur.execute(
                        "INSERT OR REPLACE INTO metrics VALUES (?, ?, ?, ?, ?, ?, ?)",
                        [m.run_id, m.checkpoint, m.encoder, m.version, m.data_key, json.dumps(m.values), at],
                    )
                for r in reports:
                    cur.execute(
                        "INSERT OR REPLACE INTO reports VALUES (?, ?, ?, ?, ?, ?)",
                        [job.experiment_id, r.key, r.version, r.data_key, r.body, at],
                    )
            else:
                failures = (
                    1
                    + first(
                        cur.execute(
                            "SELECT count(*) FROM evaluation_attempts WHERE job_id = ? AND outcome = 'error'", [job_id]
                        ).fetchall()
                    )[0]
                )
                used_up = counts and failures >= job.max_attempts
                status = EvaluationStatus.FAILED if used_up else EvaluationStatus.QUEUED
                outcome = "error" if counts else "interrupted"
            check_evaluation_transition(job.status, status)
            cur.execute(
                "UPDATE evaluation_jobs SET status = ?, error = ?, lease_expires_at = NULL, updated_at = ?, "
                "finished_at = ? WHERE id = ?",
                [status, error, at, at if status != EvaluationStatus.QUEUED else None, job_id],
            )
            cur.execute(
                "UPDATE evaluation_attempts SET finished_at = ?, outcome = ?, error = ? "
                "WHERE job_id = ? AND attempt = ?",
                [at, outcome, error, job_id, attempt],
            )
        finished = self.get_evaluation(job_id)
        assert finished is not None
        return finished

    def retry_failed_evaluations(self, experiment_id: str) -> list[str]:
        """Queue the experiment's failed evaluation jobs again, each with a fresh count of attempts."""
        with self._transaction() as cur:
            rows = cur.execute(
                "SELECT id FROM evaluation_jobs WHERE experiment_id = ? AND status = ?",
                [experiment_id, EvaluationStatus.FAILED],
            ).fetchall()
            ids = [r[0] for r in rows]
            for job_id in ids:
                check_evaluation_transition(EvaluationStatus.FAILED, EvaluationStatus.QUEUED)
                cur.execute(
                    "UPDATE evaluation_attempts SET outcome = 'error (retried)' WHERE job_id = ? AND outcome = 'error'",
                    [job_id],
                )
                cur.execute(
                    "UPDATE evaluation_jobs SET status = ?, updated_at = ?, finished_at = NULL WHERE id = ?",
                    [EvaluationStatus.QUEUED, now(), job_id],
                )
        return ids

    def _requeue_evaluations(self, where: str, params: list[Any], reason: str) -> list[str]:
        with self._transaction() as cur:
            rows = cur.execute(
                f"SELECT id, attempts FROM evaluation_jobs WHERE status = ? AND {where}",
                [EvaluationStatus.RUNNING, *params],
            ).fetchall()
            at = now()
            for job_id, attempt in rows:
                cur.execute(
                    "UPDATE evaluation_jobs SET status = ?, lease_expires_at = NULL, updated_at = ? WHERE id = ?",
                    [EvaluationStatus.QUEUED, at, job_id],
                )
                cur.execute(
                    "UPDATE evaluation_attempts SET finished_at = ?, outcome = 'lost', error = ? "
                    "WHERE job_id = ? AND attempt = ?",
                    [at, reason, job_id, attempt],
                )
        return [r[0] for r in rows]

    def requeue_orphan_evaluations(self, reason: str) -> list[str]:
        """The jobs a previous service left running: queued again (their workers are gone)."""
        return self._requeue_evaluations("TRUE", [], reason)

    def expire_evaluation_leases(self) -> list[str]:
        return self._requeue_evaluations("lease_expires_at < ?", [now()], "its worker's lease expired")
