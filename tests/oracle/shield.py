"""The plain numpy eq. (7) that ``apf_envs.shield.avoidance_potential`` replaced (it now runs the
kernel's ``_potential``), kept as the tests' oracle."""

import numpy as np


def avoidance_potential(D, r, rho):
    """Eq. (7): V = (min{0, (D^2 - (r + rho)^2) / (D^2 - r^2)})^2 and its partials.

    D: (...) centre distance [m]; r: (...) safe distance [m]; rho: avoidance range [m].
    Returns (V, dV/dD, dV/dr). V = 0 for D >= r + rho and grows without bound as D -> r+.
    Only meaningful for D > r: for D <= r the min{0, .} is zero again (DESIGN.md 2c), which
    is why the integrators never accept such a state.
    """
    D = np.asarray(D, dtype=float)
    x = D * D
    R = r + rho
    den = x - r * r
    f = np.minimum(0.0, (x - R * R) / den)
    V = f * f
    two_f_over_den = 2.0 * f / den
    # f = (x - R^2) / (x - r^2): df/dx = (R^2 - r^2) / den^2, df/dR = -2R / den, df/dr = 2 r f / den
    dV_dD = two_f_over_den * (R * R - r * r) / den * 2.0 * D
    dV_dr = two_f_over_den * (-2.0 * R + 2.0 * r * f)
    return V, dV_dD, dV_dr
