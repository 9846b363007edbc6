"""What a worker computes for an evaluation job: a stage of evaluation/stages.py on the data the
job manager loaded for it, handed to the executor as one picklable call (the local pool's pipe,
or a Ray task's argument), and its result checked before anything of it is stored.

The figures are a job of their own: they need every run, but only what the runs' own stages
computed, so they are rendered beside the seed and shared stages rather than after them, and on a
worker, which keeps the service's CPU for storing.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass

import pyarrow as pa

from evaluation.data import RunData
from evaluation.figure_data import control_window, window_run
from evaluation.models import CoverageMetrics, MetricEntry, Report, SweepSpec
from evaluation.report import Known, experiment_figures, experiment_report
from evaluation.stages import Stage, compute_stage
from service.artifacts.plots import FIGURE_FORMATS
from service.artifacts.plots import figures as render_figures


class MalformedResult(ValueError):
    """A worker's answer that is not what the job computes: nothing of it is stored."""


@dataclass(frozen=True)
class StageTask:
    """A run, seed or shared stage: its entries and coverage from the runs it reads."""

    stage: Stage
    runs: list[RunData]
    known: Known | None = None

    def __call__(self) -> Known:
        return compute_stage(self.stage, self.runs, self.known)


@dataclass(frozen=True)
class ExperimentTask:
    """The experiment stage: the report's JSON (evaluation.models.Report) of every run, given what
    the earlier stages computed."""

    runs: list[RunData]
    checkpoints: list[int]
    sweep: SweepSpec | None
    known: Known

    def __call__(self) -> bytes:
        report = experiment_report(self.runs, self.checkpoints, sweep=self.sweep, known=self.known)
        return json.dumps(report.model_dump(mode="json"), allow_nan=False).encode()


@dataclass(frozen=True)
class FiguresTask:
    """The figures stage: every figure of the report in every format ("NAME.FORMAT" -> PNG or
    SVG), given what the run stages computed. ``window_steps``: the stored control steps of
    episode 0 of the run Figs. 4.1 and 4.2 show (``window_run``), read by the caller."""

    runs: list[RunData]
    checkpoints: list[int]
    sweep: SweepSpec | None
    known: Known
    window_steps: pa.Table | None

    def __call__(self) -> dict[str, bytes]:
        inputs = experiment_figures(self.runs, self.checkpoints, sweep=self.sweep, known=self.known)
        shown = window_run(inputs.first_runs)
        if shown is not None and self.window_steps is not None:
            inputs = dataclasses.replace(inputs, control_window=control_window(shown, self.window_steps))
        figures = {}
        for fmt in FIGURE_FORMATS:
            figures.update({f"{name}.{fmt}": body for name, body in render_figures(inputs, fmt).items()})
        return figures


def check_stage_result(stage: Stage, result: object) -> Known:
    """The result of a run, seed or shared stage, if it is one: entries and coverage of the stage's own
    keys, of the evaluation's models; MalformedResult naming what is wrong otherwise."""
    if not isinstance(result, Known):
        raise MalformedResult(f"a stage answered {type(result).__name__}, not its entries and coverage")
    extra = set(result.entries) - set(stage.entries)
    if extra:
        raise MalformedResult(f"entries the stage was not asked for: {sorted(map(str, extra))[:3]}")
    if set(result.coverage) - set(stage.coverage):
        raise MalformedResult("coverage the stage was not asked for")
    if not all(isinstance(e, MetricEntry) for e in result.entries.values()):
        raise MalformedResult("an entry that is not a metric entry")
    if not all(isinstance(c, CoverageMetrics) for c in result.coverage.values()):
        raise MalformedResult("a coverage that is not coverage metrics")
    if set(stage.coverage) - set(result.coverage):
        raise MalformedResult("the coverage of a run the stage measures is missing")
    return result


def check_experiment_result(result: object) -> bytes:
    """The result of the experiment stage, if it is one (a report that parses); MalformedResult
    otherwise."""
    if not isinstance(result, bytes):
        raise MalformedResult(f"the experiment stage answered {type(result).__name__}, not a report")
    try:
        Report.model_validate_json(result)
    except ValueError as exc:
        raise MalformedResult(f"the report does not parse: {str(exc)[:300]}") from None
    return result


def check_figures_result(result: object, figure_names: list[str]) -> dict[str, bytes]:
    """The result of the figures stage, if it is one (every figure in every format, each bytes);
    MalformedResult otherwise."""
    if not isinstance(result, dict):
        raise MalformedResult(f"the figures stage answered {type(result).__name__}, not figures")
    expected = {f"{n}.{fmt}" for n in figure_names for fmt in FIGURE_FORMATS}
    missing = expected - set(result)
    if missing:
        raise MalformedResult(f"figures missing: {', '.join(sorted(missing))}")
    if set(result) - expected:
        raise MalformedResult(f"figures the stage was not asked for: {', '.join(sorted(set(result) - expected))}")
    if not all(isinstance(b, bytes) and b for b in result.values()):
        raise MalformedResult("a figure that is not bytes")
    return result
