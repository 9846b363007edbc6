"""What a run produces, episode by episode: the ``EpisodeResult`` record and the column contract
of its Arrow tables (one row per decision step).

``pairs``: run_id, episode, step, q1..q7, dq1..dq7, a1..a7, ee_x, ee_y, ee_z, then the search's
log density of the chosen pair, its iterations and stop reason.
``control_steps``: the blended trajectory at control-step resolution, for visualisation.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import pyarrow as pa

from engine.config import N_JOINTS

Q = [f"q{i}" for i in range(1, N_JOINTS + 1)]
DQ = [f"dq{i}" for i in range(1, N_JOINTS + 1)]
A = [f"a{i}" for i in range(1, N_JOINTS + 1)]
EE = ["ee_x", "ee_y", "ee_z"]
PAIR_COLUMNS = Q + DQ + A  # the 21-D (state, action) pair, in order
CMD = [f"v{i}" for i in range(1, N_JOINTS + 1)]  # commanded (blended) velocity

# What each column holds, with its unit: the Parquet exports carry it as field metadata
# ("description"), and the API's documentation lists it.
COLUMN_DOCS: dict[str, str] = {
    "run_id": "the run",
    "episode": "episode index, from 0",
    "step": "decision step within the episode, from 0",
    "control_step": "control step within the decision step, from 0",
    "t": "simulated time since the episode's start, s",
    **{q: f"joint {i} position, rad" for i, q in enumerate(Q, 1)},
    **{dq: f"joint {i} velocity, rad/s" for i, dq in enumerate(DQ, 1)},
    **{a: f"joint {i} action (target velocity) chosen at this step, rad/s" for i, a in enumerate(A, 1)},
    **{v: f"joint {i} commanded (blended, Eq. 4.1) velocity, rad/s" for i, v in enumerate(CMD, 1)},
    **{e: f"end-effector {e[-1]} position in the world frame, m" for e in EE},
    "log_density": "the search's log density of the chosen pair's code under the KDE window (novelty variants)",
    "search_iterations": "CMA-ES iterations the search ran",
    "stop_reason": "why the search stopped",
}


def described(reader: pa.RecordBatchReader) -> pa.RecordBatchReader:
    """``reader`` with each known column's COLUMN_DOCS entry as its field's "description"."""
    fields = [
        f.with_metadata({"description": COLUMN_DOCS[f.name]}) if f.name in COLUMN_DOCS else f for f in reader.schema
    ]
    return pa.RecordBatchReader.from_batches(pa.schema(fields, reader.schema.metadata), reader)


PAIRS_SCHEMA = pa.schema(
    [("run_id", pa.string()), ("episode", pa.int32()), ("step", pa.int32())]
    + [(c, pa.float64()) for c in PAIR_COLUMNS + EE]
    + [("log_density", pa.float64()), ("search_iterations", pa.int32()), ("stop_reason", pa.string())]
)
CONTROL_SCHEMA = pa.schema(
    [
        ("run_id", pa.string()),
        ("episode", pa.int32()),
        ("step", pa.int32()),
        ("control_step", pa.int32()),
        ("t", pa.float64()),
    ]
    + [(c, pa.float64()) for c in Q + DQ + CMD]
)


@dataclass(frozen=True)
class EpisodeResult:
    """One finished episode, as ``engine.runner.run_job`` yields it and the catalog stores it whole:
    its pairs and control steps (the schemas above), the strategy's checkpoint after it, the
    autoencoder's training losses of its end."""

    episode: int
    pairs: pa.Table
    control_steps: pa.Table
    checkpoint: bytes
    train_losses: list[float] = field(default_factory=list)
    # seconds: physics, decide, fit, total; and peak_rss_mb, the process's peak resident memory so far
    timings: dict[str, float] = field(default_factory=dict)


def pairs_table(
    run_id: str,
    episode: int,
    states: np.ndarray,
    actions: np.ndarray,
    ee: np.ndarray,
    log_density: np.ndarray,
    iterations: np.ndarray,
    stop_reasons: list[str],
) -> pa.Table:
    n = len(states)
    columns = {
        "run_id": pa.array([run_id] * n, pa.string()),
        "episode": pa.array(np.full(n, episode, np.int32)),
        "step": pa.array(np.arange(n, dtype=np.int32)),
    }
    values = np.hstack([states, actions, ee])
    for j, name in enumerate(PAIR_COLUMNS + EE):
        columns[name] = pa.array(values[:, j])
    columns["log_density"] = pa.array(log_density, mask=np.isnan(log_density))  # null: no search
    columns["search_iterations"] = pa.array(iterations.astype(np.int32))
    columns["stop_reason"] = pa.array(stop_reasons, pa.string())
    return pa.table(columns, schema=PAIRS_SCHEMA)


def control_table(
    run_id: str,
    episode: int,
    t0: float,
    dt: float,
    positions: np.ndarray,
    velocities: np.ndarray,
    commanded: np.ndarray,
) -> pa.Table:
    """positions/velocities/commanded: (steps, control steps, 7)."""
    steps, per = positions.shape[:2]
    n = steps * per
    columns = {
        "run_id": pa.array([run_id] * n, pa.string()),
        "episode": pa.array(np.full(n, episode, np.int32)),
        "step": pa.array(np.repeat(np.arange(steps, dtype=np.int32), per)),
        "control_step": pa.array(np.tile(np.arange(per, dtype=np.int32), steps)),
        "t": pa.array(t0 + dt * (1 + np.arange(n))),  # simulated time at the end of each control step
    }
    for block, names in ((positions, Q), (velocities, DQ), (commanded, CMD)):
        flat = block.reshape(n, N_JOINTS)
        for j, name in enumerate(names):
            columns[name] = pa.array(flat[:, j])
    return pa.table(columns, schema=CONTROL_SCHEMA)


def pairs_from_table(table: pa.Table) -> np.ndarray:
    """The (n, 21) pair matrix of a pairs table, in (episode, step) order as stored."""
    return (
        np.column_stack([table.column(c).to_numpy() for c in PAIR_COLUMNS])
        if table.num_rows
        else np.empty((0, len(PAIR_COLUMNS)))
    )
