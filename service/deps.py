"""Dependencies the routes declare (FastAPI ``Annotated`` style)."""

from __future__ import annotations

from typing import Annotated

from fastapi import Depends, Header, HTTPException, Request

from service.jobs import JobManager
from service.settings import Settings
from storage.catalog import Catalog, ExperimentRecord, RunRecord


def get_catalog(request: Request) -> Catalog:
    return request.app.state.catalog


def get_settings(request: Request) -> Settings:
    return request.app.state.settings


def get_jobs(request: Request) -> JobManager:
    return request.app.state.jobs


CatalogDep = Annotated[Catalog, Depends(get_catalog)]
JobsDep = Annotated[JobManager, Depends(get_jobs)]
SettingsDep = Annotated[Settings, Depends(get_settings)]


def get_run(run_id: str, catalog: CatalogDep) -> RunRecord:
    run = catalog.get_run(run_id)
    if run is None:
        raise HTTPException(404, f"no run {run_id!r}")
    return run


def get_experiment(experiment_id: str, catalog: CatalogDep) -> ExperimentRecord:
    experiment = catalog.get_experiment(experiment_id)
    if experiment is None:
        raise HTTPException(404, f"no experiment {experiment_id!r}")
    return experiment


RunDep = Annotated[RunRecord, Depends(get_run)]
ExperimentDep = Annotated[ExperimentRecord, Depends(get_experiment)]

# The id of the last server-sent event a reconnecting client saw (EventSource sends it itself).
LastEventId = Annotated[int | None, Header(alias="Last-Event-ID", ge=0, le=2**63 - 1)]
