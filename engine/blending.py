"""Trajectory blending between two decision steps (section 4.1).

Eq. 4.1, with the stray factor t of the printed formula dropped (it would make the blend
depend on absolute time; Fig. 4.2 shows the weights repeating every decision step):

    V(tau) = (1 - sin^3(tau*pi/2)) * Vc + sin^3(tau*pi/2) * Vn,    tau in [0, 1]

Eq. 4.2, its derivative per unit of tau (the decision step lasts 1 s, so also per second):

    A(tau) = -3/2 * pi * cos(tau*pi/2) * sin^2(tau*pi/2) * (Vc - Vn)
"""

from __future__ import annotations

import numpy as np


def blend_weight(tau: np.ndarray | float) -> np.ndarray:
    """The new velocity's weight sin^3(tau*pi/2) (W2 of Fig. 4.2 e); the old one's is 1 - W2."""
    return np.sin(np.asarray(tau, dtype=np.float64) * np.pi / 2.0) ** 3


def blend_velocity(tau: np.ndarray | float, v_current: np.ndarray, v_new: np.ndarray) -> np.ndarray:
    """Eq. 4.1 at each tau (shape (T,)) for 7-vectors Vc and Vn: returns (T, 7), or (7,) for a scalar tau."""
    w = blend_weight(tau)[..., None]
    return (1.0 - w) * np.asarray(v_current) + w * np.asarray(v_new)


def blend_acceleration(tau: np.ndarray | float, v_current: np.ndarray, v_new: np.ndarray) -> np.ndarray:
    """Eq. 4.2: dV/dtau, zero at tau = 0 and tau = 1."""
    x = np.asarray(tau, dtype=np.float64)[..., None] * np.pi / 2.0
    return -1.5 * np.pi * np.cos(x) * np.sin(x) ** 2 * (np.asarray(v_current) - np.asarray(v_new))


def control_taus(control_steps: int) -> np.ndarray:
    """tau of each control step of one decision step.

    A.2: of the 20 control steps, "18 have to be interpolated": the first commands Vc
    (tau = 0), the last Vn (tau = 1), and the 18 between are blended, so tau_k = k / (n - 1).
    """
    return np.arange(control_steps, dtype=np.float64) / (control_steps - 1)
