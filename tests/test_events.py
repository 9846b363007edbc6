"""The event log behind the server-sent event streams: one event per change of a run, written
with the change, resumable after any id, and the evaluation's progress each time it moves; and
the streams of a real `sanex serve`, where a client that reconnects with Last-Event-ID misses
nothing and sees nothing twice, and the evaluation's events come after the runs' until its report
is stored."""

from __future__ import annotations

import dataclasses
import json
import subprocess

import duckdb
import numpy as np
import pyarrow as pa
import pytest

from engine.config import ExperimentConfig
from engine.records import A
from engine.runner import JobSpec, run_job
from evaluation.progress import Coverage, episode_summary
from service.client.http_client import stream_events
from storage.catalog import Catalog, NewRun, StaleAttempt
from tests.helpers.server import SANEX

CONFIG = ExperimentConfig(episodes=2, steps_per_episode=3)


@pytest.fixture(scope="module")
def episodes():
    return list(run_job(JobSpec("placeholder", "autoencoder", CONFIG)))


@pytest.fixture
def catalog(tmp_path):
    c = Catalog(tmp_path / "c.duckdb")
    yield c
    c.close()


def own(table: pa.Table, run_id: str) -> pa.Table:
    return table.set_column(0, "run_id", pa.array([run_id] * table.num_rows, pa.string()))


def test_every_change_of_a_run_logs_one_event_with_the_state_after_it(catalog, episodes):
    runs = [NewRun("baseline", s, CONFIG.model_dump(mode="json"), CONFIG.config_hash(), 2) for s in (0, 1)]
    exp, _ = catalog.create_experiment("e", {}, "h", runs, code_version="t", package_versions={}, max_attempts=2)
    a, b = (r.id for r in catalog.list_runs(exp.id))
    catalog.claim_next("w", 60)
    r = episodes[0]
    episode = dataclasses.replace(r, pairs=own(r.pairs, a), control_steps=own(r.control_steps, a), train_losses=[])
    catalog.store_episode(a, 1, episode, summary={"ee_voxels": 5})
    catalog.request_cancel(b)  # queued: cancelled at once
    catalog.request_cancel(a)  # running: asked to stop
    catalog.finish_attempt(a, 1, "cancelled")

    log = catalog.events_after(0, experiment_id=exp.id)
    assert [(e.run_id, e.kind, e.data["status"]) for e in log] == [
        (a, "run", "queued"),
        (b, "run", "queued"),
        (a, "run", "running"),
        (a, "episode", "running"),
        (b, "run", "cancelled"),
        (a, "run", "running"),
        (a, "run", "cancelled"),
    ]
    ids = [e.id for e in log]
    assert ids == sorted(set(ids))
    stored = log[3].data
    assert (stored["episode"], stored["attempt"], stored["episodes_done"], stored["ee_voxels"]) == (0, 1, 1, 5)
    assert stored["seconds"] == r.timings["total"] and log[2].data["attempts"] == 1
    assert log[5].data["cancel_requested"] and log[6].data["partial"] and log[6].data["episodes_done"] == 1

    # Everything after any id, oldest first; per run; the newest.
    for i, event in enumerate(log):
        assert catalog.events_after(event.id, experiment_id=exp.id) == log[i + 1 :]
    assert catalog.events_after(0, experiment_id=exp.id, limit=2) == log[:2]
    assert catalog.events_after(0, run_id=b) == [log[1], log[4]]
    assert catalog.last_event_id(experiment_id=exp.id) == ids[-1] and catalog.last_event_id(run_id=b) == ids[4]
    assert catalog.last_event_id(run_id="run_none") == 0
    assert catalog.latest_events(exp.id, "episode") == {a: log[3]}

    # A change refused writes no event.
    with pytest.raises(StaleAttempt):
        catalog.finish_attempt(a, 1, "succeeded")
    assert catalog.last_event_id(experiment_id=exp.id) == ids[-1]


def test_the_evaluations_progress_is_logged_each_time_it_moves_and_only_then(catalog):
    runs = [NewRun("baseline", 0, CONFIG.model_dump(mode="json"), CONFIG.config_hash(), 2)]
    exp, _ = catalog.create_experiment("e", {}, "h", runs, code_version="t", package_versions={}, max_attempts=2)
    queued = catalog.last_event_id(experiment_id=exp.id)
    running = {"status": "running", "jobs_total": 3, "jobs_done": 1, "jobs_failed": 0, "jobs_running": 1}
    first = catalog.log_evaluation(exp.id, running)
    assert first is not None and (first.run_id, first.kind, first.data) == (None, "evaluation", running)
    assert catalog.log_evaluation(exp.id, dict(running)) is None  # the same progress again: nothing logged
    done = {**running, "status": "succeeded", "jobs_done": 3, "jobs_running": 0}
    last = catalog.log_evaluation(exp.id, done)
    assert last is not None and last.id > first.id > queued
    assert catalog.events_after(queued, experiment_id=exp.id) == [first, last]
    assert catalog.latest_evaluation(exp.id) == last and catalog.latest_evaluation(exp.id, up_to=last.id - 1) == first
    assert catalog.latest_evaluation(exp.id, up_to=queued) is None
    assert catalog.latest_events(exp.id, "run").keys() == {catalog.list_runs(exp.id)[0].id}


def test_a_file_from_before_evaluation_events_takes_them(tmp_path):
    path = tmp_path / "old.duckdb"
    old = duckdb.connect(str(path))
    old.execute(
        "CREATE TABLE events (id BIGINT PRIMARY KEY, experiment_id VARCHAR, run_id VARCHAR NOT NULL, "
        "kind VARCHAR NOT NULL, logged_at TIMESTAMPTZ NOT NULL, data JSON NOT NULL)"
    )
    old.close()
    c = Catalog(path)
    try:
        event = c.log_evaluation("exp_old", {"status": "pending"})
        assert event is not None and c.latest_evaluation("exp_old") == event
    finally:
        c.close()


def test_an_episodes_summary_counts_coverage_over_every_pair_stored_so_far(episodes):
    first, second = episodes
    alone, after_first = episode_summary(Coverage.of(first.pairs.slice(0, 0)), first.pairs, [])
    both, _ = episode_summary(after_first, second.pairs, second.train_losses)
    assert set(alone) == {"joint_grid_cells", "ee_voxels", "mean_abs_action_deg_s"}  # no training, no loss
    assert both["joint_grid_cells"] >= alone["joint_grid_cells"] and both["ee_voxels"] >= alone["ee_voxels"]
    actions = np.column_stack([second.pairs.column(c).to_numpy() for c in A])
    assert both["mean_abs_action_deg_s"] == pytest.approx(np.degrees(np.abs(actions).mean()))
    assert both["autoencoder_loss"] == second.train_losses[-1]


# ----------------------------------------------------------------------------- a real service


@pytest.fixture(scope="module")
def server(serve):
    return serve(workers=2)


def submit(client, name: str, episodes: int = 3, steps: int = 3) -> dict:
    body = {"name": name, "variants": ["baseline", "uniform"], "seeds": [0], "config": {}}
    body["config"] = {"episodes": episodes, "steps_per_episode": steps}
    response = client.post("/experiments", json=body)
    assert response.status_code == 201, response.text
    return response.json()


def test_a_client_reconnecting_with_last_event_id_misses_nothing_and_sees_nothing_twice(client):
    exp = submit(client, "reconnect", episodes=4, steps=5)
    path = f"/experiments/{exp['id']}/events"
    first = []
    for item in stream_events(client, path):
        first.append(item)
        if item[1] == "episode":
            break  # hang up in the middle
    snapshot_id, kind, snapshot = first[0]
    assert kind == "experiment" and snapshot["id"] == exp["id"] and len(snapshot["runs"]) == 2
    resumed = list(stream_events(client, path, first[-1][0]))
    assert resumed[-1][1] == "end" and resumed[-1][2] == {"status": "succeeded"}

    seen = first[1:] + resumed[:-1]
    ids = [int(i) for i, _, _ in seen]
    assert ids == sorted(set(ids)) and ids[0] > int(snapshot_id)
    everything = list(stream_events(client, path, "0"))  # the whole log, from the first change
    assert [e for e in everything if e[1] != "end" and int(e[0]) > int(snapshot_id)] == seen
    assert everything[-1] == resumed[-1]

    for run in exp["runs"]:
        stored = [d for _, k, d in everything if k == "episode" and d["run_id"] == run["id"]]
        assert [d["episode"] for d in stored] == [0, 1, 2, 3] and [d["episodes_done"] for d in stored] == [1, 2, 3, 4]
        assert all({"joint_grid_cells", "ee_voxels", "mean_abs_action_deg_s"} <= d.keys() for d in stored)
        changes = [d["status"] for _, k, d in everything if k == "run" and d["run_id"] == run["id"]]
        assert changes == ["queued", "running", "succeeded"]

    # The evaluation's progress as its jobs end, never going back, on after the runs' last event
    # until the report is stored; a fresh connection then gets it in the snapshot, and the end.
    evaluation = [(int(i), d) for i, k, d in everything if k == "evaluation"]
    runs_ended = max(int(i) for i, k, _ in everything if k in ("run", "episode"))
    assert evaluation and evaluation[-1][0] > runs_ended and everything[-2][1] == "evaluation"
    done = evaluation[-1][1]
    assert done["status"] == "succeeded" and done["jobs_done"] == done["jobs_total"] > 1 and done["jobs_failed"] == 0
    assert [d["jobs_done"] for _, d in evaluation] == sorted(d["jobs_done"] for _, d in evaluation)
    assert any(d["jobs_done"] < d["jobs_total"] for _, d in evaluation)
    assert {"at": done["at"], **client.get(f"/experiments/{exp['id']}/evaluation").json()} == done
    assert client.get(f"/experiments/{exp['id']}/report").status_code == 200
    fresh = list(stream_events(client, path))
    assert [k for _, k, _ in fresh] == ["experiment", "end"] and fresh[0][2]["evaluation"] == done


def test_the_run_stream_has_ids_and_skips_what_a_reconnecting_client_saw(client):
    exp = submit(client, "run stream", episodes=2)
    run_id = exp["runs"][0]["id"]
    fresh = list(stream_events(client, f"/runs/{run_id}/events"))
    assert [k for _, k, _ in fresh][-1] == "end" and fresh[-2][2]["status"] == "succeeded"
    last = fresh[-2][0]
    assert [k for _, k, _ in stream_events(client, f"/runs/{run_id}/events", last)] == ["end"]
    again = list(stream_events(client, f"/runs/{run_id}/events", str(int(last) - 1)))
    assert [(i, k) for i, k, _ in again] == [(last, "progress"), (None, "end")]
    for bad in ("x", "-1"):
        response = client.get(f"/runs/{run_id}/events", headers={"Last-Event-ID": bad})
        assert response.status_code == 422 and response.json()["detail"][0]["loc"] == ["header", "Last-Event-ID"]


@pytest.mark.slow
def test_sanex_submit_follows_the_stream_across_a_restart_of_the_service(serve, tmp_path):
    # No worker at first: the experiment waits, so the restart surely comes while submit follows it.
    first = serve(tmp_path / "data", workers=0)
    config = tmp_path / "c.json"
    config.write_text(json.dumps({"episodes": 3, "steps_per_episode": 5}))
    proc = subprocess.Popen(
        [SANEX, "submit", "--url", first.url, "--variants", "baseline", "--seeds", "0", "--config", str(config)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        assert "submitted" in proc.stdout.readline()
        first.stop()
        serve(tmp_path / "data", workers=1, port=first.port)
        out, err = proc.communicate(timeout=300)
    finally:
        proc.kill()
    assert proc.returncode == 0, err[-3000:]
    assert ": succeeded" in out and "3/3" in err
