"""The proven upper bounds on the safe distance ``r`` over all poses (eq. (10) and the circle
envelope), and the argument checks of the safe-distance API: numpy only, below the kernel, whose
``pack`` culls with them. ``apf_envs.safe_distance`` re-exports the bounds; the proofs are in
their docstrings."""

from __future__ import annotations

import math
from numbers import Real

import numpy as np

__all__ = ["circle_safe_distance_bound", "safe_distance_bound"]


def _check_positive_scalar(name, value):
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (Real, np.ndarray)):
        raise ValueError(f"{name} must be a finite number > 0, got {value!r}")
    if isinstance(value, np.ndarray):
        if value.ndim != 0:
            raise ValueError(
                f"{name} must be a finite number > 0 (a scalar), got an array of shape "
                f"{value.shape}"
            )
        value = value.item()
    x = float(value)
    if not (math.isfinite(x) and x > 0.0):
        raise ValueError(f"{name} must be a finite number > 0, got {value!r}")
    return x


def _check_last2(name, a, what):
    a = np.asarray(a, dtype=float)
    if a.ndim == 0 or a.shape[-1] != 2:
        raise ValueError(f"{name} must have a last axis of length 2 {what}, got shape {a.shape}")
    return a


def _check_size(name, size):
    size = _check_last2(name, size, "(length, width) [m]")
    # nan fails `> 0`; inf fails `< inf`.
    if size.size and not (size.min() > 0.0 and size.max() < np.inf):
        bad = size[~(np.isfinite(size) & (size > 0.0))].ravel()[0]
        raise ValueError(
            f"{name} must hold finite lengths and widths > 0 [m], got {float(bad)!r}"
        )
    return size


def _check_point(name, p):
    return _check_last2(name, p, "(x, y) [m]")


def _check_radius(name, radius):
    radius = np.asarray(radius, dtype=float)
    if radius.size and not (radius.min() > 0.0 and radius.max() < np.inf):
        bad = radius[~(np.isfinite(radius) & (radius > 0.0))].ravel()[0]
        raise ValueError(f"{name} must hold finite radii > 0 [m], got {float(bad)!r}")
    return radius


def _varrho_bound(l_own, w_own, l_other, w_other, eps, R=0.0):
    # Upper bounds on beta^2 + gamma^2 and lower bound on tau, see safe_distance_bound (R: the radii
    # added to beta and gamma, rounded bodies).
    ew = 0.5 * eps * (l_other + w_other)
    A1 = 0.5 * l_own + ew + R
    A2 = 0.5 * w_own + ew + R
    P = l_other * A1 + w_other * A2
    Q = w_other * A1 + l_other * A2
    s2 = A1 * A1 + A2 * A2 + np.hypot(P, Q) + 0.25 * (l_other + w_other) ** 2
    mn = 0.5 * np.minimum(l_other, w_other)
    b_lo = 0.5 * l_own + mn + R
    g_lo = 0.5 * w_own + mn + R
    tau = b_lo * g_lo / np.hypot(b_lo, g_lo)
    k = eps / tau
    return np.sqrt(s2) * (np.sqrt(1.0 + k * k) + k)


def _check_rounding(name, radius, size):
    """Rounding radii (...) [m] in [0, min(length, width) / 2] of the bodies of sizes (..., 2)."""
    radius = np.asarray(radius, dtype=float)
    half = 0.5 * np.min(size, axis=-1)
    ok = np.isfinite(radius) & (radius >= 0.0) & (radius <= half)
    if not np.all(ok):
        bad = np.broadcast_to(radius, ok.shape)[~ok].ravel()[0]
        raise ValueError(f"{name} must hold rounding radii in [0, min(length, width) / 2] [m] (a body is its size "
                         f"less 2 radius, swept by a disc of that radius), got {float(bad)!r}")
    return radius


def _with_radius(size, radius):
    """(..., 3): sizes (..., 2) with their rounding radii (...) as a third column (leading axes broadcast)."""
    size, radius = np.asarray(size, dtype=float), np.asarray(radius, dtype=float)
    lead = np.broadcast_shapes(size.shape[:-1], radius.shape)
    return np.concatenate([np.broadcast_to(size, lead + (2,)), np.broadcast_to(radius, lead)[..., None]], axis=-1)


def safe_distance_bound(size_a, size_b, eps=0.02, delta=None, radius_a=0.0, radius_b=0.0):
    """A proven upper bound on ``r`` of Eq. (10) over all poses (centres and angles).

    Useful for broad-phase culling: a pair with ``|p_b - p_a| >= bound + rho`` has ``V = 0``
    in Eq. (7) whatever the orientations.

    Parameters
    ----------
    size_a, size_b : (..., 2) array
        ``(length, width)`` [m].
    eps : float
        As in :func:`safe_distance`.
    delta : float, optional
        If given, the bound also uses ``r <= 2^(1/delta) min(varrho_ab, varrho_ba)``.
    radius_a, radius_b : (...) array, optional
        Rounding radii [m] (``safe_distance``'s, ``apf_envs.shapes``): the bound of the rounded
        bodies' envelope, the cores' with ``R = radius_a + radius_b`` added to beta and gamma
        (steps 3 and 4 below hold with the constant added); where b's core is a point (a circle),
        ``circle_safe_distance_bound`` of a's core and ``R``.

    Returns
    -------
    bound : (...) array [m], with ``r <= bound`` for every pose.

    Proof
    -----
    Write ``s(x) = sqrt(eps^2 + x^2)``, ``h(x) = s(x) - eps`` (even, convex, increasing in
    ``|x|``), ``C = |cos dphi|``, ``S = |sin dphi|``, and for reference ``a`` (own sides
    ``l, w``; other ``L, W``) ``b = beta``, ``g = gamma`` of Eq. (8).

    1. Eq. (10) is the power mean of exponent ``-delta < 0``, so
       ``min(varrho_ab, varrho_ba) <= r <= max(varrho_ab, varrho_ba)`` and
       ``r <= 2^(1/delta) min(varrho_ab, varrho_ba)``.
    2. With ``u, v = g cos a +- b sin a``, the denominator of Eq. (9c) is
       ``h(u) + h(v) >= 2 h((|u| + |v|)/2) = 2 h(max(g|cos a|, b|sin a|)) >= 2 h(tau)``
       (Jensen; and ``max(g|cos a|, b|sin a|) >= tau := bg / sqrt(b^2 + g^2)``, with
       equality at ``tan a = g/b``). So ``varrho <= bg / h(tau)
       = sqrt(b^2 + g^2) k(tau)``, ``k(tau) = (s(tau) + eps)/tau
       = sqrt(1 + (eps/tau)^2) + eps/tau``, decreasing in ``tau``.
    3. ``|x| <= s(x) <= eps + |x|`` gives ``b <= A1 + (L C + W S)/2`` and
       ``g <= A2 + (L S + W C)/2`` with ``A1 = l/2 + eps (L + W)/2``,
       ``A2 = w/2 + eps (L + W)/2``. Expanding the squares, Cauchy-Schwarz on the linear
       terms (``C^2 + S^2 = 1``) and ``(LC + WS)^2 + (LS + WC)^2 = L^2 + W^2 + 4 L W C S
       <= (L + W)^2`` give ``b^2 + g^2 <= A1^2 + A2^2 + |(P, Q)| + (L + W)^2 / 4``,
       ``P = L A1 + W A2``, ``Q = W A1 + L A2``.
    4. ``C + S >= 1`` gives ``b >= l/2 + min(L, W)/2`` and ``g >= w/2 + min(L, W)/2``;
       ``tau = (b^-2 + g^-2)^(-1/2)`` is increasing in ``b`` and ``g``, so ``tau`` is at
       least its value there, and ``k(tau)`` at most its value there.

    Steps 2-4 bound ``varrho_ab``; swapping the roles bounds ``varrho_ba``; step 1 combines
    them. As ``eps -> 0`` the bound tends to the larger of the two bounding-box
    half-diagonal bounds of step 3.
    """
    eps = _check_positive_scalar("eps", eps)
    size_a = _check_size("size_a", size_a)
    size_b = _check_size("size_b", size_b)
    ra = _check_rounding("radius_a", radius_a, size_a)
    rb = _check_rounding("radius_b", radius_b, size_b)
    la, wa = size_a[..., 0] - 2.0 * ra, size_a[..., 1] - 2.0 * ra  # the cores
    lb, wb = size_b[..., 0] - 2.0 * rb, size_b[..., 1] - 2.0 * rb
    R = ra + rb
    bound_ab = _varrho_bound(la, wa, lb, wb, eps, R)
    bound_ba = _varrho_bound(lb, wb, la, wa, eps, R)
    bound = np.maximum(bound_ab, bound_ba)
    if delta is not None:
        delta = _check_positive_scalar("delta", delta)
        bound = np.minimum(bound, 2.0 ** (1.0 / delta) * np.minimum(bound_ab, bound_ba))
    point = (lb == 0.0) & (wb == 0.0)
    if np.any(point):
        bound = np.where(point, _circle_bound(la, wa, np.broadcast_to(R, point.shape), eps), bound)
    return bound


def circle_safe_distance_bound(size_a, radius, eps=0.02):
    """A proven upper bound on :func:`circle_safe_distance` over all poses, (...) [m]:
    ``hypot(beta, gamma) (sqrt(1 + (eps / tau)^2) + eps / tau)`` with ``beta = l/2 + R``,
    ``gamma = w/2 + R``, ``tau = beta gamma / hypot(beta, gamma)``. size_a (..., 2) [m]; radius
    (...) [m]. For culling: a link-circle pair whose centres are at least ``bound + rho`` apart
    has ``V = 0`` in Eq. (7).

    Proof: step 2 of :func:`safe_distance_bound`, with ``beta`` and ``gamma`` now constants.
    With ``h(x) = s(x) - eps`` (even, convex, increasing in ``|x|``), the denominator of Eq.
    (9c) is ``h(u) + h(v) >= 2 h((|u| + |v|) / 2) = 2 h(max(gamma |cos a|, beta |sin a|)) >= 2
    h(tau)`` (Jensen; the max is smallest, ``tau``, where ``gamma |cos a| = beta |sin a|``).
    So ``r = 2 beta gamma / (h(u) + h(v)) <= beta gamma / h(tau) = beta gamma (s(tau) + eps) /
    tau^2 = hypot(beta, gamma) (s(tau) + eps) / tau``, the bound. As ``eps -> 0`` it tends to
    ``hypot(beta, gamma)``, the half diagonal of the box ``Q`` (attained at its corners).
    """
    eps = _check_positive_scalar("eps", eps)
    size_a = _check_size("size_a", size_a)
    radius = _check_radius("radius", radius)
    return _circle_bound(size_a[..., 0], size_a[..., 1], radius, eps)


def _circle_bound(la, wa, radius, eps):
    beta = 0.5 * la + radius
    gamma = 0.5 * wa + radius
    diag = np.hypot(beta, gamma)
    k = eps * diag / (beta * gamma)  # eps / tau
    return diag * (np.sqrt(1.0 + k * k) + k)
