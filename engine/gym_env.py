"""The iiwa of the thesis as a Gymnasium environment, ``sanex/KukaIiwaExplore-v0``.

Importing this module registers the environment (gymnasium 1.x has no plugin entry points), so
``gymnasium.make("engine.gym_env:sanex/KukaIiwaExplore-v0")`` works from anywhere, and
``gymnasium.make("sanex/KukaIiwaExplore-v0")`` after ``import engine.gym_env``. Keyword
arguments of ``make`` are the fields of ``engine.config.ExperimentConfig`` (validated by it: a
bad one raises pydantic's ``ValidationError``, a ``ValueError`` naming the field) and
``reward``. Fields the environment does not use (``episodes``, ``seed``, the search's and the
encoders') are accepted and kept in ``.config``, so one config describes a run and its environment.

One ``step`` is one decision step of ``engine.env.KukaEnv``: the action (7 joint velocities,
rad/s, within ±``velocity_limit``) is blended in over ``control_steps_per_decision`` control
steps (Eq. 4.1). The observation is the state S = (7 joint positions, rad; 7 joint velocities,
rad/s), in a box of the joint limits (widened by the soft limits' overshoot) and PyBullet's
velocity clamp. Episodes never terminate; they are truncated after ``steps_per_episode`` steps, and every
one starts from the same state (``initial_joint_positions`` at rest). The environment draws
nothing at random, so ``reset(seed=...)`` only seeds ``np_random`` for gymnasium's conventions;
the same actions give the same observations, bit for bit. A strategy of ``engine.strategies``
with its own generator, driven through this environment as ``engine.runner`` drives it,
reproduces the runner's pairs (tests/test_gym_env.py).

The reward is 0 (``reward="zero"``, the default: the thesis' exploration has none), or with
``reward="novelty"`` minus the log density of the step's (state, action) pair under a Gaussian
KDE (``engine.density.GaussianKDE``, bandwidth ``kde_bandwidth``) of the episode's window: the
raw 21-D pairs (q rad, dq rad/s, a rad/s, as the ``pairs`` table stores them, unencoded) of this
episode's steps 0..j, the current pair included, so that the first step has a defined reward and
every reward is at most log(j + 1) + 21/2 log(2 pi h^2) (docs/fidelity.md).
"""

from __future__ import annotations

import dataclasses
from typing import Any, Literal

import gymnasium
import numpy as np

from engine.config import N_JOINTS, PAIR_DIM, STATE_DIM, ExperimentConfig
from engine.density import GaussianKDE
from engine.env import KukaEnv
from engine.strategies.base import History

ENV_ID = "sanex/KukaIiwaExplore-v0"
REWARDS = ("zero", "novelty")
# The observation's velocity bound (rad/s): PyBullet clamps every joint velocity to its
# ``maxJointVelocity``, 100 rad/s unless changed (KukaEnv keeps it). The action limit bounds only
# the command: a joint stopped at its position limit pushes its neighbours past their commanded
# velocities (tests/test_gym_env.py), so no bound tied to it holds.
MAX_JOINT_VELOCITY = 100.0


class KukaIiwaExploreEnv(gymnasium.Env[np.ndarray, np.ndarray]):
    """The 7-DOF iiwa exploring its joint space: observation S (14,), action a (7,), float64."""

    metadata = {"render_modes": []}

    def __init__(self, reward: Literal["zero", "novelty"] = "zero", **config: Any) -> None:
        if reward not in REWARDS:
            raise ValueError(f"reward must be one of {', '.join(REWARDS)}, got {reward!r}")
        self.config = ExperimentConfig(**config)
        self.reward_kind = reward
        self._env = KukaEnv(self.config)
        limit = self.config.velocity_limit
        # PyBullet's joint limits are soft: a joint driven into one overshoots it, by far less
        # than one decision step at the action limit covers (at the thesis' speeds).
        slack = limit * self.config.control_steps_per_decision * self.config.control_step_s
        speed = np.full(N_JOINTS, MAX_JOINT_VELOCITY)
        low, high = np.concatenate([self._env.lower - slack, -speed]), np.concatenate([self._env.upper + slack, speed])
        self.observation_space = gymnasium.spaces.Box(low, high, (STATE_DIM,), np.float64)
        self.action_space = gymnasium.spaces.Box(-limit, limit, (N_JOINTS,), np.float64)
        self._state: np.ndarray | None = None
        self._steps = 0
        self._window = History()

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        self._state = self._env.reset()
        self._steps = 0
        self._window = History()
        empty = np.empty((0, N_JOINTS))
        info = {
            "end_effector": self._env.end_effector_position(),
            "commanded_velocity": empty,
            "joint_positions": empty,
            "joint_velocities": empty,
        }
        return self._state.copy(), info

    def step(self, action: np.ndarray):
        if self._state is None or self._steps >= self.config.steps_per_episode:
            raise RuntimeError("the episode has ended (or not begun): call reset()")
        action = np.asarray(action, dtype=np.float64)
        if not self.action_space.contains(action):
            raise ValueError(
                f"an action is {N_JOINTS} joint velocities within ±{self.config.velocity_limit} rad/s, got {action!r} "
                "(gymnasium.wrappers.ClipAction clips into the box)"
            )
        reward = self._reward(np.concatenate([self._state, action])) if self.reward_kind == "novelty" else 0.0
        result = self._env.step(action)
        self._state = result.next_state
        self._steps += 1
        info = {
            "end_effector": self._env.end_effector_position(),
            "commanded_velocity": result.commanded_velocity,
            "joint_positions": result.joint_positions,
            "joint_velocities": result.joint_velocities,
        }
        truncated = self._steps == self.config.steps_per_episode
        return self._state.copy(), reward, False, truncated, info

    def _reward(self, pair: np.ndarray) -> float:
        """Minus the log density of ``pair`` (21,) under the KDE of the episode's pairs so far and itself."""
        self._window.append(pair)
        window = self._window.all()
        return -float(GaussianKDE(window, self.config.kde_bandwidth).log_density(pair.reshape(1, PAIR_DIM))[0])

    def close(self) -> None:
        self._env.close()


def env_spec(config: ExperimentConfig) -> gymnasium.envs.registration.EnvSpec:
    """The registered spec with ``config``'s fields as its keyword arguments: what a dataset of a
    run names, so that ``gymnasium.make(spec)`` makes the environment the run explored."""
    return dataclasses.replace(gymnasium.spec(ENV_ID), kwargs=config.model_dump(mode="json"))


if ENV_ID not in gymnasium.registry:
    gymnasium.register(id=ENV_ID, entry_point=f"{__name__}:{KukaIiwaExploreEnv.__name__}")
