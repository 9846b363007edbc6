"""Catalog records -> API models."""

from __future__ import annotations

import datetime as dt

from service.api.schemas import Attempt, Experiment, Run, RunDetail
from storage import states
from storage.catalog import Catalog, ExperimentRecord, RunRecord
from storage.states import RunStatus


def run_view(run: RunRecord) -> Run:
    end = run.finished_at or (dt.datetime.now(dt.UTC) if run.started_at else None)
    return Run(
        id=run.id,
        experiment_id=run.experiment_id,
        variant=run.variant,
        seed=run.seed,
        status=run.status,
        episodes_done=run.episodes_done,
        episodes_total=run.episodes_total,
        progress=run.episodes_done / run.episodes_total,
        partial=run.partial,
        cancel_requested=run.cancel_requested,
        attempts=run.attempts,
        max_attempts=run.max_attempts,
        error=run.error,
        worker=run.worker,
        created_at=run.created_at,
        started_at=run.started_at,
        finished_at=run.finished_at,
        updated_at=run.updated_at,
        duration_s=(end - run.started_at).total_seconds() if end and run.started_at else None,
        config=run.config,
        config_hash=run.config_hash,
        grid_point=run.grid_point,
        code_version=run.code_version,
        package_versions=run.package_versions,
    )


def run_detail(catalog: Catalog, run: RunRecord) -> RunDetail:
    episodes = catalog.episodes(run.id)
    timings = {key: sum(e[f"{key}_s"] for e in episodes) for key in ("physics", "decide", "fit")}
    timings["total"] = sum(e["seconds"] for e in episodes)
    peaks = [e["peak_rss_mb"] for e in episodes if e["peak_rss_mb"] is not None]
    return RunDetail(
        **run_view(run).model_dump(),
        attempt_history=[Attempt(**a) for a in catalog.attempts(run.id)],
        timings=timings,
        peak_rss_mb=max(peaks) if peaks else None,
    )


def experiment_status(runs: list[RunRecord]) -> RunStatus:
    return states.experiment_status(r.status for r in runs)


def experiment_view(catalog: Catalog, experiment: ExperimentRecord) -> Experiment:
    runs = catalog.list_runs(experiment.id)
    return Experiment(
        id=experiment.id,
        name=experiment.name,
        status=experiment_status(runs),
        created_at=experiment.created_at,
        variants=experiment.spec["variants"],
        seeds=experiment.spec["seeds"],
        config=experiment.spec["config"],
        grid=experiment.spec.get("grid", {}),
        grid_mode=experiment.spec.get("grid_mode"),
        tags=list(experiment.tags),
        notes=experiment.notes,
        episodes_done=sum(r.episodes_done for r in runs),
        episodes_total=sum(r.episodes_total for r in runs),
        runs=[run_view(r) for r in runs],
    )
