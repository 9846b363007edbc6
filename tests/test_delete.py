"""Deleting an experiment through a real `sanex serve` with real workers: refused while it runs,
then everything it stored is gone from the DuckDB file (pairs, control steps, checkpoints,
episodes, attempts, stored metrics and reports, evaluation jobs and their attempts, event-log
rows) and nothing of another one."""

from __future__ import annotations

import duckdb
import pytest

from storage.queue import EXPERIMENT_TABLES, RUN_TABLES
from tests.helpers.server import wait_experiment, wait_report

CONFIG = {"episodes": 4, "steps_per_episode": 10}

pytestmark = pytest.mark.slow  # two experiments run to the end on a worker


def rows_of(db, experiment_id: str, run_ids: list[str]) -> dict[str, int]:
    """Rows per table of the experiment and its runs, in a DuckDB file no service holds."""
    con = duckdb.connect(str(db), read_only=True)
    try:
        marks = ", ".join("?" * len(run_ids))
        counts = {
            table: con.execute(f"SELECT count(*) FROM {table} WHERE run_id IN ({marks})", run_ids).fetchall()[0][0]
            for table in RUN_TABLES
        }
        for table in EXPERIMENT_TABLES:
            sql = f"SELECT count(*) FROM {table} WHERE experiment_id = ?"
            counts[table] = con.execute(sql, [experiment_id]).fetchall()[0][0]
        # evaluation jobs' attempts, by their ids (which start with the experiment's)
        sql = "SELECT count(*) FROM evaluation_attempts WHERE starts_with(job_id, ?)"
        counts["evaluation_attempts"] = con.execute(sql, [f"{experiment_id}/"]).fetchall()[0][0]
        counts["runs"] = con.execute(f"SELECT count(*) FROM runs WHERE id IN ({marks})", run_ids).fetchall()[0][0]
        counts["experiments"] = con.execute(
            "SELECT count(*) FROM experiments WHERE id = ?", [experiment_id]
        ).fetchall()[0][0]
        return counts
    finally:
        con.close()


def test_an_experiment_is_deleted_with_all_it_stored_in_one_go_and_nothing_else(serve, tmp_path):
    server = serve(tmp_path / "data", workers=1)
    db = tmp_path / "data" / "sanex.duckdb"
    with server.client() as client:
        exps = {
            name: client.post(
                "/experiments", json={"name": name, "variants": ["baseline"], "seeds": [0, 1], "config": CONFIG}
            ).json()
            for name in ("gone", "kept")
        }
        gone, kept = exps["gone"], exps["kept"]
        refused = client.delete(f"/experiments/{gone['id']}")  # queued or running
        assert refused.status_code == 409 and "not yet ended" in refused.json()["detail"], refused.text
        for exp in exps.values():
            assert wait_experiment(client, exp["id"])["status"] == "succeeded"
            # fill the caches: per-run metrics, and the report with its figures (its evaluation jobs)
            run_id = exp["runs"][0]["id"]
            assert client.get(f"/runs/{run_id}/metrics", params={"encoder": "pca"}).status_code == 200
            assert wait_report(client, exp["id"], {"format": "html"}).status_code == 200
        kept_pairs = client.get(f"/runs/{kept['runs'][0]['id']}/pairs", params={"format": "csv"}).text
    server.stop()
    run_ids = {name: [r["id"] for r in exp["runs"]] for name, exp in exps.items()}
    before = {name: rows_of(db, exps[name]["id"], ids) for name, ids in run_ids.items()}
    assert all(all(counts.values()) for counts in before.values()), before  # every table holds some

    server = serve(tmp_path / "data", workers=0)
    with server.client() as client:
        assert client.delete(f"/experiments/{gone['id']}").status_code == 204
        assert client.get(f"/experiments/{gone['id']}").status_code == 404
        assert client.get(f"/runs/{run_ids['gone'][0]}").status_code == 404
        assert client.get(f"/runs/{kept['runs'][0]['id']}/pairs", params={"format": "csv"}).text == kept_pairs
        assert client.get(f"/experiments/{kept['id']}/report").status_code == 200
    server.stop()
    assert not any(rows_of(db, gone["id"], run_ids["gone"]).values())
    assert rows_of(db, kept["id"], run_ids["kept"]) == before["kept"]
