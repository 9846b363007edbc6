"""Evaluation over what is stored: load runs from the catalog, compute metrics and reports
with ``evaluation.evaluation``, and keep the values in DuckDB with the metric's version, so they
are recomputed only when missing or stale (another version, or more stored episodes)."""

from __future__ import annotations

import hashlib
import json
from typing import Any

import pyarrow as pa

from engine.config import ExperimentConfig
from engine.variants import ENCODER_CHOICES
from evaluation.evaluation import (
    METRICS_VERSION,
    RunData,
    check_checkpoints,
    experiment_report,
    fit_shared_encoders,
    run_data_from_tables,
    run_metrics,
)
from service import reports
from storage.catalog import Catalog, RunRecord
from storage.states import RunStatus

CHECKPOINT_FRACTIONS = (0.25, 0.5, 0.75, 1.0)  # the thesis reports after 50, 100, 150, 200 of 200 episodes


class EvaluationError(ValueError):
    """Bad input for an evaluation; ``field`` names what was wrong."""

    def __init__(self, field: str, message: str) -> None:
        super().__init__(message)
        self.field = field


def default_checkpoints(episodes: int) -> list[int]:
    return sorted({max(1, round(f * episodes)) for f in CHECKPOINT_FRACTIONS}) if episodes else []


def load_run(
    catalog: Catalog, run: RunRecord, pairs: pa.Table | None = None, control_steps: pa.Table | None = None
) -> RunData:
    """A run's stored data as arrays; tables the caller has loaded already are not read again."""
    return run_data_from_tables(
        run.id,
        run.variant,
        ExperimentConfig(**run.config),
        catalog.pairs_table(run.id) if pairs is None else pairs,
        catalog.commanded_velocity_table(run.id) if control_steps is None else control_steps,
        catalog.checkpoints(run.id) if run.variant == "autoencoder" else None,
        {e["episode"]: list(e["train_losses"]) for e in catalog.episodes(run.id) if e["train_losses"]},
    )


def _checkpoints(requested: list[int] | None, available: int) -> list[int]:
    if available == 0:
        raise EvaluationError("run", "no episode is stored yet")
    try:
        return check_checkpoints(requested if requested else default_checkpoints(available), available)
    except ValueError as exc:
        raise EvaluationError("checkpoints", str(exc)) from None


def _data_key(runs: list[RunRecord]) -> str:
    return hashlib.sha256(json.dumps(sorted((r.id, r.episodes_done) for r in runs)).encode()).hexdigest()[:16]


def run_metrics_cached(catalog: Catalog, run: RunRecord, checkpoints: list[int] | None, encoder: str) -> dict[str, Any]:
    """Metrics of one run at each checkpoint (episodes 0..c-1), from the cache where fresh."""
    if run.episodes_done == 0:
        raise EvaluationError("run", "no episode is stored yet")
    if encoder not in ENCODER_CHOICES:
        raise EvaluationError("encoder", f"unknown encoder {encoder!r}; one of {', '.join(ENCODER_CHOICES)}")
    if encoder == "own" and run.variant not in ("pca", "autoencoder"):
        raise EvaluationError(
            "encoder", f"a {run.variant} run has no encoder of its own: ask for pca, autoencoder or shared"
        )
    cps = _checkpoints(checkpoints, run.episodes_done)
    peers = catalog.list_runs(run.experiment_id) if encoder == "shared" and run.experiment_id else [run]
    # A checkpoint's data (episodes 0..c-1) never changes once stored; a shared encoder also
    # depends on the other runs' stored episodes.
    shared_key = _data_key(peers) if encoder == "shared" else None
    values: dict[int, dict] = {}
    for c in cps:
        cached = catalog.get_metrics(run.id, c, encoder, METRICS_VERSION, shared_key or f"c{c}")
        if cached is not None:
            values[c] = cached
    missing = [c for c in cps if c not in values]
    if missing:
        data = load_run(catalog, run)
        shared = None
        if encoder == "shared":
            peer_data = [
                data if p.id == run.id else load_run(catalog, p) for p in peers if p.episodes_done >= max(missing)
            ]
            shared = fit_shared_encoders(peer_data, missing)
        for entry in run_metrics(data, missing, encoder, shared):
            values[entry["checkpoint"]] = entry
            catalog.put_metrics(
                run.id, entry["checkpoint"], encoder, METRICS_VERSION, shared_key or f"c{entry['checkpoint']}", entry
            )
    return {
        "run_id": run.id,
        "variant": run.variant,
        "seed": run.seed,
        "encoder": encoder,
        "metrics_version": METRICS_VERSION,
        "episodes_available": run.episodes_done,
        "partial": run.status != RunStatus.SUCCEEDED,
        "checkpoints": [values[c] for c in cps],
    }


def _experiment_runs(catalog: Catalog, experiment_id: str) -> list[RunRecord]:
    runs = [r for r in catalog.list_runs(experiment_id) if r.episodes_done > 0]
    if not runs:
        raise EvaluationError("experiment", "no run of this experiment has a stored episode yet")
    return runs


def _report_checkpoints(runs: list[RunRecord], checkpoints: list[int] | None) -> list[int]:
    return _checkpoints(checkpoints, min(r.episodes_done for r in runs))


def report_cached(catalog: Catalog, experiment_id: str, checkpoints: list[int] | None) -> dict[str, Any]:
    runs = _experiment_runs(catalog, experiment_id)
    cps = _report_checkpoints(runs, checkpoints)
    key, data_key = "report:" + ",".join(map(str, cps)), _data_key(runs)
    cached = catalog.get_report(experiment_id, key, METRICS_VERSION, data_key)
    if cached is not None:
        return json.loads(cached)
    report = experiment_report([load_run(catalog, r) for r in runs], cps)
    report["experiment_id"] = experiment_id
    report["partial"] = any(r.status != RunStatus.SUCCEEDED for r in runs)
    catalog.put_report(experiment_id, key, METRICS_VERSION, data_key, json.dumps(report, allow_nan=False).encode())
    return report


def figures_cached(catalog: Catalog, experiment_id: str, checkpoints: list[int] | None) -> dict[str, bytes]:
    runs = _experiment_runs(catalog, experiment_id)
    cps = _report_checkpoints(runs, checkpoints)
    data_key = _data_key(runs)
    keys = {name: f"figure:{name}:" + ",".join(map(str, cps)) for name in reports.FIGURE_NAMES}
    found = {name: catalog.get_report(experiment_id, k, METRICS_VERSION, data_key) for name, k in keys.items()}
    if all(v is not None for v in found.values()):
        return found  # type: ignore[return-value]
    pngs = reports.figures([load_run(catalog, r) for r in runs], report_cached(catalog, experiment_id, cps), cps)
    for name, png in pngs.items():
        catalog.put_report(experiment_id, keys[name], METRICS_VERSION, data_key, png)
    return pngs
