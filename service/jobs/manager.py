"""The job manager: the bridge between the durable queue (storage) and the workers.

It is the one queue manager: the only caller of the catalog's claims, leases, resume points and
attempt endings, and the only writer of episodes, for embedded and standalone workers alike (the
worker routes call it, never the catalog). Each slot thread claims the oldest queued run and
``execute``s it: submits it to the executor, stores every episode the job hands back (one
transaction each) and answers whether to go on. A lost worker or a job that raised ends the
attempt; the run is queued again and resumes after its last stored episode, until its attempts
are used up. ``sanex run`` executes its own run the same way, in its own thread.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Sequence
from typing import Protocol

import pyarrow as pa

from engine.config import ExperimentConfig
from engine.records import EpisodeResult
from engine.runner import JobSpec, ResumeState
from evaluation.progress import episode_summary
from storage.catalog import Catalog, Claim, RunRecord, StaleAttempt
from storage.states import TERMINAL, Outcome
from workers.executors import Episode, Executor, Failed, Finished, JobHandle

log = logging.getLogger("sanex.jobs")

POLL_SECONDS = 0.2  # how often an idle slot looks for queued runs, and a busy one for its job's events


class EpisodeListener(Protocol):
    """Hears of every stored episode and every run end (e.g. the live recordings)."""

    def episode_stored(self, run_id: str, pairs: pa.Table, control_steps: pa.Table) -> None: ...

    def run_ended(self, run_id: str) -> None: ...


class JobManager:
    def __init__(
        self, catalog: Catalog, executor: Executor, lease_seconds: float, listeners: Sequence[EpisodeListener] = ()
    ) -> None:
        self.catalog = catalog
        self.executor = executor
        self.lease_seconds = lease_seconds
        self.listeners = list(listeners)
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._handles: dict[str, JobHandle] = {}
        self._lock = threading.Lock()

    def start(self) -> None:
        orphans = self.catalog.requeue_orphans("the service restarted while the run was running")
        if orphans:
            log.info("requeued %d runs left running by a previous service: %s", len(orphans), orphans)
        self.executor.start()
        for i in range(self.executor.capacity):
            t = threading.Thread(target=self._slot, name=f"sanex-slot-{i}", daemon=True)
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
                claim = self.claim("embedded")
            except Exception:
                log.exception("claiming a run failed")
                claim = None
            if claim is None:
                self._stop.wait(POLL_SECONDS)
                continue
            try:
                self.execute(claim)
            except Exception:
                log.exception("run %s: the job manager failed", claim.run.id)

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
        self.catalog.set_worker(run.id, attempt, handle.worker)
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
        Its event carries the per-episode metrics of ``evaluation.progress.episode_summary``."""
        summary = episode_summary(self.catalog.pairs_table(run_id), result.pairs, result.train_losses)
        stop = self.catalog.store_episode(run_id, attempt, result, self.lease_seconds, summary=summary)
        for listener in self.listeners:
            listener.episode_stored(run_id, result.pairs, result.control_steps)
        return stop

    def finish(self, run_id: str, attempt: int, outcome: Outcome | None = None, error: str | None = None) -> RunRecord:
        """End an attempt: ``outcome`` None means the job ended by itself (succeeded if every
        episode is stored, else cancelled); else ``lost``, ``error`` or ``interrupted``."""
        if outcome is None:
            run = self.catalog.get_run(run_id)
            done = run is not None and run.episodes_done == run.episodes_total
            outcome = Outcome.SUCCEEDED if done else Outcome.CANCELLED
        run = self.catalog.finish_attempt(run_id, attempt, outcome, error)
        if run.status in TERMINAL:
            for listener in self.listeners:
                listener.run_ended(run_id)
        return run

    def _reap(self) -> None:
        """Runs whose worker went silent (a standalone worker that died) are requeued."""
        while not self._stop.wait(max(1.0, self.lease_seconds / 8)):
            try:
                for run_id in self.catalog.expire_leases():
                    log.warning("run %s: its worker's lease expired; requeued", run_id)
            except Exception:
                log.exception("expiring leases failed")
