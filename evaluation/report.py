"""Evaluation of an experiment (thesis chapter 5): the metrics of a run at each checkpoint, and the
report of all runs (Tables 5.2, 5.3, 5.6, a shared-encoder table, coverage) with the inputs of
its figures, computed from the runs' data in one pass.

Choices where the thesis is silent (also in ``CHOICES``, which every report carries):

* Own encoder after c episodes (what the run itself had): pca runs -> a PCA fitted on the last
  L = ``pca_window_episodes`` episodes of data[:c] (Algorithm 4, line 7, as the strategy does);
  autoencoder runs -> the weights stored with episode c-1's checkpoint. Other variants have none.
* Data under an encoder kind it has no own encoder of ("Baseline - AE" in Table 5.2, "BL on AE"
  in Table 5.3, the same definition in both): the own encoder of that kind's novelty run of the
  same seed, as the thesis compresses the baseline's pairs "using the autoencoder"; without such
  a run, an encoder fitted on the data itself: a PCA fitted on data[:c], or a *fresh*
  ``AutoencoderEncoder(config, seed=run seed)`` trained once for ``config.ae_epochs`` epochs on
  data[:c] (fewer gradient steps than a variant's own autoencoder, which was trained for
  ``ae_epochs`` epochs at every one of its c episode ends).
* A checkpoint whose data is too small to fit an encoder on (no more than latent_dim pairs in a
  run, or in a pca run's window) has coverage but no encoder tables; the report's notes say so.
* Shared encoder: ONE PCA (deterministic, no training budget to argue about) fitted on the
  union of data[:c] of all runs; its value ranges are min..max of all runs' codes in that space,
  so "entropy_shared_range" counts every run on the same fixed 1000 bins.
* Spread criterion: a difference of means is called real when |mean_a - mean_b| > 2 x the
  pooled sample standard deviation of the two groups of seeds; None with fewer than 2 seeds.
* Spread over seeds: the sample standard deviation (``sd``) and the sample variance (ddof=1, the
  thesis' form); with one seed both are None, never 0.
* Smoothness is computed per episode (each episode restarts the arm at rest, so an episode
  boundary is no blending artefact) and the maximum over the episodes is reported.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Protocol, TypeVar

import numpy as np

from engine.config import N_JOINTS
from engine.grid import GridMode
from engine.variants import (
    ABBREVIATIONS,
    CONTROL_VARIANTS,
    ENCODER_CHOICES,
    ENCODER_KINDS,
    ENCODER_VARIANTS,
    LABELS,
    NOISE_VARIANTS,
    NOVELTY_VARIANTS,
    VARIANTS,
    in_table_order,
)
from evaluation.data import (
    RunData,
    check_compatible,
    check_run_checkpoints,
    check_runs_checkpoints,
    default_joint_limits,
    first_runs,
    run_order,
    runs_by_variant,
)
from evaluation.equal_speed import Measured, at_two_speeds, equal_speed_section, family_runs, speed_setting
from evaluation.figure_data import ControlWindow, DimensionCodes, first_dimension_codes
from evaluation.fitted_encoders import (
    SHARED_ENCODER_KIND,
    Encoder,
    SharedEncoders,
    TooFewPairs,
    fit_encoder,
    fit_shared,
    own_encoder,
)
from evaluation.metrics import (
    acceleration_jumps,
    entropy_per_dimension,
    joint_grid_cells,
    joint_grid_cells_over_time,
    knn_entropy,
    mean_kde_density,
    peak_jerk,
    reconstruction_mse,
    workspace_voxels,
)
from evaluation.models import (
    COVERAGE_MEASURES,
    EXPLORATION_MEASURES,
    SWEEP_THESIS_MEASURES,
    CodeMetrics,
    Column,
    Comparison,
    ControlComparison,
    CoverageMeasures,
    CoverageMetrics,
    CoverageRow,
    CoverageTable,
    CrossCell,
    CrossRow,
    EntropyColumn,
    EqualSpeedSection,
    ExplorationMeasures,
    MetricEntry,
    Report,
    SeedStat,
    SharedCell,
    SharedEncoderTable,
    SharedRow,
    Smoothness,
    Speeds,
    StatRow,
    SweepCurve,
    SweepPoint,
    SweepSection,
    SweepSpec,
    Table52,
    Table53,
    Table56,
)
from evaluation.statistics import SPREAD_FACTOR, compare, seed_stat
from evaluation.verdicts import verdicts

METRICS_VERSION = "2"  # bump on any change of a definition in the evaluation package

CHOICES = {
    "checkpoint": "a checkpoint c is a count of episodes: the data of episodes 0..c-1",
    "own_encoder": "pca runs: PCA on the last L = pca_window_episodes episodes of data[:c]; "
    "autoencoder runs: the weights stored with episode c-1; other variants have none",
    "other_encoder": "data under an encoder kind it has no own encoder of (Table 5.2's 'Baseline - AE', "
    "Table 5.3's 'BL on AE'): the own encoder of that kind's run of the same seed; without one, a PCA fitted "
    "on data[:c] or a fresh autoencoder (seed = run seed) trained once for config.ae_epochs epochs on data[:c]",
    "shared_encoder": "one PCA fitted on the union of data[:c] of all runs; value ranges = min..max of all "
    "runs' codes in that space (degenerate ranges widened by +-0.5)",
    "spread_over_seeds": "sample standard deviation (sd) and sample variance (ddof=1, the thesis' form) over "
    "seeds; None (not available) with one seed",
    "spread": f"|mean difference| > {SPREAD_FACTOR:g} x pooled sample standard deviation; None with one seed",
    "smoothness": "acceleration_jumps / peak_jerk of the commanded velocity per episode, max over episodes",
    "too_small": "a checkpoint with no more than latent_dim pairs in a run (or in a pca run's window) has "
    "coverage only: no encoder can be fitted on it",
}

# ----------------------------------------------------------------------------- metrics of one run


def code_metrics(
    codes: np.ndarray,
    reconstruction_mse_value: float | None,
    bandwidth: float,
    value_ranges: np.ndarray | None = None,
) -> CodeMetrics:
    """Entropy per dimension (Eq. 5.1; own min..max bins, and fixed ``value_ranges`` bins if given),
    mean KDE density of the codes under themselves (Eq. 5.2), and the given MSE (Eq. 5.3)."""
    codes = np.asarray(codes, dtype=np.float64)
    return CodeMetrics(
        entropy=entropy_per_dimension(codes).tolist(),
        entropy_shared_range=None
        if value_ranges is None
        else entropy_per_dimension(codes, value_ranges=value_ranges).tolist(),
        mean_density=mean_kde_density(codes, bandwidth),
        reconstruction_mse=None if reconstruction_mse_value is None else float(reconstruction_mse_value),
    )


def encoded_metrics(
    encoder: Encoder, pairs: np.ndarray, bandwidth: float, value_ranges: np.ndarray | None = None
) -> CodeMetrics:
    """code_metrics of ``pairs`` under ``encoder``, with its reconstruction MSE on them (Eq. 5.3)."""
    mse = reconstruction_mse(pairs, encoder.reconstruct(pairs))
    return code_metrics(encoder.encode(pairs), mse, bandwidth, value_ranges)


def _smoothness(run: RunData, c: int) -> Smoothness | None:
    if run.commanded_velocity is None:
        return None
    per = run.config.control_steps_per_decision
    dt = run.config.control_step_s
    counts = np.bincount(run.episode[: run.rows(c)], minlength=c)
    jumps, jerks, start = [], [], 0
    for count in counts:  # per episode: every episode restarts the arm at rest (env.reset)
        v = run.commanded_velocity[start : start + count * per]
        start += count * per
        if len(v):
            jumps.append(acceleration_jumps(v, dt=dt, steps_per_decision=per))
            jerks.append(peak_jerk(v, dt=dt))
    if not jumps:
        return None
    return Smoothness(acceleration_jumps=float(max(jumps)), peak_jerk=float(max(jerks)))


def coverage_metrics(
    run: RunData, c: int, joint_lower: np.ndarray | None = None, joint_upper: np.ndarray | None = None
) -> CoverageMetrics:
    """Encoder-independent coverage of data[:c]: occupied 4-per-joint grid cells of the joint-limit
    box, occupied 5 cm end-effector voxels, k-NN entropy (nats) of the standardised 21-D pairs
    (None with too few distinct pairs), mean |a| in deg/s, and smoothness (None without the
    commanded velocity)."""
    check_run_checkpoints(run, [c])
    if joint_lower is None or joint_upper is None:
        joint_lower, joint_upper = default_joint_limits()
    k = run.rows(c)
    pairs = run.pairs[:k]
    try:
        knn = knn_entropy(pairs)
    except ValueError:
        knn = None
    return CoverageMetrics(
        n_pairs=int(k),
        joint_grid_cells=joint_grid_cells(pairs[:, :N_JOINTS], joint_lower, joint_upper),
        ee_voxels=workspace_voxels(run.ee[:k]),
        knn_entropy=knn,
        mean_abs_action_deg_s=float(np.degrees(np.mean(np.abs(pairs[:, 2 * N_JOINTS :])))),
        smoothness=_smoothness(run, c),
    )


EntryKey = tuple[str, int, str, "str | None"]  # run id, checkpoint, encoder, the encoder's run (cross)
CoverageKey = tuple[str, int]  # run id, checkpoint


@dataclass(frozen=True)
class Known:
    """Entries and coverage computed already (by an earlier stage of a staged evaluation, in
    another process): an evaluation takes each from here when it asks for it, instead of
    computing it again. ``strict``: a coverage missing here is an error, not computed (the
    caller loaded no commanded velocities, so a computed smoothness would differ)."""

    entries: Mapping[EntryKey, MetricEntry] = dataclasses.field(default_factory=dict)
    coverage: Mapping[CoverageKey, CoverageMetrics] = dataclasses.field(default_factory=dict)
    strict: bool = False


class Memo:
    """Encoders and metrics of one evaluation, each computed once (or taken from ``known``)."""

    def __init__(
        self, joint_lower: np.ndarray | None, joint_upper: np.ndarray | None, known: Known | None = None
    ) -> None:
        if joint_lower is None or joint_upper is None:
            joint_lower, joint_upper = default_joint_limits()
        self.lower, self.upper = np.asarray(joint_lower, float), np.asarray(joint_upper, float)
        self.known = known or Known()
        self._encoders: dict[tuple, Encoder | None] = {}
        self._coverage: dict[CoverageKey, CoverageMetrics] = {}
        self._entries: dict[EntryKey, MetricEntry] = {}
        self.computed = Known(entries={}, coverage={})  # what this evaluation computed itself

    def own(self, run: RunData, c: int) -> Encoder | None:
        key = ("own", run.run_id, c)
        if key not in self._encoders:
            self._encoders[key] = own_encoder(run, c)
        return self._encoders[key]

    def fitted(self, run: RunData, kind: str, c: int) -> Encoder:
        key = (kind, run.run_id, c)
        if key not in self._encoders:
            self._encoders[key] = fit_encoder(kind, run.data(c), run.config, seed=run.seed)
        return self._encoders[key]  # type: ignore[return-value]

    def coverage(self, run: RunData, c: int) -> CoverageMetrics:
        key = (run.run_id, c)
        if key not in self._coverage:
            if key in self.known.coverage:
                self._coverage[key] = self.known.coverage[key]
            elif self.known.strict:
                raise KeyError(f"the coverage of run {run.run_id} after {c} episodes was not computed before")
            else:
                self._coverage[key] = self.computed.coverage[key] = coverage_metrics(run, c, self.lower, self.upper)
        return self._coverage[key]

    def entry(
        self,
        run: RunData,
        c: int,
        encoder: str,
        encoder_run: RunData | None = None,
        shared: SharedEncoders | None = None,
    ) -> MetricEntry:
        """The metrics of ``run`` at checkpoint c under an encoder: "own" (the run's own),
        "pca"/"autoencoder" (fitted on the run's data[:c]), "cross" (the own encoder of
        ``encoder_run``), "shared" (``shared[c]``)."""
        key = (run.run_id, c, encoder, encoder_run.run_id if encoder_run is not None else None)
        if key in self._entries:
            return self._entries[key]
        if key in self.known.entries:
            self._entries[key] = self.known.entries[key]
            return self._entries[key]
        value_ranges = None
        if encoder == "own":
            enc = self.own(run, c)
            if enc is None:
                raise ValueError(
                    f"run {run.run_id}: variant {run.variant!r} has no own encoder "
                    f"(only {', '.join(ENCODER_VARIANTS)} do); use 'pca', 'autoencoder' or 'shared'"
                )
            kind, owner, source = run.variant, run.run_id, "own encoder of the run"
        elif encoder in ENCODER_KINDS:
            enc, kind, owner = self.fitted(run, encoder, c), encoder, None
            source = f"{encoder} fitted on the run's own data[:{c}]"
        elif encoder == "cross":
            assert encoder_run is not None
            enc, kind, owner = self.own(encoder_run, c), encoder_run.variant, encoder_run.run_id
            source = f"own encoder of {encoder_run.variant} run {encoder_run.run_id} (seed {encoder_run.seed})"
        elif encoder == "shared":
            if shared is None or c not in shared:
                raise ValueError(f"encoder 'shared' needs the shared fit of checkpoint {c} (fit_shared_encoders)")
            enc, value_ranges = shared[c]
            kind, owner, source = SHARED_ENCODER_KIND, None, "one PCA fitted on all runs of the experiment"
        else:
            raise ValueError(f"unknown encoder {encoder!r}; known: {', '.join(ENCODER_CHOICES)}")
        entry = MetricEntry(
            run_id=run.run_id,
            variant=run.variant,
            seed=run.seed,
            checkpoint=c,
            episodes=c,
            encoder=encoder,
            encoder_kind=kind,
            encoder_run=owner,
            encoder_source=source,
            **dict(encoded_metrics(enc, run.data(c), run.config.kde_bandwidth, value_ranges)),
            **dict(self.coverage(run, c)),
        )
        self._entries[key] = self.computed.entries[key] = entry
        return entry

    def entries(self, runs: Sequence[RunData]) -> dict[str, list[MetricEntry]]:
        """Every entry computed, per run (in run order), by checkpoint, encoder and encoder run."""
        out: dict[str, list[MetricEntry]] = {r.run_id: [] for r in sorted(runs, key=run_order)}
        for (run_id, *_), entry in sorted(
            self._entries.items(), key=lambda kv: (kv[0][1], str(kv[0][2]), str(kv[0][3]))
        ):
            out[run_id].append(entry)
        return out


def run_metrics(
    run: RunData,
    checkpoints: Iterable[int],
    encoder: str = "own",
    shared: SharedEncoders | None = None,
    joint_lower: np.ndarray | None = None,
    joint_upper: np.ndarray | None = None,
) -> list[MetricEntry]:
    """The metrics at each checkpoint: code metrics of data[:c] under the chosen encoder
    ("own" -- ValueError for variants without one; "pca"/"autoencoder" fitted on data[:c];
    "shared" -- ``shared[c]`` from fit_shared_encoders), and the coverage metrics."""
    if encoder not in ENCODER_CHOICES:
        raise ValueError(f"unknown encoder {encoder!r}; known: {', '.join(ENCODER_CHOICES)}")
    memo = Memo(joint_lower, joint_upper)
    return [memo.entry(run, c, encoder, shared=shared) for c in check_run_checkpoints(run, checkpoints)]


# ----------------------------------------------------------------------------- the experiment report


def table_5_2_columns(variants: Iterable[str]) -> list[EntropyColumn]:
    """Table 5.2's columns for the variants present: novelty data on its own encoder, every other
    variant's data under the autoencoder ("<X> - AE") and the PCA ("<X> - PCA"): the own encoder
    of that kind's run of the same seed, or one fitted on the data without such a run."""
    present = set(variants)
    columns = [
        EntropyColumn(key=v, label=LABELS[v], data=v, encoder="own") for v in ("autoencoder", "pca") if v in present
    ]
    for v in VARIANTS:
        if v in present and v not in ENCODER_VARIANTS:
            for kind in ENCODER_KINDS:
                columns.append(
                    EntropyColumn(
                        key=f"{v}_{ABBREVIATIONS[kind].lower()}",
                        label=f"{LABELS[v]} - {ABBREVIATIONS[kind]}",
                        data=v,
                        encoder=kind,
                    )
                )
    return columns


class _Run(Protocol):
    @property
    def run_id(self) -> str: ...
    @property
    def seed(self) -> int: ...


R = TypeVar("R", bound=_Run)


def cross_encoder(by: Mapping[str, Mapping[int, R]], run: _Run, kind: str) -> tuple[str, R | None]:
    """The encoder of ``run``'s data under the ``kind`` encoder (Tables 5.2 and 5.3), as
    (encoder, encoder run): the own encoder of the same seed's ``kind`` run ("cross"), the run's
    own if it is that run ("own"), else one fitted on its data (``kind``). ``by`` holds the runs
    of the tables by variant and seed: their data, or only their ids (a staged evaluation's plan)."""
    owner = by.get(kind, {}).get(run.seed)
    if owner is None:
        return kind, None  # fitted on the data itself
    if owner.run_id == run.run_id:
        return "own", None
    return "cross", owner


def _cross_entry(memo: Memo, by: dict[str, dict[int, RunData]], run: RunData, kind: str, c: int) -> MetricEntry:
    """``run``'s data under the ``kind`` encoder (Tables 5.2 and 5.3), by ``cross_encoder``."""
    encoder, owner = cross_encoder(by, run, kind)
    return memo.entry(run, c, encoder, encoder_run=owner)


def _summary_source(entries: Sequence[MetricEntry]) -> str:
    sources = []
    for e in entries:
        if e.encoder == "own":
            s = "own"
        elif e.encoder in ENCODER_KINDS:
            s = "fitted on the data itself"
        else:
            s = f"own encoder of the {e.encoder_kind} run of the same seed"
        if s not in sources:
            sources.append(s)
    return "; ".join(sources)


def _stat(entries: Sequence[MetricEntry], values: Iterable) -> SeedStat:
    return seed_stat(list(values), [e.run_id for e in entries])


def _by_seed(seeds: dict[int, RunData]) -> list[RunData]:
    """A variant's runs in ascending seed order."""
    return [seeds[s] for s in sorted(seeds)]


def _column_entry(
    memo: Memo, by: dict[str, dict[int, RunData]], col: EntropyColumn, run: RunData, c: int
) -> MetricEntry:
    """``run``'s entry in the Table 5.2 column ``col``: on its own encoder, or under the column's kind."""
    return memo.entry(run, c, "own") if col.encoder == "own" else _cross_entry(memo, by, run, col.encoder, c)


def _table_5_2_row(memo: Memo, by: dict[str, dict[int, RunData]], columns: Sequence[EntropyColumn], c: int) -> StatRow:
    """Table 5.2 at checkpoint c: entropy per compressed dimension (Eq. 5.1) of each column's data."""
    cells = {}
    for col in columns:
        entries = [_column_entry(memo, by, col, r, c) for r in _by_seed(by[col.data])]
        cells[col.key] = _stat(entries, (e.entropy for e in entries))
    return StatRow(checkpoint=c, cells=cells)


def _table_5_3_row(memo: Memo, by: dict[str, dict[int, RunData]], c: int) -> CrossRow:
    """Table 5.3 at checkpoint c: mean density (Eq. 5.2) of every variant's data under every encoder kind."""
    cells = []
    for kind in ENCODER_KINDS:
        for v in in_table_order(by):
            entries = [_cross_entry(memo, by, r, kind, c) for r in _by_seed(by[v])]
            cells.append(
                CrossCell(
                    data=v,
                    encoder=kind,
                    label=f"{ABBREVIATIONS[v]} on {ABBREVIATIONS[kind]}",
                    encoder_source=_summary_source(entries),
                    encoder_runs=[e.encoder_run for e in entries],
                    **dict(_stat(entries, (e.mean_density for e in entries))),
                )
            )
    return CrossRow(checkpoint=c, cells=cells)


def _table_5_6_columns(by: dict[str, dict[int, RunData]]) -> list[Column]:
    """Table 5.6's columns: the novelty variants present."""
    return [Column(key=v, label=LABELS[v]) for v in ("autoencoder", "pca") if v in by]


def _table_5_6_row(memo: Memo, by: dict[str, dict[int, RunData]], columns: Sequence[Column], c: int) -> StatRow:
    """Table 5.6 at checkpoint c: reconstruction MSE (Eq. 5.3) of each novelty variant's own encoder on its data."""
    cells = {}
    for col in columns:
        entries = [memo.entry(r, c, "own") for r in _by_seed(by[col.key])]
        cells[col.key] = _stat(entries, (e.reconstruction_mse for e in entries))
    return StatRow(checkpoint=c, cells=cells)


def _shared_encoder_row(memo: Memo, by: dict[str, dict[int, RunData]], shared: SharedEncoders, c: int) -> SharedRow:
    """The shared-encoder table at checkpoint c: every run on one PCA (``shared[c]``) and fixed bins."""
    cells = {}
    for v, seeds in by.items():
        entries = [memo.entry(r, c, "shared", shared=shared) for r in _by_seed(seeds)]
        cells[v] = SharedCell(
            entropy_shared_range=_stat(entries, (e.entropy_shared_range for e in entries)),
            entropy=_stat(entries, (e.entropy for e in entries)),
            mean_density=_stat(entries, (e.mean_density for e in entries)),
            reconstruction_mse=_stat(entries, (e.reconstruction_mse for e in entries)),
        )
    return SharedRow(checkpoint=c, value_ranges=shared[c][1].tolist(), cells=cells)


@dataclass(frozen=True)
class _EncoderRows:
    """The encoder tables' rows of one checkpoint."""

    table_5_2: StatRow
    table_5_3: CrossRow
    table_5_6: StatRow
    shared_encoder: SharedRow


def _encoder_rows(
    memo: Memo,
    runs: Sequence[RunData],
    by: dict[str, dict[int, RunData]],
    columns_52: Sequence[EntropyColumn],
    columns_56: Sequence[Column],
    c: int,
) -> _EncoderRows:
    """Every encoder table's row at checkpoint c, in this order; TooFewPairs when the data is too
    small to fit an encoder on (the entries computed until then stay in the report's per-run metrics)."""
    shared = {c: fit_shared(runs, c)}
    return _EncoderRows(
        table_5_2=_table_5_2_row(memo, by, columns_52, c),
        table_5_3=_table_5_3_row(memo, by, c),
        table_5_6=_table_5_6_row(memo, by, columns_56, c),
        shared_encoder=_shared_encoder_row(memo, by, shared, c),
    )


@dataclass(frozen=True)
class _EncoderTables:
    """Tables 5.2, 5.3, 5.6 and the shared-encoder table: a row at each of ``checkpoints`` (data
    large enough to fit the encoders on), a note for each other checkpoint."""

    table_5_2: Table52
    table_5_3: Table53
    table_5_6: Table56
    shared_encoder: SharedEncoderTable
    checkpoints: list[int]
    notes: list[str]


def _encoder_tables(
    memo: Memo, runs: Sequence[RunData], by: dict[str, dict[int, RunData]], cps: Sequence[int]
) -> _EncoderTables:
    """The tables of the codes of the runs ``by`` variant and seed, at each checkpoint."""
    columns_52, columns_56 = table_5_2_columns(by), _table_5_6_columns(by)
    rows, notes = [], []
    for c in cps:
        try:
            rows.append(_encoder_rows(memo, runs, by, columns_52, columns_56, c))
        except TooFewPairs as exc:
            notes.append(f"After {c} episode{'s' if c != 1 else ''}: coverage only, no encoder tables ({exc}).")
    return _EncoderTables(
        table_5_2=Table52(columns=columns_52, rows=[r.table_5_2 for r in rows]),
        table_5_3=Table53(
            encoder_kinds=list(ENCODER_KINDS), data_variants=in_table_order(by), rows=[r.table_5_3 for r in rows]
        ),
        table_5_6=Table56(columns=columns_56, rows=[r.table_5_6 for r in rows]),
        shared_encoder=SharedEncoderTable(encoder_kind=SHARED_ENCODER_KIND, rows=[r.shared_encoder for r in rows]),
        checkpoints=[r.table_5_2.checkpoint for r in rows],
        notes=notes,
    )


# ----------------------------------------------------------------------------- coverage


def _coverage_values(cv: CoverageMetrics) -> dict[str, int | float | None]:
    """Every coverage measure of one run, smoothness flattened (None where not available)."""
    smooth = cv.smoothness
    return {
        "joint_grid_cells": cv.joint_grid_cells,
        "ee_voxels": cv.ee_voxels,
        "knn_entropy": cv.knn_entropy,
        "mean_abs_action_deg_s": cv.mean_abs_action_deg_s,
        "acceleration_jumps": None if smooth is None else smooth.acceleration_jumps,
        "peak_jerk": None if smooth is None else smooth.peak_jerk,
    }


def _coverage_stats(runs: Sequence[RunData], covs: Sequence[CoverageMetrics]) -> CoverageMeasures[SeedStat]:
    """The seed stats of every coverage measure (smoothness flattened) over the runs of one variant."""
    ids = [r.run_id for r in runs]
    values = [_coverage_values(cv) for cv in covs]
    return CoverageMeasures[SeedStat](**{m: seed_stat([v[m] for v in values], ids) for m in COVERAGE_MEASURES})


def _coverage_row(memo: Memo, by: dict[str, dict[int, RunData]], c: int) -> CoverageRow:
    """Coverage at checkpoint c: encoder-independent measures, best variant, comparisons against spread."""
    per_variant = {}
    for v, seeds in by.items():
        runs = _by_seed(seeds)
        per_variant[v] = _coverage_stats(runs, [memo.coverage(r, c) for r in runs])
    best = {}
    for m in EXPLORATION_MEASURES:
        means = {v: getattr(stats, m).mean for v, stats in per_variant.items() if getattr(stats, m).mean is not None}
        top = max(means.values()) if means else None
        best[m] = [v for v, x in means.items() if x == top]

    def versus(v: str, other: str, measures: tuple[str, ...]) -> dict[str, Comparison]:
        return {m: compare(getattr(per_variant[v], m), getattr(per_variant[other], m)) for m in measures}

    vs_baseline = {}
    if "baseline" in by:
        for v in by:
            if v != "baseline":
                vs_baseline[v] = CoverageMeasures[Comparison](**versus(v, "baseline", COVERAGE_MEASURES))
    vs_controls: dict[str, dict[str, ControlComparison]] = {}
    for v in (x for x in NOVELTY_VARIANTS if x in by):
        for ctrl in (x for x in VARIANTS if x in by and (x in CONTROL_VARIANTS or x in NOISE_VARIANTS)):
            vs_controls.setdefault(v, {})[ctrl] = ControlComparison(
                measures=ExplorationMeasures[Comparison](**versus(v, ctrl, EXPLORATION_MEASURES)),
                mean_abs_action_deg_s=Speeds(
                    variant=per_variant[v].mean_abs_action_deg_s.mean,
                    control=per_variant[ctrl].mean_abs_action_deg_s.mean,
                ),
            )
    return CoverageRow(
        checkpoint=c,
        variants=per_variant,
        best=ExplorationMeasures[list[str]](**best),
        vs_baseline=vs_baseline,
        vs_controls=vs_controls,
    )


def _coverage_table(memo: Memo, by: dict[str, dict[int, RunData]], cps: Sequence[int]) -> CoverageTable:
    """The coverage comparisons of the runs ``by`` variant and seed, at each checkpoint."""
    return CoverageTable(
        measures=list(COVERAGE_MEASURES),
        exploration_measures=list(EXPLORATION_MEASURES),
        spread_factor=SPREAD_FACTOR,
        rows=[_coverage_row(memo, by, c) for c in cps],
    )


# ----------------------------------------------------------------------------- sweeps

SWEEP_MEASURES: tuple[str, ...] = COVERAGE_MEASURES + SWEEP_THESIS_MEASURES
SWEEP_ENCODER_KIND = "pca"  # for the runs without an encoder of their own: deterministic, as the shared one
SWEEP_MEMBERS = {
    GridMode.PRODUCT: "every run of the variant, grouped by the field's value: the other fields' values pooled "
    "(a main effect), so n counts seeds x the other fields' combinations",
    GridMode.ONE_AT_A_TIME: "the runs of the default point (the field at the config's value) and of the points "
    "changing this field alone, grouped by its value; n counts seeds",
}


def _sweep_choices(mode: GridMode) -> dict[str, str]:
    return {
        "checkpoint": "the report's last checkpoint",
        "members": SWEEP_MEMBERS[mode],
        "config": "each run measured with its own config (latent_dim, standardize, kde_bandwidth, windows...), "
        "so a measure against a swept encoder setting shows the setting's effect on the measure too",
        "encoder": "a pca or autoencoder run's own encoder; other variants a PCA fitted on data[:c]",
        "entropy": "Eq. 5.1 averaged over the compressed dimensions",
        "spread": "mean ± sample standard deviation (ddof=1) over the runs at a value; None with one run",
    }


def _sweep_measures(memo: Memo, run: RunData, c: int) -> dict[str, int | float | None]:
    """Every measure of a sweep for one run at checkpoint c, under the run's own config."""
    entry = memo.entry(run, c, "own" if run.variant in ENCODER_VARIANTS else SWEEP_ENCODER_KIND)
    return {
        **_coverage_values(memo.coverage(run, c)),
        "entropy": float(np.mean(entry.entropy)),
        "mean_density": entry.mean_density,
        "reconstruction_mse": entry.reconstruction_mse,
    }


def _in_order(values: Iterable[Any]) -> list[Any]:
    """The distinct values: ascending where all are numbers, else in the order first met."""
    distinct = list(dict.fromkeys(values))
    numbers = all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in distinct)
    return sorted(distinct) if numbers else distinct


def sweep_section(runs: Sequence[RunData], sweep: SweepSpec, c: int, memo: Memo | None = None) -> SweepSection:
    """Each measure (SWEEP_MEASURES) against each value of each swept field, per variant, at
    checkpoint c: mean ± sample sd over the runs at the value (``SWEEP_MEMBERS[sweep.mode]``)."""
    memo = memo or Memo(None, None)
    measured = {r.run_id: _sweep_measures(memo, r, c) for r in sorted(runs, key=run_order)}
    curves = []
    for field in sweep.fields:
        for variant in (v for v in VARIANTS if any(r.variant == v for r in runs)):
            members = [
                r
                for r in sorted(runs, key=run_order)
                if r.variant == variant and (sweep.mode == GridMode.PRODUCT or set(sweep.points[r.run_id]) <= {field})
            ]
            points = []
            for value in _in_order(getattr(r.config, field) for r in members):
                at = [r for r in members if getattr(r.config, field) == value]
                ids = [r.run_id for r in at]
                stats = {m: seed_stat([measured[i][m] for i in ids], ids) for m in SWEEP_MEASURES}
                points.append(SweepPoint(value=value, measures=stats))
            curves.append(SweepCurve(field=field, variant=variant, points=points))
    return SweepSection(
        checkpoint=c,
        mode=sweep.mode,
        fields=list(sweep.fields),
        measures=list(SWEEP_MEASURES),
        reference_point=dict(sweep.reference_point),
        choices=_sweep_choices(sweep.mode),
        curves=curves,
    )


# ----------------------------------------------------------------------------- equal speed


def _equal_speed(
    memo: Memo, every_run: Sequence[RunData], tables: Sequence[RunData], c: int
) -> EqualSpeedSection | None:
    """The equal-speed section (evaluation.equal_speed) of the tables' novelty runs and every run of
    the control families at checkpoint c; None unless some family ran at two or more speeds."""
    families = family_runs(sorted(every_run, key=run_order), tables)
    if not at_two_speeds(families):
        return None
    novelty = {
        v: [Measured(r.run_id, memo.coverage(r, c)) for r in sorted(tables, key=run_order) if r.variant == v]
        for v in NOVELTY_VARIANTS
    }
    measured = {
        v: [Measured(r.run_id, memo.coverage(r, c), speed_setting(r.config, v)) for r in members]
        for v, members in families.items()
    }
    return equal_speed_section(novelty, measured, c)


# ----------------------------------------------------------------------------- figures


@dataclass(frozen=True)
class LatentColumn:
    """One Table 5.2 column for Fig. 5.5: the codes (n, d) of data[:c] of its run of the lowest
    seed under the column's encoder."""

    column: EntropyColumn
    run_id: str
    seed: int
    codes: np.ndarray
    bandwidth: float


@dataclass(frozen=True)
class FigureInputs:
    """What the report's figures show, from the data the report was computed from."""

    checkpoints: list[int]
    first_runs: dict[str, RunData]  # one run per variant, the lowest seed (Figs. 5.4, B.1-B.3)
    latent: list[LatentColumn]  # every Table 5.2 column at the last checkpoint (Fig. 5.5)
    autoencoder_runs: list[RunData]  # the autoencoder runs with training losses (Fig. 5.7)
    coverage: dict[str, np.ndarray] | None = None  # variant -> (seeds, episodes) joint-grid cells after each episode
    first_dimension: DimensionCodes | None = None  # Fig. 5.1; None without an autoencoder run
    control_window: ControlWindow | None = None  # Figs. 4.1, 4.2: from the stored control steps (the caller's)
    sweep: SweepSection | None = None  # the sweep's figure, of an experiment with a grid
    equal_speed: EqualSpeedSection | None = None  # the equal-speed figure, of controls at two or more speeds


def _latent_columns(memo: Memo, by: dict[str, dict[int, RunData]], c: int) -> list[LatentColumn]:
    """Fig. 5.5: each Table 5.2 column's data of its lowest seed at the last checkpoint c, on the
    column's encoder; none where an encoder cannot be fitted there (then the tables have no
    checkpoint either: a run's pairs only grow with c)."""
    latent = []
    for col in table_5_2_columns(by):
        seeds = by[col.data]
        run = seeds[min(seeds)]
        owner = run if col.encoder == "own" else by.get(col.encoder, {}).get(run.seed)
        try:
            enc = memo.own(owner, c) if owner is not None else memo.fitted(run, col.encoder, c)
        except TooFewPairs:
            return []
        latent.append(LatentColumn(col, run.run_id, run.seed, enc.encode(run.data(c)), run.config.kde_bandwidth))
    return latent


def _coverage_over_episodes(
    by: dict[str, dict[int, RunData]], episodes: int, lower: np.ndarray, upper: np.ndarray
) -> dict[str, np.ndarray]:
    """Per variant, (seeds, episodes): each run's occupied joint-grid cells after each of its first
    ``episodes`` episodes (the report's headline figure)."""

    def curve(run: RunData) -> np.ndarray:
        q = run.pairs[: run.rows(episodes), :N_JOINTS]
        return joint_grid_cells_over_time(q, lower, upper, [run.rows(e) for e in range(1, episodes + 1)])

    return {v: np.stack([curve(r) for r in _by_seed(seeds)]) for v, seeds in by.items()}


def _figure_inputs(scope: _Scope) -> FigureInputs:
    """The figures' inputs of the tables' runs (in the caller's order) and the sections."""
    memo, runs, by, cps = scope.memo, scope.runs, scope.by, scope.checkpoints
    shown = first_runs(runs)
    return FigureInputs(
        checkpoints=cps,
        first_runs=shown,
        latent=_latent_columns(memo, by, max(cps)),
        autoencoder_runs=[r for r in runs if r.variant == "autoencoder" and r.train_losses],
        coverage=_coverage_over_episodes(by, max(cps), memo.lower, memo.upper),
        first_dimension=first_dimension_codes(shown, cps),
        sweep=scope.sweep,
        equal_speed=scope.equal_speed,
    )


# ----------------------------------------------------------------------------- the report


def _assemble_report(
    cps: list[int],
    by: dict[str, dict[int, RunData]],
    tables: _EncoderTables,
    coverage: CoverageTable,
    runs: dict[str, list[MetricEntry]],
    sweep: SweepSection | None,
    speeds: EqualSpeedSection | None,
) -> Report:
    """The report of the tables' runs (``by`` variant and seed) with every run's metrics (``runs``)
    and the verdicts on its numbers."""
    report = Report(
        metrics_version=METRICS_VERSION,
        checkpoints=cps,
        encoder_checkpoints=tables.checkpoints,
        notes=tables.notes,
        variants=list(by),
        seeds={v: sorted(seeds) for v, seeds in by.items()},
        run_ids={v: [r.run_id for r in _by_seed(seeds)] for v, seeds in by.items()},
        choices=dict(CHOICES),
        table_5_2=tables.table_5_2,
        table_5_3=tables.table_5_3,
        table_5_6=tables.table_5_6,
        shared_encoder=tables.shared_encoder,
        coverage=coverage,
        runs=runs,
        sweep=sweep,
        equal_speed=speeds,
    )
    return report.model_copy(update={"verdicts": verdicts(report)})


@dataclass(frozen=True)
class _Scope:
    """What the report and the figures both start from: the checkpoints, every run and the
    tables' runs (``by`` variant and seed), one Memo for both, and the sections of every run."""

    checkpoints: list[int]
    every_run: list[RunData]
    runs: list[RunData]  # the tables' runs: of the sweep's reference point, or every run
    by: dict[str, dict[int, RunData]]
    memo: Memo
    sweep: SweepSection | None
    equal_speed: EqualSpeedSection | None


def _scope(
    runs: Sequence[RunData],
    checkpoints: Iterable[int],
    joint_lower: np.ndarray | None,
    joint_upper: np.ndarray | None,
    sweep: SweepSpec | None,
    known: Known | None,
) -> _Scope:
    cps = check_runs_checkpoints(runs, checkpoints)
    every_run = list(runs)
    if sweep is not None:
        runs = [r for r in runs if sweep.points[r.run_id] == sweep.reference_point]
    by = runs_by_variant(runs)
    check_compatible(runs)
    memo = Memo(joint_lower, joint_upper, known)
    section = None if sweep is None else sweep_section(every_run, sweep, max(cps), memo)
    return _Scope(cps, every_run, list(runs), by, memo, section, _equal_speed(memo, every_run, runs, max(cps)))


def _report(scope: _Scope) -> Report:
    memo, by, cps = scope.memo, scope.by, scope.checkpoints
    tables = _encoder_tables(memo, scope.runs, by, cps)
    coverage = _coverage_table(memo, by, cps)
    entries = memo.entries(scope.every_run)
    return _assemble_report(cps, by, tables, coverage, entries, scope.sweep, scope.equal_speed)


@dataclass(frozen=True)
class ExperimentEvaluation:
    report: Report
    figures: FigureInputs
    computed: Known  # the entries and coverage this evaluation computed (not taken from ``known``)


def evaluate_experiment(
    runs: Sequence[RunData],
    checkpoints: Iterable[int],
    joint_lower: np.ndarray | None = None,
    joint_upper: np.ndarray | None = None,
    sweep: SweepSpec | None = None,
    known: Known | None = None,
) -> ExperimentEvaluation:
    """The report of one experiment (all runs, all variants present, any seeds): Tables 5.2, 5.3,
    5.6, a shared-encoder table, coverage comparisons and the per-run metrics; and its figures'
    inputs, each encoder fitted once for both. With a ``sweep``, the tables and figures are of
    the runs at its reference point and the sweep section of every run; with a control family at
    two or more speeds, the equal-speed section of the family's runs at every speed. What ``known`` holds is
    taken from there (evaluation/stages.py computed it), so the report is the same either way."""
    scope = _scope(runs, checkpoints, joint_lower, joint_upper, sweep, known)
    return ExperimentEvaluation(_report(scope), _figure_inputs(scope), scope.memo.computed)


def experiment_report(
    runs: Sequence[RunData],
    checkpoints: Iterable[int],
    joint_lower: np.ndarray | None = None,
    joint_upper: np.ndarray | None = None,
    sweep: SweepSpec | None = None,
    known: Known | None = None,
) -> Report:
    """The report of evaluate_experiment, without the figures' inputs."""
    return _report(_scope(runs, checkpoints, joint_lower, joint_upper, sweep, known))


def experiment_figures(
    runs: Sequence[RunData],
    checkpoints: Iterable[int],
    joint_lower: np.ndarray | None = None,
    joint_upper: np.ndarray | None = None,
    sweep: SweepSpec | None = None,
    known: Known | None = None,
) -> FigureInputs:
    """The figures' inputs of evaluate_experiment, without the report: they need only what each
    run's own stages compute (its coverage, its entries under its own or its own data's encoders)."""
    return _figure_inputs(_scope(runs, checkpoints, joint_lower, joint_upper, sweep, known))
