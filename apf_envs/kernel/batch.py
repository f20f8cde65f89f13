"""The array API's compiled loops: the certified floor, the safe distance, the exact rectangle
distance, the potential and the chain kinematics and dynamics over a batch (what
``safe_distance``, ``safety`` and ``dynamics`` run).
"""

from __future__ import annotations

import math

import numpy as np
from numba import vectorize

from .common import _jit, Kin
from .geometry import (
    _circle_safe_distance, _circle_safe_distance_grad, _envelope, _envelope_grad, _exact, _point_rectangle, _potential
)
from .dynamics import _centre_forces, _kinematics, _mass_block, _wrench


@_jit
def _certified_floor(r, rho, root):
    """The clearance a bound V <= V_bar certifies (DESIGN.md 3), root = sqrt(V_bar):
    D - r >= sqrt(r^2 + X) - r, X = ((r + rho)^2 - r^2) / (1 + root) (eq. (7) solved for D)."""
    return math.sqrt(r * r + ((r + rho) ** 2 - r * r) / (1.0 + root)) - r


@vectorize(["float64(float64, float64, float64)"], cache=True)
def certified_floor_ufunc(r, rho, V_bar):
    """``_certified_floor`` as a broadcasting ufunc of (r, rho, V_bar) (``safety.certified_floor``)."""
    return _certified_floor(r, rho, math.sqrt(V_bar))


# -- the public array API's loops (``safe_distance``, ``safety``, ``shield``) ----------------
@_jit
def safe_distance_batch(PA, PHA, SA, PB, PHB, SB, eps, delta, grad, OUT):
    """The envelope of eq. (10) at B pairs of rounded bodies (``_envelope``, with ``grad``
    ``_envelope_grad``; two rectangles: ``_safe_distance`` itself): centres PA, PB (B, 2) [m], angles
    PHA, PHB (B,) [rad], SA, SB (B, 3) (length, width, rounding radius) [m]; into OUT (B, 6) =
    [r, D, dr/dp_b (x, y), dr/dphi_a, dr/dphi_b] (the gradient columns only with grad)."""
    for k in range(PA.shape[0]):
        pose_a = (PA[k, 0], PA[k, 1], math.cos(PHA[k]), math.sin(PHA[k]), SA[k, 0], SA[k, 1])
        pose_b = (PB[k, 0], PB[k, 1], math.cos(PHB[k]), math.sin(PHB[k]), SB[k, 0], SB[k, 1])
        if grad:
            r, D, gx, gy, da, db = _envelope_grad(pose_a, SA[k, 2], pose_b, SB[k, 2], eps, delta)
            OUT[k, 0], OUT[k, 1], OUT[k, 2], OUT[k, 3], OUT[k, 4], OUT[k, 5] = r, D, gx, gy, da, db
        else:
            OUT[k, 0], OUT[k, 1] = _envelope(pose_a, SA[k, 2], pose_b, SB[k, 2], eps, delta)


@_jit
def circle_safe_distance_batch(PA, PHA, SA, C, R, eps, grad, OUT):
    """The circle envelope at B pairs (``_circle_safe_distance``, with ``grad``
    ``_circle_safe_distance_grad``): link centres PA (B, 2), angles PHA (B,), sizes SA (B, 2);
    circle centres C (B, 2), radii R (B,); into OUT (B, 5) = [r, D, dr/dc (x, y), dr/dphi_a]."""
    for k in range(PA.shape[0]):
        pose_a = (PA[k, 0], PA[k, 1], math.cos(PHA[k]), math.sin(PHA[k]), SA[k, 0], SA[k, 1])
        if grad:
            r, D, gx, gy, da = _circle_safe_distance_grad(pose_a, C[k, 0], C[k, 1], R[k], eps)
            OUT[k, 0], OUT[k, 1], OUT[k, 2], OUT[k, 3], OUT[k, 4] = r, D, gx, gy, da
        else:
            OUT[k, 0], OUT[k, 1] = _circle_safe_distance(pose_a, C[k, 0], C[k, 1], R[k], eps)


@_jit
def rectangle_distance_batch(CA, AA, SA, CB, AB, SB, OUT):
    """The exact distance at B pairs of rounded bodies (``_exact``; two rectangles, ``rect_distance``):
    centres CA, CB (B, 2), angles AA, AB (B,), SA, SB (B, 3) (length, width, rounding radius); into
    OUT (B,) [m]."""
    ca, cb = np.empty((4, 2)), np.empty((4, 2))
    for k in range(CA.shape[0]):
        OUT[k] = _exact((CA[k, 0], CA[k, 1], math.cos(AA[k]), math.sin(AA[k]), SA[k, 0], SA[k, 1]), SA[k, 2],
                        (CB[k, 0], CB[k, 1], math.cos(AB[k]), math.sin(AB[k]), SB[k, 0], SB[k, 1]), SB[k, 2], ca, cb)


@_jit
def point_rectangle_batch(P, C, A, S, OUT):
    """``_point_rectangle`` at B points P (B, 2) and rectangles (centres C (B, 2), angles A
    (B,), sizes S (B, 2)); into OUT (B, 3) = [distance, gradient x, y]."""
    for k in range(P.shape[0]):
        OUT[k, 0], OUT[k, 1], OUT[k, 2] = _point_rectangle(P[k, 0], P[k, 1], C[k, 0], C[k, 1], math.cos(A[k]),
                                                           math.sin(A[k]), S[k, 0], S[k, 1])


@_jit
def potential_batch(D, R, RHO, OUT):
    """Eq. (7) (``_potential``) at B points: D, R, RHO (B,); into OUT (B, 3) = [V, dV/dD, dV/dr]."""
    for k in range(D.shape[0]):
        OUT[k, 0], OUT[k, 1], OUT[k, 2] = _potential(D[k], R[k], RHO[k])


# -- the public array API's loops (``dynamics``): one arm at B states ------------------------
@_jit
def _arm_kin(J0, C, A, X, b):
    """State b's ``Kin`` as views of ``dynamics.Kinematics`` arrays flattened to (B, ...)."""
    n = C.shape[1]
    return Kin(J0[b, :n, 0], J0[b, :n, 1], C[b, :, 0], C[b, :, 1], A[b], X[b, :, 0], X[b, :, 1])


@_jit
def chain_kinematics(Q, lengths, base, J0, C, A, X):
    """``dynamics.forward_kinematics`` (``_kinematics``) of one arm at the states Q (B, n):
    base (1, 2); into joints J0 (B, n + 1, 2), centres C (B, n, 2), angles A (B, n), axes X
    (B, n, 2)."""
    n = Q.shape[1]
    start = np.array([0, n])
    for b in range(Q.shape[0]):
        _kinematics(Q[b], start, lengths, base, _arm_kin(J0, C, A, X, b))
        J0[b, n, 0] = J0[b, n - 1, 0] + lengths[n - 1] * X[b, n - 1, 0]
        J0[b, n, 1] = J0[b, n - 1, 1] + lengths[n - 1] * X[b, n - 1, 1]


@_jit
def chain_mass_matrix(J0, C, A, X, masses, inertias, M):
    """``_mass_block`` of one arm at B states (flattened ``Kinematics``) into M (B, n, n)."""
    for b in range(C.shape[0]):
        k = _arm_kin(J0, C, A, X, b)
        _mass_block(0, C.shape[1], k.ox, k.oy, k.cx, k.cy, masses, inertias, M[b])


@_jit
def chain_bias(J0, C, A, X, DQ, lengths, masses, g0, OUT):
    """C(q, dq) dq + g(q) of eq. (3) (``_centre_forces`` with sign +1, then ``_wrench``) of one
    arm at B states: DQ (B, n) [rad/s], g0 [m/s^2]; into OUT (B, n) [N m]."""
    n = C.shape[1]
    fx, fy, mz, half = np.empty(n), np.empty(n), np.zeros(n), np.full(n, 0.5)
    for b in range(C.shape[0]):
        kin = _arm_kin(J0, C, A, X, b)
        _centre_forces(DQ[b], 0, n, lengths, half, kin.ux, kin.uy, masses, (1.0, g0), (fx, fy))
        _wrench(0, n, kin.ox, kin.oy, kin.cx, kin.cy, fx, fy, mz, OUT[b])


@_jit
def chain_wrench(J0, C, A, X, F, T, OUT):
    """J^T F + G^T T (``_wrench``) of one arm at B states: F (B, n, 2) [N] at the link centres,
    T (B, n) [N m]; into OUT (B, n) [N m]."""
    n = C.shape[1]
    for b in range(C.shape[0]):
        k = _arm_kin(J0, C, A, X, b)
        _wrench(0, n, k.ox, k.oy, k.cx, k.cy, F[b, :, 0], F[b, :, 1], T[b], OUT[b])
