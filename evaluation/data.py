"""What the evaluation reads: the arrays of one run (``RunData``), built from the Arrow tables of
``engine.records``, and the checks on checkpoints and on the runs of one experiment.

A *checkpoint* c is a count of episodes, the thesis' "after 50, 100, 150, 200 episodes": it
means the data of episodes 0..c-1 of a run.
"""

from __future__ import annotations

import pickle
from collections.abc import Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import pyarrow as pa

from engine.config import JOINT_LIMITS_DEG, N_JOINTS, PAIR_DIM, ExperimentConfig
from engine.records import CMD, EE, PAIR_COLUMNS
from engine.variants import VARIANTS

COMPATIBLE_FIELDS = ("latent_dim", "standardize", "kde_bandwidth")  # what the runs of one report must share


class PickledStates(Mapping[int, dict]):
    """Episode -> the autoencoder state stored with it (the ``["encoder"]`` entry of the pickled
    strategy checkpoint), unpickled when first asked for: an evaluation reads the states of a few
    checkpoints of a run's hundreds, and a stage's argument crosses to a worker as the bytes."""

    def __init__(self, blobs: Mapping[int, bytes]) -> None:
        self._blobs = {int(e): blob for e, blob in blobs.items()}
        self._loaded: dict[int, dict] = {}

    def __getitem__(self, episode: int) -> dict:
        if episode not in self._loaded:
            self._loaded[episode] = pickle.loads(self._blobs[episode])["encoder"]
        return self._loaded[episode]

    def __iter__(self) -> Iterator[int]:
        return iter(self._blobs)

    def __len__(self) -> int:
        return len(self._blobs)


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
    autoencoder_states: Mapping[int, dict] | None = None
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
    pairs: pa.Table,
    control_steps: pa.Table | None = None,
    checkpoints: dict[int, bytes] | None = None,
    train_losses: dict[int, list[float]] | None = None,
) -> RunData:
    """A RunData from Arrow tables with the ``engine.records`` columns (any row order).

    ``checkpoints``: episode -> the pickled strategy checkpoint stored with it; for autoencoder
    runs its ``["encoder"]`` entry becomes ``autoencoder_states``. Pickles are only loaded from
    the project's own store.
    """

    def column(table: pa.Table, name: str) -> np.ndarray:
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
    states = PickledStates(checkpoints) if variant == "autoencoder" and checkpoints else None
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


def check_run_checkpoints(run: RunData, checkpoints: Iterable[int]) -> list[int]:
    """check_checkpoints against the run's episodes, the error naming the run."""
    try:
        return check_checkpoints(checkpoints, run.episodes_available)
    except ValueError as exc:
        raise ValueError(f"run {run.run_id}: {exc}") from None


def check_runs_checkpoints(runs: Sequence[RunData], checkpoints: Iterable[int]) -> list[int]:
    """check_run_checkpoints for every run: checkpoints all of them reach."""
    checkpoints = list(checkpoints)
    if not runs:
        raise ValueError("no runs")
    for run in runs:
        cps = check_run_checkpoints(run, checkpoints)
    return cps


def check_compatible(runs: Sequence[RunData]) -> None:
    """ValueError unless the runs agree on COMPATIBLE_FIELDS (they are encoded and compared together)."""
    first = runs[0].config
    for run in runs[1:]:
        for f in COMPATIBLE_FIELDS:
            if getattr(run.config, f) != getattr(first, f):
                raise ValueError(
                    f"runs {runs[0].run_id} and {run.run_id} differ in {f}: "
                    f"the runs of one experiment must agree on {COMPATIBLE_FIELDS}"
                )


def run_order(run: RunData) -> tuple:
    """Sort key of runs: variant (VARIANTS order), seed, id."""
    return (VARIANTS.index(run.variant), run.seed, run.run_id)


def runs_by_variant(runs: Sequence[RunData]) -> dict[str, dict[int, RunData]]:
    """variant -> seed -> run, variants in VARIANTS order; ValueError on duplicate ids or (variant, seed)."""
    if not runs:
        raise ValueError("an experiment report needs at least one run")
    ids = [r.run_id for r in runs]
    if len(set(ids)) != len(ids):
        raise ValueError("run ids must be unique")
    by: dict[str, dict[int, RunData]] = {}
    for run in sorted(runs, key=run_order):
        seeds = by.setdefault(run.variant, {})
        if run.seed in seeds:
            raise ValueError(
                f"runs {seeds[run.seed].run_id} and {run.run_id}: two {run.variant} runs with seed {run.seed}"
            )
        seeds[run.seed] = run
    return {v: by[v] for v in VARIANTS if v in by}


def first_runs(runs: Sequence[RunData]) -> dict[str, RunData]:
    """One run per variant: the lowest seed."""
    return {v: seeds[min(seeds)] for v, seeds in runs_by_variant(runs).items()}


def default_joint_limits() -> tuple[np.ndarray, np.ndarray]:
    """Table A.7's limits (equal to those of PyBullet's kuka_iiwa/model.urdf, KukaEnv.lower/upper)."""
    upper = np.radians(np.array(JOINT_LIMITS_DEG))
    return -upper, upper
