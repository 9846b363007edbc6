"""/runs: status, progress, cancel, the stored pairs and control steps, datasets, and a live event stream."""

from __future__ import annotations

import shutil
import tempfile
from collections.abc import AsyncIterator, Iterator
from pathlib import Path
from typing import Annotated, Literal

from fastapi import APIRouter, HTTPException, Query, Response
from fastapi.responses import StreamingResponse
from fastapi.sse import EventSourceResponse, ServerSentEvent
from starlette.background import BackgroundTask

from engine.config import SEED_MAX
from engine.records import COLUMN_DOCS, PAIRS_SCHEMA, described
from engine.variants import Variant
from service.api.deps import CatalogDep, Digits, LastEventId, Offset, RunDep
from service.api.event_streams import run_stream
from service.api.schemas import (
    INVALID,
    INVALID_JSON,
    NOT_FOUND,
    PAGE,
    STATE_CONFLICT,
    TOTAL_COUNT,
    EpisodeInfo,
    Error,
    Run,
    RunDetail,
)
from service.api.views import run_detail, run_view
from service.artifacts import datasets as export
from service.artifacts.downloads import csv_stream, json_stream, parquet_stream, zip_stream
from storage.states import TERMINAL, RunStatus

router = APIRouter(prefix="/runs", tags=["runs"])

MEDIA = {"parquet": "application/vnd.apache.parquet", "csv": "text/csv", "json": "application/json"}
STREAMS = {"parquet": parquet_stream, "csv": csv_stream, "json": json_stream}
Format = Literal["parquet", "csv", "json"]
EPISODE_MAX = 2**31 - 1
EpisodeFrom = Annotated[int, Query(ge=0, le=EPISODE_MAX, description="the first episode (0-based) to include"), Digits]
EpisodeTo = Annotated[
    int,
    Query(ge=0, le=EPISODE_MAX, description="the last episode to include; at least `episode_from` (a 422 otherwise)"),
    Digits,
]


@router.get("", response_model=list[Run], responses={**PAGE, **INVALID})
def list_runs(
    catalog: CatalogDep,
    response: Response,
    experiment_id: Annotated[str, Query(max_length=200, description="only this experiment's runs")] = None,
    status: Annotated[RunStatus, Query(description="only runs of this status")] = None,
    variant: Annotated[Variant, Query(description="only runs of this variant")] = None,
    seed: Annotated[int, Query(ge=0, le=SEED_MAX, description="only runs of this seed"), Digits] = None,
    limit: Annotated[int, Query(ge=1, le=10_000, description="runs per page"), Digits] = 100,
    offset: Offset = 0,
) -> list[Run]:
    """In queue order, one page of them; the total over all pages is in `X-Total-Count`."""
    filters = {"status": status, "variant": variant, "seed": seed}
    response.headers[TOTAL_COUNT] = str(catalog.count_runs(experiment_id, **filters))
    return [run_view(r) for r in catalog.list_runs(experiment_id, **filters, limit=limit, offset=offset)]


@router.get("/{run_id}", response_model=RunDetail, responses=NOT_FOUND)
def get_run(run: RunDep, catalog: CatalogDep) -> RunDetail:
    return run_detail(catalog, run)


@router.post("/{run_id}/cancel", response_model=Run, responses={**NOT_FOUND, **STATE_CONFLICT})
def cancel_run(run: RunDep, catalog: CatalogDep) -> Run:
    """A queued run is cancelled at once; a running one stops after its current episode,
    keeping what it stored (marked partial); one that has ended already is a `409` naming its status."""
    if run.status in TERMINAL:
        raise HTTPException(409, f"run {run.id} has ended: {run.status}")
    after = catalog.request_cancel(run.id)
    assert after is not None
    return run_view(after)


def _check_episodes(episode_from: int | None, episode_to: int | None) -> None:
    if episode_from is not None and episode_to is not None and episode_from > episode_to:
        raise HTTPException(
            422, [{"loc": ["query", "episode_to"], "msg": "episode_to is below episode_from", "type": "value_error"}]
        )


def _download(run_id: str, read, format: str, episode_from: int | None, episode_to: int | None) -> StreamingResponse:
    """Stream the record batches of ``read(run_id, episode_from, episode_to)`` (a catalog reader) in
    ``format``, as an attachment; Parquet carries each column's description (engine.records)."""
    return StreamingResponse(
        STREAMS[format](described(read(run_id, episode_from, episode_to))),
        media_type=MEDIA[format],
        headers={"Content-Disposition": f'attachment; filename="{run_id}.{format}"'},
    )


def _rows(description: str) -> dict:
    return {200: {"description": description, "content": {m: {} for m in MEDIA.values()}}, **NOT_FOUND, **INVALID}


@router.get(
    "/{run_id}/pairs",
    responses=_rows(
        "The stored pairs, one row per decision step, ordered by episode and step. Columns: "
        + "; ".join(f"`{name}`: {doc}" for name, doc in COLUMN_DOCS.items() if name in PAIRS_SCHEMA.names)
        + ". Parquet carries each column's description as field metadata."
    ),
)
def get_pairs(
    run: RunDep,
    catalog: CatalogDep,
    format: Format = "parquet",
    episode_from: EpisodeFrom = None,
    episode_to: EpisodeTo = None,
) -> StreamingResponse:
    _check_episodes(episode_from, episode_to)
    return _download(run.id, catalog.pairs_reader, format, episode_from, episode_to)


@router.get(
    "/{run_id}/control_steps",
    responses={
        **_rows(
            "The stored blended trajectory, one row per control step (positions q, measured velocities dq, "
            "commanded velocities v; t the simulated time at its end), ordered by episode, step and control step"
        ),
        409: {"description": "No episode stored yet", "content": {"application/json": {}}},
    },
)
def get_control_steps(
    run: RunDep,
    catalog: CatalogDep,
    format: Format = "parquet",
    episode_from: EpisodeFrom = None,
    episode_to: EpisodeTo = None,
) -> StreamingResponse:
    """The blended trajectory Eq. 4.1 commanded and the arm followed, streamed batch by batch; a
    run with no stored episode yet is a 409 (after bad input, a 422)."""
    _check_episodes(episode_from, episode_to)
    if run.episodes_done == 0:
        raise HTTPException(409, f"run {run.id} has no stored episode yet")
    return _download(run.id, catalog.control_steps_reader, format, episode_from, episode_to)


@router.get(
    "/{run_id}/dataset",
    responses={
        200: {"description": "The dataset's directory as a zip archive", "content": {"application/zip": {}}},
        **NOT_FOUND,
        409: {"model": Error, "description": "No episode stored yet", "content": {"application/json": {}}},
        **INVALID,
        501: {
            "model": Error,
            "description": "Minari is not installed on the service",
            "content": {"application/json": {}},
        },
    },
)
def get_dataset(
    run: RunDep,
    catalog: CatalogDep,
    format: Annotated[
        export.ExportFormat,
        Query(description="`minari`: a Minari dataset; `hf`: a Hugging Face dataset (Parquet shards and a card)"),
    ],
) -> StreamingResponse:
    """The run's stored episodes as one dataset offline-RL tools read, a zip of its directory
    (unzip it into `MINARI_DATASETS_PATH`, or anywhere for `datasets.load_dataset`); what each
    holds is in service/artifacts/datasets.py. A run with no stored episode yet is a 409."""
    if run.episodes_done == 0:
        raise HTTPException(409, f"run {run.id} has no stored episode yet")
    staging = Path(tempfile.mkdtemp(prefix="sanex-dataset-"))
    try:
        export.write(catalog, run, format, staging)
    except export.MinariMissing as exc:
        shutil.rmtree(staging, ignore_errors=True)
        raise HTTPException(501, str(exc)) from exc
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    return StreamingResponse(
        _zipped_then_removed(staging),
        media_type="application/zip",
        headers={"Content-Disposition": f'attachment; filename="{run.id}-{format}.zip"'},
        # after the last byte; a client that leaves early closes the generator, which removes it then
        background=BackgroundTask(shutil.rmtree, staging, ignore_errors=True),
    )


def _zipped_then_removed(staging: Path) -> Iterator[bytes]:
    try:
        yield from zip_stream(staging)
    finally:
        shutil.rmtree(staging, ignore_errors=True)


@router.get("/{run_id}/events", response_class=EventSourceResponse, responses={**NOT_FOUND, **INVALID_JSON})
async def run_events(
    run: RunDep, catalog: CatalogDep, last_event_id: LastEventId = None
) -> AsyncIterator[ServerSentEvent]:
    """Server-sent events: one ``progress`` event per change of status, episodes, attempts or
    cancel request, each with an id; then ``end`` when the run has ended. Reconnecting with
    ``Last-Event-ID`` skips what the client has seen already."""
    async for event in run_stream(catalog, run.id, last_event_id):
        yield event


@router.get("/{run_id}/episodes", response_model=list[EpisodeInfo], responses=NOT_FOUND)
def list_episodes(run: RunDep, catalog: CatalogDep) -> list[EpisodeInfo]:
    """Per stored episode: the attempt that stored it, timings, the autoencoder's losses."""
    return [EpisodeInfo(**e) for e in catalog.episodes(run.id)]
