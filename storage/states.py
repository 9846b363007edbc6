"""The states of a run and of its attempts, and which status changes are legal.

A run is created ``queued`` (one of an experiment's runs) or directly ``running`` under its
first attempt (``sanex run``'s own run, which no queue hands out). From there only the changes
in ``TRANSITIONS`` happen, each made by one method of the queue (storage/queue.py):

* queued -> running: ``claim_next`` opens a new attempt;
* queued -> cancelled: ``request_cancel`` of a run nobody runs yet;
* running -> succeeded: ``finish_attempt`` after every episode is stored;
* running -> cancelled: ``finish_attempt`` of a run asked to stop (``request_cancel``) whose
  attempt ended, in any way, before its last episode was stored;
* running -> queued: ``finish_attempt`` of an attempt that was lost, raised or was interrupted:
  the run is retried and resumes after its last stored episode;
* running -> failed: the same, once ``max_attempts`` attempts were lost or raised.

succeeded, failed and cancelled are final (``TERMINAL``). The strings are what SQL stores and
what the API shows. An experiment's status is derived from its runs' (``EXPERIMENT_STATUS``),
in Python for a view and in SQL for a filter, from the one table.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from enum import StrEnum


class RunStatus(StrEnum):
    QUEUED = "queued"
    RUNNING = "running"
    SUCCEEDED = "succeeded"
    FAILED = "failed"
    CANCELLED = "cancelled"


class Outcome(StrEnum):
    """How one attempt of a running run ended."""

    SUCCEEDED = "succeeded"  # every episode stored: the run succeeded
    CANCELLED = "cancelled"  # the job stopped on a cancel request: the run is cancelled
    LOST = "lost"  # the worker died or went silent: a failure, retried
    ERROR = "error"  # the job raised: a failure, retried
    INTERRUPTED = "interrupted"  # a graceful shutdown: retried without counting as a failure


TERMINAL = frozenset({RunStatus.SUCCEEDED, RunStatus.FAILED, RunStatus.CANCELLED})
TRANSITIONS: Mapping[RunStatus, frozenset[RunStatus]] = {
    RunStatus.QUEUED: frozenset({RunStatus.RUNNING, RunStatus.CANCELLED}),
    RunStatus.RUNNING: frozenset({RunStatus.QUEUED, RunStatus.SUCCEEDED, RunStatus.FAILED, RunStatus.CANCELLED}),
    **{status: frozenset() for status in TERMINAL},
}


# An experiment's status from its runs' statuses: the first rule that holds, else succeeded.
# ``all``: every run's status is among them (queued: nothing started yet); ``any``: some run's is.
EXPERIMENT_STATUS: tuple[tuple[RunStatus, str, frozenset[RunStatus]], ...] = (
    (RunStatus.QUEUED, "all", frozenset({RunStatus.QUEUED})),
    (RunStatus.RUNNING, "any", frozenset({RunStatus.QUEUED, RunStatus.RUNNING})),
    (RunStatus.FAILED, "any", frozenset({RunStatus.FAILED})),
    (RunStatus.CANCELLED, "any", frozenset({RunStatus.CANCELLED})),
)
ACTIVE = frozenset({RunStatus.QUEUED, RunStatus.RUNNING})  # not yet ended


def experiment_status(statuses: Iterable[RunStatus]) -> RunStatus:
    """The status of an experiment whose runs have ``statuses`` (see ``EXPERIMENT_STATUS``)."""
    statuses = set(statuses)
    quantifiers = {"all": all, "any": any}
    for status, quantifier, among in EXPERIMENT_STATUS:
        if quantifiers[quantifier](s in among for s in statuses):
            return status
    return RunStatus.SUCCEEDED


class IllegalTransition(Exception):
    """A status change outside ``TRANSITIONS``, or an attempt ended in a way its run does not allow."""


def check_transition(old: RunStatus, new: RunStatus) -> None:
    """Raise ``IllegalTransition`` unless a run may go from ``old`` to ``new``."""
    if new not in TRANSITIONS[RunStatus(old)]:
        raise IllegalTransition(f"{old} -> {new}")


class EvaluationStatus(StrEnum):
    """The states of an evaluation job (storage/evaluation_queue.py): queued -> running (a claim);
    running -> succeeded (its results stored), queued (lost, raised with attempts left, or
    interrupted) or failed (its attempts used up); failed -> queued (a retry asked for)."""

    QUEUED = "queued"
    RUNNING = "running"
    SUCCEEDED = "succeeded"
    FAILED = "failed"


EVALUATION_TRANSITIONS: Mapping[EvaluationStatus, frozenset[EvaluationStatus]] = {
    EvaluationStatus.QUEUED: frozenset({EvaluationStatus.RUNNING}),
    EvaluationStatus.RUNNING: frozenset({EvaluationStatus.QUEUED, EvaluationStatus.SUCCEEDED, EvaluationStatus.FAILED}),
    EvaluationStatus.FAILED: frozenset({EvaluationStatus.QUEUED}),
    EvaluationStatus.SUCCEEDED: frozenset(),
}


def check_evaluation_transition(old: EvaluationStatus, new: EvaluationStatus) -> None:
    """Raise ``IllegalTransition`` unless an evaluation job may go from ``old`` to ``new``."""
    if new not in EVALUATION_TRANSITIONS[EvaluationStatus(old)]:
        raise IllegalTransition(f"evaluation {old} -> {new}")
