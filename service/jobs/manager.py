"""The job manager: the bridge between the durable queue (storage) and the workers.

It is the one queue manager: the only caller of the catalog's claims, leases, resume points and
attempt endings, and the only writer of episodes, for embedded and standalone workers alike (the
worker routes call it, never the catalog). Each slot thread claims the oldest queued run and
``execute``s it: submits it to the executor, stores every episode the job hands back (one
transaction each) and answers whether to go on. A lost worker or a job that raised ends the
attempt; the run is queued again and resumes after its last stored episode, until its attempts
are used up. ``sanex run`` executes its own run the same way, in its own thread.

The slots run evaluation jobs too (service/jobs/evaluations.py), in the same executor: a slot
takes the oldest queued evaluation job before the oldest queued run (they are short, and a
report waits on them), so a pool of n processes runs at most n jobs of either kind. Whenever
something an evaluation waits for happens (an episode at a checkpoint, a run's end, a stage
stored), the manager enqueues what became ready and logs the evaluation's progress as an event
(storage/events.py) if it moved.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import Protocol

import pyarrow as pa

from engine.config import ExperimentConfig
from engine.records import EpisodeResult
from engine.runner import JobSpec, ResumeState
from evaluation.progress import Coverage, episode_summary
from service.jobs import evaluations
from service.jobs.evaluation_tasks import MalformedResult
from service.jobs.scheduling import Evaluate
from service.jobs.stored_evaluation import EvaluationError, default_checkpoints
from storage.catalog import Catalog, Claim, RunRecord, StaleAttempt
from storage.evaluation_queue import EvaluationClaim
from storage.states import TERMINAL, Outcome
from workers.executors import Episode, Executor, Failed, Finished, InProcessExecutor, JobHandle, Returned

log = logging.getLogger("sanex.jobs")

POLL_SECONDS = 0.2  # how often an idle slot looks for queued runs, and a busy one for its job's events


class EpisodeListener(Protocol):
    """Hears of every stored episode and every run end (e.g. the live recordings)."""

    def episode_stored(self, run_id: str, pairs: pa.Table, control_steps: pa.Table) -> None: ...

    def run_ended(self, run_id: str) -> None: ...


@dataclass(frozen=True)
class _Kept:
    """What ``store_episode`` keeps of a run between its episodes: the coverage of its stored
    pairs, its experiment and the episode counts at which a stage of its evaluation is ready."""

    coverage: Coverage
    experiment_id: str | None
    checkpoints: frozenset[int]


class JobManager:
    def __init__(
        self,
        catalog: Catalog,
        executor: Executor,
        lease_seconds: float,
        listeners: Sequence[EpisodeListener] = (),
        evaluation_attempts: int = 3,
        evaluate: Evaluate = Evaluate.ON_END,
    ) -> None:
        self.catalog = catalog
        self.executor = executor
        self.lease_seconds = lease_seconds
        self.evaluation_attempts = evaluation_attempts  # failures before an evaluation job is failed
        self.evaluate = evaluate
        self.listeners = list(listeners)
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._handles: dict[str, JobHandle] = {}
        self._kept: dict[str, _Kept] = {}  # per run with an attempt going
        self._lock = threading.Lock()
        self._advancing = threading.Lock()

    def start(self) -> None:
        orphans = self.catalog.requeue_orphans("the service restarted while the run was running")
        if orphans:
            log.info("requeued %d runs left running by a previous service: %s", len(orphans), orphans)
        orphans = self.catalog.requeue_orphan_evaluations("the service restarted while the job was running")
        if orphans:
            log.info("requeued %d evaluation jobs left running by a previous service", len(orphans))
        for experiment in self.catalog.list_experiments(limit=max(1, self.catalog.count_experiments())):
            self.advance(experiment.id)  # what became ready while no service ran (or before it was asked)
        self.executor.start()
        for i in range(self.executor.capacity):
            t = threading.Thread(target=self._slot, name=f"sanex-slot-{i}", daemon=True)
            t.start()
            self._threads.append(t)
        if self.executor.capacity == 0:
            # Standalone workers take runs only: without slots of its own the service evaluates
            # in one background thread (never in a request), so every experiment gets its report.
            t = threading.Thread(target=self._evaluation_slot, name="sanex-evaluation", daemon=True)
            t.start()
            self._threads.append(t)
        reaper = threading.Thread(target=self._reap, name="sanex-reaper", daemon=True)
        reaper.start()
        self._threads.append(reaper)

    def stop(self) -> None:
        self._stop.set()
        for t in self._threads:
            t.join(timeout=10.0)
        self.executor.shutdown()

    # -- one slot: claim, run, store ---------------------------------------------------------------
    def _slot(self) -> None:
        while not self._stop.is_set():
            try:
                evaluation = self.catalog.claim_evaluation("embedded", self.lease_seconds)
                claim = None if evaluation is not None else self.claim("embedded")
            except Exception:
                log.exception("claiming a job failed")
                evaluation = claim = None
            if evaluation is not None:
                try:
                    self.execute_evaluation(evaluation)
                except Exception:
                    log.exception("evaluation job %s: the job manager failed", evaluation.job.id)
                self.advance(evaluation.job.experiment_id)  # what its end made ready, and the progress
                continue
            if claim is None:
                self._stop.wait(POLL_SECONDS)
                continue
            try:
                self.execute(claim)
            except Exception:
                log.exception("run %s: the job manager failed", claim.run.id)

    def _evaluation_slot(self) -> None:
        """The evaluation jobs of a service with no slots, computed in this thread."""
        executor = InProcessExecutor("service")
        while not self._stop.is_set():
            try:
                evaluation = self.catalog.claim_evaluation("service", self.lease_seconds)
            except Exception:
                log.exception("claiming an evaluation job failed")
                evaluation = None
            if evaluation is None:
                self._stop.wait(POLL_SECONDS)
                continue
            try:
                self.execute_evaluation(evaluation, executor)
            except Exception:
                log.exception("evaluation job %s: the job manager failed", evaluation.job.id)
            self.advance(evaluation.job.experiment_id)

    # -- the queue, for the slots and the worker routes ----------------------------------------------
    def claim(self, worker: str) -> Claim | None:
        """The oldest queued run, as a new attempt held by ``worker`` for one lease."""
        return self.catalog.claim_next(worker, self.lease_seconds)

    def resume_point(self, run_id: str) -> tuple[int, bytes | None]:
        """(episodes stored, the checkpoint stored with the last one): where a claimed run resumes."""
        return self.catalog.resume_point(run_id)

    def resume_state(self, run_id: str) -> ResumeState | None:
        """The resume point with the stored pairs, as a job takes it; None: start afresh."""
        done, checkpoint = self.resume_point(run_id)
        if not done or checkpoint is None:
            return None
        return ResumeState(done, self.catalog.pairs_table(run_id), checkpoint)

    def renew_lease(self, run_id: str, attempt: int) -> bool:
        """Extend the attempt's lease; returns whether a cancel was requested."""
        return self.catalog.renew_lease(run_id, attempt, self.lease_seconds)

    def execute(self, claim: Claim) -> None:
        """Run a claimed job to the end of its attempt: each episode stored as it comes, the
        attempt ended by how the job ended."""
        run, attempt = claim.run, claim.attempt
        spec = JobSpec(run.id, run.variant, ExperimentConfig(**run.config))
        try:
            handle = self.executor.submit(spec, self.resume_state(run.id))
        except Exception as exc:  # no worker took it: the attempt ends now, not when its lease expires
            self.finish(run.id, attempt, Outcome.LOST, f"no worker took the job: {exc!r}")
            raise
        self.catalog.set_worker(run.id, attempt, handle.worker, handle.node)
        with self._lock:
            self._handles[run.id] = handle
        last_renewal = time.monotonic()
        try:
            while True:
                if self._stop.is_set():
                    handle.abort()
                    self.finish(run.id, attempt, Outcome.INTERRUPTED, "the service shut down")
                    return
                event = handle.next_event(POLL_SECONDS)
                if event is None:
                    if time.monotonic() - last_renewal > self.lease_seconds / 4:
                        self.renew_lease(run.id, attempt)
                        last_renewal = time.monotonic()
                    continue
                if isinstance(event, Episode):
                    stop = self.store_episode(run.id, attempt, event.result)
                    last_renewal = time.monotonic()
                    handle.reply(not stop)
                elif isinstance(event, Finished):
                    self.finish(run.id, attempt)
                    return
                elif isinstance(event, Failed):
                    self.finish(run.id, attempt, Outcome.LOST if event.lost else Outcome.ERROR, event.error)
                    return
        except StaleAttempt as exc:
            log.warning("run %s attempt %d is stale (%s): dropping it", run.id, attempt, exc)
            handle.abort()
        finally:
            with self._lock:
                self._handles.pop(run.id, None)

    def store_episode(self, run_id: str, attempt: int, result: EpisodeResult) -> bool:
        """Store one episode (for embedded and standalone workers alike); True: the job should stop.
        Its event carries the per-episode metrics of ``evaluation.progress.episode_summary``, from
        what is kept of the run here (read once an attempt, or whenever it is not that of the
        episodes before this one), kept again once the episode is stored."""
        kept = self._kept.get(run_id)
        if kept is None or kept.coverage.episodes != result.episode:
            run = self.catalog.get_run(run_id)
            if run is None:
                raise StaleAttempt(f"run {run_id} is gone")
            checkpoints = frozenset(default_checkpoints(run.episodes_total))
            kept = _Kept(Coverage.of(self.catalog.pairs_table(run_id)), run.experiment_id, checkpoints)
        summary, coverage = episode_summary(kept.coverage, result.pairs, result.train_losses)
        stop = self.catalog.store_episode(run_id, attempt, result, self.lease_seconds, summary=summary)
        self._kept[run_id] = replace(kept, coverage=coverage)
        for listener in self.listeners:
            listener.episode_stored(run_id, result.pairs, result.control_steps)
        if kept.experiment_id and coverage.episodes in kept.checkpoints:
            self.advance(kept.experiment_id)  # a run stage at this checkpoint is ready
        return stop

    def finish(self, run_id: str, attempt: int, outcome: Outcome | None = None, error: str | None = None) -> RunRecord:
        """End an attempt: ``outcome`` None means the job ended by itself (succeeded if every
        episode is stored, else cancelled); else ``lost``, ``error`` or ``interrupted``."""
        if outcome is None:
            run = self.catalog.get_run(run_id)
            done = run is not None and run.episodes_done == run.episodes_total
            outcome = Outcome.SUCCEEDED if done else Outcome.CANCELLED
        run = self.catalog.finish_attempt(run_id, attempt, outcome, error)
        self._kept.pop(run_id, None)
        if run.status in TERMINAL:
            for listener in self.listeners:
                listener.run_ended(run_id)
            if run.experiment_id:
                self.advance(run.experiment_id)
        return run

    # -- evaluation jobs ---------------------------------------------------------------------------
    def advance(self, experiment_id: str) -> list[str]:
        """Enqueue the stages of the experiment's evaluation that became ready: those of the
        checkpoints its runs will have (while they go), and, once every run has ended, the
        report of what they stored; then log the evaluation's progress (``GET .../evaluation``'s
        body) as an ``evaluation`` event if it moved. Never raises: an experiment that cannot be
        evaluated yet (nothing stored) has nothing ready. With ``Evaluate.ON_REQUEST``, an
        experiment whose report nobody asked for yet (no evaluation job) has nothing ready either."""
        queued: list[str] = []
        with self._advancing:  # one at a time, so the progress is logged in the order it was read
            if self.evaluate == Evaluate.ON_REQUEST and not self.catalog.evaluation_jobs(experiment_id):
                return queued
            try:
                shown = evaluations.target(self.catalog, experiment_id, eager=True)
                queued += evaluations.advance(self.catalog, shown, self.evaluation_attempts, report=False)
                if shown.final:
                    shown = evaluations.target(self.catalog, experiment_id)
                    queued += evaluations.advance(self.catalog, shown, self.evaluation_attempts, report=True)
                progress = evaluations.progress(self.catalog, shown)
                self.catalog.log_evaluation(experiment_id, {k: v for k, v in vars(progress).items() if v is not None})
            except EvaluationError:
                pass
            except Exception:
                log.exception("experiment %s: scheduling its evaluation failed", experiment_id)
        return queued

    def request_report(self, target: evaluations.Target) -> evaluations.Progress:
        """Enqueue what the report of ``target`` still needs (a request for it); its progress."""
        evaluations.advance(self.catalog, target, self.evaluation_attempts, report=True)
        return evaluations.progress(self.catalog, target)

    def retry_evaluation(self, experiment_id: str) -> list[str]:
        """Queue the experiment's failed evaluation jobs again (``POST .../evaluation``)."""
        retried = self.catalog.retry_failed_evaluations(experiment_id)
        self.advance(experiment_id)
        return retried

    def execute_evaluation(self, claim: EvaluationClaim, executor: Executor | None = None) -> None:
        """Run a claimed evaluation job: its inputs loaded here, its call on a worker (of
        ``executor``, default the manager's), its result checked and stored with the job's end
        (or its error, and a retry)."""
        job, attempt = claim.job, claim.attempt
        try:
            prepared = evaluations.prepare(self.catalog, job)
            handle = (executor or self.executor).submit_call(prepared.call)
        except Exception as exc:
            log.exception("evaluation job %s: its inputs could not be loaded", job.id)
            self.catalog.finish_evaluation(job.id, attempt, error=f"its inputs could not be loaded: {exc!r}")
            return
        try:
            self.catalog.set_evaluation_worker(job.id, attempt, handle.worker, handle.node)
            last_renewal = time.monotonic()
            while True:
                if self._stop.is_set():
                    handle.abort()
                    self.catalog.finish_evaluation(job.id, attempt, error="the service shut down", counts=False)
                    return
                event = handle.next_event(POLL_SECONDS)
                if event is None:
                    if time.monotonic() - last_renewal > self.lease_seconds / 4:
                        self.catalog.renew_evaluation_lease(job.id, attempt, self.lease_seconds)
                        last_renewal = time.monotonic()
                    continue
                if isinstance(event, Returned):
                    try:
                        metrics, reports = prepared.rows(event.value)
                    except MalformedResult as exc:
                        self.catalog.finish_evaluation(job.id, attempt, error=f"a malformed result: {exc}")
                        return
                    self.catalog.finish_evaluation(job.id, attempt, metrics=metrics, reports=reports)
                    return
                error = event.error if isinstance(event, Failed) else f"an unexpected event: {event!r}"
                self.catalog.finish_evaluation(job.id, attempt, error=error)
                return
        except StaleAttempt as exc:
            log.warning("evaluation job %s attempt %d is stale (%s): dropping it", job.id, attempt, exc)
            handle.abort()

    def _reap(self) -> None:
        """Runs whose worker went silent (a standalone worker that died) are requeued."""
        while not self._stop.wait(max(1.0, self.lease_seconds / 8)):
            try:
                for run_id in self.catalog.expire_leases():
                    self._kept.pop(run_id, None)
                    log.warning("run %s: its worker's lease expired; requeued", run_id)
                for job_id in self.catalog.expire_evaluation_leases():
                    log.warning("evaluation job %s: its lease expired; requeued", job_id)
            except Exception:
                log.exception("expiring leases failed")
