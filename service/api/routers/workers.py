"""/worker: the protocol of standalone `sanex worker` processes (compose replicas).

They never open the DuckDB file: they claim a run here, fetch its stored pairs to resume, and
post each finished episode back; the job manager stores it, as it does for embedded workers. A
worker that stops renewing its lease loses its attempt, and the run is queued again. The
messages are the models of workers/protocol.py; these routes check what only the service can
(an upload's tables against the engine's schemas and the run) and hand the rest to the job
manager.
"""

from __future__ import annotations

import pyarrow as pa
import pyarrow.compute as pc
from fastapi import APIRouter, HTTPException, Response, status

from engine.records import CONTROL_SCHEMA, PAIRS_SCHEMA, EpisodeResult
from service.api.deps import JobsDep, RunDep
from service.api.schemas import INVALID, NOT_FOUND, Run
from service.api.views import run_view
from storage.catalog import RunRecord, StaleAttempt
from storage.states import Outcome
from workers.protocol import (
    Assignment,
    ClaimRequest,
    EpisodeUpload,
    Error,
    FinishRequest,
    GoOn,
    HeartbeatRequest,
    arrow_from_b64,
    bytes_from_b64,
    bytes_to_b64,
)

router = APIRouter(prefix="/worker", tags=["workers"])
STALE = {409: {"model": Error, "description": "Not (or no longer) the running attempt of this run"}}


@router.post("/claim", response_model=Assignment, responses={204: {"description": "Nothing queued"}, **INVALID})
def claim(body: ClaimRequest, jobs: JobsDep) -> Assignment | Response:
    claimed = jobs.claim(body.worker)
    if claimed is None:
        return Response(status_code=status.HTTP_204_NO_CONTENT)
    done, checkpoint = jobs.resume_point(claimed.run.id)
    return Assignment(
        run_id=claimed.run.id,
        attempt=claimed.attempt,
        variant=claimed.run.variant,
        config=claimed.run.config,
        next_episode=done,
        lease_seconds=jobs.lease_seconds,
        checkpoint=bytes_to_b64(checkpoint) if checkpoint and done else None,
    )


def _episode_tables(run: RunRecord, body: EpisodeUpload) -> tuple[pa.Table, pa.Table, bytes]:
    """Decode and check an uploaded episode: the engine's schemas, this run, one whole episode."""
    steps = run.config["steps_per_episode"]
    expected = (
        ("pairs", PAIRS_SCHEMA, steps),
        ("control_steps", CONTROL_SCHEMA, steps * run.config["control_steps_per_decision"]),
    )
    tables = []
    for field, schema, rows in expected:
        try:
            table = arrow_from_b64(getattr(body, field))
        except (ValueError, pa.ArrowException) as exc:
            raise _invalid(field, f"not a base64 Arrow IPC stream: {exc}") from None
        if not table.schema.equals(schema) or table.num_rows != rows:
            raise _invalid(field, f"expected {rows} rows of the engine's schema")
        if not (_only(table.column("run_id"), run.id) and _only(table.column("episode"), body.episode)):
            raise _invalid(field, "rows of another run or episode")
        tables.append(table)
    try:
        checkpoint = bytes_from_b64(body.checkpoint)
    except ValueError as exc:
        raise _invalid("checkpoint", f"not base64: {exc}") from None
    return tables[0], tables[1], checkpoint


def _only(column: pa.ChunkedArray, value: object) -> bool:
    """Whether every value of ``column`` is ``value`` (none null)."""
    distinct = pc.unique(column)
    return len(distinct) == 1 and distinct[0].as_py() == value


def _invalid(field: str, msg: str) -> HTTPException:
    return HTTPException(422, [{"loc": ["body", field], "msg": msg, "type": "value_error"}])


def _stale(exc: StaleAttempt) -> HTTPException:
    return HTTPException(status.HTTP_409_CONFLICT, str(exc))


@router.post("/runs/{run_id}/episodes", response_model=GoOn, responses={**NOT_FOUND, **STALE, **INVALID})
def store_episode(run: RunDep, body: EpisodeUpload, jobs: JobsDep) -> GoOn:
    """Store one finished episode of the running attempt. Its `pairs` and `control_steps` must
    be base64 Arrow IPC streams of the engine's schemas holding this run's rows of this one
    episode, and `checkpoint` base64 (a `422` naming the field otherwise)."""
    pairs, control_steps, checkpoint = _episode_tables(run, body)
    result = EpisodeResult(body.episode, pairs, control_steps, checkpoint, body.train_losses, body.timings)
    try:
        stop = jobs.store_episode(run.id, body.attempt, result)
    except StaleAttempt as exc:
        raise _stale(exc) from None
    return GoOn(go_on=not stop)


@router.post("/runs/{run_id}/heartbeat", response_model=GoOn, responses={**NOT_FOUND, **STALE, **INVALID})
def heartbeat(run: RunDep, body: HeartbeatRequest, jobs: JobsDep) -> GoOn:
    try:
        return GoOn(go_on=not jobs.renew_lease(run.id, body.attempt))
    except StaleAttempt as exc:
        raise _stale(exc) from None


@router.post("/runs/{run_id}/finish", response_model=Run, responses={**NOT_FOUND, **STALE, **INVALID})
def finish(run: RunDep, body: FinishRequest, jobs: JobsDep) -> Run:
    try:
        if body.outcome == Outcome.ERROR:
            return run_view(jobs.finish(run.id, body.attempt, Outcome.ERROR, body.error))
        return run_view(jobs.finish(run.id, body.attempt))
    except StaleAttempt as exc:
        raise _stale(exc) from None
