"""Catalog records -> API models: a record's fields as they are, the rest computed here."""

from __future__ import annotations

import datetime as dt
from typing import Any

from service.api.schemas import Experiment, Run, RunDetail
from storage import states
from storage.catalog import Catalog, ExperimentRecord, RunRecord
from storage.states import RunStatus


def _run_fields(run: RunRecord) -> dict[str, Any]:
    """The record's fields and the two a run's view computes: its progress and duration."""
    end = run.finished_at or (dt.datetime.now(dt.UTC) if run.started_at else None)
    return {
        **vars(run),
        "progress": run.episodes_done / run.episodes_total,
        "duration_s": (end - run.started_at).total_seconds() if end and run.started_at else None,
    }


def run_view(run: RunRecord) -> Run:
    return Run.model_validate(_run_fields(run))


def run_detail(catalog: Catalog, run: RunRecord) -> RunDetail:
    episodes = catalog.episodes(run.id)
    timings = {key: sum(e[f"{key}_s"] for e in episodes) for key in ("physics", "decide", "fit")}
    timings["total"] = sum(e["seconds"] for e in episodes)
    peaks = [e["peak_rss_mb"] for e in episodes if e["peak_rss_mb"] is not None]
    return RunDetail.model_validate(
        {
            **_run_fields(run),
            "attempt_history": catalog.attempts(run.id),
            "timings": timings,
            "peak_rss_mb": max(peaks) if peaks else None,
        }
    )


def experiment_status(runs: list[RunRecord]) -> RunStatus:
    return states.experiment_status(r.status for r in runs)


def experiment_view(catalog: Catalog, experiment: ExperimentRecord) -> Experiment:
    """The record's fields (id, name, created_at, tags, notes), its spec's, and the sums over its runs."""
    runs = catalog.list_runs(experiment.id)
    spec = experiment.spec
    return Experiment.model_validate(
        {
            **vars(experiment),
            "status": experiment_status(runs),
            "variants": spec["variants"],
            "seeds": spec["seeds"],
            "config": spec["config"],
            "grid": spec.get("grid", {}),
            "grid_mode": spec.get("grid_mode"),
            "episodes_done": sum(r.episodes_done for r in runs),
            "episodes_total": sum(r.episodes_total for r in runs),
            "runs": [run_view(r) for r in runs],
        }
    )
