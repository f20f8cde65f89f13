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

Every function broadcasts over arbitrary leading axes; the arithmetic is the compiled
kernel's own (``kernel._safe_distance``, ``_safe_distance_grad``, ``_varrho``,
``_circle_safe_distance``), so the shield in the envs and this array API share one
implementation of each equation. The plain numpy one it replaced is the tests' oracle
(``tests/oracle/safe_distance.py``), next to shapely and finite differences.
"""

from __future__ import annotations

import numpy as np

from . import kernel
from ._bounds import (_check_point, _check_positive_scalar, _check_radius, _check_rounding, _check_size, _with_radius,
                      circle_safe_distance_bound, safe_distance_bound)  # noqa: F401 (re-exported)

__all__ = ["circle_safe_distance", "circle_safe_distance_and_grad", "circle_safe_distance_bound", "safe_distance",
           "safe_distance_and_grad", "safe_distance_bound"]


def _flat(batch, *pairs):
    """Each (array, trailing shape) broadcast to ``batch`` and flattened to (B, ...), contiguous."""
    return [np.ascontiguousarray(np.broadcast_to(a, batch + tail).reshape((-1,) + tail), dtype=float)
            for a, tail in pairs]


def _rounded(name, size, radius):
    """(..., 3) (length, width, rounding radius): the kernel's body row (``kernel.safe_distance_batch``)."""
    size = _check_size(name, size)
    return _with_radius(size, _check_rounding("radius" + name[-2:], radius, size))


def _core(p_a, phi_a, rounded_a, p_b, phi_b, rounded_b, eps, delta, grad):
    """Eqs. (8)-(10) by the kernel's primitives (``kernel._envelope``, ``_envelope_grad``; two
    rectangles: ``_safe_distance``, ``_safe_distance_grad``) over the broadcast batch; each body
    rounded_a, rounded_b given as (size, rounding radius)."""
    eps = _check_positive_scalar("eps", eps)
    delta = _check_positive_scalar("delta", delta)
    body_a = _rounded("size_a", *rounded_a)
    body_b = _rounded("size_b", *rounded_b)
    p_a = _check_point("p_a", p_a)
    p_b = _check_point("p_b", p_b)
    phi_a = np.asarray(phi_a, dtype=float)
    phi_b = np.asarray(phi_b, dtype=float)
    batch = np.broadcast_shapes(p_a.shape[:-1], phi_a.shape, body_a.shape[:-1], p_b.shape[:-1], phi_b.shape,
                                body_b.shape[:-1])
    flat = _flat(batch, (p_a, (2,)), (phi_a, ()), (body_a, (3,)), (p_b, (2,)), (phi_b, ()), (body_b, (3,)))
    out = np.empty((flat[0].shape[0], 6))
    kernel.safe_distance_batch(*flat, eps, delta, grad, out)
    r = out[:, 0].reshape(batch)[()]  # [()]: a scalar for scalar inputs
    if not grad:
        return r
    dr_dp_b = out[:, 2:4].reshape(batch + (2,))
    return r, -dr_dp_b, out[:, 4].reshape(batch)[()], dr_dp_b, out[:, 5].reshape(batch)[()]


def safe_distance(p_a, phi_a, size_a, p_b, phi_b, size_b, eps=0.02, delta=8.0, radius_a=0.0, radius_b=0.0):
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
    radius_a, radius_b : (...) array, optional
        Rounding radii [m] in ``[0, min(length, width) / 2]`` (``apf_envs.shapes``): body ``k`` is
        then its core, the ``size_k - 2 radius_k`` rectangle, swept by a disc of ``radius_k`` (a
        capsule: ``width = 2 radius``; a circle: ``length = width = 2 radius``). 0: rectangles, eq.
        (10) itself.

    Returns
    -------
    r : (...) array
        ``r_ab = r_ba`` [m], symmetric in ``a`` and ``b``; ``|p_b - p_a| > r`` implies the
        rectangles are disjoint. All inputs broadcast together (leading axes).

    Rounded bodies
    --------------
    With radii, r is eq. (10) on the cores with ``R = radius_a + radius_b`` added to every
    ``beta`` and ``gamma`` of Eq. (8); where b's core is a point (a circle), it is
    :func:`circle_safe_distance` of a's core with radius ``R``. Conservative: the bodies overlap
    iff the offset lies in ``K (+) B_R``, ``K`` the cores' Minkowski sum ``A_c (+) (-B_c)`` and
    ``B_R`` the disc; the bounding box of ``K (+) B_R`` in any frame is ``K``'s grown by ``R`` on
    every side, so ``beta + R`` and ``gamma + R`` are its half sides (with ``eps > 0``, larger), and
    the argument above (eq. (9) bounds each box's exit distance, the power mean lies above the
    smaller) applies to ``K (+) B_R`` word for word. Checked on 1e5 random capsule pairs against
    exact geometry (``tests/test_capsule.py``).

    Raises
    ------
    ValueError
        If ``eps`` or ``delta`` is not a finite number > 0, a size is not finite and > 0,
        or a last axis is not of length 2.
    """
    return _core(p_a, phi_a, (size_a, radius_a), p_b, phi_b, (size_b, radius_b), eps, delta, False)


def safe_distance_and_grad(p_a, phi_a, size_a, p_b, phi_b, size_b, eps=0.02, delta=8.0, radius_a=0.0, radius_b=0.0):
    """Eq. (10) and its analytic gradient (hand-written chain rule through Eq. (8), (9), (10)).

    Arguments as :func:`safe_distance` (the radii are constants: the chain rule is unchanged).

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
    return _core(p_a, phi_a, (size_a, radius_a), p_b, phi_b, (size_b, radius_b), eps, delta, True)


# -- a rectangle against a circle --------------------------------------------------------------


def _circle_core(p_a, phi_a, size_a, center, radius, eps, grad):
    """The circle envelope by the kernel's primitives (``kernel._circle_safe_distance``,
    ``_circle_safe_distance_grad``) over the broadcast batch."""
    eps = _check_positive_scalar("eps", eps)
    size_a = _check_size("size_a", size_a)
    p_a = _check_point("p_a", p_a)
    center = _check_point("center", center)
    radius = _check_radius("radius", radius)
    phi_a = np.asarray(phi_a, dtype=float)
    batch = np.broadcast_shapes(p_a.shape[:-1], phi_a.shape, size_a.shape[:-1], center.shape[:-1], radius.shape)
    flat = _flat(batch, (p_a, (2,)), (phi_a, ()), (size_a, (2,)), (center, (2,)), (radius, ()))
    out = np.empty((flat[0].shape[0], 5))
    kernel.circle_safe_distance_batch(*flat, eps, grad, out)
    r = out[:, 0].reshape(batch)[()]
    if not grad:
        return r
    dr_dc = out[:, 2:4].reshape(batch + (2,))
    return r, -dr_dc, out[:, 4].reshape(batch)[()], dr_dc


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
