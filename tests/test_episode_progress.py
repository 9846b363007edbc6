"""The numbers of a stored episode's event (evaluation/progress.py): the run's coverage grown an
episode at a time, as the job manager keeps it, counts exactly what a recount over every stored
pair counts, across a stale upload, a resumed attempt and a restarted manager."""

from __future__ import annotations

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pytest

from engine.config import N_JOINTS, ExperimentConfig
from engine.records import EE, A, Q, pairs_table
from engine.runner import JobSpec, run_job
from evaluation.progress import Coverage, episode_progress, episode_summary
from service.jobs.manager import JobManager
from storage.catalog import Catalog, NewRun, StaleAttempt
from storage.states import Outcome
from workers.executors import LocalPoolExecutor

CONFIG = ExperimentConfig(episodes=5, steps_per_episode=4)


def columns(table: pa.Table, names: list[str]) -> np.ndarray:
    return np.column_stack([table.column(n).to_numpy() for n in names])


def recount(pairs: pa.Table, episode: int, train_losses: list[float]) -> dict:
    """The event's numbers as they were computed before: over every pair up to the episode's end."""
    upto = pairs.filter(pc.less_equal(pairs.column("episode"), episode))
    own = pairs.filter(pc.equal(pairs.column("episode"), episode))
    return episode_progress(columns(upto, Q), columns(upto, EE), columns(own, A), train_losses)


@pytest.mark.filterwarnings("ignore:invalid value encountered in cast:RuntimeWarning")
def test_the_coverage_grown_episode_by_episode_counts_what_a_recount_counts():
    rng = np.random.default_rng(7)
    episodes = []
    for e in range(12):
        states = rng.standard_normal((50, 2 * N_JOINTS)) * 2.0  # many outside the joint limits: the edge cells
        ee = rng.standard_normal((50, 3)) * 0.3
        states[e, e % N_JOINTS] = ee[e, e % 3] = np.nan  # even a NaN counts as the recount counts it
        actions = rng.standard_normal((50, N_JOINTS))
        episodes.append(pairs_table("r", e, states, actions, ee, np.zeros(50), np.ones(50), ["maxiter"] * 50))
    coverage = Coverage.of(episodes[0].slice(0, 0))
    for e, pairs in enumerate(episodes):
        summary, coverage = episode_summary(coverage, pairs, [0.5, 0.25])
        assert summary == recount(pa.concat_tables(episodes), e, [0.5, 0.25])
        again = Coverage.of(pa.concat_tables(episodes[: e + 1]))  # what a resume reads back
        assert again.episodes == coverage.episodes == e + 1
        assert np.array_equal(again.cells, coverage.cells) and np.array_equal(again.voxels, coverage.voxels)


def test_every_stored_episodes_event_carries_the_recount_across_a_resume_and_a_restart(tmp_path):
    catalog = Catalog(tmp_path / "c.duckdb")
    try:
        config = CONFIG.model_dump(mode="json")
        runs = [NewRun("autoencoder", 0, config, CONFIG.config_hash(), CONFIG.episodes)]
        catalog.create_experiment("e", {}, "h", runs, code_version="t", package_versions={}, max_attempts=3)
        jobs = JobManager(catalog, LocalPoolExecutor(0), 60)
        claim = jobs.claim("w")
        run_id = claim.run.id
        results = list(run_job(JobSpec(run_id, "autoencoder", CONFIG)))
        jobs.store_episode(run_id, claim.attempt, results[0])
        with pytest.raises(StaleAttempt):
            jobs.store_episode(run_id, claim.attempt + 1, results[1])  # refused: counts nothing
        jobs.store_episode(run_id, claim.attempt, results[1])
        with pytest.raises(StaleAttempt):
            jobs.store_episode(run_id, claim.attempt, results[3])  # out of order: counts nothing
        jobs.store_episode(run_id, claim.attempt, results[2])
        jobs.finish(run_id, claim.attempt, Outcome.LOST, "killed")
        claim = jobs.claim("w")  # resumed by the same manager
        jobs.store_episode(run_id, claim.attempt, results[3])
        restarted = JobManager(catalog, LocalPoolExecutor(0), 60)  # a new service: nothing kept
        restarted.store_episode(run_id, claim.attempt, results[4])

        stored = catalog.pairs_table(run_id)
        events = [e for e in catalog.events_after(0, run_id=run_id) if e.kind == "episode"]
        assert [e.data["episode"] for e in events] == list(range(CONFIG.episodes))
        for event, result in zip(events, results, strict=True):
            expected = recount(stored, result.episode, result.train_losses)
            assert {k: event.data[k] for k in expected} == expected
        assert events[-1].data["joint_grid_cells"] > events[0].data["joint_grid_cells"]
        assert "autoencoder_loss" in events[-1].data
    finally:
        catalog.close()
