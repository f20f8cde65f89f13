"""Smooth, shape- and orientation-aware minimum safe distance between two rectangles.

This is Section IV-A of the paper, eqs. (8)-(10), with the typos fixed as in
``DESIGN.md`` section 2. For two rectangles ``a`` and ``b`` (centres ``p``, orientation
``phi`` of the length axis, size ``(length, width)``), :func:`safe_distance` returns a
smooth radius ``r`` such that ``|p_b - p_a| > r`` implies that the rectangles do not
overlap.

Why it is conservative (the argument the tests check against exact geometry):

* With ``eps = 0``, ``beta`` and ``gamma`` of Eq. (8) are the half-sides of the bounding
  box, in ``a``'s frame, of the Minkowski sum ``K = A (+) (-B)`` (the set of centre offsets
  ``p_b - p_a`` at which the rectangles overlap), and ``varrho`` of Eq. (9c) is exactly
  that box's polar radius in the direction ``psi`` of Eq. (9): since
  ``s(x) + s(y) - 2 eps = |x| + |y|`` at ``eps = 0``, ``varrho = bg / max(g|cos a|, b|sin a|)``.
* ``eps > 0`` only enlarges it: ``s(x) >= |x|`` makes ``beta`` and ``gamma`` larger, and
  ``s(x) - eps <= |x|`` makes the denominator of Eq. (9c) smaller.
* ``K`` is the intersection of the two boxes (in ``a``'s and in ``b``'s frame), so its
  radial function is ``min`` of the two boxes' radial functions; the power mean (10) with
  ``delta > 0`` lies above ``min(varrho_ab, varrho_ba)``. Hence ``r >= t*``, the exact
  contact distance along ``psi``, and ``r -> t*`` as ``eps -> 0``, ``delta -> inf``.

For a rectangle against a circle (a round obstacle), :func:`circle_safe_distance` is the same
construction with the disc in place of the second rectangle: one eq. (9) polar radius, no
power mean (its docstring has the proof).

Everything is vectorised numpy and broadcasts over arbitrary leading axes.
"""

from __future__ import annotations

import math
from numbers import Real

import numpy as np

__all__ = ["circle_safe_distance", "circle_safe_distance_and_grad", "circle_safe_distance_bound", "safe_distance",
           "safe_distance_and_grad", "safe_distance_bound"]

# Floor on D^2 in dpsi/dp: coincident centres give finite (meaningless) gradients.
_D2_FLOOR = 1e-300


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


def _varrho(beta, gamma, ca, sa, eps, e2, grad):
    """Eq. (9a)-(9c): smoothed polar radius of the rectangle with half-sides ``beta`` (along
    the reference rectangle's length axis) and ``gamma`` (across it), in the direction at
    angle ``a`` from that axis (``ca = cos a``, ``sa = sin a``).

    Returns ``varrho`` and, with ``grad``, ``(d/dbeta, d/dgamma, d/da)``.
    """
    u = gamma * ca + beta * sa
    v = gamma * ca - beta * sa
    zeta = np.sqrt(e2 + u * u)  # Eq. (9a)
    eta = np.sqrt(e2 + v * v)  # Eq. (9b)
    # zeta - eps == u^2 / (zeta + eps), free of cancellation when |u| << eps.
    den = u * u / (zeta + eps) + v * v / (eta + eps)
    rho = 2.0 * beta * gamma / den  # Eq. (9c)
    if not grad:
        return rho, None, None, None
    ku = u / zeta
    kv = v / eta
    kd = ku - kv
    ks = ku + kv
    inv = 1.0 / den
    d_beta = (2.0 * gamma - rho * sa * kd) * inv
    d_gamma = (2.0 * beta - rho * ca * ks) * inv
    d_a = -rho * (beta * ca * kd - gamma * sa * ks) * inv
    return rho, d_beta, d_gamma, d_a


def _core(p_a, phi_a, size_a, p_b, phi_b, size_b, eps, delta, grad):
    eps = _check_positive_scalar("eps", eps)
    delta = _check_positive_scalar("delta", delta)
    size_a = _check_size("size_a", size_a)
    size_b = _check_size("size_b", size_b)
    p_a = _check_point("p_a", p_a)
    p_b = _check_point("p_b", p_b)
    phi_a = np.asarray(phi_a, dtype=float)
    phi_b = np.asarray(phi_b, dtype=float)

    e2 = eps * eps
    la, wa = size_a[..., 0], size_a[..., 1]
    lb, wb = size_b[..., 0], size_b[..., 1]
    dx = p_b[..., 0] - p_a[..., 0]
    dy = p_b[..., 1] - p_a[..., 1]

    # One cos/sin per angle; everything else by the angle-difference identities.
    cA, sA = np.cos(phi_a), np.sin(phi_a)
    cB, sB = np.cos(phi_b), np.sin(phi_b)
    c = cA * cB + sA * sB  # cos(dphi), dphi = phi_a - phi_b
    sn = sA * cB - cA * sB  # sin(dphi)
    sc = np.sqrt(e2 + c * c)  # s(cos dphi)
    ss = np.sqrt(e2 + sn * sn)  # s(sin dphi)

    # Eq. (8a), (8b) for reference a (other b) and for reference b (other a); s() is even,
    # so dphi_ba = -dphi_ab gives the same s(cos), s(sin).
    beta_a = 0.5 * (la + lb * sc + wb * ss)
    gamma_a = 0.5 * (wa + lb * ss + wb * sc)
    beta_b = 0.5 * (lb + la * sc + wa * ss)
    gamma_b = 0.5 * (wb + la * ss + wa * sc)

    # Direction psi = atan2(dy, dx) as a unit vector; atan2(0, 0) = 0 at coincident centres.
    D = np.hypot(dx, dy)
    pos = D > 0.0
    Dsafe = np.where(pos, D, 1.0)
    ux = np.where(pos, dx, 1.0) / Dsafe
    uy = dy / Dsafe
    # a = psi - phi_a; for reference b the direction is psi + pi, and both zeta and eta
    # are even in (cos, sin) -> (-cos, -sin), so psi - phi_b serves.
    ca_a = ux * cA + uy * sA
    sa_a = uy * cA - ux * sA
    ca_b = ux * cB + uy * sB
    sa_b = uy * cB - ux * sB

    x, dx_beta, dx_gamma, dx_a = _varrho(beta_a, gamma_a, ca_a, sa_a, eps, e2, grad)
    y, dy_beta, dy_gamma, dy_a = _varrho(beta_b, gamma_b, ca_b, sa_b, eps, e2, grad)

    # Eq. (10), overflow-safe: r = m (2 / (1 + (m/M)^delta))^(1/delta).
    m = np.minimum(x, y)
    M = np.maximum(x, y)
    r = m * (2.0 / (1.0 + (m / M) ** delta)) ** (1.0 / delta)
    if not grad:
        return r

    # dr/dx = (r/x)^(delta+1) / 2 (from r^-delta = (x^-delta + y^-delta)/2), smooth across
    # x = y; r/x <= 2^(1/delta) for the smaller one, so no overflow.
    wx = 0.5 * (r / x) ** (delta + 1.0)
    wy = 0.5 * (r / y) ** (delta + 1.0)

    # d s(cos dphi)/d dphi = -c sn / sc, d s(sin dphi)/d dphi = c sn / ss.
    cs = 0.5 * c * sn
    isc = cs / sc
    iss = cs / ss
    dbeta_a = wb * iss - lb * isc
    dgamma_a = lb * iss - wb * isc
    dbeta_b = wa * iss - la * isc
    dgamma_b = la * iss - wa * isc

    dr_ddphi = wx * (dx_beta * dbeta_a + dx_gamma * dgamma_a) + wy * (
        dy_beta * dbeta_b + dy_gamma * dgamma_b
    )
    ta = wx * dx_a  # through a = psi - phi_a
    tb = wy * dy_a  # through psi - phi_b
    dr_dpsi = ta + tb
    dr_dphi_a = dr_ddphi - ta
    dr_dphi_b = -dr_ddphi - tb

    # dpsi/dp_b = [-dy, dx] / D^2 (meaningless at D = 0, where the floor keeps it finite).
    k = dr_dpsi / np.maximum(D * D, _D2_FLOOR)
    dr_dp_b = np.stack([-dy * k, dx * k], axis=-1)
    dr_dp_a = -dr_dp_b
    return r, dr_dp_a, dr_dphi_a, dr_dp_b, dr_dphi_b


def safe_distance(p_a, phi_a, size_a, p_b, phi_b, size_b, eps=0.02, delta=8.0):
    """Minimum safe centre distance ``r`` of Eq. (10), built from Eq. (8a)-(8b) and Eq. (9a)-(9c).

    Parameters
    ----------
    p_a, p_b : (..., 2) array
        Rectangle centres [m].
    phi_a, phi_b : (...) array
        Orientation of each rectangle's length axis [rad].
    size_a, size_b : (..., 2) array
        ``(length, width)`` [m], finite and > 0.
    eps : float
        Smoothing constant ``epsilon > 0`` of Eq. (8) and (9) (a pure number in (8), a
        length in (9); see DESIGN.md section 2c).
    delta : float
        Power-mean exponent ``delta > 0`` of Eq. (10) (the paper asks ``delta >= 2``; any
        ``delta > 0`` keeps the envelope conservative).

    Returns
    -------
    r : (...) array
        ``r_ab = r_ba`` [m], symmetric in ``a`` and ``b``; ``|p_b - p_a| > r`` implies the
        rectangles are disjoint. All inputs broadcast together (leading axes).

    Raises
    ------
    ValueError
        If ``eps`` or ``delta`` is not a finite number > 0, a size is not finite and > 0,
        or a last axis is not of length 2.
    """
    return _core(p_a, phi_a, size_a, p_b, phi_b, size_b, eps, delta, grad=False)


def safe_distance_and_grad(p_a, phi_a, size_a, p_b, phi_b, size_b, eps=0.02, delta=8.0):
    """Eq. (10) and its analytic gradient (hand-written chain rule through Eq. (8), (9), (10)).

    Arguments as :func:`safe_distance`.

    Returns
    -------
    r : (...) array
        Eq. (10) [m].
    dr_dp_a : (..., 2) array
        ``dr/dp_a`` [m/m].
    dr_dphi_a : (...) array
        ``dr/dphi_a`` [m/rad].
    dr_dp_b : (..., 2) array
        ``dr/dp_b = -dr/dp_a`` (``r`` depends on the centres only through ``p_b - p_a``).
    dr_dphi_b : (...) array
        ``dr/dphi_b`` [m/rad].

    Notes
    -----
    The gradient of the power mean, ``dr/dvarrho = (r / varrho)^(delta + 1) / 2``, is smooth
    across ``varrho_ab = varrho_ba``, so the overflow-safe min/max evaluation of ``r``
    introduces no kink. At coincident centres (``p_a == p_b``) the direction ``psi`` is
    undefined (taken as ``atan2(0, 0) = 0``) and the position gradient is meaningless,
    but finite: ``D^2`` is floored at 1e-300.
    """
    return _core(p_a, phi_a, size_a, p_b, phi_b, size_b, eps, delta, grad=True)


def _varrho_bound(l_own, w_own, l_other, w_other, eps):
    # Upper bounds on beta^2 + gamma^2 and lower bound on tau, see safe_distance_bound.
    ew = 0.5 * eps * (l_other + w_other)
    A1 = 0.5 * l_own + ew
    A2 = 0.5 * w_own + ew
    P = l_other * A1 + w_other * A2
    Q = w_other * A1 + l_other * A2
    s2 = A1 * A1 + A2 * A2 + np.hypot(P, Q) + 0.25 * (l_other + w_other) ** 2
    mn = 0.5 * np.minimum(l_other, w_other)
    b_lo = 0.5 * l_own + mn
    g_lo = 0.5 * w_own + mn
    tau = b_lo * g_lo / np.hypot(b_lo, g_lo)
    k = eps / tau
    return np.sqrt(s2) * (np.sqrt(1.0 + k * k) + k)


def safe_distance_bound(size_a, size_b, eps=0.02, delta=None):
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
    la, wa = size_a[..., 0], size_a[..., 1]
    lb, wb = size_b[..., 0], size_b[..., 1]
    bound_ab = _varrho_bound(la, wa, lb, wb, eps)
    bound_ba = _varrho_bound(lb, wb, la, wa, eps)
    bound = np.maximum(bound_ab, bound_ba)
    if delta is not None:
        delta = _check_positive_scalar("delta", delta)
        bound = np.minimum(bound, 2.0 ** (1.0 / delta) * np.minimum(bound_ab, bound_ba))
    return bound


# -- a rectangle against a circle --------------------------------------------------------------


def _check_radius(name, radius):
    radius = np.asarray(radius, dtype=float)
    if radius.size and not (radius.min() > 0.0 and radius.max() < np.inf):
        bad = radius[~(np.isfinite(radius) & (radius > 0.0))].ravel()[0]
        raise ValueError(f"{name} must hold finite radii > 0 [m], got {float(bad)!r}")
    return radius


def _circle_core(p_a, phi_a, size_a, center, radius, eps, grad):
    eps = _check_positive_scalar("eps", eps)
    size_a = _check_size("size_a", size_a)
    p_a = _check_point("p_a", p_a)
    center = _check_point("center", center)
    radius = _check_radius("radius", radius)
    phi_a = np.asarray(phi_a, dtype=float)
    e2 = eps * eps
    # The bounding box of the Minkowski sum of the rectangle and the disc, in the link's frame.
    beta = 0.5 * size_a[..., 0] + radius
    gamma = 0.5 * size_a[..., 1] + radius
    dx = center[..., 0] - p_a[..., 0]
    dy = center[..., 1] - p_a[..., 1]
    cA, sA = np.cos(phi_a), np.sin(phi_a)
    D = np.hypot(dx, dy)
    pos = D > 0.0
    Dsafe = np.where(pos, D, 1.0)
    ux = np.where(pos, dx, 1.0) / Dsafe
    uy = dy / Dsafe
    ca = ux * cA + uy * sA  # cos(psi - phi_a)
    sa = uy * cA - ux * sA  # sin(psi - phi_a)
    r, _, _, d_a = _varrho(beta, gamma, ca, sa, eps, e2, grad)
    if not grad:
        return r
    # r depends on the pose only through a = psi - phi_a: dr/dphi_a = -dr/da, dr/dpsi = dr/da,
    # dpsi/dc = [-dy, dx] / D^2.
    k = d_a / np.maximum(D * D, _D2_FLOOR)
    dr_dc = np.stack([-dy * k, dx * k], axis=-1)
    return r, -dr_dc, -d_a, dr_dc


def circle_safe_distance(p_a, phi_a, size_a, center, radius, eps=0.02):
    """Safe centre distance ``r`` between a rectangle (a link) and a circle, in the spirit of
    eqs. (8)-(10): ``r = varrho(beta, gamma, a)`` of Eq. (9a)-(9c) with ``beta = l/2 + R``,
    ``gamma = w/2 + R`` and ``a = psi - phi_a``, ``psi`` the direction from the rectangle's
    centre to the circle's. ``|center - p_a| > r`` implies the two do not overlap.

    Parameters
    ----------
    p_a : (..., 2) array
        The rectangle's centre [m].
    phi_a : (...) array
        Its length axis [rad].
    size_a : (..., 2) array
        Its ``(length, width)`` [m], finite and > 0.
    center : (..., 2) array
        The circle's centre [m].
    radius : (...) array
        Its radius ``R`` [m], finite and > 0.
    eps : float
        The smoothing ``epsilon > 0`` of Eq. (9) (a length there).

    Returns
    -------
    r : (...) array [m]; all inputs broadcast together.

    Proof of conservativeness
    -------------------------
    Let ``A`` be the centred rectangle (half sides ``l/2`` along its axis ``e1``, ``w/2``
    along ``e2``) and ``B_R`` the disc of radius ``R`` about the origin. The rectangle and the
    circle overlap (share a point) iff ``d = center - p_a`` lies in the Minkowski sum
    ``K = A (+) B_R``. A point ``x + v`` of ``K`` (``x`` in ``A``, ``|v| <= R``) has
    ``|(x + v).e1| <= l/2 + R = beta`` and ``|(x + v).e2| <= w/2 + R = gamma``, so ``K`` lies in
    the box ``Q`` of half sides ``(beta, gamma)`` in the rectangle's frame. ``Q`` is convex and
    holds the origin, so the ray from the origin at angle ``a`` from ``e1`` leaves ``Q`` for
    good at ``t_Q(a) = min(beta / |cos a|, gamma / |sin a|) = beta gamma / max(gamma |cos a|,
    beta |sin a|)``. With ``u, v = gamma cos a +- beta sin a``, ``|u| + |v| = 2 max(gamma |cos
    a|, beta |sin a|)``, so at ``eps = 0`` Eq. (9c) is exactly ``t_Q(a)``; with ``eps > 0`` each
    term of its denominator, ``s(x) - eps = x^2 / (s(x) + eps)``, is ``<= |x|``, so
    ``varrho >= t_Q``. Hence ``D = |d| > r >= t_Q(a)`` puts ``d`` outside the closed box ``Q``,
    outside ``K``, and the exact distance (``safety.circle_rectangle_distance``) is > 0.

    No power mean (Eq. (10)) is needed: it combines the boxes of two frames (each rectangle's)
    because the Minkowski sum of two rectangles is their intersection; a disc has no frame of
    its own (it is rotation invariant), and its Minkowski sum with the rectangle is bounded by
    the one box ``Q``. So ``delta`` does not enter; ``r`` exceeds the exact contact distance
    only by the ``eps`` rounding and near ``Q``'s corners, which the disc rounds off.
    """
    return _circle_core(p_a, phi_a, size_a, center, radius, eps, grad=False)


def circle_safe_distance_and_grad(p_a, phi_a, size_a, center, radius, eps=0.02):
    """:func:`circle_safe_distance` and its analytic gradient (chain rule through Eq. (9),
    ``safe_distance._varrho``'s ``d/da``). Arguments as there.

    Returns
    -------
    r : (...) array [m].
    dr_dp_a : (..., 2) array
        ``dr/dp_a`` [m/m] (``= -dr/dcenter``: ``r`` depends on the centres only through the
        direction ``psi`` of ``center - p_a``).
    dr_dphi_a : (...) array
        ``dr/dphi_a`` [m/rad] (``= -dr/da``, ``a = psi - phi_a``).
    dr_dcenter : (..., 2) array
        ``dr/dcenter = (dr/da) [-dy, dx] / D^2`` [m/m]; at coincident centres ``D^2`` is floored
        at 1e-300 (as in :func:`safe_distance_and_grad`).
    """
    return _circle_core(p_a, phi_a, size_a, center, radius, eps, grad=True)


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
    beta = 0.5 * size_a[..., 0] + radius
    gamma = 0.5 * size_a[..., 1] + radius
    diag = np.hypot(beta, gamma)
    k = eps * diag / (beta * gamma)  # eps / tau
    return diag * (np.sqrt(1.0 + k * k) + k)
