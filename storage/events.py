"""The event log: one row per change of a run, for the server-sent event streams.

Every change the catalog commits to a run (queued, claimed, an episode stored, a cancel asked
for, an attempt ended) appends an event *in the same transaction*, numbered by one sequence
across the whole file. The number is the stream's event id: "everything after id N" is one
query, so a client that reconnects with ``Last-Event-ID: N`` misses nothing and sees nothing
twice. Each event carries the run's whole state after the change (and, for an episode, the
numbers the caller hands in), so applying an event twice changes nothing.
"""

from __future__ import annotations

import datetime as dt
import json
from dataclasses import dataclass
from typing import Any

import duckdb
import pyarrow as pa

from storage.database import Database

RUN = "run"  # a change of status, attempts or cancel request
EPISODE = "episode"  # an episode stored
KINDS = (RUN, EPISODE)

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
    run_id: str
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


def record_runs(cur: duckdb.DuckDBPyConnection, run_ids: list[str], kind: str, at: dt.datetime) -> None:
    """``record`` for many runs at once (an experiment's creation): one read of their states and
    one insert, the events numbered in the order of ``run_ids``."""
    assert kind in KINDS, kind
    if not run_ids:
        return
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
            "data": [_data(state[r][1:]) for r in run_ids],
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


def latest_per_run(cur: duckdb.DuckDBPyConnection, experiment_id: str, kind: str) -> dict[str, Event]:
    """The newest event of ``kind`` of each run of an experiment, by run id."""
    rows = cur.execute(
        f"SELECT {COLUMNS} FROM events WHERE experiment_id = ? AND kind = ? "
        "QUALIFY row_number() OVER (PARTITION BY run_id ORDER BY id DESC) = 1",
        [experiment_id, kind],
    ).fetchall()
    return {r[2]: _event(r) for r in rows}


class EventLog(Database):
    """The catalog's reads of the event log (its writes happen inside the queue's transactions)."""

    def events_after(
        self, last_id: int, *, experiment_id: str | None = None, run_id: str | None = None, limit: int = 1000
    ) -> list[Event]:
        return after(self._cursor(), last_id, experiment_id=experiment_id, run_id=run_id, limit=limit)

    def last_event_id(self, *, experiment_id: str | None = None, run_id: str | None = None) -> int:
        return last_id(self._cursor(), experiment_id=experiment_id, run_id=run_id)

    def latest_events(self, experiment_id: str, kind: str) -> dict[str, Event]:
        return latest_per_run(self._cursor(), experiment_id, kind)
