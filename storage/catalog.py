"""The DuckDB catalog: the one entry point to storage, the only package that speaks SQL.

``Catalog`` opens the file once (storage/database.py: who writes, transactions) and offers both
halves of what it holds:

* the queue (storage/queue.py): experiments, runs, attempts and leases, the one write of an
  episode, and the status changes of storage/states.py;
* the results (storage/results.py): the stored pairs, control steps, episodes and checkpoints,
  and the caches of metric values and reports;
* the evaluation's jobs (storage/evaluation_queue.py): the stages of an experiment's
  evaluation, queued and leased like runs, their results stored with their end;
* the event log (storage/events.py): one event per change of a run, which the queue appends in
  the change's own transaction.

The records and errors its methods hand out are importable from here.
"""

from __future__ import annotations

from storage.database import UnopenableDatabase
from storage.evaluation_queue import EvaluationClaim, EvaluationJob, EvaluationQueue
from storage.events import EventLog
from storage.queue import (
    Claim,
    ExperimentActive,
    ExperimentRecord,
    NewEpisode,
    NewRun,
    RunQueue,
    RunRecord,
    StaleAttempt,
    new_id,
)
from storage.results import Results
from storage.states import IllegalTransition

__all__ = [
    "Catalog",
    "Claim",
    "EvaluationClaim",
    "EvaluationJob",
    "ExperimentActive",
    "ExperimentRecord",
    "IllegalTransition",
    "NewEpisode",
    "NewRun",
    "RunRecord",
    "StaleAttempt",
    "UnopenableDatabase",
    "new_id",
]


class Catalog(RunQueue, EvaluationQueue, Results, EventLog):
    """One DuckDB file: its queue, its results and its event log, over one connection and one write lock."""
