"""An experiment's evaluation as jobs in the durable queue (storage/evaluation_queue.py): when
each stage is ready, what its job reads and stores, how far the evaluation is, and what it stored.

``advance`` is called whenever something an evaluation waits for may have happened (an episode
stored, a run ended, a stage stored, a report asked for, the service started). It plans the
experiment's stages (evaluation/stages.py) and enqueues each one whose inputs are stored:

* a run stage (a run at checkpoint c) once the run has stored c episodes;
* a seed stage (a seed at c) once the run stages of that seed's runs at c have succeeded;
* a shared stage (every run at c under the shared encoder) once the run stages of every table
  run at c have succeeded: for the last checkpoint that is once the last run ended, and it runs
  beside that run's seed stage;
* the figures stage once every run stage has succeeded (it needs every run, but none of the seed
  or shared entries: it runs beside those stages), and the experiment stage (the report) once
  every other stage has succeeded; each of the two when either every run has ended (the report
  every finished experiment gets) or someone asked for a report of these checkpoints and stored
  episodes.

Job ids name what a job computes (and, for the figures and experiment stages, the stored
episodes they are of), so enqueueing is idempotent: concurrent requests, retries and restarts
never queue a stored or running computation twice. Checkpoints are the report's: the defaults of the experiment's
episodes while its runs go, then of the episodes they stored (as ``GET .../report`` asks).
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from evaluation.data import first_runs
from evaluation.figure_data import window_run
from evaluation.models import CoverageMetrics, MetricEntry, Report
from evaluation.report import METRICS_VERSION, CoverageKey, EntryKey, Known
from evaluation.stages import Plan, PlannedRun, Stage, plan
from service.artifacts.plots import FIGURE_FORMATS, FIGURES_VERSION, figure_names
from service.jobs.evaluation_tasks import (
    ExperimentTask,
    FiguresTask,
    StageTask,
    check_experiment_result,
    check_figures_result,
    check_stage_result,
)
from service.jobs.stored_evaluation import (
    REPORT,
    EvaluationError,
    ExperimentReport,
    checkpoint_key,
    checkpoints_for,
    data_key,
    default_checkpoints,
    load_run,
    report_header,
    sweep_spec,
)
from storage.catalog import Catalog, ExperimentRecord, RunRecord
from storage.evaluation_queue import EvaluationJob, MetricRow, ReportRow
from storage.states import ACTIVE, EvaluationStatus, RunStatus
from workers.executors import Call

RUN, SEED, SHARED, FIGURES, EXPERIMENT = "run", "seed", "shared", "figures", "experiment"  # as the queue stores them
COVERAGE = "coverage"  # the metrics table's encoder of a run's coverage measures


def _digest(value: Any) -> str:
    return hashlib.sha256(json.dumps(value, sort_keys=True).encode()).hexdigest()[:12]


def fit_key(run_ids: list[str]) -> str:
    """What a shared entry depends on besides its run's data[:c]: the runs the shared encoder
    was fitted on (every table run of the evaluation)."""
    return _digest(sorted(run_ids))


def metric_key(key: EntryKey, fit: str | None = None) -> tuple[str, str]:
    """How the metrics table keys an entry: its encoder ("cross:<run>" for another run's own)
    and its data ("c<c>": a checkpoint's data never changes; a shared entry's adds ``fit``)."""
    _, c, encoder, owner = key
    if encoder == "cross":
        return f"cross:{owner}", checkpoint_key(c)
    if encoder == "shared":
        if fit is None:
            raise ValueError("a shared entry is keyed by the runs its encoder was fitted on: fit missing")
        return encoder, f"{checkpoint_key(c)}/{fit}"
    return encoder, checkpoint_key(c)


def entry_rows(known: Known, fit: str | None = None) -> list[MetricRow]:
    """What a stage computed, as rows of the metrics table."""
    rows = []
    for key, v in known.entries.items():
        encoder, data = metric_key(key, fit)
        rows.append(MetricRow(key[0], key[1], encoder, METRICS_VERSION, data, v.model_dump(mode="json")))
    rows += [
        MetricRow(r, c, COVERAGE, METRICS_VERSION, checkpoint_key(c), v.model_dump(mode="json"))
        for (r, c), v in known.coverage.items()
    ]
    return rows


def stored_known(
    catalog: Catalog, entries: list[EntryKey], coverage: list[CoverageKey], fit: str | None = None
) -> Known:
    """What the earlier stages stored of ``entries`` and ``coverage`` (strict: a later stage
    never measures coverage itself)."""
    found_entries, found_coverage = {}, {}
    for key in entries:
        run_id, c, _, _ = key
        encoder, data = metric_key(key, fit)
        values = catalog.get_metrics(run_id, c, encoder, METRICS_VERSION, data)
        if values is not None:
            found_entries[key] = MetricEntry.model_validate(values)
    for run_id, c in coverage:
        values = catalog.get_metrics(run_id, c, COVERAGE, METRICS_VERSION, checkpoint_key(c))
        if values is not None:
            found_coverage[(run_id, c)] = CoverageMetrics.model_validate(values)
    return Known(found_entries, found_coverage, strict=True)


@dataclass(frozen=True)
class Target:
    """One evaluation of an experiment: its stages at ``checkpoints`` of its runs as stored now."""

    experiment: ExperimentRecord
    runs: list[RunRecord]  # the runs with a stored episode, in the catalog's order
    planned: list[PlannedRun]
    checkpoints: list[int]
    plan: Plan
    data_key: str
    final: bool  # every run of the experiment has ended

    @property
    def suffix(self) -> str:
        return ",".join(map(str, self.checkpoints))

    @property
    def fit(self) -> str:
        """The runs its shared encoder is fitted on (``fit_key``)."""
        return fit_key(Plan.table_runs(self.planned))

    def report_key(self) -> str:
        return f"{REPORT}:{self.suffix}"

    def figure_key(self, name: str) -> str:
        return f"figure:v{FIGURES_VERSION}:{name}:{self.suffix}"


def stage_spec(stage: Stage) -> dict[str, Any]:
    return {"entries": [list(k) for k in stage.entries], "coverage": [list(k) for k in stage.coverage]}


def spec_stage(spec: dict[str, Any]) -> Stage:
    return Stage(tuple(tuple(k) for k in spec["entries"]), tuple(tuple(k) for k in spec["coverage"]))


def run_job_id(experiment_id: str, run_id: str, c: int, stage: Stage) -> str:
    return f"{experiment_id}/run/{run_id}/c{c}/{_digest(stage_spec(stage))}"


def seed_job_id(experiment_id: str, seed: int, c: int, stage: Stage) -> str:
    return f"{experiment_id}/seed/{seed}/c{c}/{_digest(stage_spec(stage))}"


def shared_job_id(experiment_id: str, c: int, stage: Stage) -> str:
    return f"{experiment_id}/shared/c{c}/{_digest(stage_spec(stage))}"


def experiment_job_id(target: Target) -> str:
    return f"{target.experiment.id}/experiment/{target.suffix}/{target.data_key}"


def figures_job_id(target: Target) -> str:
    return f"{target.experiment.id}/figures/{target.suffix}/{target.data_key}"


def target(
    catalog: Catalog, experiment_id: str, checkpoints: list[int] | None = None, *, eager: bool = False
) -> Target:
    """The evaluation a report of ``checkpoints`` (None: the defaults) would be, of the stored
    episodes; ``eager``: of the checkpoints the runs will have once they all succeed (the stages
    the workers compute while the runs go)."""
    experiment = catalog.get_experiment(experiment_id)
    if experiment is None:
        raise EvaluationError("experiment", f"no experiment {experiment_id!r}")
    every = catalog.list_runs(experiment_id)
    final = not any(r.status in ACTIVE for r in every)
    runs = every if eager else [r for r in every if r.episodes_done > 0]
    if not runs:
        raise EvaluationError("experiment", "no run of this experiment has a stored episode yet")
    sweep = sweep_spec(experiment.spec, runs)
    if eager:
        cps = default_checkpoints(min(r.episodes_total for r in runs))
    else:
        cps = checkpoints_for(checkpoints, min(r.episodes_done for r in runs))
    planned = [
        PlannedRun(r.id, r.variant, r.seed, sweep is None or r.grid_point == sweep.reference_point) for r in runs
    ]
    if sweep is not None and not any(p.in_tables for p in planned):
        raise EvaluationError(
            "experiment", f"no run of the grid point {sweep.reference_point} (the tables') has a stored episode yet"
        )
    return Target(experiment, runs, planned, cps, plan(planned, cps, sweep=sweep is not None), data_key(runs), final)


@dataclass(frozen=True)
class Progress:
    status: str  # "pending", "running", "succeeded" or "failed"
    jobs_total: int
    jobs_done: int
    jobs_failed: int
    jobs_running: int
    error: str | None = None
    failed_job: str | None = None


def stage_job_ids(t: Target) -> dict[str, tuple[str, dict[str, Any]]]:
    """Every run and seed stage of the target: job id -> (stage, spec)."""
    out = {}
    for (run_id, c), stage in t.plan.runs.items():
        out[run_job_id(t.experiment.id, run_id, c, stage)] = (
            RUN,
            {"run_id": run_id, "checkpoint": c, **stage_spec(stage)},
        )
    for (seed, c), stage in t.plan.seeds.items():
        out[seed_job_id(t.experiment.id, seed, c, stage)] = (SEED, {"seed": seed, "checkpoint": c, **stage_spec(stage)})
    for c, stage in t.plan.shared.items():
        out[shared_job_id(t.experiment.id, c, stage)] = (SHARED, {"checkpoint": c, "fit": t.fit, **stage_spec(stage)})
    return out


def advance(catalog: Catalog, t: Target, max_attempts: int, *, report: bool) -> list[str]:
    """Enqueue every stage of ``t`` whose inputs are stored (the experiment stage only if
    ``report``: asked for, or every run ended); the ids queued now."""
    jobs = {j.id: j for j in catalog.evaluation_jobs(t.experiment.id)}
    done = {i for i, j in jobs.items() if j.status == EvaluationStatus.SUCCEEDED}
    runs = {r.id: r for r in t.runs}
    queued = []

    def enqueue(job_id: str, stage: str, spec: dict[str, Any]) -> None:
        if job_id not in jobs and catalog.enqueue_evaluation(job_id, t.experiment.id, stage, spec, max_attempts):
            queued.append(job_id)

    stages = stage_job_ids(t)
    run_ids = {(s["run_id"], s["checkpoint"]): i for i, (kind, s) in stages.items() if kind == RUN}
    for job_id, (kind, spec) in stages.items():
        c = spec["checkpoint"]
        if kind == RUN and runs[spec["run_id"]].episodes_done >= c:
            enqueue(job_id, kind, spec)
        elif kind in (SEED, SHARED):
            readers = t.plan.seed_runs(spec["seed"], t.planned) if kind == SEED else Plan.table_runs(t.planned)
            if all(run_ids[(r, c)] in done for r in readers):
                enqueue(job_id, kind, spec)
    whole = {"checkpoints": t.checkpoints, "data_key": t.data_key}
    if report and set(run_ids.values()) <= done:
        enqueue(figures_job_id(t), FIGURES, whole)
    if report and set(stages) | {figures_job_id(t)} <= done:
        enqueue(experiment_job_id(t), EXPERIMENT, whole)
    return queued


def progress(catalog: Catalog, t: Target) -> Progress:
    """How far the evaluation of ``t`` is: its stages, its figures and its experiment stage."""
    jobs = {j.id: j for j in catalog.evaluation_jobs(t.experiment.id)}
    ids = [*stage_job_ids(t), figures_job_id(t), experiment_job_id(t)]
    mine: list[EvaluationJob | None] = [jobs.get(i) for i in ids]
    done = sum(1 for j in mine if j is not None and j.status == EvaluationStatus.SUCCEEDED)
    failed = [j for j in mine if j is not None and j.status == EvaluationStatus.FAILED]
    if catalog.get_report(t.experiment.id, t.report_key(), METRICS_VERSION, t.data_key) is not None:
        status = "succeeded"
    elif failed:
        status = "failed"
    elif any(j is not None and j.status == EvaluationStatus.RUNNING for j in mine) or done:
        status = "running"
    else:
        status = "pending"
    first_failed = failed[0] if failed else None
    return Progress(
        status=status,
        jobs_total=len(ids),
        jobs_done=len(ids) if status == "succeeded" else done,
        jobs_failed=len(failed),
        jobs_running=sum(1 for j in mine if j is not None and j.status == EvaluationStatus.RUNNING),
        error=None if first_failed is None else first_failed.error,
        failed_job=None if first_failed is None else first_failed.id,
    )


# ----------------------------------------------------------------------------- a job's inputs and results


@dataclass(frozen=True)
class Prepared:
    """A claimed job's call, and how its value becomes rows to store (checked first: a value that
    is not the job's result raises ``MalformedResult`` and nothing is stored)."""

    call: Call
    rows: Callable[[object], tuple[list[MetricRow], list[ReportRow]]]


def _run(catalog: Catalog, run_id: str) -> RunRecord:
    run = catalog.get_run(run_id)
    if run is None:
        raise EvaluationError("run", f"no run {run_id!r}")
    return run


def prepare(catalog: Catalog, job: EvaluationJob) -> Prepared:
    """Load what ``job`` reads from the catalog (the service is the only reader of the file too)."""
    spec = job.spec
    if job.stage == RUN:
        stage = spec_stage(spec)
        task = StageTask(stage, [load_run(catalog, _run(catalog, spec["run_id"]))])
        return Prepared(Call(task), lambda value: (entry_rows(check_stage_result(stage, value)), []))
    if job.stage in (SEED, SHARED):  # the runs the entries are of (and whose encoders they use)
        stage, c, fit = spec_stage(spec), spec["checkpoint"], spec.get("fit")
        ids = list(dict.fromkeys([r for r, *_ in stage.entries] + [o for *_, o in stage.entries if o]))
        runs = [load_run(catalog, _run(catalog, i), commanded=False) for i in ids]
        task = StageTask(stage, runs, stored_known(catalog, [], [(i, c) for i in ids]))
        return Prepared(Call(task), lambda value: (entry_rows(check_stage_result(stage, value), fit), []))
    t = target(catalog, job.experiment_id, spec["checkpoints"])
    sweep = sweep_spec(t.experiment.spec, t.runs)
    runs = [load_run(catalog, r, commanded=False) for r in t.runs]
    read = list(t.plan.runs.values())  # what earlier stages stored: the figures read the run stages'
    if job.stage == EXPERIMENT:
        read += [*t.plan.seeds.values(), *t.plan.shared.values()]  # the report every stage's
    entries = [k for stage in read for k in stage.entries]
    coverage = [k for stage in t.plan.runs.values() for k in stage.coverage]
    known = stored_known(catalog, entries, coverage, t.fit)
    if job.stage == FIGURES:  # and the control steps Figs. 4.1 and 4.2 show
        tables = [r for r, p in zip(runs, t.planned, strict=True) if p.in_tables]
        shown = window_run(first_runs(tables))
        window = None if shown is None else catalog.control_steps_table(shown.run_id, episode_from=0, episode_to=0)
        names = list(figure_names(sweep.fields if sweep is not None else ()))
        figures = FiguresTask(runs, t.checkpoints, sweep, known, window)

        def figure_rows(value: object) -> tuple[list[MetricRow], list[ReportRow]]:
            bodies = check_figures_result(value, names)
            return [], [ReportRow(t.figure_key(n), METRICS_VERSION, t.data_key, b) for n, b in bodies.items()]

        return Prepared(Call(figures), figure_rows)
    task = ExperimentTask(runs, t.checkpoints, sweep, known)

    def report_rows(value: object) -> tuple[list[MetricRow], list[ReportRow]]:
        body = check_experiment_result(value)
        return [], [ReportRow(t.report_key(), METRICS_VERSION, t.data_key, body)]

    return Prepared(Call(task), report_rows)


# ----------------------------------------------------------------------------- what is stored


def stored_report(catalog: Catalog, t: Target) -> ExperimentReport | None:
    """The report of ``t`` if its experiment stage has stored it, with its header."""
    body = catalog.get_report(t.experiment.id, t.report_key(), METRICS_VERSION, t.data_key)
    if body is None:
        return None
    report = Report.model_validate_json(body)
    partial = any(r.status != RunStatus.SUCCEEDED for r in t.runs)
    header = report_header(t.experiment, t.runs)
    return ExperimentReport(**dict(report), experiment_id=t.experiment.id, partial=partial, header=header)


def stored_figure(catalog: Catalog, t: Target, name: str, fmt: str) -> bytes | None:
    """A figure of ``t``'s report as PNG or SVG, if stored."""
    if fmt not in FIGURE_FORMATS:
        raise EvaluationError("format", f"unknown figure format {fmt!r}; known: {', '.join(FIGURE_FORMATS)}")
    return catalog.get_report(t.experiment.id, t.figure_key(f"{name}.{fmt}"), METRICS_VERSION, t.data_key)
