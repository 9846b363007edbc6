"""The durable queue: experiments, runs, their attempts and leases, and the one write of episodes.

* **Which status changes are legal**: ``storage.states.TRANSITIONS``. A claim takes only a
  queued run; every other change (ending an attempt, cancelling) is checked against the table.
  Each claim opens a numbered attempt, and only the current attempt of a running run may store
  episodes, renew its lease or end it (a fencing token), so a job never runs twice at the same
  time and a stale worker cannot write.
* **What is durable when.** ``store_episode`` commits an episode's pairs, its control-step
  trajectory, its episode row, the strategy checkpoint and the run's progress in one
  transaction: an episode is stored whole or not at all, and a committed episode survives a
  crash of any process (DuckDB's write-ahead log). Episodes of other runs handed in meanwhile
  share that transaction (group commit); none is answered before it is committed. A run
  resumes after its last committed episode, from the checkpoint stored with it.
* **Leases.** A claim holds the run for ``lease_seconds``; every stored episode and every
  renewal extends it. A holder that stops renewing loses its attempt (``expire_leases``), and so
  do the attempts left running by a process that is gone (``requeue_orphans``).

Only the job manager (service/jobs/manager.py) claims runs, renews leases, reads resume points,
stores episodes and ends attempts, those of ``sanex run``'s own run too (``create_run``: no queue
hands it out). The routers read, cancel, tag and delete experiments; ``delete_experiment`` removes
one with everything stored for it in one transaction, and only once none of its runs is queued or
running.
"""

from __future__ import annotations

import datetime as dt
import json
import threading
import uuid
from collections.abc import Sized
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import duckdb
import pyarrow as pa

from storage import events
from storage.database import Database, first, now
from storage.states import (
    ACTIVE,
    EXPERIMENT_STATUS,
    TERMINAL,
    IllegalTransition,
    Outcome,
    RunStatus,
    check_transition,
)

RUN_COLUMNS = (
    "id, experiment_id, variant, seed, config, config_hash, status, episodes_done, episodes_total, attempts, "
    "max_attempts, error, partial, cancel_requested, code_version, package_versions, worker, lease_expires_at, "
    "created_at, started_at, finished_at, updated_at, grid_point"
)
EXPERIMENT_COLUMNS = "id, name, spec_hash, spec, created_at, tags, notes"
FAILURES = (Outcome.LOST, Outcome.ERROR)  # the outcomes that use up one of a run's attempts
# Every table holding rows of a run, and the tables keyed by experiment, that a delete empties.
RUN_TABLES = ("pairs", "control_steps", "checkpoints", "episodes", "attempts", "metrics")
EXPERIMENT_TABLES = ("reports", "events", "evaluation_jobs")


class StaleAttempt(Exception):
    """The caller is not (or no longer) the current attempt of a running run."""


class ExperimentActive(Exception):
    """An experiment with runs still queued or running cannot be deleted."""


@dataclass(frozen=True)
class RunRecord:
    id: str
    experiment_id: str | None
    variant: str
    seed: int
    config: dict[str, Any]
    config_hash: str
    status: RunStatus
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
    grid_point: dict[str, Any] = field(default_factory=dict)  # the sweep's overrides applied over the config


@dataclass(frozen=True)
class ExperimentRecord:
    id: str
    name: str | None
    spec_hash: str
    spec: dict[str, Any]
    created_at: dt.datetime
    tags: tuple[str, ...] = ()
    notes: str = ""


@dataclass(frozen=True)
class NewRun:
    variant: str
    seed: int
    config: dict[str, Any]
    config_hash: str
    episodes_total: int
    grid_point: dict[str, Any] = field(default_factory=dict)


class NewEpisode(Protocol):
    """What ``store_episode`` writes of one finished episode. The engine's ``EpisodeResult`` is one,
    by its attributes: storage names what it reads rather than importing the engine."""

    @property
    def episode(self) -> int: ...

    @property
    def pairs(self) -> pa.Table: ...

    @property
    def control_steps(self) -> pa.Table: ...

    @property
    def checkpoint(self) -> bytes: ...

    @property
    def train_losses(self) -> list[float]: ...

    @property
    def timings(self) -> dict[str, float]: ...


@dataclass(frozen=True)
class Claim:
    run: RunRecord
    attempt: int


def new_id(prefix: str) -> str:
    return f"{prefix}_{uuid.uuid4().hex[:12]}"


def _run(row: tuple) -> RunRecord:
    values = list(row)
    values[4] = json.loads(values[4])
    values[6] = RunStatus(values[6])
    values[15] = json.loads(values[15])
    values[22] = json.loads(values[22]) if values[22] is not None else {}
    return RunRecord(*values)


def _experiment(row: tuple) -> ExperimentRecord:
    return ExperimentRecord(row[0], row[1], row[2], json.loads(row[3]), row[4], tuple(row[5] or ()), row[6] or "")


def _marks(values: Sized) -> str:
    """One ``?`` placeholder per value."""
    return ", ".join("?" * len(values))


def _insert(cur: duckdb.DuckDBPyConnection, table: str, *rows: dict[str, Any]) -> None:
    """Rows of the same columns, by column name, in one statement (the columns left out take their
    default: NULL, or the queue order)."""
    columns = list(rows[0])
    values = ", ".join(f"({_marks(columns)})" for _ in rows)
    cur.execute(
        f"INSERT INTO {table} ({', '.join(columns)}) VALUES {values}", [row[c] for row in rows for c in columns]
    )


def _experiment_status_sql() -> str:
    """``EXPERIMENT_STATUS`` as an aggregate over the ``status`` of an experiment's runs."""
    aggregate = {"all": "bool_and", "any": "bool_or"}
    cases = " ".join(
        f"WHEN {aggregate[quantifier]}(status IN ({', '.join(repr(str(s)) for s in sorted(among))})) THEN '{status}'"
        for status, quantifier, among in EXPERIMENT_STATUS
    )
    return f"CASE {cases} ELSE '{RunStatus.SUCCEEDED}' END"


EXPERIMENT_STATUS_SQL = _experiment_status_sql()


def _where(conditions: list[tuple[str, Any]]) -> tuple[str, list[Any]]:
    """`` WHERE a AND b`` of the conditions whose value is given (not None), with their parameters."""
    given = [(sql, value) for sql, value in conditions if value is not None]
    if not given:
        return "", []
    return " WHERE " + " AND ".join(sql for sql, _ in given), [value for _, value in given]


def _experiment_filter(status: str | None, name: str | None, tag: str | None) -> tuple[str, list[Any]]:
    return _where(
        [
            (
                f"id IN (SELECT experiment_id FROM runs WHERE experiment_id IS NOT NULL "
                f"GROUP BY experiment_id HAVING {EXPERIMENT_STATUS_SQL} = ?)",
                status,
            ),
            ("contains(lower(coalesce(name, '')), lower(?))", name),
            ("list_contains(tags, ?)", tag),
        ]
    )


def _run_filter(
    experiment_id: str | None, status: str | None, variant: str | None, seed: int | None
) -> tuple[str, list[Any]]:
    return _where(
        [("experiment_id = ?", experiment_id), ("status = ?", status), ("variant = ?", variant), ("seed = ?", seed)]
    )


CURRENT_COLUMNS = "status, attempts, episodes_done, episodes_total, cancel_requested, max_attempts"


def _fenced(run_id: str, attempt: int, row: tuple | None) -> tuple:
    """The run's ``CURRENT_COLUMNS`` if ``attempt`` is its running attempt; else ``StaleAttempt``."""
    if row is None or row[0] != RunStatus.RUNNING or row[1] != attempt:
        raise StaleAttempt(f"run {run_id} attempt {attempt} is not the running attempt")
    return row


@dataclass(eq=False)
class _Upload:
    """An episode handed to ``store_episode``, and once committed or refused its outcome: whether
    its run should stop, or the error."""

    run_id: str
    attempt: int
    result: NewEpisode
    lease_seconds: float
    summary: dict[str, Any]
    outcome: bool | Exception | None = None


def _first_of_each_run(waiting: list[_Upload]) -> tuple[list[_Upload], list[_Upload]]:
    """The uploads of one commit (the first waiting of each run, the order kept) and the rest."""
    runs: set[str] = set()
    batch, rest = [], []
    for upload in waiting:
        (rest if upload.run_id in runs else batch).append(upload)
        runs.add(upload.run_id)
    return batch, rest


def _next_episode(upload: _Upload, row: tuple | None) -> bool:
    """Whether the run should stop, if ``upload`` is its running attempt's next episode (``row``:
    the run's ``CURRENT_COLUMNS``); else ``StaleAttempt``."""
    _, _, done, total, cancel, _ = _fenced(upload.run_id, upload.attempt, row)
    episode = upload.result.episode
    if episode != done or episode >= total:
        raise StaleAttempt(f"run {upload.run_id} expects episode {done}, got {episode}")
    return bool(cancel)


def _write_episodes(cur: duckdb.DuckDBPyConnection, uploads: list[_Upload], stored: dt.datetime) -> None:
    """The rows of episodes of distinct runs, each its run's next: pairs, control steps, episode
    rows, checkpoints, the runs' progress and leases, and one event each."""
    results = [u.result for u in uploads]
    cur.from_arrow(pa.concat_tables([r.pairs for r in results])).insert_into("pairs")
    cur.from_arrow(pa.concat_tables([r.control_steps for r in results])).insert_into("control_steps")
    rows = [
        {
            "run_id": u.run_id,
            "episode": u.result.episode,
            "attempt": u.attempt,
            "stored_at": stored,
            "seconds": u.result.timings.get("total", 0.0),
            "physics_s": u.result.timings.get("physics", 0.0),
            "decide_s": u.result.timings.get("decide", 0.0),
            "fit_s": u.result.timings.get("fit", 0.0),
            "train_losses": list(u.result.train_losses),
            "peak_rss_mb": u.result.timings.get("peak_rss_mb"),
        }
        for u in uploads
    ]
    _insert(cur, "episodes", *rows)
    _insert(
        cur,
        "checkpoints",
        *({"run_id": u.run_id, "episode": u.result.episode, "state": u.result.checkpoint} for u in uploads),
    )
    leases = [(u.run_id, stored + dt.timedelta(seconds=u.lease_seconds)) for u in uploads]
    cur.execute(
        "UPDATE runs SET episodes_done = episodes_done + 1, lease_expires_at = leases.lease, updated_at = ? "
        f"FROM (VALUES {', '.join(['(?, ?)'] * len(leases))}) AS leases(id, lease) WHERE runs.id = leases.id",
        [stored, *(value for lease in leases for value in lease)],
    )
    extras = [
        {"episode": row["episode"], "attempt": row["attempt"], "seconds": row["seconds"], **u.summary}
        for row, u in zip(rows, uploads, strict=True)
    ]
    events.record_runs(cur, [u.run_id for u in uploads], events.EPISODE, stored, extras)


class RunQueue(Database):
    def __init__(self, path: str | Path, **options: Any) -> None:
        super().__init__(path, **options)
        self._waiting: list[_Upload] = []  # episodes handed in, not yet taken by a commit
        self._waiting_lock = threading.Lock()
        self._storing = threading.Lock()  # held by the thread committing the waiting episodes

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
                row = first(
                    cur.execute(
                        f"SELECT {EXPERIMENT_COLUMNS} FROM experiments WHERE spec_hash = ? ORDER BY created_at LIMIT 1",
                        [spec_hash],
                    ).fetchall()
                )
                if row:
                    return _experiment(row), False
            created = now()
            experiment = ExperimentRecord(new_id("exp"), name, spec_hash, spec, created)
            _insert(
                cur,
                "experiments",
                {
                    "id": experiment.id,
                    "name": name,
                    "spec_hash": spec_hash,
                    "spec": json.dumps(spec),
                    "created_at": created,
                },
            )
            # One insert of every run (a sweep may hold thousands), queued in the order given.
            n = len(runs)
            order = sorted(r[0] for r in cur.execute("SELECT nextval('run_order') FROM range(?)", [n]).fetchall())
            run_ids = [new_id("run") for _ in runs]
            table = pa.table(
                {
                    "id": run_ids,
                    "queue_order": pa.array(order, pa.int64()),
                    "experiment_id": [experiment.id] * n,
                    "variant": [run.variant for run in runs],
                    "seed": pa.array([run.seed for run in runs], pa.int64()),
                    "config": [json.dumps(run.config) for run in runs],
                    "config_hash": [run.config_hash for run in runs],
                    "status": [str(RunStatus.QUEUED)] * n,
                    "episodes_done": pa.array([0] * n, pa.int32()),
                    "episodes_total": pa.array([run.episodes_total for run in runs], pa.int32()),
                    "attempts": pa.array([0] * n, pa.int32()),
                    "max_attempts": pa.array([max_attempts] * n, pa.int32()),
                    "partial": [False] * n,
                    "cancel_requested": [False] * n,
                    "code_version": [code_version] * n,
                    "package_versions": [json.dumps(package_versions)] * n,
                    "created_at": pa.array([created] * n, pa.timestamp("us", tz="UTC")),
                    "updated_at": pa.array([created] * n, pa.timestamp("us", tz="UTC")),
                    "grid_point": [json.dumps(run.grid_point) for run in runs],
                }
            )
            cur.register("_runs", table)
            try:
                columns = ", ".join(table.column_names)
                cur.execute(f"INSERT INTO runs ({columns}) SELECT {columns} FROM _runs")
            finally:
                cur.unregister("_runs")
            events.record_runs(cur, run_ids, events.RUN, created)
            return experiment, True

    def get_experiment(self, experiment_id: str) -> ExperimentRecord | None:
        row = first(
            self._cursor()
            .execute(f"SELECT {EXPERIMENT_COLUMNS} FROM experiments WHERE id = ?", [experiment_id])
            .fetchall()
        )
        return _experiment(row) if row else None

    def list_experiments(
        self,
        limit: int = 100,
        offset: int = 0,
        *,
        status: str | None = None,
        name: str | None = None,
        tag: str | None = None,
    ) -> list[ExperimentRecord]:
        """The newest first; ``status`` keeps those of that status (``EXPERIMENT_STATUS``), ``name``
        those whose name contains it (case-insensitive), ``tag`` those carrying that tag."""
        where, params = _experiment_filter(status, name, tag)
        rows = (
            self._cursor()
            .execute(
                f"SELECT {EXPERIMENT_COLUMNS} FROM experiments{where} ORDER BY created_at DESC, id LIMIT ? OFFSET ?",
                [*params, limit, offset],
            )
            .fetchall()
        )
        return [_experiment(r) for r in rows]

    def count_experiments(self, *, status: str | None = None, name: str | None = None, tag: str | None = None) -> int:
        """How many experiments ``list_experiments`` with these filters has in all pages."""
        where, params = _experiment_filter(status, name, tag)
        return self._cursor().execute(f"SELECT count(*) FROM experiments{where}", params).fetchall()[0][0]

    def update_experiment(
        self, experiment_id: str, *, tags: list[str] | None = None, notes: str | None = None
    ) -> ExperimentRecord | None:
        """Set the tags and/or the notes (None: left as they are); None if there is no such experiment."""
        with self._transaction() as cur:
            if tags is not None:
                cur.execute("UPDATE experiments SET tags = ? WHERE id = ?", [list(tags), experiment_id])
            if notes is not None:
                cur.execute("UPDATE experiments SET notes = ? WHERE id = ?", [notes, experiment_id])
        return self.get_experiment(experiment_id)

    def delete_experiment(self, experiment_id: str) -> bool:
        """Remove an experiment, its runs and everything stored for them (pairs, control steps,
        episodes, attempts, checkpoints, cached metrics and reports, evaluation jobs, event-log
        rows) in one transaction; returns whether it existed. Raises ``ExperimentActive`` while
        any of its runs is queued or running, or an evaluation job of it runs (nothing is removed
        then; its queued evaluation jobs go with it)."""
        runs = "SELECT id FROM runs WHERE experiment_id = ?"
        with self._transaction() as cur:
            if not cur.execute("SELECT count(*) FROM experiments WHERE id = ?", [experiment_id]).fetchall()[0][0]:
                return False
            active = cur.execute(
                f"SELECT status, count(*) FROM runs WHERE experiment_id = ? AND status IN ({_marks(ACTIVE)}) "
                "GROUP BY status ORDER BY status",
                [experiment_id, *sorted(ACTIVE)],
            ).fetchall()
            if active:
                counts = ", ".join(f"{n} {status}" for status, n in active)
                raise ExperimentActive(f"experiment {experiment_id} has runs not yet ended ({counts}); cancel it first")
            evaluating = cur.execute(
                "SELECT count(*) FROM evaluation_jobs WHERE experiment_id = ? AND status = 'running'", [experiment_id]
            ).fetchall()[0][0]
            if evaluating:
                raise ExperimentActive(
                    f"experiment {experiment_id} is being evaluated ({evaluating} evaluation jobs running); "
                    "delete it once they end"
                )
            cur.execute(
                "DELETE FROM evaluation_attempts WHERE job_id IN "
                "(SELECT id FROM evaluation_jobs WHERE experiment_id = ?)",
                [experiment_id],
            )
            for table in RUN_TABLES:
                cur.execute(f"DELETE FROM {table} WHERE run_id IN ({runs})", [experiment_id])
            for table in EXPERIMENT_TABLES:
                cur.execute(f"DELETE FROM {table} WHERE experiment_id = ?", [experiment_id])
            cur.execute("DELETE FROM runs WHERE experiment_id = ?", [experiment_id])
            cur.execute("DELETE FROM experiments WHERE id = ?", [experiment_id])
            return True

    def get_run(self, run_id: str) -> RunRecord | None:
        row = first(self._cursor().execute(f"SELECT {RUN_COLUMNS} FROM runs WHERE id = ?", [run_id]).fetchall())
        return _run(row) if row else None

    def run_status_counts(self) -> dict[str, int]:
        """How many runs are in each state (the states with none left out)."""
        rows = self._cursor().execute("SELECT status, count(*) FROM runs GROUP BY status").fetchall()
        return {status: count for status, count in rows}

    def list_runs(
        self,
        experiment_id: str | None = None,
        *,
        status: str | None = None,
        variant: str | None = None,
        seed: int | None = None,
        limit: int | None = None,
        offset: int = 0,
    ) -> list[RunRecord]:
        """In queue order, those matching every filter given; ``limit`` None: all of them."""
        where, params = _run_filter(experiment_id, status, variant, seed)
        rows = (
            self._cursor()
            .execute(
                f"SELECT {RUN_COLUMNS} FROM runs{where} ORDER BY queue_order LIMIT ? OFFSET ?",
                [*params, limit, offset],
            )
            .fetchall()
        )
        return [_run(r) for r in rows]

    def count_runs(
        self,
        experiment_id: str | None = None,
        *,
        status: str | None = None,
        variant: str | None = None,
        seed: int | None = None,
    ) -> int:
        """How many runs ``list_runs`` with these filters has in all pages."""
        where, params = _run_filter(experiment_id, status, variant, seed)
        return self._cursor().execute(f"SELECT count(*) FROM runs{where}", params).fetchall()[0][0]

    def create_run(
        self,
        run_id: str,
        variant: str,
        seed: int,
        config: dict[str, Any],
        config_hash: str,
        episodes_total: int,
        *,
        worker: str,
        code_version: str,
        package_versions: dict[str, str],
    ) -> Claim:
        """A run outside any experiment (``sanex run``), created directly as claimed by ``worker``
        under attempt 1."""
        with self._transaction() as cur:
            created = now()
            _insert(
                cur,
                "runs",
                {
                    "id": run_id,
                    "variant": variant,
                    "seed": seed,
                    "config": json.dumps(config),
                    "config_hash": config_hash,
                    "status": RunStatus.RUNNING,
                    "episodes_done": 0,
                    "episodes_total": episodes_total,
                    "attempts": 1,
                    "max_attempts": 1,
                    "partial": False,
                    "cancel_requested": False,
                    "code_version": code_version,
                    "package_versions": json.dumps(package_versions),
                    "worker": worker,
                    "created_at": created,
                    "started_at": created,
                    "updated_at": created,
                },
            )
            _insert(
                cur,
                "attempts",
                {"run_id": run_id, "attempt": 1, "worker": worker, "first_episode": 0, "started_at": created},
            )
            events.record(cur, run_id, events.RUN, created)
        run = self.get_run(run_id)
        assert run is not None
        return Claim(run, 1)

    def attempts(self, run_id: str) -> list[dict[str, Any]]:
        cur = self._cursor().execute(
            "SELECT attempt, worker, node, first_episode, started_at, finished_at, outcome, error FROM attempts "
            "WHERE run_id = ? ORDER BY attempt",
            [run_id],
        )
        names = [d[0] for d in cur.description]
        return [dict(zip(names, row, strict=False)) for row in cur.fetchall()]

    # -- claims, leases, episodes and attempts ----------------------------------------------------
    def claim_next(self, worker: str, lease_seconds: float) -> Claim | None:
        """The oldest queued run becomes running under a new attempt held by ``worker``."""
        with self._transaction() as cur:
            row = first(
                cur.execute(
                    "SELECT id, episodes_done FROM runs WHERE status = ? ORDER BY queue_order LIMIT 1",
                    [RunStatus.QUEUED],
                ).fetchall()
            )
            if row is None:
                return None
            run_id, first_episode = row
            started = now()
            cur.execute(
                "UPDATE runs SET status = ?, attempts = attempts + 1, worker = ?, lease_expires_at = ?, "
                "started_at = coalesce(started_at, ?), updated_at = ? WHERE id = ?",
                [RunStatus.RUNNING, worker, started + dt.timedelta(seconds=lease_seconds), started, started, run_id],
            )
            attempt = first(cur.execute("SELECT attempts FROM runs WHERE id = ?", [run_id]).fetchall())[0]
            _insert(
                cur,
                "attempts",
                {
                    "run_id": run_id,
                    "attempt": attempt,
                    "worker": worker,
                    "first_episode": first_episode,
                    "started_at": started,
                },
            )
            events.record(cur, run_id, events.RUN, started)
        run = self.get_run(run_id)
        assert run is not None
        return Claim(run, attempt)

    def _current(self, cur: duckdb.DuckDBPyConnection, run_id: str, attempt: int) -> tuple:
        row = first(cur.execute(f"SELECT {CURRENT_COLUMNS} FROM runs WHERE id = ?", [run_id]).fetchall())
        return _fenced(run_id, attempt, row)

    def resume_point(self, run_id: str) -> tuple[int, bytes | None]:
        """(episodes stored, the checkpoint written with the last one: None before the first)."""
        cur = self._cursor()
        done = first(cur.execute("SELECT episodes_done FROM runs WHERE id = ?", [run_id]).fetchall())[0]
        row = first(
            cur.execute(
                "SELECT episode, state FROM checkpoints WHERE run_id = ? ORDER BY episode DESC LIMIT 1", [run_id]
            ).fetchall()
        )
        if done and (row is None or row[0] != done - 1):
            raise RuntimeError(f"run {run_id}: checkpoint does not match {done} stored episodes")
        return done, (row[1] if row else None)

    def renew_lease(self, run_id: str, attempt: int, lease_seconds: float) -> bool:
        """Extend the lease; returns whether a cancel was requested."""
        with self._transaction() as cur:
            row = self._current(cur, run_id, attempt)
            cur.execute(
                "UPDATE runs SET lease_expires_at = ? WHERE id = ?",
                [now() + dt.timedelta(seconds=lease_seconds), run_id],
            )
            return bool(row[4])

    def set_worker(self, run_id: str, attempt: int, worker: str, node: str | None) -> None:
        """Who runs the attempt, and on which node (a Ray node id; the host for the local pool)."""
        with self._transaction() as cur:
            self._current(cur, run_id, attempt)
            cur.execute("UPDATE runs SET worker = ? WHERE id = ?", [worker, run_id])
            cur.execute(
                "UPDATE attempts SET worker = ?, node = ? WHERE run_id = ? AND attempt = ?",
                [worker, node, run_id, attempt],
            )

    def store_episode(
        self,
        run_id: str,
        attempt: int,
        result: NewEpisode,
        lease_seconds: float = 600.0,
        summary: dict[str, Any] | None = None,
    ) -> bool:
        """Commit one whole episode of the run's current attempt; returns whether the run should
        stop (cancel requested). ``summary`` (numbers such as per-episode metrics) goes into the
        episode's event. The episodes that threads hand in while a commit runs wait for the next
        one and go in together (group commit): one transaction of a few statements for them all,
        each episode whole in it; each call returns once its own episode is committed, or raises
        what refused it (``StaleAttempt``) or failed it."""
        upload = _Upload(run_id, attempt, result, lease_seconds, summary or {})
        with self._waiting_lock:
            self._waiting.append(upload)
        with self._storing:
            while upload.outcome is None:
                with self._waiting_lock:
                    batch, self._waiting = _first_of_each_run(self._waiting)
                self._settle(batch)
        if isinstance(upload.outcome, Exception):
            raise upload.outcome
        return upload.outcome

    def _settle(self, batch: list[_Upload]) -> None:
        """Commit ``batch`` and give each upload its outcome; should the transaction fail, each
        is committed again alone, so that an episode's failure is its own."""
        try:
            outcomes = self._commit_episodes(batch)
        except Exception as exc:
            if len(batch) > 1:
                for upload in batch:
                    self._settle([upload])
                return
            outcomes = [exc]
        except BaseException:  # the committing thread is stopped: the others must not wait for it
            for upload in batch:
                upload.outcome = RuntimeError("the commit of this episode was interrupted")
            raise
        for upload, outcome in zip(batch, outcomes, strict=True):
            upload.outcome = outcome

    def _commit_episodes(self, batch: list[_Upload]) -> list[bool | Exception]:
        """One transaction storing the uploads (of distinct runs) that are their run's running
        attempt and next episode; the others are refused with ``StaleAttempt``."""
        with self._transaction() as cur:
            rows = cur.execute(
                f"SELECT id, {CURRENT_COLUMNS} FROM runs WHERE list_contains(?, id)", [[u.run_id for u in batch]]
            ).fetchall()
            current = {row[0]: row[1:] for row in rows}
            outcomes: list[bool | Exception] = []
            accepted = []
            for upload in batch:
                try:
                    outcomes.append(_next_episode(upload, current.get(upload.run_id)))
                    accepted.append(upload)
                except StaleAttempt as exc:
                    outcomes.append(exc)
            if accepted:
                _write_episodes(cur, accepted, now())
        return outcomes

    def finish_attempt(self, run_id: str, attempt: int, outcome: Outcome, error: str | None = None) -> RunRecord:
        """End the current attempt (see ``Outcome``): ``succeeded`` (every episode stored) and
        ``cancelled`` are final; ``lost`` and ``error`` queue the run again until ``max_attempts``
        such failures, then fail it with the reason; ``interrupted`` queues it again without
        counting as a failure. A run asked to stop is cancelled rather than queued again.
        """
        try:
            outcome = Outcome(outcome)
        except ValueError:
            raise IllegalTransition(f"unknown outcome {outcome!r}") from None
        with self._transaction() as cur:
            _, _, done, total, cancel, max_attempts = self._current(cur, run_id, attempt)
            cur.execute(
                "UPDATE attempts SET finished_at = ?, outcome = ?, error = ? WHERE run_id = ? AND attempt = ?",
                [now(), outcome, error, run_id, attempt],
            )
            if outcome == Outcome.SUCCEEDED and done != total:
                raise IllegalTransition(f"run {run_id} has {done} of {total} episodes")
            if outcome == Outcome.SUCCEEDED:
                status = RunStatus.SUCCEEDED
            elif outcome == Outcome.CANCELLED:
                status = RunStatus.CANCELLED
            elif outcome == Outcome.INTERRUPTED:
                status = RunStatus.QUEUED
            else:
                failures = first(
                    cur.execute(
                        f"SELECT count(*) FROM attempts WHERE run_id = ? AND outcome IN ({_marks(FAILURES)})",
                        [run_id, *FAILURES],
                    ).fetchall()
                )[0]
                status = RunStatus.QUEUED if failures < max_attempts else RunStatus.FAILED
                if status == RunStatus.FAILED:
                    error = f"gave up after {failures} failed attempts; last: {error}"
            if status == RunStatus.QUEUED and cancel:
                status = RunStatus.CANCELLED  # asked to stop: not worth another attempt
            partial = status == RunStatus.CANCELLED and done < total
            self._transition(cur, run_id, RunStatus.RUNNING, status, error=error, partial=partial)
        run = self.get_run(run_id)
        assert run is not None
        return run

    def _transition(
        self,
        cur: duckdb.DuckDBPyConnection,
        run_id: str,
        old: RunStatus,
        new: RunStatus,
        *,
        error: str | None = None,
        partial: bool = False,
    ) -> None:
        check_transition(old, new)
        changed = now()
        cur.execute(
            "UPDATE runs SET status = ?, error = coalesce(?, error), partial = ?, updated_at = ?, "
            "finished_at = CASE WHEN ? THEN ? ELSE finished_at END, "
            "lease_expires_at = CASE WHEN ? THEN lease_expires_at ELSE NULL END "
            "WHERE id = ? AND status = ?",
            [new, error, partial, changed, new in TERMINAL, changed, new == RunStatus.RUNNING, run_id, old],
        )
        events.record(cur, run_id, events.RUN, changed)

    def request_cancel(self, run_id: str) -> RunRecord | None:
        """A queued run is cancelled at once; a running one stops after its current episode."""
        with self._transaction() as cur:
            row = first(cur.execute("SELECT status, episodes_done FROM runs WHERE id = ?", [run_id]).fetchall())
            if row is None:
                return None
            status, done = row
            if status == RunStatus.QUEUED:
                self._transition(cur, run_id, RunStatus.QUEUED, RunStatus.CANCELLED, partial=done > 0)
            elif status == RunStatus.RUNNING:
                asked = now()
                cur.execute("UPDATE runs SET cancel_requested = TRUE, updated_at = ? WHERE id = ?", [asked, run_id])
                events.record(cur, run_id, events.RUN, asked)
        return self.get_run(run_id)

    def requeue_orphans(self, reason: str) -> list[str]:
        """Runs left running by a process that is gone (at start-up): their attempt is lost."""
        rows = self._cursor().execute("SELECT id, attempts FROM runs WHERE status = ?", [RunStatus.RUNNING]).fetchall()
        for run_id, attempt in rows:
            self.finish_attempt(run_id, attempt, Outcome.LOST, reason)
        return [r[0] for r in rows]

    def expire_leases(self) -> list[str]:
        """Running runs whose holder stopped renewing its lease: the attempt is lost."""
        rows = (
            self._cursor()
            .execute(
                "SELECT id, attempts, worker FROM runs WHERE status = ? AND lease_expires_at < ?",
                [RunStatus.RUNNING, now()],
            )
            .fetchall()
        )
        expired = []
        for run_id, attempt, worker in rows:
            try:
                self.finish_attempt(run_id, attempt, Outcome.LOST, f"lease of worker {worker} expired")
                expired.append(run_id)
            except StaleAttempt:
                continue
        return expired
