"""The stored results: pairs, control steps, episodes and checkpoints, and the caches derived from them.

The run tables are written only by ``RunQueue.store_episode`` (storage/queue.py), one whole
episode per transaction under the run's current attempt; this module reads them. The metric
values and reports are caches of what the evaluation computes from them, each stored with the
version of the code that computed it and a key of the data it was computed from, so a stale
entry is recomputed rather than served.
"""

from __future__ import annotations

import json
from typing import Any

import pyarrow as pa

from storage.database import Database, first, now

ROW_ORDER = {"pairs": "episode, step", "control_steps": "episode, step, control_step"}  # as the engine wrote them


class Results(Database):
    # -- what the runs stored ------------------------------------------------------------------
    def episodes(self, run_id: str) -> list[dict[str, Any]]:
        cur = self._cursor().execute(
            "SELECT episode, attempt, stored_at, seconds, physics_s, decide_s, fit_s, train_losses, peak_rss_mb "
            "FROM episodes WHERE run_id = ? ORDER BY episode",
            [run_id],
        )
        names = [d[0] for d in cur.description]
        return [dict(zip(names, row, strict=False)) for row in cur.fetchall()]

    def checkpoint(self, run_id: str, episode: int) -> bytes | None:
        """The strategy state stored with ``episode`` (0-based) of a run."""
        row = first(
            self._cursor()
            .execute("SELECT state FROM checkpoints WHERE run_id = ? AND episode = ?", [run_id, episode])
            .fetchall()
        )
        return row[0] if row else None

    def checkpoints(self, run_id: str) -> dict[int, bytes]:
        """Every stored strategy checkpoint of a run, by episode."""
        rows = (
            self._cursor()
            .execute("SELECT episode, state FROM checkpoints WHERE run_id = ? ORDER BY episode", [run_id])
            .fetchall()
        )
        return {int(e): bytes(state) for e, state in rows}

    def _select(
        self, table: str, run_id: str, episode_from: int | None, episode_to: int | None
    ) -> tuple[str, list[Any]]:
        sql = f"SELECT * FROM {table} WHERE run_id = ?"
        params: list[Any] = [run_id]
        if episode_from is not None:
            sql += " AND episode >= ?"
            params.append(episode_from)
        if episode_to is not None:
            sql += " AND episode <= ?"
            params.append(episode_to)
        return sql + f" ORDER BY {ROW_ORDER[table]}", params

    def _reader(
        self, table: str, run_id: str, episode_from: int | None, episode_to: int | None, batch_rows: int
    ) -> pa.RecordBatchReader:
        """A run's rows of ``table`` as a stream of record batches, never the whole table in memory."""
        sql, params = self._select(table, run_id, episode_from, episode_to)
        return self._con.cursor().sql(sql, params=params).to_arrow_reader(batch_rows)

    def pairs_table(self, run_id: str, episode_from: int | None = None, episode_to: int | None = None) -> pa.Table:
        sql, params = self._select("pairs", run_id, episode_from, episode_to)
        return self._cursor().sql(sql, params=params).to_arrow_table()

    def pairs_reader(
        self, run_id: str, episode_from: int | None = None, episode_to: int | None = None, batch_rows: int = 10_000
    ) -> pa.RecordBatchReader:
        """The pairs as a stream of record batches, never the whole table in memory."""
        return self._reader("pairs", run_id, episode_from, episode_to, batch_rows)

    def control_steps_table(
        self, run_id: str, episode_from: int | None = None, episode_to: int | None = None
    ) -> pa.Table:
        sql, params = self._select("control_steps", run_id, episode_from, episode_to)
        return self._cursor().sql(sql, params=params).to_arrow_table()

    def control_steps_reader(
        self, run_id: str, episode_from: int | None = None, episode_to: int | None = None, batch_rows: int = 10_000
    ) -> pa.RecordBatchReader:
        """The blended control-step trajectory as a stream of record batches, as ``pairs_reader``."""
        return self._reader("control_steps", run_id, episode_from, episode_to, batch_rows)

    def episode_ends(self, run_id: str, episode_to: int) -> pa.Table:
        """The last control-step row of each episode 0..``episode_to``, in order: its measured q
        and dq are the state the episode ended in, after its last action."""
        return (
            self._cursor()
            .sql(
                "SELECT * FROM control_steps WHERE run_id = ? AND episode <= ? "
                "QUALIFY row_number() OVER (PARTITION BY episode ORDER BY step DESC, control_step DESC) = 1 "
                "ORDER BY episode",
                params=[run_id, episode_to],
            )
            .to_arrow_table()
        )

    def commanded_velocity_table(self, run_id: str) -> pa.Table:
        """The blended velocity commands of a run at control-step resolution (for smoothness)."""
        return (
            self._cursor()
            .sql(
                "SELECT episode, step, control_step, v1, v2, v3, v4, v5, v6, v7 FROM control_steps "
                "WHERE run_id = ? ORDER BY episode, step, control_step",
                params=[run_id],
            )
            .to_arrow_table()
        )

    def episode_durations(self, bounds: tuple[float, ...]) -> tuple[list[int], int, float]:
        """Every stored episode's duration as a histogram: the count at or below each bound
        (cumulative), the count and the sum of all."""
        columns = ", ".join("count(*) FILTER (WHERE seconds <= ?)" for _ in bounds)
        sql = f"SELECT {columns}, count(*), coalesce(sum(seconds), 0) FROM episodes"
        row = first(self._cursor().execute(sql, [float(b) for b in bounds]).fetchall())
        return list(row[: len(bounds)]), row[len(bounds)], row[len(bounds) + 1]

    def count_pairs(self, run_id: str) -> int:
        return first(self._cursor().execute("SELECT count(*) FROM pairs WHERE run_id = ?", [run_id]).fetchall())[0]

    # -- metric values and reports, stored with the version that computed them ---------------------
    def get_metrics(self, run_id: str, checkpoint: int, encoder: str, version: str, data_key: str) -> dict | None:
        """Stored values, or None when missing or stale (another version or other data)."""
        row = first(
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
                [run_id, checkpoint, encoder, version, data_key, json.dumps(values), now()],
            )

    def forget_results(self, experiment_id: str) -> None:
        """Drops the stored metrics of the experiment's runs, its reports and figures and its
        evaluation jobs, so the next evaluation computes them from the pairs (what a first report costs,
        benchmarks/bench_report.py). Nothing else changes."""
        with self._transaction() as cur:
            runs = "SELECT id FROM runs WHERE experiment_id = ?"
            cur.execute(f"DELETE FROM metrics WHERE run_id IN ({runs})", [experiment_id])
            cur.execute("DELETE FROM reports WHERE experiment_id = ?", [experiment_id])
            jobs = "SELECT id FROM evaluation_jobs WHERE experiment_id = ?"
            cur.execute(f"DELETE FROM evaluation_attempts WHERE job_id IN ({jobs})", [experiment_id])
            cur.execute("DELETE FROM evaluation_jobs WHERE experiment_id = ?", [experiment_id])

    def forget_evaluation_jobs(
        self, experiment_id: str, job_ids: list[str], metrics: list[tuple[str, int, str, str]]
    ) -> None:
        """Drops these evaluation jobs of the experiment with their attempts, the ``metrics`` rows
        they stored (run id, checkpoint, encoder, data key; any version) and the experiment's
        reports and figures, so that the service queues and computes them again at start-up (the
        wait after the last run, replayed: benchmarks/bench_report.py --tail)."""
        with self._transaction() as cur:
            for run_id, checkpoint, encoder, data_key in metrics:
                cur.execute(
                    "DELETE FROM metrics WHERE run_id = ? AND checkpoint = ? AND encoder = ? AND data_key = ?",
                    [run_id, checkpoint, encoder, data_key],
                )
            cur.execute("DELETE FROM reports WHERE experiment_id = ?", [experiment_id])
            for job_id in job_ids:
                cur.execute("DELETE FROM evaluation_attempts WHERE job_id = ?", [job_id])
                cur.execute("DELETE FROM evaluation_jobs WHERE id = ? AND experiment_id = ?", [job_id, experiment_id])

    def get_report(self, experiment_id: str, key: str, version: str, data_key: str) -> bytes | None:
        row = first(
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
                [experiment_id, key, version, data_key, body, now()],
            )
