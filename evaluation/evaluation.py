"""Evaluation of an experiment (thesis chapter 5): Tables 5.2, 5.3, 5.6 and coverage measures.

Pure functions over the arrays of finished runs: nothing here reads a database or serves HTTP.
A *checkpoint* c is a count of episodes, the thesis' "after 50, 100, 150, 200 episodes": it
means the data of episodes 0..c-1 of a run.

Choices where the thesis is silent (also in ``CHOICES``, which every report carries):

* Own encoder after c episodes (what the run itself had): pca runs -> a PCA fitted on the last
  L = ``pca_window_episodes`` episodes of data[:c] (Algorithm 4, line 7, as the strategy does);
  autoencoder runs -> the weights stored with episode c-1's checkpoint. Other variants have none.
* Fitted encoder (for data without an own encoder of that kind, e.g. "Baseline - AE"): a PCA
  fitted on data[:c], or a *fresh* ``AutoencoderEncoder(config, seed=run seed)`` trained once
  for ``config.ae_epochs`` epochs on data[:c]. It has fewer gradient steps than a variant's own
  autoencoder, which was trained for ``ae_epochs`` epochs at every one of its c episode ends.
* Shared encoder: ONE PCA (deterministic, no training budget to argue about) fitted on the
  union of data[:c] of all runs; its value ranges are min..max of all runs' codes in that space,
  so "entropy_shared_range" counts every run on the same fixed 1000 bins.
* Spread criterion: a difference of means is called real when |mean_a - mean_b| > 2 x the
  pooled sample standard deviation of the two groups of seeds; None with fewer than 2 seeds.
* Variance over seeds is the sample variance (ddof=1); with one seed it is None, never 0.
* Smoothness is computed per episode (each episode restarts the arm at rest, so an episode
  boundary is no blending artefact) and the maximum over the episodes is reported.
"""

from __future__ import annotations

import contextlib
import math
import pickle
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from engine.config import JOINT_LIMITS_DEG, N_JOINTS, PAIR_DIM, ExperimentConfig
from engine.density import gaussian_kde_log_density
from engine.encoders import AutoencoderEncoder, PCAEncoder
from engine.variants import (
    ABBREVIATIONS,
    CONTROL_VARIANTS,
    ENCODER_CHOICES,
    ENCODER_KINDS,
    LABELS,
    NOVELTY_VARIANTS,
    TABLE_ORDER,
    VARIANTS,
)
from evaluation.metrics import (
    acceleration_jumps,
    entropy_per_dimension,
    joint_grid_cells,
    knn_entropy,
    mean_kde_density,
    peak_jerk,
    reconstruction_mse,
    workspace_voxels,
)

METRICS_VERSION = "1"  # bump on any change of a definition below or in evaluation.metrics

SHARED_ENCODER_KIND = "pca"
SPREAD_FACTOR = 2.0  # |mean diff| > SPREAD_FACTOR x pooled sd counts as beyond seed-to-seed spread
EXPLORATION_MEASURES: tuple[str, ...] = ("joint_grid_cells", "ee_voxels", "knn_entropy")  # higher = more
COVERAGE_MEASURES: tuple[str, ...] = EXPLORATION_MEASURES + ("mean_abs_action_deg_s", "acceleration_jumps", "peak_jerk")

CHOICES = {
    "checkpoint": "a checkpoint c is a count of episodes: the data of episodes 0..c-1",
    "own_encoder": "pca runs: PCA on the last L = pca_window_episodes episodes of data[:c]; "
    "autoencoder runs: the weights stored with episode c-1; other variants have none",
    "fitted_encoder": "PCA fitted on data[:c], or a fresh autoencoder (seed = run seed) trained once for "
    "config.ae_epochs epochs on data[:c]",
    "shared_encoder": "one PCA fitted on the union of data[:c] of all runs; value ranges = min..max of all "
    "runs' codes in that space (degenerate ranges widened by +-0.5)",
    "variance": "sample variance over seeds (ddof=1); None (not available) with one seed",
    "spread": f"|mean difference| > {SPREAD_FACTOR:g} x pooled sample standard deviation; None with one seed",
    "smoothness": "acceleration_jumps / peak_jerk of the commanded velocity per episode, max over episodes",
    "table_5_3": "encoder columns are the own encoders of the autoencoder / pca runs of the same seed; "
    "without such a run, an encoder of that kind fitted on the data itself (see encoder_source)",
}

_DENSITY_BLOCK = 4_000_000  # queries x points per KDE call: bounds the (queries, points) matrix


# ----------------------------------------------------------------------------- run data


@dataclass
class RunData:
    """What one finished (or partly finished) run produced, as arrays.

    pairs (n, 21), ee (n, 3) and episode (n,) are in (episode, step) order; episodes are
    0..E-1 without gaps. ``autoencoder_states[e]`` is the ``AutoencoderEncoder.state_dict()``
    stored with episode e, ``train_losses[e]`` its per-epoch losses; ``commanded_velocity`` is
    (n * control_steps_per_decision, 7), in the same order.
    """

    run_id: str
    variant: str
    seed: int
    config: ExperimentConfig
    pairs: np.ndarray
    ee: np.ndarray
    episode: np.ndarray
    autoencoder_states: dict[int, dict] | None = None
    train_losses: dict[int, list[float]] | None = None
    commanded_velocity: np.ndarray | None = None

    def __post_init__(self) -> None:
        self.seed = int(self.seed)
        self.pairs = np.asarray(self.pairs, dtype=np.float64).reshape(-1, PAIR_DIM)
        n = self.pairs.shape[0]
        self.ee = np.asarray(self.ee, dtype=np.float64).reshape(-1, 3)
        self.episode = np.asarray(self.episode, dtype=np.int64).ravel()
        if self.variant not in VARIANTS:
            raise ValueError(f"run {self.run_id}: unknown variant {self.variant!r}")
        if self.ee.shape[0] != n or self.episode.shape[0] != n:
            raise ValueError(f"run {self.run_id}: pairs, ee and episode need the same number of rows")
        if n and (self.episode[0] != 0 or np.any(np.diff(self.episode) < 0) or np.any(np.diff(self.episode) > 1)):
            raise ValueError(f"run {self.run_id}: episodes must be 0..E-1 in order, without gaps")
        if self.commanded_velocity is not None:
            self.commanded_velocity = np.asarray(self.commanded_velocity, dtype=np.float64).reshape(-1, N_JOINTS)
            expected = n * self.config.control_steps_per_decision
            if self.commanded_velocity.shape[0] != expected:
                raise ValueError(
                    f"run {self.run_id}: commanded_velocity has {self.commanded_velocity.shape[0]} rows, "
                    f"expected {expected} (pairs x control_steps_per_decision)"
                )

    @property
    def episodes_available(self) -> int:
        return int(self.episode[-1]) + 1 if self.episode.size else 0

    def rows(self, c: int) -> int:
        """Number of rows of episodes 0..c-1."""
        return int(np.searchsorted(self.episode, c, side="left"))

    def data(self, c: int) -> np.ndarray:
        """data[:c]: the pairs of episodes 0..c-1."""
        return self.pairs[: self.rows(c)]


def run_data_from_tables(
    run_id: str,
    variant: str,
    config: ExperimentConfig,
    pairs: Any,
    control_steps: Any = None,
    checkpoints: dict[int, bytes] | None = None,
    train_losses: dict[int, list[float]] | None = None,
) -> RunData:
    """A RunData from Arrow tables with the ``engine.records`` columns (any row order).

    ``checkpoints``: episode -> the pickled strategy checkpoint stored with it; for autoencoder
    runs its ``["encoder"]`` entry becomes ``autoencoder_states``. Pickles are only loaded from
    the project's own store.
    """
    from engine.records import CMD, EE, PAIR_COLUMNS

    def column(table: Any, name: str) -> np.ndarray:
        return np.asarray(table.column(name).to_numpy(zero_copy_only=False))

    order = np.lexsort((column(pairs, "step"), column(pairs, "episode"))) if pairs.num_rows else np.arange(0)
    matrix = np.column_stack([column(pairs, c) for c in PAIR_COLUMNS]) if pairs.num_rows else np.empty((0, PAIR_DIM))
    ee = np.column_stack([column(pairs, c) for c in EE]) if pairs.num_rows else np.empty((0, 3))
    episode = column(pairs, "episode")[order] if pairs.num_rows else np.empty(0, np.int64)
    commanded = None
    if control_steps is not None and control_steps.num_rows:
        corder = np.lexsort(
            (column(control_steps, "control_step"), column(control_steps, "step"), column(control_steps, "episode"))
        )
        commanded = np.column_stack([column(control_steps, c) for c in CMD])[corder]
    states = None
    if variant == "autoencoder" and checkpoints:
        states = {int(e): pickle.loads(blob)["encoder"] for e, blob in checkpoints.items()}
    return RunData(
        run_id=run_id,
        variant=variant,
        seed=int(config.seed),
        config=config,
        pairs=matrix[order],
        ee=ee[order],
        episode=episode,
        autoencoder_states=states,
        train_losses=dict(train_losses) if train_losses else None,
        commanded_velocity=commanded,
    )


def run_data_from_results(run_id: str, variant: str, config: ExperimentConfig, results: Iterable[Any]) -> RunData:
    """A RunData from the ``EpisodeResult``s of ``engine.runner.run_job``."""
    import pyarrow as pa

    results = list(results)
    if not results:
        raise ValueError(f"run {run_id}: no episodes")
    return run_data_from_tables(
        run_id,
        variant,
        config,
        pa.concat_tables([r.pairs for r in results]),
        pa.concat_tables([r.control_steps for r in results]),
        {r.episode: r.checkpoint for r in results},
        {r.episode: list(r.train_losses) for r in results if r.train_losses},
    )


def check_checkpoints(checkpoints: Iterable[int], episodes_available: int) -> list[int]:
    """The checkpoints sorted and deduplicated; ValueError naming the first bad one."""
    out = []
    for c in checkpoints:
        if isinstance(c, bool) or not isinstance(c, (int, np.integer)):
            raise ValueError(f"checkpoint {c!r} is not an integer count of episodes")
        if c < 1:
            raise ValueError(f"checkpoint {c} must be at least 1 (a count of episodes)")
        if c > episodes_available:
            raise ValueError(f"checkpoint {c} is beyond the {episodes_available} episodes available")
        out.append(int(c))
    if not out:
        raise ValueError("no checkpoints given")
    return sorted(set(out))


def _check_run_checkpoints(run: RunData, checkpoints: Iterable[int]) -> list[int]:
    try:
        return check_checkpoints(checkpoints, run.episodes_available)
    except ValueError as exc:
        raise ValueError(f"run {run.run_id}: {exc}") from None


def default_joint_limits() -> tuple[np.ndarray, np.ndarray]:
    """Table A.7's limits (equal to those of PyBullet's kuka_iiwa/model.urdf, KukaEnv.lower/upper)."""
    upper = np.radians(np.array(JOINT_LIMITS_DEG))
    return -upper, upper


# ----------------------------------------------------------------------------- encoders

Encoder = PCAEncoder | AutoencoderEncoder


@contextlib.contextmanager
def _one_torch_thread() -> Iterator[None]:
    # As the runner: one intra-op thread, so a fitted autoencoder is the same process after process.
    import torch

    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(previous)


def fit_encoder(kind: str, pairs: np.ndarray, config: ExperimentConfig, seed: int) -> Encoder:
    """A PCA (Table A.5) fitted on ``pairs``, or a fresh autoencoder (Tables A.3, A.4) trained on them
    once for ``config.ae_epochs`` epochs (initialisation and shuffling from ``seed``)."""
    pairs = np.asarray(pairs, dtype=np.float64)
    if len(pairs) <= config.latent_dim:
        raise ValueError(
            f"fitting a {kind} encoder needs more than latent_dim={config.latent_dim} pairs, got {len(pairs)}"
        )
    if kind == "pca":
        encoder: Encoder = PCAEncoder(config)
        encoder.fit(pairs)
    elif kind == "autoencoder":
        encoder = AutoencoderEncoder(config, seed=int(seed))
        with _one_torch_thread():
            encoder.train(pairs, seed=int(seed))
    else:
        raise ValueError(f"unknown encoder kind {kind!r}; known: {', '.join(ENCODER_KINDS)}")
    return encoder


def own_encoder(run: RunData, c: int) -> Encoder | None:
    """The encoder the run itself had after c episodes; None for variants without one."""
    _check_run_checkpoints(run, [c])
    if run.variant == "pca":
        window = run.pairs[run.rows(max(0, c - run.config.pca_window_episodes)) : run.rows(c)]
        return fit_encoder("pca", window, run.config, seed=0)  # Algorithm 4, line 7: last L episodes
    if run.variant == "autoencoder":
        state = (run.autoencoder_states or {}).get(c - 1)
        if state is None:
            raise ValueError(f"run {run.run_id}: no autoencoder state stored with episode {c - 1} (checkpoint {c})")
        encoder = AutoencoderEncoder(run.config, seed=0)
        encoder.load_state_dict(state)
        return encoder
    return None


# ----------------------------------------------------------------------------- metrics


def _mean_density(codes: np.ndarray, bandwidth: float) -> float:
    """mean_kde_density(codes, bandwidth), the queries taken a block at a time (bounded memory)."""
    codes = np.asarray(codes, dtype=np.float64)
    n = codes.shape[0]
    if n * n <= _DENSITY_BLOCK:
        return mean_kde_density(codes, bandwidth)
    block = max(1, _DENSITY_BLOCK // n)
    log_density = np.concatenate(
        [gaussian_kde_log_density(codes[i : i + block], codes, bandwidth) for i in range(0, n, block)]
    )
    return float(np.mean(np.exp(log_density)))


def code_metrics(
    codes: np.ndarray,
    reconstruction_mse_value: float | None,
    bandwidth: float,
    value_ranges: np.ndarray | None = None,
) -> dict[str, Any]:
    """Entropy per dimension (Eq. 5.1; own min..max bins, and fixed ``value_ranges`` bins if given),
    mean KDE density of the codes under themselves (Eq. 5.2), and the given MSE (Eq. 5.3)."""
    codes = np.asarray(codes, dtype=np.float64)
    return {
        "entropy": entropy_per_dimension(codes).tolist(),
        "entropy_shared_range": None
        if value_ranges is None
        else entropy_per_dimension(codes, value_ranges=value_ranges).tolist(),
        "mean_density": _mean_density(codes, bandwidth),
        "reconstruction_mse": None if reconstruction_mse_value is None else float(reconstruction_mse_value),
    }


def encoded_metrics(
    encoder: Encoder, pairs: np.ndarray, bandwidth: float, value_ranges: np.ndarray | None = None
) -> dict[str, Any]:
    """code_metrics of ``pairs`` under ``encoder``, with its reconstruction MSE on them (Eq. 5.3)."""
    mse = reconstruction_mse(pairs, encoder.reconstruct(pairs))
    return code_metrics(encoder.encode(pairs), mse, bandwidth, value_ranges)


def _smoothness(run: RunData, c: int) -> dict[str, float] | None:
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
    return {"acceleration_jumps": float(max(jumps)), "peak_jerk": float(max(jerks))}


def coverage_metrics(
    run: RunData, c: int, joint_lower: np.ndarray | None = None, joint_upper: np.ndarray | None = None
) -> dict[str, Any]:
    """Encoder-independent coverage of data[:c]: occupied 4-per-joint grid cells of the joint-limit
    box, occupied 5 cm end-effector voxels, k-NN entropy (nats) of the standardised 21-D pairs
    (None with too few distinct pairs), mean |a| in deg/s, and smoothness (None without the
    commanded velocity)."""
    _check_run_checkpoints(run, [c])
    if joint_lower is None or joint_upper is None:
        joint_lower, joint_upper = default_joint_limits()
    k = run.rows(c)
    pairs = run.pairs[:k]
    try:
        knn = knn_entropy(pairs)
    except ValueError:
        knn = None
    return {
        "n_pairs": int(k),
        "joint_grid_cells": joint_grid_cells(pairs[:, :N_JOINTS], joint_lower, joint_upper),
        "ee_voxels": workspace_voxels(run.ee[:k]),
        "knn_entropy": knn,
        "mean_abs_action_deg_s": float(np.degrees(np.mean(np.abs(pairs[:, 2 * N_JOINTS :])))),
        "smoothness": _smoothness(run, c),
    }


# ----------------------------------------------------------------------------- shared encoder

SharedEncoders = dict[int, tuple[PCAEncoder, np.ndarray]]  # checkpoint -> (encoder, value ranges (d, 2))


def _run_order(run: RunData) -> tuple:
    return (VARIANTS.index(run.variant), run.seed, run.run_id)


def _check_compatible(runs: Sequence[RunData]) -> None:
    fields = ("latent_dim", "standardize", "kde_bandwidth")
    first = runs[0].config
    for run in runs[1:]:
        for f in fields:
            if getattr(run.config, f) != getattr(first, f):
                raise ValueError(
                    f"runs {runs[0].run_id} and {run.run_id} differ in {f}: "
                    f"the runs of one experiment must agree on {fields}"
                )


def fit_shared(runs: Sequence[RunData], c: int) -> tuple[PCAEncoder, np.ndarray]:
    """ONE PCA on the union of data[:c] of all runs, and the (d, 2) min..max of all runs' codes."""
    if not runs:
        raise ValueError("no runs")
    _check_compatible(runs)
    for run in runs:
        _check_run_checkpoints(run, [c])
    ordered = sorted(runs, key=_run_order)
    encoder = fit_encoder(SHARED_ENCODER_KIND, np.concatenate([r.data(c) for r in ordered]), ordered[0].config, seed=0)
    codes = np.concatenate([encoder.encode(r.data(c)) for r in ordered])
    lo, hi = codes.min(axis=0), codes.max(axis=0)
    degenerate = ~(hi > lo)
    lo, hi = np.where(degenerate, lo - 0.5, lo), np.where(degenerate, hi + 0.5, hi)
    return encoder, np.column_stack([lo, hi])


def fit_shared_encoders(runs: Sequence[RunData], checkpoints: Iterable[int]) -> SharedEncoders:
    """fit_shared at every checkpoint: fit once per experiment, pass to run_metrics."""
    return {c: fit_shared(runs, c) for c in sorted(set(int(c) for c in checkpoints))}


# ----------------------------------------------------------------------------- per-run metrics


class _Cache:
    """Encoders and metrics of one evaluation, each computed once."""

    def __init__(self, joint_lower: np.ndarray | None, joint_upper: np.ndarray | None) -> None:
        if joint_lower is None or joint_upper is None:
            joint_lower, joint_upper = default_joint_limits()
        self.lower, self.upper = np.asarray(joint_lower, float), np.asarray(joint_upper, float)
        self._encoders: dict[tuple, Encoder | None] = {}
        self._coverage: dict[tuple, dict] = {}
        self._entries: dict[tuple, dict] = {}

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

    def coverage(self, run: RunData, c: int) -> dict:
        key = (run.run_id, c)
        if key not in self._coverage:
            self._coverage[key] = coverage_metrics(run, c, self.lower, self.upper)
        return self._coverage[key]

    def entry(
        self,
        run: RunData,
        c: int,
        encoder: str,
        encoder_run: RunData | None = None,
        shared: SharedEncoders | None = None,
    ) -> dict:
        """One per-checkpoint metric dict of ``run`` under an encoder:
        "own" (the run's own), "pca"/"autoencoder" (fitted on the run's data[:c]),
        "cross" (the own encoder of ``encoder_run``), "shared" (``shared[c]``)."""
        key = (run.run_id, c, encoder, encoder_run.run_id if encoder_run is not None else None)
        if key in self._entries:
            return self._entries[key]
        value_ranges = None
        if encoder == "own":
            enc = self.own(run, c)
            if enc is None:
                raise ValueError(
                    f"run {run.run_id}: variant {run.variant!r} has no own encoder "
                    f"(only {', '.join(NOVELTY_VARIANTS)} do); use 'pca', 'autoencoder' or 'shared'"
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
        entry = {
            "run_id": run.run_id,
            "variant": run.variant,
            "seed": run.seed,
            "checkpoint": c,
            "episodes": c,
            "encoder": encoder,
            "encoder_kind": kind,
            "encoder_run": owner,
            "encoder_source": source,
            **encoded_metrics(enc, run.data(c), run.config.kde_bandwidth, value_ranges),
            **self.coverage(run, c),
        }
        self._entries[key] = entry
        return entry


def run_metrics(
    run: RunData,
    checkpoints: Iterable[int],
    encoder: str = "own",
    shared: SharedEncoders | None = None,
    joint_lower: np.ndarray | None = None,
    joint_upper: np.ndarray | None = None,
) -> list[dict]:
    """One metric dict per checkpoint: header, code metrics of data[:c] under the chosen encoder
    ("own" -- ValueError for variants without one; "pca"/"autoencoder" fitted on data[:c];
    "shared" -- ``shared[c]`` from fit_shared_encoders), and the coverage metrics."""
    if encoder not in ENCODER_CHOICES:
        raise ValueError(f"unknown encoder {encoder!r}; known: {', '.join(ENCODER_CHOICES)}")
    cache = _Cache(joint_lower, joint_upper)
    return [cache.entry(run, c, encoder, shared=shared) for c in _check_run_checkpoints(run, checkpoints)]


# ----------------------------------------------------------------------------- statistics


def _to_list(x: Any) -> Any:
    return x.tolist() if isinstance(x, np.ndarray) else float(x)


def seed_stat(values: Sequence[Any], run_ids: Sequence[str] | None = None) -> dict[str, Any]:
    """Mean and sample variance (ddof=1) over seeds of scalars or equal-length vectors.

    None values (a metric not available for a run) are left out; variance is None with fewer
    than two values ("not available", never 0).
    """
    run_ids = list(run_ids) if run_ids is not None else [None] * len(values)
    kept = [(v, r) for v, r in zip(values, run_ids, strict=False) if v is not None]
    out: dict[str, Any] = {"n": len(kept), "values": [v for v, _ in kept], "run_ids": [r for _, r in kept]}
    if not kept:
        return {"mean": None, "variance": None, **out}
    arr = np.asarray([v for v, _ in kept], dtype=np.float64)
    mean = _to_list(arr.mean(axis=0))
    variance = _to_list(arr.var(axis=0, ddof=1)) if len(kept) >= 2 else None
    return {"mean": mean, "variance": variance, **out}


def compare(a: dict[str, Any], b: dict[str, Any]) -> dict[str, Any]:
    """Difference of two scalar seed stats (a - b), the spread (SPREAD_FACTOR x pooled sample
    standard deviation), whether |difference| exceeds it, and a verdict: "higher" / "lower" (beyond
    the spread), "within spread", or None when the spread is not available (fewer than 2 seeds)."""
    if a["mean"] is None or b["mean"] is None:
        return {"difference": None, "spread": None, "exceeds_spread": None, "verdict": None}
    difference = float(a["mean"] - b["mean"])
    if a["variance"] is None or b["variance"] is None:
        return {"difference": difference, "spread": None, "exceeds_spread": None, "verdict": None}
    na, nb = a["n"], b["n"]
    pooled = ((na - 1) * a["variance"] + (nb - 1) * b["variance"]) / (na + nb - 2)
    spread = SPREAD_FACTOR * math.sqrt(pooled)
    exceeds = bool(abs(difference) > spread)
    verdict = ("higher" if difference > 0 else "lower") if exceeds else "within spread"
    return {"difference": difference, "spread": spread, "exceeds_spread": exceeds, "verdict": verdict}


# ----------------------------------------------------------------------------- experiment report


def runs_by_variant(runs: Sequence[RunData]) -> dict[str, dict[int, RunData]]:
    """variant -> seed -> run, variants in VARIANTS order; ValueError on duplicate ids or (variant, seed)."""
    if not runs:
        raise ValueError("an experiment report needs at least one run")
    ids = [r.run_id for r in runs]
    if len(set(ids)) != len(ids):
        raise ValueError("run ids must be unique")
    by: dict[str, dict[int, RunData]] = {}
    for run in sorted(runs, key=_run_order):
        seeds = by.setdefault(run.variant, {})
        if run.seed in seeds:
            raise ValueError(
                f"runs {seeds[run.seed].run_id} and {run.run_id}: two {run.variant} runs with seed {run.seed}"
            )
        seeds[run.seed] = run
    return {v: by[v] for v in VARIANTS if v in by}


def table_5_2_columns(variants: Iterable[str]) -> list[dict[str, str]]:
    """Table 5.2's columns for the variants present: novelty data on its own encoder, every other
    variant's data on a fitted autoencoder ("<X> - AE") and a fitted PCA ("<X> - PCA")."""
    present = set(variants)
    columns = [
        {"key": v, "label": LABELS[v], "data": v, "encoder": "own"} for v in ("autoencoder", "pca") if v in present
    ]
    for v in VARIANTS:
        if v in present and v not in NOVELTY_VARIANTS:
            for kind in ENCODER_KINDS:
                columns.append(
                    {
                        "key": f"{v}_{ABBREVIATIONS[kind].lower()}",
                        "label": f"{LABELS[v]} - {ABBREVIATIONS[kind]}",
                        "data": v,
                        "encoder": kind,
                    }
                )
    return columns


def _cross_entry(cache: _Cache, by: dict[str, dict[int, RunData]], run: RunData, kind: str, c: int) -> dict:
    """Table 5.3 cell entry: ``run``'s data under the own ``kind`` encoder of the same seed's run."""
    owner = by.get(kind, {}).get(run.seed)
    if owner is None:
        return cache.entry(run, c, kind)  # fitted on the data itself
    if owner is run:
        return cache.entry(run, c, "own")
    return cache.entry(run, c, "cross", encoder_run=owner)


def _summary_source(entries: Sequence[dict]) -> str:
    sources = []
    for e in entries:
        s = (
            "own"
            if e["encoder"] == "own"
            else (
                "fitted on the data itself"
                if e["encoder"] in ENCODER_KINDS
                else f"own encoder of the {e['encoder_kind']} run of the same seed"
            )
        )
        if s not in sources:
            sources.append(s)
    return "; ".join(sources)


def column_codes(runs: Sequence[RunData], c: int, seed: int | None = None) -> list[dict[str, Any]]:
    """For every Table 5.2 column, the codes (n, d) of data[:c] of that column's run of ``seed``
    (default: the lowest seed of the variant) under the column's encoder (for Fig. 5.5)."""
    by = runs_by_variant(runs)
    cache = _Cache(None, None)
    out = []
    for col in table_5_2_columns(by):
        seeds = by[col["data"]]
        run = seeds.get(seed) if seed is not None else seeds[min(seeds)]
        if run is None:
            continue
        _check_run_checkpoints(run, [c])
        enc = cache.own(run, c) if col["encoder"] == "own" else cache.fitted(run, col["encoder"], c)
        out.append(
            {
                **col,
                "run_id": run.run_id,
                "seed": run.seed,
                "codes": enc.encode(run.data(c)),
                "bandwidth": run.config.kde_bandwidth,
            }
        )
    return out


def experiment_report(
    runs: Sequence[RunData],
    checkpoints: Iterable[int],
    joint_lower: np.ndarray | None = None,
    joint_upper: np.ndarray | None = None,
) -> dict[str, Any]:
    """The JSON-serialisable report of one experiment (all runs, all variants present, any seeds):
    Tables 5.2, 5.3, 5.6, a shared-encoder table, coverage comparisons and the per-run metrics."""
    by = runs_by_variant(runs)
    checkpoints = list(checkpoints)
    cps: list[int] = []
    for run in runs:
        cps = _check_run_checkpoints(run, checkpoints)
    _check_compatible(list(runs))
    cache = _Cache(joint_lower, joint_upper)
    shared = fit_shared_encoders(runs, cps)
    variants = list(by)
    table_variants = [v for v in TABLE_ORDER if v in by]  # the thesis' column order: AE, PCA, BL (+ controls)
    runs_in = {v: [by[v][s] for s in sorted(by[v])] for v in variants}

    def stat(entries: Sequence[dict], metric: str) -> dict[str, Any]:
        return seed_stat([e[metric] for e in entries], [e["run_id"] for e in entries])

    # Table 5.2: entropy per compressed dimension (Eq. 5.1).
    columns_52 = table_5_2_columns(variants)
    rows_52 = []
    for c in cps:
        cells = {}
        for col in columns_52:
            entries = [cache.entry(r, c, col["encoder"]) for r in runs_in[col["data"]]]
            cells[col["key"]] = stat(entries, "entropy")
        rows_52.append({"checkpoint": c, "cells": cells})

    # Table 5.3: mean density (Eq. 5.2), every variant's data under every encoder kind.
    rows_53 = []
    for c in cps:
        cells = []
        for kind in ENCODER_KINDS:
            for v in table_variants:
                entries = [_cross_entry(cache, by, r, kind, c) for r in runs_in[v]]
                cells.append(
                    {
                        "data": v,
                        "encoder": kind,
                        "label": f"{ABBREVIATIONS[v]} on {ABBREVIATIONS[kind]}",
                        "encoder_source": _summary_source(entries),
                        "encoder_runs": [e["encoder_run"] for e in entries],
                        **stat(entries, "mean_density"),
                    }
                )
        rows_53.append({"checkpoint": c, "cells": cells})

    # Table 5.6: reconstruction MSE (Eq. 5.3) of each novelty variant's own encoder on its own data.
    columns_56 = [{"key": v, "label": LABELS[v]} for v in ("autoencoder", "pca") if v in by]
    rows_56 = [
        {
            "checkpoint": c,
            "cells": {
                col["key"]: stat([cache.entry(r, c, "own") for r in runs_in[col["key"]]], "reconstruction_mse")
                for col in columns_56
            },
        }
        for c in cps
    ]

    # The shared encoder: every run on one PCA and fixed bins.
    rows_shared = []
    for c in cps:
        cells = {}
        for v in variants:
            entries = [cache.entry(r, c, "shared", shared=shared) for r in runs_in[v]]
            cells[v] = {
                m: stat(entries, m) for m in ("entropy_shared_range", "entropy", "mean_density", "reconstruction_mse")
            }
        rows_shared.append({"checkpoint": c, "value_ranges": shared[c][1].tolist(), "cells": cells})

    # Coverage: encoder-independent measures, best variant, comparisons against spread.
    rows_cov = []
    for c in cps:
        per_variant = {}
        for v in variants:
            covs = [cache.coverage(r, c) for r in runs_in[v]]
            ids = [r.run_id for r in runs_in[v]]
            flat = [
                {
                    **{m: cv[m] for m in COVERAGE_MEASURES[:4]},
                    **{m: (cv["smoothness"] or {}).get(m) for m in COVERAGE_MEASURES[4:]},
                }
                for cv in covs
            ]
            per_variant[v] = {m: seed_stat([f[m] for f in flat], ids) for m in COVERAGE_MEASURES}
        best = {}
        for m in EXPLORATION_MEASURES:
            means = {v: per_variant[v][m]["mean"] for v in variants if per_variant[v][m]["mean"] is not None}
            top = max(means.values()) if means else None
            best[m] = [v for v, x in means.items() if x == top]
        vs_baseline = {}
        if "baseline" in by:
            for v in variants:
                if v != "baseline":
                    vs_baseline[v] = {
                        m: compare(per_variant[v][m], per_variant["baseline"][m]) for m in COVERAGE_MEASURES
                    }
        vs_controls: dict[str, dict] = {}
        for v in (x for x in NOVELTY_VARIANTS if x in by):
            for ctrl in (x for x in CONTROL_VARIANTS if x in by):
                measures = {m: compare(per_variant[v][m], per_variant[ctrl][m]) for m in EXPLORATION_MEASURES}
                vs_controls.setdefault(v, {})[ctrl] = {
                    "measures": measures,
                    "mean_abs_action_deg_s": {
                        "variant": per_variant[v]["mean_abs_action_deg_s"]["mean"],
                        "control": per_variant[ctrl]["mean_abs_action_deg_s"]["mean"],
                    },
                }
        rows_cov.append(
            {
                "checkpoint": c,
                "variants": per_variant,
                "best": best,
                "vs_baseline": vs_baseline,
                "vs_controls": vs_controls,
            }
        )

    per_run: dict[str, list[dict]] = {r.run_id: [] for r in sorted(runs, key=_run_order)}
    for (run_id, *_), entry in sorted(cache._entries.items(), key=lambda kv: (kv[0][1], str(kv[0][2]), str(kv[0][3]))):
        per_run[run_id].append(entry)

    return {
        "metrics_version": METRICS_VERSION,
        "checkpoints": cps,
        "variants": variants,
        "seeds": {v: sorted(by[v]) for v in variants},
        "run_ids": {v: [r.run_id for r in runs_in[v]] for v in variants},
        "choices": dict(CHOICES),
        "table_5_2": {
            "title": "Entropy per compressed dimension (bits)",
            "equation": "5.1",
            "metric": "entropy",
            "higher_is_better": True,
            "columns": columns_52,
            "rows": rows_52,
        },
        "table_5_3": {
            "title": "Mean density of the compressed representation",
            "equation": "5.2",
            "metric": "mean_density",
            "higher_is_better": False,
            "encoder_kinds": list(ENCODER_KINDS),
            "data_variants": table_variants,
            "rows": rows_53,
        },
        "table_5_6": {
            "title": "Reconstruction MSE of the own encoder",
            "equation": "5.3",
            "metric": "reconstruction_mse",
            "higher_is_better": False,
            "columns": columns_56,
            "rows": rows_56,
        },
        "shared_encoder": {
            "title": "All runs on one shared PCA (fixed bins)",
            "encoder_kind": SHARED_ENCODER_KIND,
            "rows": rows_shared,
        },
        "coverage": {
            "measures": list(COVERAGE_MEASURES),
            "exploration_measures": list(EXPLORATION_MEASURES),
            "spread_factor": SPREAD_FACTOR,
            "rows": rows_cov,
        },
        "runs": per_run,
    }
