"""The evaluation in stages (evaluation/stages.py) gives the synchronous report, every number
equal: run stages each see one run's data, seed and shared stages their runs without commanded
velocities, the experiment stage computes no entry at all, and the figures stage, given only
what the run stages computed, draws from the synchronous figures' inputs."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from engine.config import ExperimentConfig
from engine.runner import JobSpec, run_job
from evaluation.data import RunData, run_data_from_results
from evaluation.report import FigureInputs, Known, evaluate_experiment, experiment_figures
from evaluation.stages import PlannedRun, Stage, compute_stage, plan

VARIANTS = ("baseline", "pca", "autoencoder", "uniform", "max_speed", "pink", "ou")
SEEDS = (0, 1)
CHECKPOINTS = [1, 3]


def config(seed: int) -> ExperimentConfig:
    return ExperimentConfig(
        episodes=3,
        steps_per_episode=12,
        seed=seed,
        cma_maxiter=4,
        cma_popsize=8,
        ae_epochs=4,
        pca_window_episodes=2,
        kde_window_episodes=2,
    )


@pytest.fixture(scope="module")
def runs() -> dict[str, RunData]:
    out = {}
    for variant in VARIANTS:
        for seed in SEEDS:
            run_id = f"{variant}-{seed}"
            results = run_job(JobSpec(run_id, variant, config(seed)))
            out[run_id] = run_data_from_results(run_id, variant, config(seed), results)
    return out


def without_commanded(run: RunData) -> RunData:
    """What a later stage loads: no control steps (their smoothness is the run stage's)."""
    return dataclasses.replace(run, commanded_velocity=None)


def staged(runs: list[RunData], checkpoints: list[int]):
    """Every stage in its own call, on only the data it reads, then the experiment stage."""
    infos = [PlannedRun(r.run_id, r.variant, r.seed) for r in runs]
    the_plan = plan(infos, checkpoints)
    by_id = {r.run_id: r for r in runs}
    known = Known(entries={}, coverage={})
    for (run_id, _), stage in the_plan.runs.items():
        got = compute_stage(stage, [by_id[run_id]])
        known.entries.update(got.entries)
        known.coverage.update(got.coverage)
    for (seed, _), stage in the_plan.seeds.items():
        readers = [without_commanded(by_id[i]) for i in the_plan.seed_runs(seed, infos)]
        got = compute_stage(stage, readers, Known(known.entries, known.coverage, strict=True))
        assert not got.coverage  # a seed stage measures no coverage again
        known.entries.update(got.entries)
    for _, stage in the_plan.shared.items():
        readers = [without_commanded(by_id[i]) for i in the_plan.table_runs(infos)]
        got = compute_stage(stage, readers, Known(known.entries, known.coverage, strict=True))
        assert not got.coverage and set(got.entries) == set(stage.entries)
        known.entries.update(got.entries)
    lean = [without_commanded(r) for r in runs]
    return evaluate_experiment(lean, checkpoints, known=Known(known.entries, known.coverage, strict=True)), known


def report_json(evaluation) -> str:
    return json.dumps(evaluation.report.model_dump(mode="json"), allow_nan=False)


@pytest.mark.parametrize(
    "variants",
    [VARIANTS, ("baseline", "autoencoder", "ou"), ("pca", "uniform")],
    ids=["every-variant", "no-pca-run", "no-autoencoder-run"],
)
def test_the_staged_report_equals_the_synchronous_one_number_for_number(runs, variants):
    chosen = [r for r in runs.values() if r.variant in variants]
    synchronous = evaluate_experiment(chosen, CHECKPOINTS)
    evaluation, known = staged(chosen, CHECKPOINTS)
    assert report_json(evaluation) == report_json(synchronous)
    # The experiment stage computed nothing: the earlier stages computed exactly the entries
    # the report lists, none twice.
    assert not evaluation.computed.coverage and not evaluation.computed.entries
    listed = {
        (e.run_id, e.checkpoint, e.encoder, e.encoder_run if e.encoder == "cross" else None)
        for entries in synchronous.report.runs.values()
        for e in entries
    }
    assert set(known.entries) == listed


def same(a: object, b: object) -> bool:
    """Equal to the bit: arrays by value and dtype, dataclasses field by field, the rest by ==."""
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        return isinstance(a, np.ndarray) and isinstance(b, np.ndarray) and a.dtype == b.dtype and np.array_equal(a, b)
    if dataclasses.is_dataclass(a) and not isinstance(a, type):
        return type(a) is type(b) and all(same(getattr(a, f.name), getattr(b, f.name)) for f in dataclasses.fields(a))
    if isinstance(a, dict):
        return isinstance(b, dict) and a.keys() == b.keys() and all(same(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)):
        return type(a) is type(b) and len(a) == len(b) and all(same(x, y) for x, y in zip(a, b, strict=True))
    return a == b


def test_same_compares_arrays_to_the_bit():
    assert same({"a": [np.array([1.0, 2.0])]}, {"a": [np.array([1.0, 2.0])]})
    assert not same(np.array([1.0, 2.0]), np.array([1.0, 2.0 + 1e-15]))
    assert not same(np.array([1, 2]), np.array([1.0, 2.0]))


def run_ids(runs: dict[str, RunData] | list[RunData]) -> list[str]:
    return sorted(r.run_id for r in (runs.values() if isinstance(runs, dict) else runs))


@pytest.mark.parametrize("variants", [VARIANTS, ("baseline", "ou")], ids=["every-variant", "no-novelty-run"])
def test_the_figures_stage_needs_only_the_run_stages_and_draws_the_synchronous_inputs(runs, variants):
    chosen = [r for r in runs.values() if r.variant in variants]
    synchronous = evaluate_experiment(chosen, CHECKPOINTS).figures
    infos = [PlannedRun(r.run_id, r.variant, r.seed) for r in chosen]
    by_id = {r.run_id: r for r in chosen}
    known = Known(entries={}, coverage={})
    for (run_id, _), stage in plan(infos, CHECKPOINTS).runs.items():
        got = compute_stage(stage, [by_id[run_id]])
        known.entries.update(got.entries)
        known.coverage.update(got.coverage)
    lean = [without_commanded(r) for r in chosen]
    staged_inputs = experiment_figures(lean, CHECKPOINTS, known=Known(known.entries, known.coverage, strict=True))
    assert isinstance(staged_inputs, FigureInputs)
    # Every input but the runs themselves (the stage reads them without commanded velocities).
    for field in dataclasses.fields(FigureInputs):
        if field.name in ("first_runs", "autoencoder_runs"):
            assert run_ids(getattr(staged_inputs, field.name)) == run_ids(getattr(synchronous, field.name))
        else:
            assert same(getattr(staged_inputs, field.name), getattr(synchronous, field.name)), field.name
    if "autoencoder" in variants:
        assert synchronous.latent and synchronous.first_dimension is not None  # compared, not absent on both sides


def test_without_the_run_stages_coverage_a_later_stage_refuses_rather_than_guess(runs):
    chosen = [without_commanded(r) for r in runs.values() if r.seed == 0]
    with pytest.raises(KeyError, match="coverage of run"):
        evaluate_experiment(chosen, CHECKPOINTS, known=Known(strict=True))


def test_the_plan_puts_cross_encoder_entries_in_seed_stages_and_fitted_ones_in_run_stages():
    infos = [PlannedRun("b0", "baseline", 0), PlannedRun("p0", "pca", 0), PlannedRun("b1", "baseline", 1)]
    the_plan = plan(infos, [2])
    # Seed 0 has a pca run: the baseline's data goes under its encoder (seed stage), and under
    # an autoencoder fitted on its own data (no autoencoder run of seed 0: run stage).
    assert the_plan.seeds[(0, 2)].entries == (("b0", 2, "cross", "p0"),)
    assert the_plan.runs[("b0", 2)].entries == (("b0", 2, "autoencoder", None),)
    assert the_plan.runs[("p0", 2)].entries == (("p0", 2, "own", None), ("p0", 2, "autoencoder", None))
    # Seed 1 has no novelty run: both encoders are fitted on the baseline's own data.
    assert (1, 2) not in the_plan.seeds
    assert the_plan.runs[("b1", 2)].entries == (("b1", 2, "autoencoder", None), ("b1", 2, "pca", None))
    assert all(stage.coverage == ((run_id, 2),) for (run_id, _), stage in the_plan.runs.items())
    # One shared stage per checkpoint: every run under the encoder fitted on all of them.
    assert the_plan.shared == {2: Stage(tuple((r, 2, "shared", None) for r in ("b0", "p0", "b1")))}
    # An experiment of one run has none: the experiment stage measures its shared entries.
    assert plan(infos[:1], [1, 2]).shared == {}
