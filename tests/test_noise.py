"""The correlated-noise variants pink and ou (engine/strategies/noise.py): the pink spectrum, the
OU autocorrelation, every step's standard deviation before the box, and the strategies playing
their draws clipped into the box. Resume, the real engine's box and bad input are tested with
every variant's (tests/test_engine.py, tests/test_api_input.py, tests/test_cli_run.py)."""

from __future__ import annotations

import copy
import math

import numpy as np
import pytest

from engine.config import N_JOINTS, ExperimentConfig
from engine.strategies import History, make_strategy
from engine.strategies.noise import ou_sequences, pink_sequences

LIMIT = np.radians(10.0)
SIGMA = LIMIT / math.sqrt(2.0)  # the baseline's
SEQUENCES = 20_000  # independent sequences per statistic
STEPS = 200  # M, the thesis' decision steps per episode


@pytest.mark.parametrize("beta", [0.0, 1.0, 2.0])
def test_the_pink_power_spectrum_falls_as_f_to_the_minus_beta(beta):
    """Over 4,000 sequences of 200 steps, drawn and as played (clipped into the box)."""
    x = pink_sequences(np.random.default_rng(0), beta, (4000, STEPS), SIGMA)
    for actions in (x, np.clip(x, -LIMIT, LIMIT)):
        power = np.mean(np.abs(np.fft.rfft(actions, axis=-1)) ** 2, axis=0)[1:]  # the mean periodogram, f > 0
        slope = np.polyfit(np.log(np.fft.rfftfreq(STEPS)[1:]), np.log(power), 1)[0]
        assert slope == pytest.approx(-beta, abs=0.15)


@pytest.mark.parametrize("theta, dt", [(0.15, 1.0), (0.5, 2.0)])
def test_the_ou_lag_1_autocorrelation_is_exp_minus_theta_dt(theta, dt):
    x = ou_sequences(np.random.default_rng(1), theta, dt, (SEQUENCES, STEPS), SIGMA)
    lag1 = np.sum(x[:, 1:] * x[:, :-1]) / math.sqrt(np.sum(x[:, 1:] ** 2) * np.sum(x[:, :-1] ** 2))
    rho, n = math.exp(-theta * dt), SEQUENCES * (STEPS - 1)
    # An AR(1)'s lag-1 sample autocorrelation over n pairs has standard error sqrt((1 - rho^2) / n)
    # (Bartlett): about 0.0003 at theta dt = 0.15; five of them allowed.
    assert abs(lag1 - rho) < 5 * math.sqrt((1 - rho**2) / n)


@pytest.mark.parametrize(
    "draw",
    [
        pytest.param(lambda rng, m: pink_sequences(rng, 0.0, (SEQUENCES, m), SIGMA), id="pink-beta0"),
        pytest.param(lambda rng, m: pink_sequences(rng, 1.0, (SEQUENCES, m), SIGMA), id="pink-beta1"),
        pytest.param(lambda rng, m: pink_sequences(rng, 2.0, (SEQUENCES, m), SIGMA), id="pink-beta2"),
        pytest.param(lambda rng, m: pink_sequences(rng, 3.0, (SEQUENCES, m), SIGMA), id="pink-beta3"),
        pytest.param(lambda rng, m: ou_sequences(rng, 0.15, 1.0, (SEQUENCES, m), SIGMA), id="ou"),
        pytest.param(lambda rng, m: ou_sequences(rng, 3.0, 1.0, (SEQUENCES, m), SIGMA), id="ou-fast"),
    ],
)
@pytest.mark.parametrize("steps", [STEPS, 7, 1])
def test_every_step_has_the_baselines_sigma_before_the_box(draw, steps):
    """Each step of each sequence is N(0, a_c / sqrt 2), the first as the last (OU starts
    stationary; pink corrects colorednoise's scale, which at beta = 1 and M = 200 is 4.7 % above)."""
    x = draw(np.random.default_rng(2), steps)
    assert x.shape == (SEQUENCES, steps)
    # the standard deviation of a step over n independent sequences: relative standard error
    # 1 / sqrt(2 n) = 0.5 %, the mean's sigma / sqrt(n); five of them allowed
    assert np.abs(x.std(axis=0) / SIGMA - 1.0).max() < 5 / math.sqrt(2 * SEQUENCES)
    assert np.abs(x.mean(axis=0)).max() < 5 * SIGMA / math.sqrt(SEQUENCES)


@pytest.mark.parametrize(
    "variant, config, draw",
    [
        ("pink", {"noise_beta": 2.0}, lambda rng, shape: pink_sequences(rng, 2.0, shape, SIGMA)),
        ("ou", {"ou_theta": 0.3, "ou_dt": 0.5}, lambda rng, shape: ou_sequences(rng, 0.3, 0.5, shape, SIGMA)),
    ],
)
def test_each_episode_plays_its_draw_per_joint_clipped_into_the_box(variant, config, draw):
    episodes, steps = 60, 50
    rng = np.random.default_rng(3)
    expected = copy.deepcopy(rng)
    strategy = make_strategy(variant, ExperimentConfig(steps_per_episode=steps, **config), rng)
    history, played = History(), []
    for _ in range(episodes * steps):
        state = np.zeros(14)
        action = strategy.choose_action(state, history).action
        history.append(np.concatenate([state, action]))
        played.append(action)
    played = np.array(played).reshape(episodes, steps, N_JOINTS)
    for episode in played:  # one draw (joints, M) per episode, from the run's generator alone
        np.testing.assert_array_equal(episode, np.clip(draw(expected, (N_JOINTS, steps)).T, -LIMIT, LIMIT))
    assert np.abs(played).max() <= LIMIT
    # clipping N(0, a_c / sqrt 2) puts P(|z| > sqrt 2) = erfc(1) = 15.7 % of the steps on a face of the box
    assert np.mean(np.abs(played) == LIMIT) == pytest.approx(math.erfc(1.0), abs=0.03)
