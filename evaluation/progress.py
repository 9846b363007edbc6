"""How far a run has come after an episode: the numbers its live event stream and its
recording show per episode, cheap enough to compute as each episode is stored."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from engine.records import EE, A, Q
from evaluation.data import default_joint_limits
from evaluation.metrics import JOINT_GRID_BINS, grid_cells, joint_grid_cells, voxels, workspace_voxels


def episode_progress(
    joint_positions: np.ndarray,
    end_effector: np.ndarray,
    actions: np.ndarray,
    train_losses: Sequence[float] = (),
) -> dict[str, float | int]:
    """Coverage so far (joint-grid cells and end-effector voxels over every pair up to the end
    of the episode: ``joint_positions`` (n, 7) and ``end_effector`` (n, 3)), the episode's mean
    |a| (``actions`` (m, 7) of this episode, in deg/s), and the autoencoder's loss after its last
    training epoch of this episode when it trained."""
    lower, upper = default_joint_limits()
    return _progress(
        joint_grid_cells(joint_positions, lower, upper), workspace_voxels(end_effector), actions, train_losses
    )


def _progress(cells: int, ee_voxels: int, actions: np.ndarray, train_losses: Sequence[float]) -> dict[str, float | int]:
    out: dict[str, float | int] = {
        "joint_grid_cells": cells,
        "ee_voxels": ee_voxels,
        "mean_abs_action_deg_s": float(np.degrees(np.abs(actions).mean())),
    }
    if len(train_losses):
        out["autoencoder_loss"] = float(train_losses[-1])
    return out


@dataclass(frozen=True, eq=False)
class Coverage:
    """The joint-grid cells and end-effector voxels a run's first ``episodes`` episodes occupy,
    each once (sorted rows of bytes): what ``episode_progress`` counts over every pair so far,
    grown by one episode's pairs instead of counted again over all of them (quadratic over a run)."""

    episodes: int
    cells: np.ndarray
    voxels: np.ndarray

    @classmethod
    def of(cls, stored: pa.Table) -> Coverage:
        """The coverage of a run's stored pairs (whole episodes)."""
        joint, ee = _cells(stored)
        return cls(len(pc.unique(stored.column("episode"))), np.unique(joint), np.unique(ee))

    def grown(self, pairs: pa.Table) -> Coverage:
        """This coverage and one more episode's ``pairs``."""
        joint, ee = _cells(pairs)
        return Coverage(self.episodes + 1, _union(self.cells, joint), _union(self.voxels, ee))


def episode_summary(
    before: Coverage, pairs: pa.Table, train_losses: Sequence[float]
) -> tuple[dict[str, float | int], Coverage]:
    """The numbers a stored episode's event carries (``episode_progress`` over every pair up to
    its end) from the ``Coverage`` of the run's episodes before it and its own ``pairs``; and
    the coverage after it."""
    after = before.grown(pairs)
    return _progress(len(after.cells), len(after.voxels), _columns(pairs, A), train_losses), after


def _cells(pairs: pa.Table) -> tuple[np.ndarray, np.ndarray]:
    """Each pair's joint-grid cell and end-effector voxel, as one row of bytes each."""
    lower, upper = default_joint_limits()
    joint = grid_cells(_columns(pairs, Q), lower, upper, JOINT_GRID_BINS)
    return _as_rows(joint), _as_rows(voxels(_columns(pairs, EE)))


def _as_rows(cells: np.ndarray) -> np.ndarray:
    """(n, k) int64 as n rows of bytes: equal rows are equal bytes, and they sort."""
    cells = np.ascontiguousarray(cells, dtype=np.int64)
    return cells.view(np.dtype((np.void, cells.dtype.itemsize * cells.shape[1]))).ravel()


def _union(occupied: np.ndarray, rows: np.ndarray) -> np.ndarray:
    """The sorted distinct ``occupied`` rows with ``rows`` added."""
    new = np.unique(rows)
    at = np.searchsorted(occupied, new)
    there = np.zeros(len(new), dtype=bool)
    inside = at < len(occupied)
    there[inside] = occupied[at[inside]] == new[inside]
    return np.insert(occupied, at[~there], new[~there])


def _columns(table: pa.Table, names: list[str]) -> np.ndarray:
    return np.column_stack([table.column(n).to_numpy() for n in names])
