"""What an evaluation reads from the catalog and what it keeps there: a run's stored data as the
evaluation's arrays (``load_run``), the report's header, the checkpoints and data keys that name
a result, and the per-run metrics of ``GET /runs/{id}/metrics`` through ``cached``, keyed by the
metrics' version and the stored data they come from, so they are recomputed only when missing or
stale. An experiment's report is computed by evaluation jobs (service/jobs/evaluations.py)."""

from __future__ import annotations

import hashlib
import json
from collections.abc import Callable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any

import pyarrow as pa
from pydantic import BaseModel, Field

from engine.config import ExperimentConfig
from engine.grid import GridMode, grid_points
from engine.variants import ENCODER_CHOICES, ENCODER_VARIANTS, FACTS, PLUGIN_VARIANTS
from evaluation.data import RunData, check_checkpoints, run_data_from_tables
from evaluation.fitted_encoders import TooFewPairs, fit_shared_encoders
from evaluation.models import MetricEntry, Report, ReportHeader, SweepSpec
from evaluation.report import METRICS_VERSION, run_metrics
from storage.catalog import Catalog, ExperimentRecord, RunRecord
from storage.states import RunStatus

CHECKPOINT_FRACTIONS = (0.25, 0.5, 0.75, 1.0)  # the thesis reports after 50, 100, 150, 200 of 200 episodes
REPORT = "report"  # the name of the report among the figures' names ("NAME.FORMAT") of one experiment's results


class EvaluationError(ValueError):
    """Bad input for an evaluation; ``field`` names what was wrong."""

    def __init__(self, field: str, message: str) -> None:
        super().__init__(message)
        self.field = field


class RunMetrics(BaseModel):
    run_id: str
    variant: str
    seed: int
    encoder: str
    metrics_version: str
    episodes_available: int
    partial: bool = Field(description="the run has not succeeded (yet): metrics cover its stored episodes only")
    checkpoints: list[MetricEntry]


class ExperimentReport(Report):
    experiment_id: str
    partial: bool = Field(description="a run has not succeeded (yet): the report covers its stored episodes only")
    header: ReportHeader = Field(description="what the report is of: experiment, config changes, code and packages")


def _differing(values: Sequence[str]) -> str:
    """One value, or the distinct values of the runs in order, comma-separated."""
    return ", ".join(dict.fromkeys(values))


def report_header(experiment: ExperimentRecord, runs: Sequence[RunRecord]) -> ReportHeader:
    """The experiment, the config fields its runs changed from the defaults (as JSON; where
    runs differ, e.g. over a grid, each distinct value), the code and package versions, and the
    distribution and version of each plugin strategy."""
    defaults = ExperimentConfig().model_dump(mode="json")
    changes = {}
    for key, default in defaults.items():
        values = [json.dumps(r.config.get(key, default)) for r in runs]
        if key != "seed" and any(v != json.dumps(default) for v in values):  # the seeds head the report
            changes[key] = _differing(values)
    packages = sorted({name for r in runs for name in r.package_versions})
    variants = {r.variant for r in runs}
    return ReportHeader(
        experiment_id=experiment.id,
        name=experiment.name,
        created=experiment.created_at.isoformat(),
        config_changes=changes,
        code_versions=list(dict.fromkeys(r.code_version for r in runs)),
        package_versions={p: _differing([r.package_versions.get(p, "absent") for r in runs]) for p in packages},
        strategies={v: _strategy(v, [r for r in runs if r.variant == v]) for v in PLUGIN_VARIANTS if v in variants},
    )


def _strategy(variant: str, runs: Sequence[RunRecord]) -> str:
    """The distribution of ``variant``'s plugin strategy and the version its runs recorded."""
    distribution = FACTS[variant].distribution
    return f"{distribution} {_differing([r.package_versions.get(distribution, 'absent') for r in runs])}"


# ----------------------------------------------------------------------------- the cache


@dataclass(frozen=True)
class MetricsKey:
    """The metrics of one run at one checkpoint under one encoder."""

    run_id: str
    checkpoint: int
    encoder: str
    data_key: str


def cached(
    catalog: Catalog,
    keys: Sequence[MetricsKey],
    compute: Callable[[list[MetricsKey]], Mapping[MetricsKey, MetricEntry]],
) -> dict[MetricsKey, MetricEntry]:
    """The entries of ``keys``: the stored ones where fresh (this METRICS_VERSION, the same data
    key), the others from ONE call of ``compute(missing keys)``, each stored."""
    found: dict[MetricsKey, MetricEntry] = {}
    for key in keys:
        values = catalog.get_metrics(key.run_id, key.checkpoint, key.encoder, METRICS_VERSION, key.data_key)
        if values is not None:
            found[key] = MetricEntry.model_validate(values)
    missing = [k for k in keys if k not in found]
    if missing:
        for key, entry in compute(missing).items():
            values = entry.model_dump(mode="json")
            catalog.put_metrics(key.run_id, key.checkpoint, key.encoder, METRICS_VERSION, key.data_key, values)
            found[key] = entry
    return {k: found[k] for k in keys}


def checkpoint_key(c: int) -> str:
    """The metrics table's data key of what depends on a run's first c episodes alone: stored
    once, it never changes."""
    return f"c{c}"


def data_key(runs: list[RunRecord]) -> str:
    """Which stored episodes an evaluation of these runs is of."""
    return hashlib.sha256(json.dumps(sorted((r.id, r.episodes_done) for r in runs)).encode()).hexdigest()[:16]


# ----------------------------------------------------------------------------- loading and checks


def default_checkpoints(episodes: int) -> list[int]:
    return sorted({max(1, round(f * episodes)) for f in CHECKPOINT_FRACTIONS}) if episodes else []


def load_run(
    catalog: Catalog,
    run: RunRecord,
    pairs: pa.Table | None = None,
    control_steps: pa.Table | None = None,
    *,
    commanded: bool = True,
) -> RunData:
    """A run's stored data as arrays; tables the caller has loaded already are not read again.
    ``commanded=False`` leaves out the commanded velocities (the control steps: most of the
    rows) for a caller that needs none of the measures computed from them."""
    if commanded and control_steps is None:
        control_steps = catalog.commanded_velocity_table(run.id)
    return run_data_from_tables(
        run.id,
        run.variant,
        ExperimentConfig(**run.config),
        catalog.pairs_table(run.id) if pairs is None else pairs,
        control_steps if commanded else None,
        catalog.checkpoints(run.id) if run.variant == "autoencoder" else None,
        {e["episode"]: list(e["train_losses"]) for e in catalog.episodes(run.id) if e["train_losses"]},
    )


@contextmanager
def _enough_pairs() -> Iterator[None]:
    """A checkpoint too early to fit an encoder on (no more than latent_dim pairs) is the
    request's to change: a 422 naming ``checkpoints``, not a server error."""
    try:
        yield
    except TooFewPairs as exc:
        raise EvaluationError("checkpoints", f"too early to evaluate: {exc}") from None


def checkpoints_for(requested: list[int] | None, available: int) -> list[int]:
    """The requested checkpoints, checked, or the defaults of ``available`` episodes."""
    if available == 0:
        raise EvaluationError("run", "no episode is stored yet")
    try:
        return check_checkpoints(requested if requested else default_checkpoints(available), available)
    except ValueError as exc:
        raise EvaluationError("checkpoints", str(exc)) from None


# ----------------------------------------------------------------------------- per-run metrics


def run_metrics_cached(catalog: Catalog, run: RunRecord, checkpoints: list[int] | None, encoder: str) -> RunMetrics:
    """Metrics of one run at each checkpoint (episodes 0..c-1), from the cache where fresh."""
    if run.episodes_done == 0:
        raise EvaluationError("run", "no episode is stored yet")
    if encoder not in ENCODER_CHOICES:
        raise EvaluationError("encoder", f"unknown encoder {encoder!r}; one of {', '.join(ENCODER_CHOICES)}")
    if encoder == "own" and run.variant not in ENCODER_VARIANTS:
        raise EvaluationError(
            "encoder", f"a {run.variant} run has no encoder of its own: ask for pca, autoencoder or shared"
        )
    cps = checkpoints_for(checkpoints, run.episodes_done)
    peers = catalog.list_runs(run.experiment_id) if encoder == "shared" and run.experiment_id else [run]
    # A checkpoint's data (episodes 0..c-1) never changes once stored; a shared encoder also
    # depends on the other runs' stored episodes.
    shared_key = data_key(peers) if encoder == "shared" else None

    def key(c: int) -> MetricsKey:
        return MetricsKey(run.id, c, encoder, shared_key or checkpoint_key(c))

    def compute(missing: list[MetricsKey]) -> dict[MetricsKey, MetricEntry]:
        missing_cps = [k.checkpoint for k in missing]
        data = load_run(catalog, run)
        shared = None
        if encoder == "shared":
            peer_data = [
                data if p.id == run.id else load_run(catalog, p) for p in peers if p.episodes_done >= max(missing_cps)
            ]
            shared = fit_shared_encoders(peer_data, missing_cps)
        return {key(e.checkpoint): e for e in run_metrics(data, missing_cps, encoder, shared)}

    with _enough_pairs():
        values = cached(catalog, [key(c) for c in cps], compute)
    return RunMetrics(
        run_id=run.id,
        variant=run.variant,
        seed=run.seed,
        encoder=encoder,
        metrics_version=METRICS_VERSION,
        episodes_available=run.episodes_done,
        partial=run.status != RunStatus.SUCCEEDED,
        checkpoints=list(values.values()),
    )


# ----------------------------------------------------------------------------- the experiment report


def sweep_spec(spec: dict[str, Any], runs: Sequence[RunRecord]) -> SweepSpec | None:
    """The grid of an experiment's specification as the evaluation reads it; None without one.
    The thesis' tables are of the runs at the grid's first point (one_at_a_time: the default)."""
    grid = spec.get("grid")
    if not grid:
        return None
    mode = GridMode(spec["grid_mode"])
    base = ExperimentConfig(**spec["config"]).model_dump(mode="json")
    return SweepSpec(
        fields=list(grid),
        mode=mode,
        points={r.id: r.grid_point for r in runs},
        reference_point=grid_points(grid, mode, base)[0],
    )
