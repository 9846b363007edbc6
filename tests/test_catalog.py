"""The storage contract: legal status changes, fencing of attempts, whole episodes."""

from __future__ import annotations

import dataclasses
import itertools
import threading
import time

import duckdb
import pyarrow as pa
import pytest

from engine.config import ExperimentConfig
from engine.records import EpisodeResult
from engine.runner import JobSpec, run_job
from storage.catalog import Catalog, ExperimentActive, IllegalTransition, NewRun, StaleAttempt
from storage.queue import EXPERIMENT_STATUS_SQL, EXPERIMENT_TABLES, RUN_TABLES
from storage.states import TERMINAL, TRANSITIONS, RunStatus, check_transition, experiment_status

CONFIG = ExperimentConfig(episodes=2, steps_per_episode=3)


@pytest.fixture(scope="module")
def episodes():
    return list(run_job(JobSpec("placeholder", "baseline", CONFIG)))


def with_run_id(table: pa.Table, run_id: str) -> pa.Table:
    return table.set_column(0, "run_id", pa.array([run_id] * table.num_rows, pa.string()))


@pytest.fixture
def catalog(tmp_path):
    c = Catalog(tmp_path / "c.duckdb")
    yield c
    c.close()


def new_experiment(catalog: Catalog, n_runs: int = 1, max_attempts: int = 2, name: str = "e") -> list[str]:
    runs = [
        NewRun("baseline", i, CONFIG.model_dump(mode="json"), CONFIG.config_hash(), CONFIG.episodes)
        for i in range(n_runs)
    ]
    exp, created = catalog.create_experiment(
        name,
        {"k": n_runs},
        f"hash{n_runs}{name}",
        runs,
        code_version="test",
        package_versions={},
        max_attempts=max_attempts,
    )
    assert created
    return [r.id for r in catalog.list_runs(exp.id)]


def of_run(result: EpisodeResult, run_id: str) -> EpisodeResult:
    return dataclasses.replace(
        result, pairs=with_run_id(result.pairs, run_id), control_steps=with_run_id(result.control_steps, run_id)
    )


def store(catalog, run_id, attempt, episodes, i):
    return catalog.store_episode(run_id, attempt, of_run(episodes[i], run_id))


# The legal status changes, written out once more so that a change of the table is a change of this test.
LEGAL = {
    ("queued", "running"),
    ("queued", "cancelled"),
    ("running", "queued"),
    ("running", "succeeded"),
    ("running", "failed"),
    ("running", "cancelled"),
}


@pytest.mark.parametrize(("old", "new"), list(itertools.product(RunStatus, RunStatus)))
def test_the_transition_table_accepts_every_legal_change_and_refuses_the_others(old, new):
    if (old, new) in LEGAL:
        check_transition(old, new)
    else:
        with pytest.raises(IllegalTransition):
            check_transition(old, new)


def test_the_final_states_are_those_without_a_way_out():
    assert TERMINAL == {s for s in RunStatus if not TRANSITIONS[s]} == {"succeeded", "failed", "cancelled"}
    assert set(TRANSITIONS) == set(RunStatus)


def test_the_catalog_makes_every_legal_change_and_no_other(catalog, episodes):
    """Each legal change, made by the catalog method that owns it; a final run stays final."""
    seen = set()

    def change(run_id, act):
        before = catalog.get_run(run_id).status
        act()
        seen.add((before, catalog.get_run(run_id).status))

    def claim():
        return catalog.claim_next("w", 60)

    cancelled, succeeded, stopped, failed = new_experiment(catalog, n_runs=4, max_attempts=1)
    change(cancelled, lambda: catalog.request_cancel(cancelled))  # queued -> cancelled
    change(succeeded, claim)  # queued -> running
    change(succeeded, lambda: catalog.finish_attempt(succeeded, 1, "interrupted"))  # running -> queued
    claim()
    for i in range(2):
        store(catalog, succeeded, 2, episodes, i)
    change(succeeded, lambda: catalog.finish_attempt(succeeded, 2, "succeeded"))  # running -> succeeded
    claim()
    change(stopped, lambda: catalog.finish_attempt(stopped, 1, "cancelled"))  # running -> cancelled
    claim()
    change(failed, lambda: catalog.finish_attempt(failed, 1, "error", "boom"))  # running -> failed
    assert seen == LEGAL
    for run_id in (cancelled, succeeded, stopped, failed):
        final = catalog.get_run(run_id)
        assert final.status in TERMINAL
        assert catalog.request_cancel(run_id).status == final.status
        with pytest.raises(StaleAttempt):
            catalog.finish_attempt(run_id, final.attempts, "succeeded")
    assert catalog.claim_next("w", 60) is None
    with pytest.raises(IllegalTransition):
        catalog.finish_attempt(succeeded, 2, "vanished")  # not an outcome


def test_a_run_goes_queued_running_succeeded(catalog, episodes):
    (run_id,) = new_experiment(catalog)
    claim = catalog.claim_next("w", 60)
    assert claim.run.id == run_id and claim.attempt == 1 and claim.run.status == "running"
    assert catalog.claim_next("w2", 60) is None  # nothing else queued: it cannot be claimed twice
    with pytest.raises(IllegalTransition):
        catalog.finish_attempt(run_id, 1, "succeeded")  # not all episodes stored
    for i in range(2):
        assert store(catalog, run_id, 1, episodes, i) is False
    run = catalog.finish_attempt(run_id, 1, "succeeded")
    assert run.status == "succeeded" and run.episodes_done == 2 and run.finished_at is not None
    with pytest.raises(StaleAttempt):
        catalog.finish_attempt(run_id, 1, "cancelled")  # final


def test_only_the_current_attempt_may_store_and_episodes_come_in_order(catalog, episodes):
    (run_id,) = new_experiment(catalog)
    catalog.claim_next("w", 60)
    with pytest.raises(StaleAttempt):
        store(catalog, run_id, 2, episodes, 0)  # not the running attempt
    with pytest.raises(StaleAttempt):
        store(catalog, run_id, 1, episodes, 1)  # episode 0 comes first
    store(catalog, run_id, 1, episodes, 0)
    with pytest.raises(StaleAttempt):
        store(catalog, run_id, 1, episodes, 0)  # never twice
    assert catalog.count_pairs(run_id) == 3


def test_an_episode_is_stored_whole_or_not_at_all(catalog, episodes):
    (run_id,) = new_experiment(catalog)
    catalog.claim_next("w", 60)
    r = of_run(episodes[0], run_id)
    broken = dataclasses.replace(r, control_steps=r.control_steps.drop_columns(["v7"]))  # the second insert fails
    with pytest.raises(Exception):  # noqa: B017  (whichever error DuckDB raises for the missing column)
        catalog.store_episode(run_id, 1, broken)
    assert catalog.count_pairs(run_id) == 0 and catalog.get_run(run_id).episodes_done == 0
    assert catalog.resume_point(run_id) == (0, None) and catalog.checkpoints(run_id) == {}
    store(catalog, run_id, 1, episodes, 0)  # and the run goes on
    assert catalog.get_run(run_id).episodes_done == 1


def hand_in_together(catalog: Catalog, uploads: dict[str, tuple[int, EpisodeResult]]) -> dict[str, object]:
    """Store the uploads from a thread each while a commit runs, so that they wait and are committed
    together; what each store returned or raised."""
    outcomes: dict[str, object] = {}

    def hand_in(run_id: str) -> None:
        try:
            outcomes[run_id] = catalog.store_episode(run_id, *uploads[run_id])
        except Exception as exc:
            outcomes[run_id] = exc

    threads = [threading.Thread(target=hand_in, args=(run_id,)) for run_id in uploads]
    with catalog._storing:  # the commit that runs meanwhile
        for t in threads:
            t.start()
        deadline = time.monotonic() + 30
        while len(catalog._waiting) < len(uploads) and time.monotonic() < deadline:
            time.sleep(0.01)
    for t in threads:
        t.join()
    return outcomes


def test_episodes_handed_in_during_a_commit_are_committed_together_each_whole_or_refused(catalog, episodes):
    runs = new_experiment(catalog, n_runs=5)
    for _ in runs:
        catalog.claim_next("w", 60)
    a, b, stale, early, broken = runs
    r = episodes[0]
    uploads = {
        a: (1, of_run(r, a)),
        b: (1, of_run(r, b)),
        stale: (2, of_run(r, stale)),  # not the running attempt
        early: (1, of_run(episodes[1], early)),  # episode 0 comes first
    }
    outcomes = hand_in_together(catalog, uploads)
    assert outcomes[a] is False and outcomes[b] is False
    assert isinstance(outcomes[stale], StaleAttempt) and isinstance(outcomes[early], StaleAttempt)
    assert [catalog.count_pairs(run_id) for run_id in (a, b, stale, early)] == [3, 3, 0, 0]
    assert [catalog.get_run(run_id).episodes_done for run_id in (a, b, stale, early)] == [1, 1, 0, 0]
    stored = [e for e in catalog.events_after(0, experiment_id=catalog.get_run(a).experiment_id) if e.kind == "episode"]
    assert [e.run_id for e in stored] == [a, b] and stored[0].at == stored[1].at  # one commit
    assert [e.data["episodes_done"] for e in stored] == [1, 1]

    # One episode that fails its insert fails alone: the others of its commit are stored.
    wrong = dataclasses.replace(of_run(r, broken), control_steps=of_run(r, broken).control_steps.drop_columns(["v7"]))
    outcomes = hand_in_together(catalog, {a: (1, of_run(episodes[1], a)), broken: (1, wrong)})
    assert outcomes[a] is False and isinstance(outcomes[broken], Exception)
    assert not isinstance(outcomes[broken], StaleAttempt)
    assert catalog.count_pairs(a) == 6 and catalog.count_pairs(broken) == 0
    assert catalog.get_run(a).episodes_done == 2 and catalog.get_run(broken).episodes_done == 0


def test_lost_attempts_are_retried_then_failed_with_the_reason(catalog, episodes):
    (run_id,) = new_experiment(catalog, max_attempts=2)
    catalog.claim_next("w", 60)
    store(catalog, run_id, 1, episodes, 0)
    assert catalog.finish_attempt(run_id, 1, "lost", "killed").status == "queued"
    claim = catalog.claim_next("w", 60)
    assert claim.attempt == 2 and claim.run.episodes_done == 1
    done, checkpoint = catalog.resume_point(run_id)
    assert done == 1 and catalog.pairs_table(run_id).num_rows == 3 and checkpoint == episodes[0].checkpoint
    run = catalog.finish_attempt(run_id, 2, "error", "boom")
    assert run.status == "failed" and "2 failed attempts" in run.error and "boom" in run.error
    assert [a["outcome"] for a in catalog.attempts(run_id)] == ["lost", "error"]


def test_a_graceful_interruption_does_not_count_as_a_failure(catalog):
    (run_id,) = new_experiment(catalog, max_attempts=1)
    catalog.claim_next("w", 60)
    assert catalog.finish_attempt(run_id, 1, "interrupted", "shutdown").status == "queued"
    catalog.claim_next("w", 60)
    assert catalog.finish_attempt(run_id, 2, "lost", "killed").status == "failed"


def test_cancel_a_queued_run_at_once_and_a_running_one_at_its_next_episode(catalog, episodes):
    queued, running = new_experiment(catalog, n_runs=2)
    claim = catalog.claim_next("w", 60)
    assert claim.run.id == queued  # oldest first
    queued, running = running, queued
    assert catalog.request_cancel(queued).status == "cancelled"
    after = catalog.request_cancel(running)
    assert after.status == "running" and after.cancel_requested
    assert store(catalog, running, 1, episodes, 0) is True  # the job is told to stop
    run = catalog.finish_attempt(running, 1, "cancelled")
    assert run.status == "cancelled" and run.partial and run.episodes_done == 1


def test_a_lost_attempt_of_a_run_asked_to_stop_is_not_retried(catalog):
    (run_id,) = new_experiment(catalog)
    catalog.claim_next("w", 60)
    catalog.request_cancel(run_id)
    assert catalog.finish_attempt(run_id, 1, "lost", "killed").status == "cancelled"


def test_orphans_and_expired_leases_lose_their_attempt(catalog):
    a, b = new_experiment(catalog, n_runs=2, max_attempts=3)
    catalog.claim_next("w", 60)
    catalog.claim_next("w", -1)  # a lease already expired
    assert catalog.expire_leases() == [b]
    assert catalog.requeue_orphans("restart") == [a]
    assert {r.status for r in catalog.list_runs()} == {"queued"}


def test_idempotent_experiments_and_forced_copies(catalog):
    run = NewRun("pca", 0, CONFIG.model_dump(mode="json"), CONFIG.config_hash(), 2)
    first, created = catalog.create_experiment(
        "x", {}, "same", [run], code_version="t", package_versions={}, max_attempts=1
    )
    again, created_again = catalog.create_experiment(
        "x", {}, "same", [run], code_version="t", package_versions={}, max_attempts=1
    )
    forced, created_forced = catalog.create_experiment(
        "x", {}, "same", [run], code_version="t", package_versions={}, max_attempts=1, force=True
    )
    assert (created, created_again, created_forced) == (True, False, True)
    assert again.id == first.id != forced.id and len(catalog.list_runs()) == 2


# -- organising experiments ---------------------------------------------------------------------------
def test_the_sql_status_of_an_experiment_is_the_python_one_for_every_mix_of_run_statuses():
    con = duckdb.connect()
    for n in (1, 2, 3):
        for mix in itertools.combinations_with_replacement(RunStatus, n):
            values = ", ".join(f"('{s}')" for s in mix)
            (sql,) = con.execute(f"SELECT {EXPERIMENT_STATUS_SQL} FROM (VALUES {values}) runs(status)").fetchall()[0]
            assert sql == experiment_status(mix), mix


def _run_to_the_end(catalog, run_id, episodes):
    claim = catalog.claim_next("w", 60)
    assert claim.run.id == run_id
    for i in range(2):
        store(catalog, run_id, claim.attempt, episodes, i)
    catalog.finish_attempt(run_id, claim.attempt, "succeeded")


def _rows(catalog: Catalog, experiment_id: str, run_ids: list[str]) -> dict[str, int]:
    """Rows per table that belong to the experiment or its runs."""
    cur = catalog._cursor()
    marks = ", ".join("?" * len(run_ids))
    counts = {
        t: cur.execute(f"SELECT count(*) FROM {t} WHERE run_id IN ({marks})", run_ids).fetchall()[0][0]
        for t in RUN_TABLES
    }
    for table in EXPERIMENT_TABLES:
        counts[table] = cur.execute(
            f"SELECT count(*) FROM {table} WHERE experiment_id = ?", [experiment_id]
        ).fetchall()[0][0]
    counts["runs"] = cur.execute(f"SELECT count(*) FROM runs WHERE id IN ({marks})", run_ids).fetchall()[0][0]
    counts["experiments"] = cur.execute("SELECT count(*) FROM experiments WHERE id = ?", [experiment_id]).fetchall()[0][
        0
    ]
    return counts


def test_deleting_an_experiment_removes_all_it_stored_and_nothing_else(catalog, episodes):
    gone, kept = (new_experiment(catalog, name=name) for name in ("gone", "kept"))
    gone_id, kept_id = (catalog.get_run(ids[0]).experiment_id for ids in (gone, kept))
    _run_to_the_end(catalog, gone[0], episodes)
    with pytest.raises(ExperimentActive, match="1 queued"):
        catalog.delete_experiment(kept_id)  # a run still queued: nothing is removed
    _run_to_the_end(catalog, kept[0], episodes)
    for run_id, experiment_id in ((gone[0], gone_id), (kept[0], kept_id)):
        catalog.put_metrics(run_id, 2, "pca", "v", "k", {"x": 1})
        catalog.put_report(experiment_id, "report:2", "v", "k", b"{}")
        catalog.enqueue_evaluation(f"{experiment_id}/run/{run_id}/c2", experiment_id, "run", {}, 1)
        claim = catalog.claim_evaluation("w", 60)
        catalog.finish_evaluation(claim.job.id, claim.attempt, error="an attempt on record")
    kept_before = _rows(catalog, kept_id, kept)
    assert all(kept_before.values()) and all(_rows(catalog, gone_id, gone).values())

    gone_jobs = [j.id for j in catalog.evaluation_jobs(gone_id)]
    assert catalog.delete_experiment(gone_id) is True
    assert not any(_rows(catalog, gone_id, gone).values())
    assert gone_jobs and all(catalog.evaluation_attempts(j) == [] for j in gone_jobs)
    assert _rows(catalog, kept_id, kept) == kept_before
    assert catalog.get_experiment(gone_id) is None and catalog.get_run(gone[0]) is None
    assert catalog.delete_experiment(gone_id) is False  # unknown now


def test_a_running_experiment_is_not_deleted(catalog, episodes):
    (run_id,) = new_experiment(catalog)
    experiment_id = catalog.get_run(run_id).experiment_id
    catalog.claim_next("w", 60)
    store(catalog, run_id, 1, episodes, 0)
    before = _rows(catalog, experiment_id, [run_id])
    with pytest.raises(ExperimentActive, match="1 running"):
        catalog.delete_experiment(experiment_id)
    assert _rows(catalog, experiment_id, [run_id]) == before


def test_experiments_are_tagged_filtered_counted_and_paged(catalog):
    ids = {}
    for name in ("Alpha one", "alpha two", "beta"):
        (run_id,) = new_experiment(catalog, name=name)
        ids[name] = catalog.get_run(run_id).experiment_id
    catalog.update_experiment(ids["Alpha one"], tags=["x", "y"], notes="first")
    catalog.update_experiment(ids["alpha two"], tags=["y"])
    catalog.update_experiment(ids["alpha two"], notes="second")  # the tags stay
    catalog.request_cancel(catalog.list_runs(ids["beta"])[0].id)
    assert catalog.get_experiment(ids["alpha two"]).tags == ("y",)
    assert catalog.get_experiment(ids["alpha two"]).notes == "second"
    assert catalog.update_experiment("exp_nope", tags=["z"]) is None

    def names(**filters):
        found = [e.name for e in catalog.list_experiments(**filters)]
        assert catalog.count_experiments(**filters) == len(found)
        return found

    assert names(name="ALPHA") == ["alpha two", "Alpha one"]  # newest first, any case
    assert names(tag="y") == ["alpha two", "Alpha one"] and names(tag="x") == ["Alpha one"]
    assert names(status="cancelled") == ["beta"] and names(status="queued", tag="x") == ["Alpha one"]
    assert names(name="gamma") == [] and names(tag="nope") == []
    assert [e.name for e in catalog.list_experiments(1, 1)] == ["alpha two"]
    assert catalog.count_experiments() == 3

    runs = catalog.list_runs(status="queued")
    assert {r.experiment_id for r in runs} == {ids["Alpha one"], ids["alpha two"]}
    assert catalog.count_runs(status="queued") == 2 and catalog.count_runs(variant="pca") == 0
    assert [r.id for r in catalog.list_runs(limit=1, offset=1)] == [catalog.list_runs()[1].id]
    assert catalog.count_runs(ids["beta"], status="cancelled", variant="baseline", seed=0) == 1


def test_a_file_written_before_tags_existed_gains_them(tmp_path):
    path = tmp_path / "old.duckdb"
    con = duckdb.connect(str(path))
    con.execute(
        "CREATE TABLE experiments (id VARCHAR PRIMARY KEY, name VARCHAR, spec_hash VARCHAR NOT NULL, "
        "spec JSON NOT NULL, created_at TIMESTAMPTZ NOT NULL)"
    )
    con.execute("INSERT INTO experiments VALUES ('exp_old', 'old', 'h', '{}', now())")
    con.close()
    catalog = Catalog(path)
    try:
        (old,) = catalog.list_experiments()
        assert (old.id, old.tags, old.notes) == ("exp_old", (), "")
        catalog.update_experiment("exp_old", tags=["kept"], notes="n")
        assert catalog.list_experiments(tag="kept")[0].notes == "n"
    finally:
        catalog.close()


def test_forgetting_evaluation_jobs_drops_them_their_metrics_and_the_reports_only(catalog, episodes):
    (run_id,) = new_experiment(catalog)
    experiment_id = catalog.get_run(run_id).experiment_id
    _run_to_the_end(catalog, run_id, episodes)
    for c in (1, 2):
        catalog.put_metrics(run_id, c, "coverage", "v", f"c{c}", {"c": c})
        catalog.enqueue_evaluation(f"{experiment_id}/run/{run_id}/c{c}", experiment_id, "run", {}, 1)
        claim = catalog.claim_evaluation("w", 60)
        catalog.finish_evaluation(claim.job.id, claim.attempt)
    catalog.put_report(experiment_id, "report:1,2", "v", "k", b"{}")

    catalog.forget_evaluation_jobs(experiment_id, [f"{experiment_id}/run/{run_id}/c2"], [(run_id, 2, "coverage", "c2")])
    assert [j.id for j in catalog.evaluation_jobs(experiment_id)] == [f"{experiment_id}/run/{run_id}/c1"]
    assert catalog.evaluation_attempts(f"{experiment_id}/run/{run_id}/c2") == []
    assert catalog.get_metrics(run_id, 2, "coverage", "v", "c2") is None
    assert catalog.get_metrics(run_id, 1, "coverage", "v", "c1") == {"c": 1}
    assert catalog.get_report(experiment_id, "report:1,2", "v", "k") is None
