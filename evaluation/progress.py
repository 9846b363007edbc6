"""How far a run has come after an episode: the numbers its live event stream and its
recording show per episode, cheap enough to compute as each episode is stored."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import pyarrow as pa

from engine.records import EE, A, Q
from evaluation.data import default_joint_limits
from evaluation.metrics import joint_grid_cells, workspace_voxels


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
    out: dict[str, float | int] = {
        "joint_grid_cells": joint_grid_cells(joint_positions, lower, upper),
        "ee_voxels": workspace_voxels(end_effector),
        "mean_abs_action_deg_s": float(np.degrees(np.abs(actions).mean())),
    }
    if len(train_losses):
        out["autoencoder_loss"] = float(train_losses[-1])
    return out


def episode_summary(stored: pa.Table, pairs: pa.Table, train_losses: Sequence[float]) -> dict[str, float | int]:
    """``episode_progress`` of a stored episode, the numbers its event carries: ``stored`` holds
    the run's pairs before this episode, ``pairs`` the episode's own."""
    both = pa.concat_tables([stored.select(Q + EE), pairs.select(Q + EE)])
    return episode_progress(_columns(both, Q), _columns(both, EE), _columns(pairs, A), train_losses)


def _columns(table: pa.Table, names: list[str]) -> np.ndarray:
    return np.column_stack([table.column(n).to_numpy() for n in names])
