"""Rerun recordings (.rrd) of runs and experiments, and live views of running runs."""

from __future__ import annotations

from collections.abc import AsyncIterator, Iterator
from typing import Annotated

from fastapi import APIRouter, HTTPException, Query, Request
from fastapi.responses import StreamingResponse
from pydantic import BaseModel, Field
from starlette.concurrency import iterate_in_threadpool, run_in_threadpool

from service.api.deps import CatalogDep, Digits, ExperimentDep, RunDep
from service.api.schemas import INVALID, NOT_FOUND
from service.artifacts.visualise import experiment_rrd, run_rrd
from storage.states import TERMINAL

router = APIRouter(tags=["recordings"])

RRD = "application/vnd.rerun.rrd"
NOTHING_STORED = {
    409: {
        "description": "No episode stored yet (or, for /live, the run has ended)",
        "content": {"application/json": {}},
    }
}
Stride = Annotated[
    int,
    Query(ge=1, le=1000, description="keep every n-th control step (the last of each decision step always)"),
    Digits,
]


class LiveView(BaseModel):
    run_id: str
    url: str = Field(description="connect a viewer: `rerun URL`, or the web viewer with ?url=URL")
    episodes_done: int


def _rrd(pieces: Iterator[bytes], name: str) -> StreamingResponse:
    """The recording sent as it is built (chunked: its length is known only at its end)."""
    return StreamingResponse(
        _closing(pieces), media_type=RRD, headers={"Content-Disposition": f'attachment; filename="{name}.rrd"'}
    )


async def _closing(pieces: Iterator[bytes]) -> AsyncIterator[bytes]:
    """``pieces`` taken in the thread pool, and closed there however the response ends: a
    client that goes away stops the recording's builder rather than leaving it blocked."""
    try:
        async for piece in iterate_in_threadpool(pieces):
            yield piece
    finally:
        await run_in_threadpool(pieces.close)


@router.get(
    "/runs/{run_id}/recording.rrd",
    responses={
        200: {"description": "One valid .rrd file: open it with `rerun FILE`", "content": {RRD: {}}},
        **NOT_FOUND,
        **INVALID,
        **NOTHING_STORED,
    },
)
def run_recording(run: RunDep, catalog: CatalogDep, control_stride: Stride = 1) -> StreamingResponse:
    if run.episodes_done == 0:
        raise HTTPException(409, f"run {run.id} has no stored episode yet; watch it live at /runs/{run.id}/live")
    return _rrd(run_rrd(catalog, run, control_stride), run.id)


@router.get(
    "/experiments/{experiment_id}/recording.rrd",
    responses={
        200: {
            "description": "All runs of the experiment, each under <variant>/seed_<seed>, side by side",
            "content": {RRD: {}},
        },
        **NOT_FOUND,
        **INVALID,
        **NOTHING_STORED,
    },
)
def experiment_recording(
    experiment: ExperimentDep, catalog: CatalogDep, control_stride: Stride = 1
) -> StreamingResponse:
    runs = [r for r in catalog.list_runs(experiment.id) if r.episodes_done > 0]
    if not runs:
        raise HTTPException(409, f"no run of experiment {experiment.id} has a stored episode yet")
    return _rrd(experiment_rrd(catalog, experiment.id, runs, control_stride), experiment.id)


@router.get("/runs/{run_id}/live", response_model=LiveView, responses={**NOT_FOUND, **NOTHING_STORED})
def live(run: RunDep, request: Request) -> LiveView:
    """A gRPC URL that streams the run to a Rerun viewer: every stored episode at once, then
    each new one as it is stored, until the run ends."""
    if run.status in TERMINAL:
        raise HTTPException(409, f"run {run.id} has ended ({run.status}); download /runs/{run.id}/recording.rrd")
    return LiveView(run_id=run.id, url=request.app.state.live.open(run), episodes_done=run.episodes_done)
