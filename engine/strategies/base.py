"""The strategy interface: choose an action in a state given the history; hear about episode ends.

Like stable-baselines3's ``ActionNoise``: small, and all randomness comes from the explicit
``numpy.random.Generator`` handed in (derived from the run's seed), never a global one.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np

from engine.config import PAIR_DIM, ExperimentConfig


class History:
    """The replay buffer R of Algorithms 3 and 4: every (state, action) pair so far, in the order
    the actions were chosen. A pair joins as soon as its action is chosen (Algorithm 3, line 9;
    Algorithm 4, line 10), so the windows of the next decision step hold it.

    A window of the last n pairs holds all of R while R is shorter than n.
    """

    def __init__(self, pairs: np.ndarray | None = None) -> None:
        rows = np.empty((0, PAIR_DIM)) if pairs is None else np.asarray(pairs, dtype=np.float64).reshape(-1, PAIR_DIM)
        self._pairs = np.array(rows)  # the storage; rows past len(self) are free (grown by doubling)
        self._n = len(rows)

    def append(self, pair: np.ndarray) -> None:
        """Add one (state, action) pair (21,) at the end."""
        if self._n == len(self._pairs):
            grown = np.empty((max(2 * self._n, 64), PAIR_DIM))
            grown[: self._n] = self._pairs[: self._n]
            self._pairs = grown
        self._pairs[self._n] = pair
        self._n += 1

    def __len__(self) -> int:
        return self._n

    def window(self, pairs: int) -> np.ndarray:
        """The last ``pairs`` pairs (fewer while R is shorter), oldest first: a read-only view (n, 21)."""
        view = self._pairs[max(0, self._n - pairs) : self._n]
        view.flags.writeable = False
        return view

    def all(self) -> np.ndarray:
        return self.window(self._n)


@dataclass(frozen=True)
class Choice:
    """An action and why it was chosen."""

    action: np.ndarray
    log_density: float = math.nan  # of the chosen pair under the search's KDE; NaN without a search
    iterations: int = 0
    evaluations: int = 0
    stop_reason: str = ""


@dataclass
class EpisodeUpdate:
    """What a strategy did at an episode end (e.g. the autoencoder's loss per epoch)."""

    train_losses: list[float] = field(default_factory=list)
    fit_seconds: float = 0.0


class Strategy(ABC):
    name: ClassVar[str]
    uses_torch: ClassVar[bool] = False  # the runner configures torch's determinism for it

    def __init__(self, config: ExperimentConfig, rng: np.random.Generator) -> None:
        self.config = config
        self.rng = rng

    @abstractmethod
    def choose_action(self, state: np.ndarray, history: History) -> Choice:
        """The action for one decision step in ``state`` (14,), |a_i| <= the velocity limit."""

    def end_episode(self, history: History) -> EpisodeUpdate:
        """Called at the end of an episode (its pairs are in ``history``)."""
        return EpisodeUpdate()

    def state_dict(self) -> dict[str, Any]:
        """Everything needed to continue exactly after the last completed episode, besides the
        pairs of ``history`` (which load_state_dict is given)."""
        return {"rng": self.rng.bit_generator.state}

    def load_state_dict(self, state: dict[str, Any], history: History) -> None:
        self.rng.bit_generator.state = state["rng"]
