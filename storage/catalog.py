"""The DuckDB catalog: the only module that speaks SQL.

The contract (like Optuna's storages and procrastinate's job manager):

* **Who writes.** DuckDB lets one process open a file read-write, and that process locks
  every other one out, readers too. So exactly one process, the service (or ``sanex run``
  for its own file), opens the catalog; worker processes never do. They hand finished
  episodes back to it as Arrow tables. Inside the process, writes are serialised by one lock
  and every thread reads through its own cursor.
* **What is durable when.** ``store_episode`` commits an episode's pairs, its control-step
  trajectory, its episode row, the strategy checkpoint and the run's progress in one
  transaction: an episode is stored whole or not at all, and a committed episode survives a
  crash of any process (DuckDB's write-ahead log).
* **Which status changes are legal** (``TRANSITIONS``): queued -> running | cancelled;
  running -> queued (a lost or failed attempt, retried) | succeeded | failed | cancelled.
  succeeded, failed and cancelled are final. Each claim opens a numbered attempt, and only the
  current attempt of a running run may store episodes or finish it (a fencing token), so a
  job never runs twice at the same time and a stale worker cannot write.
"""

from __future__ import annotations

import datetime as dt
import json
import threading
import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import duckdb
import pyarrow as pa

SCHEMA = (Path(__file__).with_name("schema.sql")).read_text()

QUEUED, RUNNING, SUCCEEDED, FAILED, CANCELLED = "queued", "running", "succeeded", "failed", "cancelled"
TERMINAL = frozenset({SUCCEEDED, FAILED, CANCELLED})
TRANSITIONS: dict[str, frozenset[str]] = {
    QUEUED: frozenset({RUNNING, CANCELLED}),
    RUNNING: frozenset({QUEUED, SUCCEEDED, FAILED, CANCELLED}),
    SUCCEEDED: frozenset(),
    FAILED: frozenset(),
    CANCELLED: frozenset(),
}

RUN_COLUMNS = (
    "id, experiment_id, variant, seed, config, config_hash, status, episodes_done, episodes_total, attempts, "
    "max_attempts, error, partial, cancel_requested, code_version, package_versions, worker, lease_expires_at, "
    "created_at, started_at, finished_at, updated_at"
)


OUTCOMES = frozenset({SUCCEEDED, CANCELLED, "lost", "error", "interrupted"})


class StaleAttempt(Exception):
    """The caller is not (or no longer) the current attempt of a running run."""


class IllegalTransition(Exception):
    pass


@dataclass(frozen=True)
class RunRecord:
    id: str
    experiment_id: str | None
    variant: str
    seed: int
    config: dict[str, Any]
    config_hash: str
    status: str
    episodes_done: int
    episodes_total: int
    attempts: int
    max_attempts: int
    error: str | None
    partial: bool
    cancel_requested: bool
    code_version: str
    package_versions: dict[str, str]
    worker: str | None
    lease_expires_at: dt.datetime | None
    created_at: dt.datetime
    started_at: dt.datetime | None
    finished_at: dt.datetime | None
    updated_at: dt.datetime


@dataclass(frozen=True)
class ExperimentRecord:
    id: str
    name: str | None
    spec_hash: str
    spec: dict[str, Any]
    created_at: dt.datetime


@dataclass(frozen=True)
class NewRun:
    variant: str
    seed: int
    config: dict[str, Any]
    config_hash: str
    episodes_total: int


@dataclass(frozen=True)
class Claim:
    run: RunRecord
    attempt: int


def _first(rows: list[tuple]) -> tuple | None:
    # DuckDB 2 keeps a half-fetched result open on the connection: always fetch all.
    return rows[0] if rows else None


def _now() -> dt.datetime:
    return dt.datetime.now(dt.UTC)


def new_id(prefix: str) -> str:
    return f"{prefix}_{uuid.uuid4().hex[:12]}"


def _run(row: tuple) -> RunRecord:
    values = list(row)
    values[4] = json.loads(values[4])
    values[15] = json.loads(values[15])
    return RunRecord(*values)


class Catalog:
    def __init__(self, path: str | Path, *, read_only: bool = False, memory_limit: str | None = None) -> None:
        """``memory_limit`` caps DuckDB's buffer pool (a size such as "1GiB"; None: DuckDB's default)."""
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        config = {"memory_limit": memory_limit} if memory_limit is not None else {}
        self._con = duckdb.connect(str(self.path), read_only=read_only, config=config)
        self._write = threading.Lock()
        self._local = threading.local()
        if not read_only:
            self._con.execute(SCHEMA)

    # -- plumbing ------------------------------------------------------------------------
    def _cursor(self) -> duckdb.DuckDBPyConnection:
        cursor = getattr(self._local, "cursor", None)
        if cursor is None:
            cursor = self._local.cursor = self._con.cursor()
        return cursor

    @contextmanager
    def _transaction(self) -> Iterator[duckdb.DuckDBPyConnection]:
        with self._write:
            cur = self._cursor()
            cur.execute("BEGIN TRANSACTION")
            try:
                yield cur
                cur.execute("COMMIT")
            except BaseException:
                try:
                    cur.execute("ROLLBACK")
                except duckdb.Error:
                    pass  # a failed COMMIT has already rolled back
                raise

    def close(self) -> None:
        self._con.close()

    def memory_limit(self) -> str:
        """DuckDB's buffer-pool cap on this connection, as DuckDB prints it."""
        return self._cursor().execute("SELECT current_setting('memory_limit')").fetchall()[0][0]

    # -- experiments and runs --------------------------------------------------------------
    def create_experiment(
        self,
        name: str | None,
        spec: dict[str, Any],
        spec_hash: str,
        runs: list[NewRun],
        *,
        code_version: str,
        package_versions: dict[str, str],
        max_attempts: int,
        force: bool = False,
    ) -> tuple[ExperimentRecord, bool]:
        """Create an experiment and its queued runs; returns (experiment, created). Unless
        ``force``, an experiment of the same spec hash is returned instead of a new one."""
        with self._transaction() as cur:
            if not force:
                row = _first(
                    cur.execute(
                        "SELECT id, name, spec_hash, spec, created_at FROM experiments WHERE spec_hash = ? "
                        "ORDER BY created_at LIMIT 1",
                        [spec_hash],
                    ).fetchall()
                )
                if row:
                    return self._experiment(row), False
            now = _now()
            exp_id = new_id("exp")
            cur.execute(
                "INSERT INTO experiments VALUES (?, ?, ?, ?, ?)", [exp_id, name, spec_hash, json.dumps(spec), now]
            )
            versions = json.dumps(package_versions)
            for run in runs:
                cur.execute(
                    f"INSERT INTO runs ({RUN_COLUMNS}) VALUES (?, ?, ?, ?, ?, ?, '{QUEUED}', 0, ?, 0, ?, NULL, "
                    "FALSE, FALSE, "
                    "?, ?, NULL, NULL, ?, NULL, NULL, ?)",
                    [
                        new_id("run"),
                        exp_id,
                        run.variant,
                        run.seed,
                        json.dumps(run.config),
                        run.config_hash,
                        run.episodes_total,
                        max_attempts,
                        code_version,
                        versions,
                        now,
                        now,
                    ],
                )
            return ExperimentRecord(exp_id, name, spec_hash, spec, now), True

    @staticmethod
    def _experiment(row: tuple) -> ExperimentRecord:
        return ExperimentRecord(row[0], row[1], row[2], json.loads(row[3]), row[4])

    def get_experiment(self, experiment_id: str) -> ExperimentRecord | None:
        row = _first(
            self._cursor()
            .execute("SELECT id, name, spec_hash, spec, created_at FROM experiments WHERE id = ?", [experiment_id])
            .fetchall()
        )
        return self._experiment(row) if row else None

    def list_experiments(self, limit: int = 100, offset: int = 0) -> list[ExperimentRecord]:
        rows = (
            self._cursor()
            .execute(
                "SELECT id, name, spec_hash, spec, created_at FROM experiments "
                "ORDER BY created_at DESC, id LIMIT ? OFFSET ?",
                [limit, offset],
            )
            .fetchall()
        )
        return [self._experiment(r) for r in rows]

    def get_run(self, run_id: str) -> RunRecord | None:
        row = _first(self._cursor().execute(f"SELECT {RUN_COLUMNS} FROM runs WHERE id = ?", [run_id]).fetchall())
        return _run(row) if row else None

    def list_runs(self, experiment_id: str | None = None) -> list[RunRecord]:
        if experiment_id is None:
            rows = self._cursor().execute(f"SELECT {RUN_COLUMNS} FROM runs ORDER BY queue_order").fetchall()
        else:
            rows = (
                self._cursor()
                .execute(
                    f"SELECT {RUN_COLUMNS} FROM runs WHERE experiment_id = ? ORDER BY queue_order", [experiment_id]
                )
                .fetchall()
            )
        return [_run(r) for r in rows]

    def create_run(
        self,
        run_id: str,
        variant: str,
        seed: int,
        config: dict[str, Any],
        config_hash: str,
        episodes_total: int,
        *,
        code_version: str,
        package_versions: dict[str, str],
    ) -> RunRecord:
        """A run outside any experiment (``sanex run``), created directly as running."""
        with self._transaction() as cur:
            now = _now()
            cur.execute(
                f"INSERT INTO runs ({RUN_COLUMNS}) VALUES (?, NULL, ?, ?, ?, ?, '{RUNNING}', 0, ?, 1, 1, NULL, "
                "FALSE, FALSE, "
                "?, ?, 'cli', NULL, ?, ?, NULL, ?)",
                [
                    run_id,
                    variant,
                    seed,
                    json.dumps(config),
                    config_hash,
                    episodes_total,
                    code_version,
                    json.dumps(package_versions),
                    now,
                    now,
                    now,
                ],
            )
            cur.execute("INSERT INTO attempts VALUES (?, 1, 'cli', 0, ?, NULL, NULL, NULL)", [run_id, now])
        run = self.get_run(run_id)
        assert run is not None
        return run

    # -- the queue ---------------------------------------------------------------------------
    def claim_next(self, worker: str, lease_seconds: float) -> Claim | None:
        """The oldest queued run becomes running under a new attempt held by ``worker``."""
        with self._transaction() as cur:
            row = _first(
                cur.execute(
                    f"SELECT id, episodes_done FROM runs WHERE status = '{QUEUED}' ORDER BY queue_order LIMIT 1"
                ).fetchall()
            )
            if row is None:
                return None
            run_id, first_episode = row
            now = _now()
            cur.execute(
                f"UPDATE runs SET status = '{RUNNING}', attempts = attempts + 1, worker = ?, lease_expires_at = ?, "
                "started_at = coalesce(started_at, ?), updated_at = ? WHERE id = ?",
                [worker, now + dt.timedelta(seconds=lease_seconds), now, now, run_id],
            )
            attempt = _first(cur.execute("SELECT attempts FROM runs WHERE id = ?", [run_id]).fetchall())[0]
            cur.execute(
                "INSERT INTO attempts VALUES (?, ?, ?, ?, ?, NULL, NULL, NULL)",
                [run_id, attempt, worker, first_episode, now],
            )
        run = self.get_run(run_id)
        assert run is not None
        return Claim(run, attempt)

    def _current(self, cur: duckdb.DuckDBPyConnection, run_id: str, attempt: int) -> tuple:
        row = _first(
            cur.execute(
                "SELECT status, attempts, episodes_done, episodes_total, cancel_requested, max_attempts "
                "FROM runs WHERE id = ?",
                [run_id],
            ).fetchall()
        )
        if row is None or row[0] != RUNNING or row[1] != attempt:
            raise StaleAttempt(f"run {run_id} attempt {attempt} is not the running attempt")
        return row

    def renew_lease(self, run_id: str, attempt: int, lease_seconds: float) -> bool:
        """Extend the lease; returns whether a cancel was requested."""
        with self._transaction() as cur:
            row = self._current(cur, run_id, attempt)
            cur.execute(
                "UPDATE runs SET lease_expires_at = ? WHERE id = ?",
                [_now() + dt.timedelta(seconds=lease_seconds), run_id],
            )
            return bool(row[4])

    def store_episode(
        self,
        run_id: str,
        attempt: int,
        episode: int,
        pairs: pa.Table,
        control_steps: pa.Table,
        checkpoint: bytes,
        timings: dict[str, float],
        train_losses: list[float],
        lease_seconds: float = 600.0,
    ) -> bool:
        """Commit one whole episode; returns whether the run should stop (cancel requested)."""
        with self._transaction() as cur:
            _, _, done, total, cancel, _ = self._current(cur, run_id, attempt)
            if episode != done or episode >= total:
                raise StaleAttempt(f"run {run_id} expects episode {done}, got {episode}")
            cur.register("_pairs", pairs)
            cur.register("_control", control_steps)
            try:
                cur.execute("INSERT INTO pairs SELECT * FROM _pairs")
                cur.execute("INSERT INTO control_steps SELECT * FROM _control")
            finally:
                cur.unregister("_pairs")
                cur.unregister("_control")
            now = _now()
            cur.execute(
                "INSERT INTO episodes (run_id, episode, attempt, stored_at, seconds, physics_s, decide_s, fit_s, "
                "train_losses, peak_rss_mb) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                [
                    run_id,
                    episode,
                    attempt,
                    now,
                    timings.get("total", 0.0),
                    timings.get("physics", 0.0),
                    timings.get("decide", 0.0),
                    timings.get("fit", 0.0),
                    list(train_losses),
                    timings.get("peak_rss_mb"),
                ],
            )
            cur.execute("INSERT INTO checkpoints VALUES (?, ?, ?)", [run_id, episode, checkpoint])
            cur.execute(
                "UPDATE runs SET episodes_done = episodes_done + 1, lease_expires_at = ?, updated_at = ? WHERE id = ?",
                [now + dt.timedelta(seconds=lease_seconds), now, run_id],
            )
            return bool(cancel)

    def finish_attempt(self, run_id: str, attempt: int, outcome: str, error: str | None = None) -> RunRecord:
        """End the current attempt with one of ``OUTCOMES``:

        ``succeeded`` (every episode stored) and ``cancelled`` are final; ``lost`` (the worker
        died) and ``error`` (the job raised) queue the run again until ``max_attempts`` such
        failures, then fail it with the reason; ``interrupted`` (a graceful shutdown) queues it
        again without counting as a failure.
        """
        if outcome not in OUTCOMES:
            raise IllegalTransition(f"unknown outcome {outcome!r}")
        with self._transaction() as cur:
            _, _, done, total, cancel, max_attempts = self._current(cur, run_id, attempt)
            cur.execute(
                "UPDATE attempts SET finished_at = ?, outcome = ?, error = ? WHERE run_id = ? AND attempt = ?",
                [_now(), outcome, error, run_id, attempt],
            )
            if outcome == SUCCEEDED and done != total:
                raise IllegalTransition(f"run {run_id} has {done} of {total} episodes")
            if outcome in (SUCCEEDED, CANCELLED):
                status = outcome
            elif outcome == "interrupted":
                status = QUEUED
            else:
                failures = _first(
                    cur.execute(
                        "SELECT count(*) FROM attempts WHERE run_id = ? AND outcome IN ('lost', 'error')", [run_id]
                    ).fetchall()
                )[0]
                status = QUEUED if failures < max_attempts else FAILED
                if status == FAILED:
                    error = f"gave up after {failures} failed attempts; last: {error}"
            if status == QUEUED and cancel:
                status = CANCELLED  # asked to stop: not worth another attempt
            self._transition(cur, run_id, RUNNING, status, error=error, partial=status == CANCELLED and done < total)
        run = self.get_run(run_id)
        assert run is not None
        return run

    def set_worker(self, run_id: str, attempt: int, worker: str) -> None:
        with self._transaction() as cur:
            self._current(cur, run_id, attempt)
            cur.execute("UPDATE runs SET worker = ? WHERE id = ?", [worker, run_id])
            cur.execute("UPDATE attempts SET worker = ? WHERE run_id = ? AND attempt = ?", [worker, run_id, attempt])

    def _transition(
        self,
        cur: duckdb.DuckDBPyConnection,
        run_id: str,
        old: str,
        new: str,
        *,
        error: str | None = None,
        partial: bool = False,
    ) -> None:
        if new not in TRANSITIONS[old]:
            raise IllegalTransition(f"{old} -> {new}")
        now = _now()
        final = new in TERMINAL
        cur.execute(
            "UPDATE runs SET status = ?, error = coalesce(?, error), partial = ?, updated_at = ?, "
            "finished_at = CASE WHEN ? THEN ? ELSE finished_at END, "
            "lease_expires_at = CASE WHEN ? = 'running' THEN lease_expires_at ELSE NULL END "
            "WHERE id = ? AND status = ?",
            [new, error, partial, now, final, now, new, run_id, old],
        )

    def request_cancel(self, run_id: str) -> RunRecord | None:
        """A queued run is cancelled at once; a running one stops after its current episode."""
        with self._transaction() as cur:
            row = _first(cur.execute("SELECT status FROM runs WHERE id = ?", [run_id]).fetchall())
            if row is None:
                return None
            if row[0] == QUEUED:
                done = _first(cur.execute("SELECT episodes_done FROM runs WHERE id = ?", [run_id]).fetchall())[0]
                self._transition(cur, run_id, QUEUED, CANCELLED, partial=done > 0)
            elif row[0] == RUNNING:
                cur.execute("UPDATE runs SET cancel_requested = TRUE, updated_at = ? WHERE id = ?", [_now(), run_id])
        return self.get_run(run_id)

    def requeue_orphans(self, reason: str) -> list[str]:
        """Runs left running by a process that is gone (at start-up): their attempt is lost."""
        rows = self._cursor().execute(f"SELECT id, attempts FROM runs WHERE status = '{RUNNING}'").fetchall()
        for run_id, attempt in rows:
            self.finish_attempt(run_id, attempt, "lost", reason)
        return [r[0] for r in rows]

    def expire_leases(self) -> list[str]:
        """Running runs whose holder stopped renewing its lease: the attempt is lost."""
        rows = (
            self._cursor()
            .execute(
                f"SELECT id, attempts, worker FROM runs WHERE status = '{RUNNING}' AND lease_expires_at < ?", [_now()]
            )
            .fetchall()
        )
        expired = []
        for run_id, attempt, worker in rows:
            try:
                self.finish_attempt(run_id, attempt, "lost", f"lease of worker {worker} expired")
                expired.append(run_id)
            except StaleAttempt:
                continue
        return expired

    # -- reading results ------------------------------------------------------------------------
    def attempts(self, run_id: str) -> list[dict[str, Any]]:
        cur = self._cursor().execute(
            "SELECT attempt, worker, first_episode, started_at, finished_at, outcome, error FROM attempts "
            "WHERE run_id = ? ORDER BY attempt",
            [run_id],
        )
        names = [d[0] for d in cur.description]
        return [dict(zip(names, row, strict=False)) for row in cur.fetchall()]

    def episodes(self, run_id: str) -> list[dict[str, Any]]:
        cur = self._cursor().execute(
            "SELECT episode, attempt, stored_at, seconds, physics_s, decide_s, fit_s, train_losses, peak_rss_mb "
            "FROM episodes "
            "WHERE run_id = ? ORDER BY episode",
            [run_id],
        )
        names = [d[0] for d in cur.description]
        return [dict(zip(names, row, strict=False)) for row in cur.fetchall()]

    def resume_point(self, run_id: str) -> tuple[int, pa.Table, bytes | None]:
        """(episodes stored, their pairs in order, the checkpoint written with the last one)."""
        cur = self._cursor()
        done = _first(cur.execute("SELECT episodes_done FROM runs WHERE id = ?", [run_id]).fetchall())[0]
        row = _first(
            cur.execute(
                "SELECT episode, state FROM checkpoints WHERE run_id = ? ORDER BY episode DESC LIMIT 1", [run_id]
            ).fetchall()
        )
        pairs = self.pairs_table(run_id)
        if done and (row is None or row[0] != done - 1):
            raise RuntimeError(f"run {run_id}: checkpoint does not match {done} stored episodes")
        return done, pairs, (row[1] if row else None)

    def checkpoint(self, run_id: str, episode: int) -> bytes | None:
        """The strategy state stored with ``episode`` (0-based) of a run."""
        row = _first(
            self._cursor()
            .execute("SELECT state FROM checkpoints WHERE run_id = ? AND episode = ?", [run_id, episode])
            .fetchall()
        )
        return row[0] if row else None

    def _select(
        self, table: str, run_id: str, episode_from: int | None, episode_to: int | None, order: str
    ) -> tuple[str, list[Any]]:
        sql = f"SELECT * FROM {table} WHERE run_id = ?"
        params: list[Any] = [run_id]
        if episode_from is not None:
            sql += " AND episode >= ?"
            params.append(episode_from)
        if episode_to is not None:
            sql += " AND episode <= ?"
            params.append(episode_to)
        return sql + f" ORDER BY {order}", params

    def pairs_table(self, run_id: str, episode_from: int | None = None, episode_to: int | None = None) -> pa.Table:
        sql, params = self._select("pairs", run_id, episode_from, episode_to, "episode, step")
        return self._cursor().sql(sql, params=params).to_arrow_table()

    def pairs_reader(
        self, run_id: str, episode_from: int | None = None, episode_to: int | None = None, batch_rows: int = 10_000
    ) -> pa.RecordBatchReader:
        """The pairs as a stream of record batches, never the whole table in memory."""
        sql, params = self._select("pairs", run_id, episode_from, episode_to, "episode, step")
        return self._con.cursor().sql(sql, params=params).to_arrow_reader(batch_rows)

    def control_steps_table(
        self, run_id: str, episode_from: int | None = None, episode_to: int | None = None
    ) -> pa.Table:
        sql, params = self._select("control_steps", run_id, episode_from, episode_to, "episode, step, control_step")
        return self._cursor().sql(sql, params=params).to_arrow_table()

    # -- metric values, stored with the metric's version --------------------------------------------
    def get_metrics(self, run_id: str, checkpoint: int, encoder: str, version: str, data_key: str) -> dict | None:
        """Stored values, or None when missing or stale (another version or other data)."""
        row = _first(
            self._cursor()
            .execute(
                "SELECT values FROM metrics "
                "WHERE run_id = ? AND checkpoint = ? AND encoder = ? AND version = ? AND data_key = ?",
                [run_id, checkpoint, encoder, version, data_key],
            )
            .fetchall()
        )
        return json.loads(row[0]) if row else None

    def put_metrics(
        self, run_id: str, checkpoint: int, encoder: str, version: str, data_key: str, values: dict
    ) -> None:
        with self._transaction() as cur:
            cur.execute(
                "INSERT OR REPLACE INTO metrics VALUES (?, ?, ?, ?, ?, ?, ?)",
                [run_id, checkpoint, encoder, version, data_key, json.dumps(values), _now()],
            )

    def get_report(self, experiment_id: str, key: str, version: str, data_key: str) -> bytes | None:
        row = _first(
            self._cursor()
            .execute(
                "SELECT body FROM reports WHERE experiment_id = ? AND key = ? AND version = ? AND data_key = ?",
                [experiment_id, key, version, data_key],
            )
            .fetchall()
        )
        return row[0] if row else None

    def put_report(self, experiment_id: str, key: str, version: str, data_key: str, body: bytes) -> None:
        with self._transaction() as cur:
            cur.execute(
                "INSERT OR REPLACE INTO reports VALUES (?, ?, ?, ?, ?, ?)",
                [experiment_id, key, version, data_key, body, _now()],
            )

    def checkpoints(self, run_id: str) -> dict[int, bytes]:
        """Every stored strategy checkpoint of a run, by episode."""
        rows = (
            self._cursor()
            .execute("SELECT episode, state FROM checkpoints WHERE run_id = ? ORDER BY episode", [run_id])
            .fetchall()
        )
        return {int(e): bytes(state) for e, state in rows}

    def commanded_velocity_table(self, run_id: str) -> pa.Table:
        """The blended velocity commands of a run at control-step resolution (for smoothness)."""
        return (
            self._cursor()
            .sql(
                "SELECT episode, step, control_step, v1, v2, v3, v4, v5, v6, v7 FROM control_steps WHERE run_id = ? "
                "ORDER BY episode, step, control_step",
                params=[run_id],
            )
            .to_arrow_table()
        )

    def count_pairs(self, run_id: str) -> int:
        return _first(self._cursor().execute("SELECT count(*) FROM pairs WHERE run_id = ?", [run_id]).fetchall())[0]
