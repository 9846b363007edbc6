"""Eq. 4.1 / 4.2: the blended velocity and its derivative."""

import numpy as np

from engine.blending import blend_acceleration, blend_velocity, control_taus

VC = np.array([1.0, -0.5, 0.2, 0.0, 0.3, -0.1, 0.05])
VN = np.array([-1.0, 0.5, 0.1, 0.4, 0.3, 0.2, -0.05])


def test_velocity_starts_at_current_and_reaches_the_action():
    np.testing.assert_allclose(blend_velocity(0.0, VC, VN), VC)
    np.testing.assert_allclose(blend_velocity(1.0, VC, VN), VN, atol=1e-15)


def test_acceleration_is_zero_at_both_ends():
    np.testing.assert_allclose(blend_acceleration(0.0, VC, VN), 0.0, atol=1e-15)
    np.testing.assert_allclose(blend_acceleration(1.0, VC, VN), 0.0, atol=1e-15)


def test_acceleration_is_the_numerical_derivative_of_the_velocity():
    tau = np.linspace(0.01, 0.99, 99)
    h = 1e-6
    numeric = (blend_velocity(tau + h, VC, VN) - blend_velocity(tau - h, VC, VN)) / (2 * h)
    np.testing.assert_allclose(numeric, blend_acceleration(tau, VC, VN), atol=1e-7)


def test_velocity_and_acceleration_are_continuous_across_decision_steps():
    actions = [VC, VN, VC * 0.5, -VN]
    h = 1e-6
    for v_prev, v_mid, v_next in zip(actions, actions[1:], actions[2:], strict=False):
        # The decision step blending v_prev -> v_mid ends where the next (v_mid -> v_next) starts.
        np.testing.assert_allclose(blend_velocity(1.0, v_prev, v_mid), blend_velocity(0.0, v_mid, v_next), atol=1e-15)
        left = blend_acceleration(1.0 - h, v_prev, v_mid)
        right = blend_acceleration(h, v_mid, v_next)
        # Both one-sided accelerations vanish like O(h) (Eq. 4.2 has a cos factor at tau = 1
        # and a sin^2 factor at tau = 0), so they meet at 0: continuity, with no jump.
        np.testing.assert_allclose(left, right, atol=50 * h)
        # ... whereas a plain step change (no blending) jumps by the whole difference.
        assert np.abs(v_next - v_mid).max() > 0.1


def test_control_steps_interpolate_eighteen_of_twenty():
    taus = control_taus(20)
    assert taus[0] == 0.0 and taus[-1] == 1.0
    assert ((taus > 0) & (taus < 1)).sum() == 18
