"""What the report's figures show beyond the tables' data: the codes of Fig. 5.1 and the window of
control steps of Figs. 4.1 and 4.2 (``FigureInputs`` in evaluation/report.py carries them).

* Fig. 5.1: compressed dimension 1 of the autoencoder variant's data (its run of the lowest
  seed) under its own autoencoder after ``FIRST_DIMENSION_EPISODES`` episodes, or after the
  report's last checkpoint where that comes earlier (the figure never shows more data than the
  report).
* Figs. 4.1 and 4.2: the first ``WINDOW_STEPS`` decision steps of episode 0 of one run, at
  control-step resolution, as stored: the actions chosen, the measured positions and
  velocities and the commanded (blended, Eq. 4.1) velocities, for the joint whose action
  changes most over the window.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from engine.config import N_JOINTS
from engine.records import CMD, DQ, Q
from evaluation.data import RunData
from evaluation.fitted_encoders import own_encoder

FIRST_DIMENSION_EPISODES = 50  # Fig. 5.1: "after 50 episodes"
WINDOW_STEPS = 3  # Figs. 4.1 and 4.2 blend three actions in


@dataclass(frozen=True)
class DimensionCodes:
    """Fig. 5.1: one compressed dimension of a run's data[:episodes] under the run's own encoder."""

    run_id: str
    seed: int
    episodes: int
    dimension: int  # 0-based
    codes: np.ndarray  # (n,)
    bandwidth: float


@dataclass(frozen=True)
class ControlWindow:
    """Figs. 4.1 and 4.2: the first decision steps of a run's episode 0, as stored.

    ``actions`` (steps, 7) are the actions chosen at each decision step; ``position``,
    ``velocity`` (measured) and ``commanded`` (Eq. 4.1) are (steps * steps_per_decision, 7),
    one row per control step, in time order; ``start`` is the state (q, dq) at the first
    decision step. ``joint`` (0-based) is the one the figures show."""

    run_id: str
    variant: str
    seed: int
    joint: int
    control_step_s: float
    steps_per_decision: int
    start: np.ndarray
    actions: np.ndarray
    position: np.ndarray
    velocity: np.ndarray
    commanded: np.ndarray

    @property
    def steps(self) -> int:
        return len(self.actions)


def first_dimension_codes(first_runs: dict[str, RunData], checkpoints: list[int]) -> DimensionCodes | None:
    """Fig. 5.1's codes from the autoencoder run among ``first_runs``; None without one."""
    run = first_runs.get("autoencoder")
    if run is None or not run.autoencoder_states:
        return None
    episodes = min(FIRST_DIMENSION_EPISODES, max(checkpoints))
    encoder = own_encoder(run, episodes)
    assert encoder is not None  # an autoencoder run has its own encoder
    codes = encoder.encode(run.data(episodes))[:, 0]
    return DimensionCodes(run.run_id, run.seed, episodes, 0, codes, run.config.kde_bandwidth)


def window_run(first_runs: dict[str, RunData]) -> RunData | None:
    """The run Figs. 4.1 and 4.2 show: the first of ``first_runs`` (variant order, lowest seed)."""
    return next(iter(first_runs.values()), None)


def control_window(run: RunData, control_steps: pa.Table, steps: int = WINDOW_STEPS) -> ControlWindow | None:
    """The window of Figs. 4.1 and 4.2 from the run's stored control steps (the columns of
    ``engine.records.CONTROL_SCHEMA``; rows of other episodes and steps are ignored, any order);
    None when episode 0 of the run has no stored control step."""
    steps = min(steps, run.rows(1))
    per = run.config.control_steps_per_decision
    table = control_steps.filter(
        pc.and_(pc.equal(control_steps["episode"], 0), pc.less(control_steps["step"], steps))
    ).sort_by([("step", "ascending"), ("control_step", "ascending")])
    if steps == 0 or table.num_rows != steps * per:
        return None

    def block(names: list[str]) -> np.ndarray:
        return np.column_stack([table.column(c).to_numpy() for c in names])

    actions = run.pairs[:steps, 2 * N_JOINTS :]
    start = run.pairs[0, : 2 * N_JOINTS]
    # The joint whose velocity target changes most: from the resting start to a_0, then a_t to a_t+1.
    changes = np.abs(actions[0] - start[N_JOINTS:]) + np.abs(np.diff(actions, axis=0)).sum(axis=0)
    return ControlWindow(
        run_id=run.run_id,
        variant=run.variant,
        seed=run.seed,
        joint=int(np.argmax(changes)),
        control_step_s=run.config.control_step_s,
        steps_per_decision=per,
        start=start.copy(),
        actions=actions.copy(),
        position=block(Q),
        velocity=block(DQ),
        commanded=block(CMD),
    )
