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

from engine.config import ExperimentConfig


class History:
    """The replay buffer R: the (state, action) pairs of every completed episode, in order.

    A window of the last k episodes holds all of the history while it is shorter than k.
    """

    def __init__(self, episodes: list[np.ndarray] | None = None) -> None:
        self._episodes: list[np.ndarray] = list(episodes or [])

    def append(self, pairs: np.ndarray) -> None:
        self._episodes.append(pairs)

    def __len__(self) -> int:
        return len(self._episodes)

    def window(self, episodes: int) -> np.ndarray:
        """Pairs of the last ``episodes`` completed episodes, stacked (n, 21)."""
        return np.concatenate(self._episodes[-episodes:]) if self._episodes else np.empty((0, 0))

    def all(self) -> np.ndarray:
        return self.window(len(self._episodes))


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
        """Called once an episode's pairs are in ``history``."""
        return EpisodeUpdate()

    def state_dict(self) -> dict[str, Any]:
        """Everything needed to continue exactly after the last completed episode."""
        return {"rng": self.rng.bit_generator.state}

    def load_state_dict(self, state: dict[str, Any], history: History) -> None:
        self.rng.bit_generator.state = state["rng"]
