"""The Gymnasium environment sanex/KukaIiwaExplore-v0: gymnasium's own checker, both make()
spellings, the runner's baseline pairs and control steps reproduced through it bit for bit,
determinism under reset(seed), the novelty reward, and bad keywords and actions refused."""

from __future__ import annotations

import subprocess
import sys

import gymnasium
import numpy as np
import pyarrow as pa
import pytest
from gymnasium.utils.env_checker import check_env
from scipy.special import logsumexp

from engine.config import ExperimentConfig
from engine.density import GaussianKDE
from engine.gym_env import ENV_ID, KukaIiwaExploreEnv
from engine.records import control_table, pairs_table
from engine.runner import JobSpec, run_job
from engine.strategies.base import History
from engine.strategies.baseline import Baseline
from tests.helpers.pairs import run_pairs

SMALL = {"episodes": 2, "steps_per_episode": 6}


@pytest.mark.parametrize("reward", ["zero", "novelty"])
def test_it_passes_gymnasiums_environment_checker(reward):
    env = gymnasium.make(ENV_ID, reward=reward, steps_per_episode=4)
    try:
        check_env(env.unwrapped, skip_render_check=True)
    finally:
        env.close()


def test_both_make_spellings_find_it():
    """The module-qualified id imports engine.gym_env, which registers the id: a fresh interpreter."""
    code = (
        "import gymnasium; env = gymnasium.make('engine.gym_env:sanex/KukaIiwaExplore-v0', steps_per_episode=3); "
        "obs, _ = env.reset(seed=0); print(env.spec.id, obs.shape, env.action_space.shape); env.close()"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.split("\n")[0] == "sanex/KukaIiwaExplore-v0 (14,) (7,)"
    env = gymnasium.make("sanex/KukaIiwaExplore-v0")
    assert isinstance(env.unwrapped, KukaIiwaExploreEnv) and env.unwrapped.config == ExperimentConfig()
    env.close()


def test_the_baseline_driven_through_it_reproduces_the_runners_pairs_and_control_steps():
    """The runner's loop (engine/runner.py): one generator seeded by the run's seed for the whole
    run, a reset per episode, the pair (s_j, a_j) with the end-effector position of s_j."""
    config = ExperimentConfig(**SMALL, seed=3)
    rng = np.random.default_rng(config.seed)
    strategy, history = Baseline(config, rng), History()
    env = gymnasium.make(ENV_ID, **config.model_dump())
    m, c = config.steps_per_episode, config.control_steps_per_decision
    pairs, controls = [], []
    for episode in range(config.episodes):
        state, info = env.reset(seed=config.seed)
        states, actions, ee = np.empty((m, 14)), np.empty((m, 7)), np.empty((m, 3))
        positions, velocities, commanded = (np.empty((m, c, 7)) for _ in range(3))
        truncated = False
        for step in range(m):
            assert not truncated
            choice = strategy.choose_action(state, history)
            states[step], actions[step], ee[step] = state, choice.action, info["end_effector"]
            history.append(np.concatenate([state, choice.action]))
            state, reward, terminated, truncated, info = env.step(choice.action)
            assert reward == 0.0 and not terminated
            positions[step], velocities[step] = info["joint_positions"], info["joint_velocities"]
            commanded[step] = info["commanded_velocity"]
        assert truncated
        strategy.end_episode(history)
        nan, zeros = np.full(m, np.nan), np.zeros(m, np.int64)
        pairs.append(pairs_table("r", episode, states, actions, ee, nan, zeros, [""] * m))
        t0 = episode * m * c * config.control_step_s
        controls.append(control_table("r", episode, t0, config.control_step_s, positions, velocities, commanded))
    env.close()
    assert pa.concat_tables(pairs).equals(run_pairs("baseline", **SMALL, seed=3))
    runner = pa.concat_tables([r.control_steps for r in run_job(JobSpec("r", "baseline", config))])
    assert pa.concat_tables(controls).equals(runner)


def rollout(env: gymnasium.Env, seed: int, actions: np.ndarray) -> list:
    steps = [env.reset(seed=seed)]
    steps += [env.step(a) for a in actions]
    return steps


def same(a, b) -> bool:
    if isinstance(a, dict):
        return a.keys() == b.keys() and all(same(a[k], b[k]) for k in a)
    if isinstance(a, tuple):
        return len(a) == len(b) and all(same(x, y) for x, y in zip(a, b, strict=True))
    return np.array_equal(a, b)


def test_it_is_deterministic_under_reset_seed():
    env, other = (gymnasium.make(ENV_ID, reward="novelty", steps_per_episode=5) for _ in range(2))
    env.action_space.seed(11)
    actions = np.array([env.action_space.sample() for _ in range(5)])
    first = rollout(env, 7, actions)
    rollout(env, 1, actions[::-1])  # an episode in between changes nothing of the next
    assert all(same(x, y) for x, y in zip(first, rollout(env, 7, actions), strict=True))
    assert all(same(x, y) for x, y in zip(first, rollout(other, 7, actions), strict=True))
    assert len({float(step[1]) for step in first[1:]}) > 1  # the rewards are not all alike
    env.close()
    other.close()


def test_the_novelty_reward_is_minus_the_log_density_under_the_episodes_window():
    config = ExperimentConfig(steps_per_episode=6, kde_bandwidth=0.3)
    env = gymnasium.make(ENV_ID, reward="novelty", **config.model_dump())
    rng = np.random.default_rng(5)
    for _ in range(2):  # the window is the episode's: a second episode starts afresh
        state, _ = env.reset()
        window = []
        for _ in range(config.steps_per_episode):
            action = rng.uniform(-config.velocity_limit, config.velocity_limit, 7)
            pair = np.concatenate([state, action])
            window.append(pair)
            state, reward, *_ = env.step(action)
            points = np.array(window)
            assert reward == -GaussianKDE(points, config.kde_bandwidth).log_density(pair[None])[0]
            # the definition itself: log (1/n sum_i N(pair; x_i, h^2 I)) on the raw 21-D pairs
            h, n = config.kde_bandwidth, len(points)
            direct = logsumexp(-((points - pair) ** 2).sum(axis=1) / (2 * h * h)) - np.log(n)
            direct -= 21 / 2 * np.log(2 * np.pi * h * h)
            assert reward == pytest.approx(-direct, rel=1e-12, abs=1e-12)
    env.close()


def test_observations_stay_in_their_box_with_every_joint_driven_into_its_limits():
    """Full speed up into every upper limit, down into every lower one, then random signs: the
    measured states, of each decision step and each control step, lie within the observation box,
    every joint reaches its limit, and a joint stopped there pushes another past the action limit."""
    for velocity_limit_deg_s in (10.0, 90.0):
        env = gymnasium.make(ENV_ID, velocity_limit_deg_s=velocity_limit_deg_s, steps_per_episode=1000)
        space, limit, upper = env.observation_space, env.unwrapped.config.velocity_limit, env.unwrapped._env.upper
        steps = int(np.ceil(np.radians(360) / limit))  # more than any joint's range of positions
        rng = np.random.default_rng(0)
        actions = [np.full(7, limit)] * steps + [np.full(7, -limit)] * steps
        actions += [rng.choice([-1.0, 1.0], 7) * limit for _ in range(20)]
        state, _ = env.reset(seed=0)
        assert space.contains(state)
        reached, fastest = np.zeros(7, bool), 0.0
        for action in actions:
            state, *_, info = env.step(action)
            assert space.contains(state), state
            for row in np.hstack([info["joint_positions"], info["joint_velocities"]]):
                assert space.contains(row), row
            reached |= np.abs(state[:7]) >= upper - 1e-3
            fastest = max(fastest, np.abs(info["joint_velocities"]).max())
        assert reached.all() and fastest > 1.5 * limit
        env.close()


def test_an_episode_is_truncated_after_steps_per_episode_and_then_needs_a_reset():
    env = KukaIiwaExploreEnv(steps_per_episode=2)
    env.reset(seed=0)
    assert env.step(np.zeros(7))[3] is False
    assert env.step(np.zeros(7))[2:4] == (False, True)
    with pytest.raises(RuntimeError, match="reset"):
        env.step(np.zeros(7))
    env.close()


@pytest.mark.parametrize(
    "keywords, field",
    [
        ({"velocity_limit_deg_s": -1.0}, "velocity_limit_deg_s"),
        ({"steps_per_episode": 0}, "steps_per_episode"),
        ({"kde_bandwith": 0.5}, "kde_bandwith"),
        ({"initial_joint_positions": (4.0,) * 7}, "initial_joint_positions"),
        ({"reward": "curiosity"}, "reward"),
    ],
)
def test_a_bad_keyword_raises_naming_it(keywords, field):
    with pytest.raises(ValueError, match=field):
        gymnasium.make(ENV_ID, **keywords)


def test_an_action_outside_the_box_is_refused():
    env = KukaIiwaExploreEnv()
    env.reset(seed=0)
    limit = env.config.velocity_limit
    for action in (np.full(7, 1.01 * limit), np.zeros(6), np.full(7, np.nan)):
        with pytest.raises(ValueError, match="joint velocities"):
            env.step(action)
    env.close()
