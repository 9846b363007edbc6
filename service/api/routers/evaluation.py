"""Evaluation endpoints: per-run metrics, the experiment report and its figures."""

from __future__ import annotations

import json
from typing import Annotated, Literal

from fastapi import APIRouter, HTTPException, Query
from fastapi.responses import HTMLResponse, PlainTextResponse, Response

from engine.variants import ENCODER_CHOICES
from service.api.deps import CatalogDep, ExperimentDep, RunDep
from service.api.schemas import INVALID, NOT_FOUND
from service.artifacts import rendering as reports
from service.artifacts.plots import FIGURE_FORMATS, figure_names
from service.jobs.stored_evaluation import EvaluationError, RunMetrics, figure_cached, report_cached, run_metrics_cached

router = APIRouter(tags=["evaluation"])

CHECKPOINTS_HELP = (
    "comma-separated episode counts c >= 1 (metrics over episodes 1..c), each at most the episodes stored; "
    "default: a quarter, half, three quarters and all of the stored episodes"
)
# What the schema promises: positive counts of up to 9 digits, separated by commas (spaces and
# empty items allowed), so that every string it matches parses.
COUNT = r" *([1-9][0-9]{0,8})? *"
CHECKPOINTS_PATTERN = rf"^{COUNT}(,{COUNT})*$"


def _parse(checkpoints: str | None) -> list[int] | None:
    counts = [int(c) for c in (checkpoints or "").split(",") if c.strip()]
    return counts or None


def _invalid(field: str, msg: str) -> HTTPException:
    return HTTPException(422, [{"loc": ["query", field], "msg": msg, "type": "value_error"}])


def _guard(call, *args):
    try:
        return call(*args)
    except EvaluationError as exc:
        if exc.field in ("run", "experiment"):
            raise HTTPException(409, str(exc)) from None
        raise _invalid(exc.field, str(exc)) from None


CONFLICT = {409: {"description": "Nothing stored yet to evaluate", "content": {"application/json": {}}}}
Checkpoints = Annotated[str, Query(description=CHECKPOINTS_HELP, max_length=2000, pattern=CHECKPOINTS_PATTERN)]


@router.get("/runs/{run_id}/metrics", response_model=RunMetrics, responses={**NOT_FOUND, **INVALID, **CONFLICT})
def get_run_metrics(
    run: RunDep,
    catalog: CatalogDep,
    checkpoints: Checkpoints = None,
    encoder: Literal["own", "pca", "autoencoder", "shared"] = "own",
) -> RunMetrics:
    """Eq. 5.1-5.3 on the compressed pairs and the encoder-independent coverage, per checkpoint.
    A run still going is evaluated on its stored episodes, marked ``partial``."""
    assert encoder in ENCODER_CHOICES
    return _guard(run_metrics_cached, catalog, run, _parse(checkpoints), encoder)


@router.get(
    "/experiments/{experiment_id}/report",
    responses={
        200: {
            "description": "Tables 5.2, 5.3, 5.6 and coverage: mean, sample sd and variance over seeds",
            "content": {"application/json": {}, "text/markdown": {}, "text/html": {}},
        },
        **NOT_FOUND,
        **INVALID,
        **CONFLICT,
    },
)
def get_report(
    experiment: ExperimentDep,
    catalog: CatalogDep,
    checkpoints: Checkpoints = None,
    format: Literal["json", "markdown", "html"] = "json",
    spread: Annotated[
        Literal["sd", "variance"],
        Query(description="markdown and html: what follows ± in the thesis' tables (variance: the thesis' form)"),
    ] = "sd",
) -> Response:
    figures = figure_names(bool(experiment.spec.get("grid"))) if format == "html" else ()
    report, pngs = _guard(report_cached, catalog, experiment.id, _parse(checkpoints), figures)
    if format == "markdown":
        return PlainTextResponse(reports.render_markdown(report, report.header, spread), media_type="text/markdown")
    if format == "html":
        return HTMLResponse(reports.render_html(report, pngs, report.header, spread))
    return Response(content=json.dumps(report.model_dump(mode="json")), media_type="application/json")


def _figure(experiment, name: str, catalog, checkpoints: str | None, fmt: str) -> Response:
    names = figure_names(bool(experiment.spec.get("grid")))
    if name not in names:
        raise HTTPException(404, f"no figure {name!r}; this experiment's figures: {', '.join(names)}")
    body = _guard(figure_cached, catalog, experiment.id, _parse(checkpoints), name, fmt)
    return Response(content=body, media_type=FIGURE_FORMATS[fmt])


def _figure_responses(fmt: str) -> dict:
    return {
        200: {"description": f"A figure of the report as {fmt.upper()}", "content": {FIGURE_FORMATS[fmt]: {}}},
        **NOT_FOUND,
        **INVALID,
        **CONFLICT,
    }


@router.get("/experiments/{experiment_id}/figures/{name}.png", responses=_figure_responses("png"))
def get_figure(experiment: ExperimentDep, name: str, catalog: CatalogDep, checkpoints: Checkpoints = None) -> Response:
    """A figure of the report as PNG."""
    return _figure(experiment, name, catalog, checkpoints, "png")


@router.get("/experiments/{experiment_id}/figures/{name}.svg", responses=_figure_responses("svg"))
def get_figure_svg(
    experiment: ExperimentDep, name: str, catalog: CatalogDep, checkpoints: Checkpoints = None
) -> Response:
    """A figure of the report as SVG (dense data rasterised inside it)."""
    return _figure(experiment, name, catalog, checkpoints, "svg")
