"""/experiments: submit, list, read and cancel experiments (one run per variant x seed)."""

from __future__ import annotations

import hashlib
import json
from typing import Annotated

from fastapi import APIRouter, Query, Response, status
from fastapi.exceptions import RequestValidationError

from engine.provenance import code_version, package_versions
from engine.variants import DEAREST_FIRST
from service.deps import CatalogDep, ExperimentDep, SettingsDep
from service.models import INVALID, NOT_FOUND, CancelResult, Experiment, ExperimentCreate
from service.views import experiment_view
from storage.catalog import NewRun
from storage.states import TERMINAL, RunStatus

router = APIRouter(prefix="/experiments", tags=["experiments"])


def spec_of(body: ExperimentCreate) -> dict:
    return {
        "name": body.name,
        "variants": list(body.variants),
        "seeds": list(body.seeds),
        "config": body.config.model_dump(mode="json", exclude={"seed"}),
    }


@router.post(
    "",
    status_code=status.HTTP_201_CREATED,
    response_model=Experiment,
    responses={200: {"model": Experiment, "description": "The same specification exists already"}, **INVALID},
)
def create_experiment(
    body: ExperimentCreate, response: Response, catalog: CatalogDep, settings: SettingsDep
) -> Experiment:
    cfg = body.config
    work = len(body.variants) * len(body.seeds) * cfg.episodes * cfg.steps_per_episode
    if work > settings.max_decision_steps:
        raise RequestValidationError(
            [
                {
                    "loc": ("body", "config", "episodes"),
                    "type": "value_error",
                    "msg": "experiment too large: variants x seeds x episodes x steps_per_episode = "
                    f"{work} decision steps, "
                    f"above the cap of {settings.max_decision_steps}",
                }
            ]
        )
    spec = spec_of(body)
    spec_hash = hashlib.sha256(json.dumps(spec, sort_keys=True).encode()).hexdigest()
    # Queued dearest variant first (see DEAREST_FIRST), seeds in the order given.
    runs = sorted(
        (
            NewRun(variant, c.seed, c.model_dump(mode="json"), c.config_hash(), c.episodes)
            for variant, c in body.run_configs()
        ),
        key=lambda run: DEAREST_FIRST.index(run.variant),
    )
    experiment, created = catalog.create_experiment(
        body.name,
        spec,
        spec_hash,
        runs,
        code_version=code_version(),
        package_versions=package_versions(),
        max_attempts=settings.max_attempts,
        force=body.force,
    )
    if not created:
        response.status_code = status.HTTP_200_OK
    return experiment_view(catalog, experiment)


@router.get("", response_model=list[Experiment], responses=INVALID)
def list_experiments(
    catalog: CatalogDep,
    limit: Annotated[int, Query(ge=1, le=1000)] = 100,
    offset: Annotated[int, Query(ge=0, le=2**31 - 1)] = 0,
) -> list[Experiment]:
    return [experiment_view(catalog, e) for e in catalog.list_experiments(limit, offset)]


@router.get("/{experiment_id}", response_model=Experiment, responses=NOT_FOUND)
def get_experiment(experiment: ExperimentDep, catalog: CatalogDep) -> Experiment:
    return experiment_view(catalog, experiment)


@router.post("/{experiment_id}/cancel", response_model=CancelResult, responses=NOT_FOUND)
def cancel_experiment(experiment: ExperimentDep, catalog: CatalogDep) -> CancelResult:
    result = CancelResult(cancelled=[], stopping=[])
    for run in catalog.list_runs(experiment.id):
        if run.status not in TERMINAL:
            after = catalog.request_cancel(run.id)
            (result.cancelled if after and after.status == RunStatus.CANCELLED else result.stopping).append(run.id)
    return result
