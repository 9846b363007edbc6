"""The event log: one row per change of a run or of an experiment's evaluation, for the
server-sent event streams.

Every change the catalog commits to a run (queued, claimed, an episode stored, a cancel asked
for, an attempt ended) appends an event *in the same transaction*, numbered by one sequence
across the whole file. The number is the stream's event id: "everything after id N" is one
query, so a client that reconnects with ``Last-Event-ID: N`` misses nothing and sees nothing
twice. Each event carries the run's whole state after the change (and, for an episode, the
numbers the caller hands in), so applying an event twice changes nothing.

An ``evaluation`` event (no run) carries the progress of the experiment's evaluation as its
scheduler reads it (service/jobs/evaluations.py ``progress``: the jobs are planned there, not
here), logged by the job manager after the change that moved it; it is logged only when it
differs from the experiment's newest one, so it may be logged as often as the scheduler runs.
"""

from __future__ import annotations

import datetime as dt
import json
from dataclasses import dataclass
from typing import Any

import duckdb
import pyarrow as pa

from storage.database import Database, first, now

RUN = "run"  # a change of status, attempts or cancel request
EPISODE = "episode"  # an episode stored
EVALUATION = "evaluation"  # the experiment's evaluation moved (of no run)
KINDS = (RUN, EPISODE)  # the kinds of a run's events

# The run's state that every event carries, as the runs table names it.
STATE_COLUMNS = (
    "status",
    "episodes_done",
    "episodes_total",
    "attempts",
    "max_attempts",
    "cancel_requested",
    "partial",
    "error",
    "worker",
)


COLUMNS = "id, experiment_id, run_id, kind, logged_at, data"


@dataclass(frozen=True)
class Event:
    id: int
    experiment_id: str | None
    run_id: str | None  # None: an evaluation event
    kind: str
    at: dt.datetime
    data: dict[str, Any]


def _event(row: tuple) -> Event:
    return Event(row[0], row[1], row[2], row[3], row[4], json.loads(row[5]))


def _data(state: tuple, extra: dict[str, Any] | None = None) -> str:
    return json.dumps({**dict(zip(STATE_COLUMNS, state, strict=True)), **(extra or {})}, allow_nan=False)


def record(
    cur: duckdb.DuckDBPyConnection, run_id: str, kind: str, at: dt.datetime, extra: dict[str, Any] | None = None
) -> None:
    """Append an event with the run's state as ``cur`` sees it now (call it inside the
    transaction that made the change, after the change)."""
    assert kind in KINDS, kind
    row = cur.execute(f"SELECT experiment_id, {', '.join(STATE_COLUMNS)} FROM runs WHERE id = ?", [run_id]).fetchall()
    experiment_id, *state = row[0]
    cur.execute(
        "INSERT INTO events VALUES (nextval('event_order'), ?, ?, ?, ?, ?)",
        [experiment_id, run_id, kind, at, _data(tuple(state), extra)],
    )


def record_runs(
    cur: duckdb.DuckDBPyConnection,
    run_ids: list[str],
    kind: str,
    at: dt.datetime,
    extras: list[dict[str, Any]] | None = None,
) -> None:
    """``record`` for many distinct runs at once (an experiment's creation, the episodes of one
    commit), ``extras`` the numbers of each: one read of their states and one insert, the events
    numbered in the order of ``run_ids``."""
    assert kind in KINDS, kind
    if not run_ids:
        return
    extras = extras or [{}] * len(run_ids)
    rows = cur.execute(
        f"SELECT id, experiment_id, {', '.join(STATE_COLUMNS)} FROM runs WHERE list_contains(?, id)", [run_ids]
    ).fetchall()
    state = {row[0]: row[1:] for row in rows}
    ids = sorted(r[0] for r in cur.execute("SELECT nextval('event_order') FROM range(?)", [len(run_ids)]).fetchall())
    table = pa.table(
        {
            "id": pa.array(ids, pa.int64()),
            "experiment_id": [state[r][0] for r in run_ids],
            "run_id": run_ids,
            "kind": [kind] * len(run_ids),
            "logged_at": pa.array([at] * len(run_ids), pa.timestamp("us", tz="UTC")),
            "data": [_data(state[r][1:], extra) for r, extra in zip(run_ids, extras, strict=True)],
        }
    )
    cur.register("_events", table)
    try:
        cur.execute(f"INSERT INTO events ({COLUMNS}) SELECT {COLUMNS} FROM _events")
    finally:
        cur.unregister("_events")


def after(
    cur: duckdb.DuckDBPyConnection,
    last_id: int,
    *,
    experiment_id: str | None = None,
    run_id: str | None = None,
    limit: int = 1000,
) -> list[Event]:
    """The events after ``last_id`` of one experiment or one run, oldest first, at most ``limit``."""
    assert (experiment_id is None) != (run_id is None), "one experiment or one run"
    column, value = ("experiment_id", experiment_id) if run_id is None else ("run_id", run_id)
    rows = cur.execute(
        f"SELECT {COLUMNS} FROM events WHERE {column} = ? AND id > ? ORDER BY id LIMIT ?",
        [value, last_id, limit],
    ).fetchall()
    return [_event(r) for r in rows]


def last_id(cur: duckdb.DuckDBPyConnection, *, experiment_id: str | None = None, run_id: str | None = None) -> int:
    """The id of the newest event of one experiment or one run (0: none yet)."""
    assert (experiment_id is None) != (run_id is None), "one experiment or one run"
    column, value = ("experiment_id", experiment_id) if run_id is None else ("run_id", run_id)
    return cur.execute(f"SELECT coalesce(max(id), 0) FROM events WHERE {column} = ?", [value]).fetchall()[0][0]


def record_evaluation(
    cur: duckdb.DuckDBPyConnection, experiment_id: str, at: dt.datetime, progress: dict[str, Any]
) -> Event | None:
    """Append an evaluation event of ``progress`` unless the experiment's newest one says the
    same; the event appended, if any."""
    newest = latest_evaluation(cur, experiment_id)
    if newest is not None and newest.data == progress:
        return None
    (event_id,) = first(cur.execute("SELECT nextval('event_order')").fetchall())
    data = json.dumps(progress, allow_nan=False)
    cur.execute(
        f"INSERT INTO events ({COLUMNS}) VALUES (?, ?, NULL, ?, ?, ?)", [event_id, experiment_id, EVALUATION, at, data]
    )
    return Event(event_id, experiment_id, None, EVALUATION, at, json.loads(data))


def latest_evaluation(cur: duckdb.DuckDBPyConnection, experiment_id: str, up_to: int | None = None) -> Event | None:
    """The experiment's newest evaluation event (of those up to id ``up_to``, if given)."""
    bound, params = ("", []) if up_to is None else (" AND id <= ?", [up_to])
    row = first(
        cur.execute(
            f"SELECT {COLUMNS} FROM events WHERE experiment_id = ? AND kind = ?{bound} ORDER BY id DESC LIMIT 1",
            [experiment_id, EVALUATION, *params],
        ).fetchall()
    )
    return None if row is None else _event(row)


def latest_per_run(cur: duckdb.DuckDBPyConnection, experiment_id: str, kind: str) -> dict[str, Event]:
    """The newest event of ``kind`` of each run of an experiment, by run id."""
    rows = cur.execute(
        f"SELECT {COLUMNS} FROM events WHERE experiment_id = ? AND kind = ? "
        "QUALIFY row_number() OVER (PARTITION BY run_id ORDER BY id DESC) = 1",
        [experiment_id, kind],
    ).fetchall()
    return {r[2]: _event(r) for r in rows}


class EventLog(Database):
    """The catalog's reads of the event log, and its evaluation events (a run's are written
    inside the queue's transactions)."""

    def log_evaluation(self, experiment_id: str, progress: dict[str, Any]) -> Event | None:
        """``record_evaluation`` in a transaction of its own."""
        with self._transaction() as cur:
            return record_evaluation(cur, experiment_id, now(), progress)

    def latest_evaluation(self, experiment_id: str, up_to: int | None = None) -> Event | None:
        return latest_evaluation(self._cursor(), experiment_id, up_to)

    def events_after(
        self, last_id: int, *, experiment_id: str | None = None, run_id: str | None = None, limit: int = 1000
    ) -> list[Event]:
        return after(self._cursor(), last_id, experiment_id=experiment_id, run_id=run_id, limit=limit)

    def last_event_id(self, *, experiment_id: str | None = None, run_id: str | None = None) -> int:
        return last_id(self._cursor(), experiment_id=experiment_id, run_id=run_id)

    def latest_events(self, experiment_id: str, kind: str) -> dict[str, Event]:
        return latest_per_run(self._cursor(), experiment_id, kind)
