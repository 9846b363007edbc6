from __future__ import annotations

from fastapi import APIRouter, Request

from engine.provenance import code_version
from service.api.deps import CatalogDep, SettingsDep
from service.api.schemas import Health, Worker

router = APIRouter(tags=["health"])


@router.get("/health", response_model=Health)
def health(request: Request, catalog: CatalogDep, settings: SettingsDep) -> Health:
    counts: dict[str, int] = {}
    for run in catalog.list_runs():
        counts[run.status] = counts.get(run.status, 0) + 1
    workers = [Worker(**w) for w in request.app.state.jobs.executor.workers()]
    return Health(
        status="ok",
        version=code_version(),
        executor=settings.executor,
        workers=workers,
        runs=counts,
        duckdb_memory_limit=catalog.memory_limit(),
    )
