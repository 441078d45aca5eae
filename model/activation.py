"""Excitation-contraction (activation) dynamics, first order, vectorised over muscles.

Implements the first-order excitation-activation equation of Zajac (1989) [paper ref. 15],
in the form used by Anderson & Pandy (1999, CMBBE 2:201-231) and cited by Anderson & Pandy
(2001, "Muscle excitation-contraction dynamics were modeled using a first-order differential
equation ... rise and decay time constants ... 22 and 200 ms"):

    da/dt = (u / tau_rise) (1 - a) + (1 / tau_fall) (a_min - a) (1 - u)          (A1)

With a_min = 0 this is Zajac's  da/dt + [beta + (1 - beta) u] a / tau_rise = u / tau_rise,
beta = tau_rise / tau_fall. Full excitation (u = 1) gives a pure rise with time constant
tau_rise; zero excitation (u = 0) gives a pure decay with time constant tau_fall. For a constant
u the equation is LINEAR in a:

    da/dt = p - q a,   p = u / tau_rise + a_min (1 - u) / tau_fall,
                       q = u / tau_rise + (1 - u) / tau_fall                      (A2)

so a step with u held over [t, t + dt] is integrated exactly:

    a(t + dt) = a_inf + (a - a_inf) exp(-q dt),  a_inf = p / q.                  (A3)

a_inf is a convex combination of 1 and a_min, so for u, a in [0, 1] the result stays in [0, 1]
without any clamp, at any dt, and the map is smooth (C-infinity) in u and a. Note the
steady-state activation of (A1) is a_inf = u / (u + (1 - u) beta), not u (Zajac's form).

Symbols
-------
| symbol     | meaning                                   | unit |
|------------|-------------------------------------------|------|
| u          | neural excitation, in [0, 1]              | -    |
| a          | muscle activation, in [0, 1]              | -    |
| a_min      | activation floor of (A1), 0 here          | -    |
| tau_rise   | activation (rise) time constant, 22 ms    | s    |
| tau_fall   | deactivation (decay) time constant, 200 ms| s    |
| dt         | step length                               | s    |
"""
from __future__ import annotations

import numpy as np

#: Rise time constant, s (Anderson & Pandy 2001, Methods: "22 and 200 ms").
TAU_RISE = 0.022
#: Decay time constant, s (same source).
TAU_FALL = 0.200
#: Activation floor of Eq. (A1). 0: activation may decay to zero (paper: "between zero ... and one").
A_MIN = 0.0

_INV_RISE = 1.0 / TAU_RISE
_INV_FALL = 1.0 / TAU_FALL


def activation_rate(u: np.ndarray, a: np.ndarray) -> np.ndarray:
    """da/dt of Eq. (A1).

    Args:
        u: excitation, any shape (e.g. (54,)), values in [0, 1].
        a: activation, same shape, values in [0, 1].

    Returns:
        da/dt in 1/s, same shape.
    """
    return u * _INV_RISE * (1.0 - a) + (A_MIN - a) * (1.0 - u) * _INV_FALL


def activation_step(u: np.ndarray, a: np.ndarray, dt: float) -> np.ndarray:
    """Activation after dt with u held constant: exact solution (A3) of the linear ODE (A2).

    Args:
        u: excitation held over the step, shape (n,), in [0, 1].
        a: activation at the start of the step, shape (n,), in [0, 1].
        dt: step length in s (> 0).

    Returns:
        a at the end of the step, shape (n,); inside [0, 1] whenever u and a are.
    """
    q = u * (_INV_RISE - _INV_FALL) + _INV_FALL  # = u/tau_rise + (1-u)/tau_fall >= 1/tau_fall > 0
    a_inf = (u * _INV_RISE + A_MIN * _INV_FALL * (1.0 - u)) / q
    return a_inf + (a - a_inf) * np.exp(-q * dt)
