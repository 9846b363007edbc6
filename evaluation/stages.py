"""An experiment's evaluation in stages, each computable as soon as its inputs are stored, so
that a worker computes it while other runs still go (docs/design.md, "Evaluation as jobs"):

- the **run stage** of a run at checkpoint c: its coverage measures (the k-NN entropy among
  them) and its entries that need no other run: under its own encoder (a novelty run), under an
  encoder fitted on its own data (where its seed has no run of that encoder kind), and a sweep's
  measure at the last checkpoint;
- the **seed stage** of a seed at c: each run of the seed under the other runs' own encoders
  (the cross-encoder cells of Tables 5.2 and 5.3), once every run of the seed reached c;
- the **shared stage** at c: every run under the one PCA fitted on all runs' data[:c] (the
  shared-encoder table), once every run reached c: beside the seed stages, and before the last
  run ends for every checkpoint but the last. An experiment of one run has none: its shared
  encoder is fitted on that run alone, a run stage's worth of work with nothing to run beside,
  which a job of its own would only delay (the experiment stage measures it);
- the **experiment stage**: ``evaluate_experiment`` itself, given what the earlier stages
  computed (``Known``): the tables, verdicts and figures.

The stages call the functions the report calls, on the same data, and the experiment stage
takes their results where the report would compute them: its numbers are the synchronous
report's, every one. The plan needs no data, only which runs there are.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np

from engine.variants import ENCODER_KINDS, ENCODER_VARIANTS
from evaluation.data import RunData
from evaluation.fitted_encoders import SharedEncoders, TooFewPairs, fit_shared
from evaluation.report import SWEEP_ENCODER_KIND, CoverageKey, EntryKey, Known, Memo, cross_encoder


@dataclass(frozen=True)
class PlannedRun:
    """What the plan needs of a run: no data."""

    run_id: str
    variant: str
    seed: int
    in_tables: bool = True  # False: a run of a sweep's other grid points (in the sweep section only)


@dataclass(frozen=True)
class Stage:
    """The entries and coverage one stage computes."""

    entries: tuple[EntryKey, ...]
    coverage: tuple[CoverageKey, ...] = ()


@dataclass(frozen=True)
class Plan:
    """The stages of one experiment's evaluation at ``checkpoints``."""

    checkpoints: tuple[int, ...]
    runs: dict[tuple[str, int], Stage]  # (run id, c) -> its run stage
    seeds: dict[tuple[int, int], Stage]  # (seed, c) -> its seed stage, where it has one
    shared: dict[int, Stage]  # c -> its shared stage: every table run under the shared encoder

    def seed_runs(self, seed: int, infos: Iterable[PlannedRun]) -> list[str]:
        """The runs a seed stage reads: the tables' runs of that seed."""
        return [r.run_id for r in infos if r.in_tables and r.seed == seed]

    @staticmethod
    def table_runs(infos: Iterable[PlannedRun]) -> list[str]:
        """The runs a shared stage reads (the shared encoder is fitted on all of them)."""
        return [r.run_id for r in infos if r.in_tables]


def plan(runs: Sequence[PlannedRun], checkpoints: Iterable[int], sweep: bool = False) -> Plan:
    """Which stage computes which of the entries and coverage the report asks for."""
    cps = tuple(sorted(set(checkpoints)))
    tables = [r for r in runs if r.in_tables]
    by: dict[str, dict[int, PlannedRun]] = {}
    for r in tables:
        by.setdefault(r.variant, {})[r.seed] = r
    run_stages: dict[tuple[str, int], tuple[list[EntryKey], list[CoverageKey]]] = {}
    seed_entries: dict[tuple[int, int], list[EntryKey]] = {}
    shared_entries: dict[int, tuple[EntryKey, ...]] = {}
    for c in cps:
        if len(tables) > 1:
            shared_entries[c] = tuple((r.run_id, c, "shared", None) for r in tables)
        for r in tables:
            entries, coverage = run_stages.setdefault((r.run_id, c), ([], []))
            coverage.append((r.run_id, c))
            if r.variant in ENCODER_VARIANTS:
                entries.append((r.run_id, c, "own", None))
            for kind in ENCODER_KINDS:
                encoder, owner = cross_encoder(by, r, kind)
                if encoder == "cross":
                    assert owner is not None
                    seed_entries.setdefault((r.seed, c), []).append((r.run_id, c, "cross", owner.run_id))
                elif encoder != "own":
                    entries.append((r.run_id, c, encoder, None))
    if sweep and cps:
        last = cps[-1]
        for r in runs:  # the sweep section measures every run at the last checkpoint
            entries, coverage = run_stages.setdefault((r.run_id, last), ([], []))
            encoder = "own" if r.variant in ENCODER_VARIANTS else SWEEP_ENCODER_KIND
            entries.append((r.run_id, last, encoder, None))
            if (r.run_id, last) not in coverage:
                coverage.append((r.run_id, last))
    return Plan(
        checkpoints=cps,
        runs={k: Stage(tuple(dict.fromkeys(e)), tuple(cv)) for k, (e, cv) in run_stages.items()},
        seeds={k: Stage(tuple(dict.fromkeys(e))) for k, e in seed_entries.items()},
        shared={c: Stage(e) for c, e in shared_entries.items()},
    )


def _shared_fits(stage: Stage, by_id: dict[str, RunData]) -> SharedEncoders:
    """The shared encoder of each checkpoint the stage has shared entries of, fitted on the runs
    those entries are of (a shared stage lists every table run); none where the data is too small."""
    fits: SharedEncoders = {}
    for c in dict.fromkeys(c for _, c, encoder, _ in stage.entries if encoder == "shared"):
        try:
            fits[c] = fit_shared([by_id[r] for r, cc, e, _ in stage.entries if e == "shared" and cc == c], c)
        except TooFewPairs:
            continue
    return fits


def compute_stage(
    stage: Stage,
    runs: Sequence[RunData],
    known: Known | None = None,
    joint_lower: np.ndarray | None = None,
    joint_upper: np.ndarray | None = None,
) -> Known:
    """What ``stage`` computes, from the data of the ``runs`` it reads (and what is ``known``:
    a seed stage takes its runs' coverage from their run stages). An entry whose encoder cannot
    be fitted yet (too few pairs) is left out: the experiment stage meets it as the report does."""
    memo = Memo(joint_lower, joint_upper, known)
    by_id = {r.run_id: r for r in runs}
    shared = _shared_fits(stage, by_id)
    for run_id, c in stage.coverage:
        memo.coverage(by_id[run_id], c)
    for run_id, c, encoder, owner in stage.entries:
        if encoder == "shared" and c not in shared:
            continue  # too few pairs to fit it: the experiment stage notes the checkpoint
        try:
            memo.entry(by_id[run_id], c, encoder, encoder_run=None if owner is None else by_id[owner], shared=shared)
        except TooFewPairs:
            continue
    return memo.computed
