"""The server-sent event streams of experiments and runs, read from the event log (storage.events).

``GET /experiments/{id}/events`` sends, in order:

* ``experiment`` (a fresh connection only): the experiment as ``GET /experiments/{id}`` shows it,
  with the id of the newest event it includes, and under ``evaluation`` the newest evaluation
  event's data up to it (null before the first);
* ``run`` and ``episode``: each logged change of one of its runs, oldest first, each with its id
  from the log and the run's whole state after it (an episode adds its number, attempt and
  per-episode metrics: coverage so far, mean |a|, the autoencoder's last loss);
* ``evaluation``: each move of the experiment's evaluation, with ``GET .../evaluation``'s body
  (its jobs total, done, failed and running; the report is stored once it says ``succeeded``);
* ``end`` once every run has ended, the evaluation too (its last event says ``succeeded`` or
  ``failed``, or nothing was stored to evaluate), and everything logged was sent.

A client that reconnects with ``Last-Event-ID: N`` gets every event after N, then goes on live.
"""

from __future__ import annotations

import asyncio
from collections.abc import AsyncIterator
from typing import Any

from fastapi.sse import ServerSentEvent

from service.api.views import experiment_status, experiment_view, run_view
from service.jobs import evaluations
from service.jobs.stored_evaluation import EvaluationError
from storage.catalog import Catalog
from storage.events import Event
from storage.states import TERMINAL

POLL_SECONDS = 0.25  # how often a stream looks for new events
BATCH = 1000  # events read at once


def event_data(event: Event) -> dict[str, Any]:
    about = {} if event.run_id is None else {"run_id": event.run_id}
    return {**about, "at": event.at.isoformat(), **event.data}


def _sse(event: Event) -> ServerSentEvent:
    return ServerSentEvent(id=str(event.id), event=event.kind, data=event_data(event))


def evaluation_ended(catalog: Catalog, experiment_id: str, up_to: int) -> bool:
    """Whether the events up to id ``up_to`` end the experiment's evaluation (succeeded or
    failed), or no evaluation will come (no stored episode to evaluate)."""
    newest = catalog.latest_evaluation(experiment_id, up_to)
    if newest is not None and newest.data["status"] in ("succeeded", "failed"):
        return True
    try:
        evaluations.target(catalog, experiment_id)
    except EvaluationError:
        return True
    return False


async def experiment_stream(
    catalog: Catalog, experiment_id: str, last_id: int | None
) -> AsyncIterator[ServerSentEvent]:
    if last_id is None:
        # The id first: the snapshot read after it may already show newer changes, which then
        # come again as events (each carries the whole state, so applying one twice is harmless).
        last_id = await asyncio.to_thread(catalog.last_event_id, experiment_id=experiment_id)
        experiment = await asyncio.to_thread(catalog.get_experiment, experiment_id)
        assert experiment is not None
        view = await asyncio.to_thread(experiment_view, catalog, experiment)
        evaluation = await asyncio.to_thread(catalog.latest_evaluation, experiment_id, last_id)
        data = {**view.model_dump(mode="json"), "evaluation": None if evaluation is None else event_data(evaluation)}
        yield ServerSentEvent(id=str(last_id), event="experiment", data=data)
    while True:
        # The statuses before the events: a run seen ended here has logged its last event already
        # (an evaluation's end is judged from the events sent, so its last one is sent first).
        runs = await asyncio.to_thread(catalog.list_runs, experiment_id)
        events = await asyncio.to_thread(catalog.events_after, last_id, experiment_id=experiment_id, limit=BATCH)
        for event in events:
            yield _sse(event)
            last_id = event.id
        if len(events) == BATCH:
            continue
        if all(r.status in TERMINAL for r in runs) and await asyncio.to_thread(
            evaluation_ended, catalog, experiment_id, last_id
        ):
            yield ServerSentEvent(event="end", data={"status": experiment_status(runs)})
            return
        await asyncio.sleep(POLL_SECONDS)


async def run_stream(catalog: Catalog, run_id: str, last_id: int | None) -> AsyncIterator[ServerSentEvent]:
    """One ``progress`` event (the run as ``GET /runs/{id}`` shows it) per logged change, with
    the id of the change, then ``end``; after ``Last-Event-ID: N`` the first one comes only if
    the run changed since N."""
    seen = last_id
    while True:
        # The id before the state: a change between the two reads comes again with its own id.
        newest = await asyncio.to_thread(catalog.last_event_id, run_id=run_id)
        current = await asyncio.to_thread(catalog.get_run, run_id)
        assert current is not None
        if newest != seen:
            seen = newest
            yield ServerSentEvent(id=str(newest), event="progress", data=run_view(current).model_dump(mode="json"))
        if current.status in TERMINAL:
            yield ServerSentEvent(event="end", data={"status": current.status})
            return
        await asyncio.sleep(POLL_SECONDS)
