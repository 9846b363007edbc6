"""Dependencies the routes declare (FastAPI ``Annotated`` style)."""

from __future__ import annotations

import re
from typing import Annotated

from fastapi import Depends, Header, HTTPException, Query, Request
from fastapi.dependencies.models import Dependant
from fastapi.exceptions import RequestValidationError
from fastapi.routing import APIRoute
from pydantic import BeforeValidator

from service.api.settings import Settings
from service.jobs.manager import JobManager
from storage.catalog import Catalog, ExperimentRecord, RunRecord


def _query_names(dependant: Dependant) -> set[str]:
    names = {param.alias for param in dependant.query_params}
    for sub in dependant.dependencies:
        names |= _query_names(sub)
    return names


def declared_query(route: APIRoute) -> set[str]:
    """The query parameters a route (with its dependencies) declares."""
    return _query_names(route.dependant)


def reject_unknown_query(request: Request) -> None:
    """A query parameter the route does not declare is a 422 naming it, not silently ignored
    (a misspelt filter would otherwise return everything). Every router includes it."""
    known = declared_query(request.scope["route"])
    unknown = [name for name in dict.fromkeys(request.query_params) if name not in known]
    if unknown:
        expected = ", ".join(sorted(known)) or "none"
        raise RequestValidationError(
            [
                {
                    "loc": ("query", name),
                    "msg": f"unknown query parameter; this route takes: {expected}",
                    "type": "extra_forbidden",
                    "input": request.query_params.getlist(name),
                }
                for name in unknown
            ]
        )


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

_DIGITS = re.compile(r"[0-9]+")


def _decimal(value: object) -> object:
    # pydantic's lax mode would also take "1.0", "+1", " 1" or "1_000" for an integer.
    if isinstance(value, str) and not _DIGITS.fullmatch(value):
        raise ValueError("an integer in decimal digits is expected")
    return value


# Every integer of a query or a header is plain decimal digits (the strict reading of a string).
Digits = BeforeValidator(_decimal)

# A page of a list: at most ``limit`` items after the first ``offset``.
Offset = Annotated[int, Query(ge=0, le=2**31 - 1, description="items to skip"), Digits]


# The id of the last server-sent event a reconnecting client saw (EventSource sends it itself).
# Optional parameters are typed without None (their default): a query or a header carries no null,
# so the schema does not offer one.
LastEventId = Annotated[int, Header(alias="Last-Event-ID", ge=0, le=2**63 - 1), Digits]
