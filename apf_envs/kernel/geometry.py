"""Stage 1, geometry: the safe distance r of a rectangle pair and of a rectangle and a circle
(eq. (5), with gradients), the same for rounded bodies (every shape, ``_envelope``), the APF
potential of eq. (7), a point against a rectangle, and the exact distance of the audit
(separating-axis theorem).
"""

from __future__ import annotations

import math

import numpy as np

from .common import _jit, O_COS, O_LEN, O_SIN, O_WID, O_X, O_Y


@_jit
def _pow(x, p):
    """x ** p, by repeated squaring when p is a small whole number (eq. (10) with delta = 8)."""
    if p == math.floor(p) and 0.0 < p <= 64.0:
        n = int(p)
        out = 1.0
        while n:
            if n & 1:
                out *= x
            x *= x
            n >>= 1
        return out
    return x ** p


@_jit
def _direction(dx, dy):
    """(D, unit vector) of the offset (dx, dy): the direction psi of eq. (9); (1, 0) at D = 0
    (atan2(0, 0) = 0)."""
    D = math.hypot(dx, dy)
    if D > 0.0:
        return D, dx / D, dy / D
    return D, 1.0, 0.0


@_jit(borrow=True)
def _safe_distance(pose_a, pose_b, eps, delta, R=0.0):
    """r of eq. (10) alone (``safe_distance.safe_distance``, one pair) and D. A pose is a tuple
    (x, y, cos phi, sin phi, length, width) of a rectangle [m, -, -, m, m]. R: the sum of the
    two bodies' rounding radii (``_envelope``; 0 for two rectangles), added to eq. (8)'s beta and gamma."""
    pax, pay, cA, sA, la, wa = pose_a
    pbx, pby, cB, sB, lb, wb = pose_b
    e2 = eps * eps
    dx = pbx - pax
    dy = pby - pay
    c = cA * cB + sA * sB
    sn = sA * cB - cA * sB
    sc = math.sqrt(e2 + c * c)
    ss = math.sqrt(e2 + sn * sn)
    D, ux, uy = _direction(dx, dy)
    x = _varrho_only(0.5 * (la + lb * sc + wb * ss) + R, 0.5 * (wa + lb * ss + wb * sc) + R, ux * cA + uy * sA,
                     uy * cA - ux * sA, eps, e2)
    y = _varrho_only(0.5 * (lb + la * sc + wa * ss) + R, 0.5 * (wb + la * ss + wa * sc) + R, ux * cB + uy * sB,
                     uy * cB - ux * sB, eps, e2)
    m = min(x, y)
    M = max(x, y)
    return m * (2.0 / (1.0 + _pow(m / M, delta))) ** (1.0 / delta), D


@_jit
def _varrho_only(beta, gamma, ca, sa, eps, e2):
    u = gamma * ca + beta * sa
    v = gamma * ca - beta * sa
    zeta = math.sqrt(e2 + u * u)
    eta = math.sqrt(e2 + v * v)
    return 2.0 * beta * gamma / (u * u / (zeta + eps) + v * v / (eta + eps))


@_jit
def _varrho(beta, gamma, ca, sa, eps, e2):
    """Eq. (9a)-(9c) and d/dbeta, d/dgamma, d/da (``safe_distance._varrho``)."""
    u = gamma * ca + beta * sa
    v = gamma * ca - beta * sa
    zeta = math.sqrt(e2 + u * u)
    eta = math.sqrt(e2 + v * v)
    den = u * u / (zeta + eps) + v * v / (eta + eps)
    rho = 2.0 * beta * gamma / den
    ku = u / zeta
    kv = v / eta
    kd = ku - kv
    ks = ku + kv
    inv = 1.0 / den
    d_beta = (2.0 * gamma - rho * sa * kd) * inv
    d_gamma = (2.0 * beta - rho * ca * ks) * inv
    d_a = -rho * (beta * ca * kd - gamma * sa * ks) * inv
    return rho, d_beta, d_gamma, d_a


@_jit(borrow=True)
def _safe_distance_grad(pose_a, pose_b, eps, delta, R=0.0):
    """r of eq. (10) (eqs. (8)-(10)) and dr/dp_b (= -dr/dp_a), dr/dphi_a, dr/dphi_b
    (``safe_distance._core`` with grad, one pair). R as in ``_safe_distance`` (a constant: the
    derivatives of beta and gamma do not change)."""
    pax, pay, cA, sA, la, wa = pose_a
    pbx, pby, cB, sB, lb, wb = pose_b
    e2 = eps * eps
    dx = pbx - pax
    dy = pby - pay
    c = cA * cB + sA * sB
    sn = sA * cB - cA * sB
    sc = math.sqrt(e2 + c * c)
    ss = math.sqrt(e2 + sn * sn)
    beta_a = 0.5 * (la + lb * sc + wb * ss) + R
    gamma_a = 0.5 * (wa + lb * ss + wb * sc) + R
    beta_b = 0.5 * (lb + la * sc + wa * ss) + R
    gamma_b = 0.5 * (wb + la * ss + wa * sc) + R
    D, ux, uy = _direction(dx, dy)
    ca_a = ux * cA + uy * sA
    sa_a = uy * cA - ux * sA
    ca_b = ux * cB + uy * sB
    sa_b = uy * cB - ux * sB
    x, dx_beta, dx_gamma, dx_a = _varrho(beta_a, gamma_a, ca_a, sa_a, eps, e2)
    y, dy_beta, dy_gamma, dy_a = _varrho(beta_b, gamma_b, ca_b, sa_b, eps, e2)
    m = min(x, y)
    M = max(x, y)
    r = m * (2.0 / (1.0 + _pow(m / M, delta))) ** (1.0 / delta)
    wx = 0.5 * _pow(r / x, delta + 1.0)
    wy = 0.5 * _pow(r / y, delta + 1.0)
    cs = 0.5 * c * sn
    isc = cs / sc
    iss = cs / ss
    dbeta_a = wb * iss - lb * isc
    dgamma_a = lb * iss - wb * isc
    dbeta_b = wa * iss - la * isc
    dgamma_b = la * iss - wa * isc
    dr_ddphi = wx * (dx_beta * dbeta_a + dx_gamma * dgamma_a) + wy * (dy_beta * dbeta_b + dy_gamma * dgamma_b)
    ta = wx * dx_a
    tb = wy * dy_a
    dr_dpsi = ta + tb
    k = dr_dpsi / max(D * D, 1e-300)
    return r, D, -dy * k, dx * k, dr_ddphi - ta, -dr_ddphi - tb


@_jit(borrow=True)
def _circle_safe_distance(pose_a, ccx, ccy, R, eps):
    """r of the circle envelope (``safe_distance.circle_safe_distance``, one pair: link a against
    the circle of radius R at (ccx, ccy)): eq. (9) with beta = la/2 + R, gamma = wa/2 + R; and D."""
    pax, pay, cA, sA, la, wa = pose_a
    dx = ccx - pax
    dy = ccy - pay
    D, ux, uy = _direction(dx, dy)
    return _varrho_only(0.5 * la + R, 0.5 * wa + R, ux * cA + uy * sA, uy * cA - ux * sA, eps, eps * eps), D


@_jit(borrow=True)
def _circle_safe_distance_grad(pose_a, ccx, ccy, R, eps):
    """The circle envelope r, D, dr/dc (= -dr/dp_a) and dr/dphi_a
    (``safe_distance.circle_safe_distance_and_grad``, one pair)."""
    pax, pay, cA, sA, la, wa = pose_a
    dx = ccx - pax
    dy = ccy - pay
    D, ux, uy = _direction(dx, dy)
    r, _, _, d_a = _varrho(0.5 * la + R, 0.5 * wa + R, ux * cA + uy * sA, uy * cA - ux * sA, eps, eps * eps)
    k = d_a / max(D * D, 1e-300)
    return r, D, -dy * k, dx * k, -d_a


# -- rounded bodies: every shape is a core rectangle swept by a disc (apf_envs.shapes) ---------
# A body of extents (l, w) and rounding radius R is the set of points within R of its core, the
# rectangle (l - 2R, w - 2R) of the same pose: a rectangle (R = 0), a capsule (a segment: w = 2R), a
# circle (a point: l = w = 2R). Every pair's envelope, exact distance and culling bound below is the
# rectangles' construction on the cores with the radii added, so a shape of this family needs no code
# here (``apf_envs.shapes``). The proofs are in ``safe_distance.rounded_safe_distance``.
@_jit(inline="always")
def _core(pose, R):
    """The core rectangle's pose of a body of pose (extents) ``pose`` and rounding radius R."""
    x, y, c, s, l, w = pose
    return (x, y, c, s, max(l - 2.0 * R, 0.0), max(w - 2.0 * R, 0.0))


@_jit(borrow=True)
def _envelope(pose_a, Ra, pose_b, Rb, eps, delta):
    """r and D of the pair's envelope: eq. (10) on the cores with beta and gamma grown by Ra + Rb; when
    b's core is a point (a circle), one eq. (9) radius of a's core grown by Ra + Rb (``_circle_safe_distance``)."""
    ca, cb = _core(pose_a, Ra), _core(pose_b, Rb)
    if cb[4] == 0.0 and cb[5] == 0.0:
        return _circle_safe_distance(ca, pose_b[0], pose_b[1], Ra + Rb, eps)
    return _safe_distance(ca, cb, eps, delta, Ra + Rb)


@_jit(borrow=True)
def _envelope_grad(pose_a, Ra, pose_b, Rb, eps, delta):
    """``_envelope`` with its gradient: r, D, dr/dp_b (x, y) (= -dr/dp_a), dr/dphi_a, dr/dphi_b."""
    ca, cb = _core(pose_a, Ra), _core(pose_b, Rb)
    if cb[4] == 0.0 and cb[5] == 0.0:
        r, D, gx, gy, da = _circle_safe_distance_grad(ca, pose_b[0], pose_b[1], Ra + Rb, eps)
        return r, D, gx, gy, da, 0.0
    return _safe_distance_grad(ca, cb, eps, delta, Ra + Rb)


@_jit(borrow=True)
def _exact(pose_a, Ra, pose_b, Rb, corners_a, corners_b):
    """The exact signed distance of two rounded bodies: their cores' (``rect_distance``; b's core a point,
    ``_point_rectangle``) less Ra + Rb. corners_a, corners_b: (4, 2) scratch."""
    ca, cb = _core(pose_a, Ra), _core(pose_b, Rb)
    if cb[4] == 0.0 and cb[5] == 0.0:
        return _point_rectangle(pose_b[0], pose_b[1], ca[0], ca[1], ca[2], ca[3], ca[4], ca[5])[0] - (Ra + Rb)
    return rect_distance(ca, cb, corners_a, corners_b) - (Ra + Rb)


@_jit(inline="always")
def _half_extent(l, w, R):
    """The radius about its centre of a body of extents (l, w) and rounding R: its core's half diagonal plus R."""
    lc, wc = max(l - 2.0 * R, 0.0), max(w - 2.0 * R, 0.0)
    return 0.5 * math.sqrt(lc * lc + wc * wc) + R


@_jit(borrow=True)
def _sphere_obstacle(px, py, obs, rad, o):
    """Exact distance from the point (px, py) [m] to obstacle o (a row of ``World.obs``, rounding radius
    rad) and its gradient w.r.t. the point: ``_point_rectangle`` to its core less rad (a point core, a
    circle: ``|p - c_o| - R``)."""
    lc, wc = max(obs[o, O_LEN] - 2.0 * rad, 0.0), max(obs[o, O_WID] - 2.0 * rad, 0.0)
    if lc == 0.0 and wc == 0.0:
        rx, ry = px - obs[o, O_X], py - obs[o, O_Y]
        dist = math.sqrt(rx * rx + ry * ry)
        dm = max(dist, 1e-300)
        return dist - rad, rx / dm, ry / dm
    d, gx, gy = _point_rectangle(px, py, obs[o, O_X], obs[o, O_Y], obs[o, O_COS], obs[o, O_SIN], lc, wc)
    return d - rad, gx, gy


@_jit  # D = r exactly: inf, as in numpy (a state never accepted), not a raise
def _potential(D, r, rho):
    """Eq. (7): V, dV/dD, dV/dr (``shield.avoidance_potential``)."""
    x = D * D
    R = r + rho
    den = x - r * r
    f = min(0.0, (x - R * R) / den)
    two_f_over_den = 2.0 * f / den
    return f * f, two_f_over_den * (R * R - r * r) / den * 2.0 * D, two_f_over_den * (-2.0 * R + 2.0 * r * f)


@_jit(borrow=True)
def _point_rectangle(px, py, ocx, ocy, oc, os, olen, owid):
    """Exact signed distance from a point to a rectangle and its gradient
    (``safety.point_rectangle_distance``)."""
    rx, ry = px - ocx, py - ocy
    q1 = rx * oc + ry * os
    q2 = -rx * os + ry * oc
    d1 = abs(q1) - 0.5 * olen
    d2 = abs(q2) - 0.5 * owid
    o1 = max(d1, 0.0)
    o2 = max(d2, 0.0)
    outside = math.hypot(o1, o2)
    dist = outside + min(max(d1, d2), 0.0)
    s1 = 1.0 if q1 >= 0.0 else -1.0
    s2 = 1.0 if q2 >= 0.0 else -1.0
    if outside > 0.0:
        g1, g2 = o1 / outside * s1, o2 / outside * s2
    elif d1 >= d2:
        g1, g2 = s1, 0.0
    else:
        g1, g2 = 0.0, s2
    return dist, g1 * oc - g2 * os, g1 * os + g2 * oc


@_jit(borrow=True)
def _body(k, nq, cx, cy, ux, uy, obs):
    """Centre and axis (cos, sin) of body k: link k < nq, else obstacle k - nq. (Arrays, not a
    ``Kin``: from a caller that counts references, a NamedTuple of arrays passed in a hot loop
    costs a reference count per array; the callers here borrow, ``_jit``.)"""
    if k < nq:
        return cx[k], cy[k], ux[k], uy[k]
    o = k - nq
    return obs[o, O_X], obs[o, O_Y], obs[o, O_COS], obs[o, O_SIN]


# -- the exact audit and the per-arm report of the envs -------------------------------------
_SIGNS = np.array([[-1.0, -1.0], [1.0, -1.0], [1.0, 1.0], [-1.0, 1.0]])


@_jit(borrow=True)
def _corners(cx, cy, c, s, l, w, out):
    for k in range(4):
        hx = 0.5 * l * _SIGNS[k, 0]
        hy = 0.5 * w * _SIGNS[k, 1]
        out[k, 0] = cx + hx * c + hy * (-s)
        out[k, 1] = cy + hx * s + hy * c


@_jit(borrow=True)
def _segment_d2(px, py, sx, sy, ex, ey):
    dx, dy = px - sx, py - sy
    ee = ex * ex + ey * ey  # 0: an edge of a core of no width (a capsule's segment, _exact)
    t = min(max((dx * ex + dy * ey) / ee, 0.0), 1.0) if ee > 0.0 else 0.0
    rx, ry = dx - t * ex, dy - t * ey
    return rx * rx + ry * ry


@_jit(borrow=True)
def rect_distance(pose_a, pose_b, corners_a, corners_b):
    """Exact signed distance between two rectangles (``safety.rectangle_distance``, one pair):
    the Euclidean distance when disjoint, minus the penetration depth (separating-axis theorem
    over the 4 edge normals) when they overlap. corners_a, corners_b: (4, 2) scratch."""
    ax, ay, ca, sa, la, wa = pose_a
    bx, by, cb, sb, lb, wb = pose_b
    dx, dy = bx - ax, by - ay
    depth = math.inf
    for k in range(4):
        if k == 0:
            nx, ny = ca, sa
        elif k == 1:
            nx, ny = -sa, ca
        elif k == 2:
            nx, ny = cb, sb
        else:
            nx, ny = -sb, cb
        h = 0.5 * (la * abs(nx * ca + ny * sa) + wa * abs(nx * (-sa) + ny * ca)) + 0.5 * (
            lb * abs(nx * cb + ny * sb) + wb * abs(nx * (-sb) + ny * cb))
        depth = min(depth, h - abs(nx * dx + ny * dy))
    if depth > 0.0:
        return -depth
    _corners(ax, ay, ca, sa, la, wa, corners_a)
    _corners(bx, by, cb, sb, lb, wb, corners_b)
    d2 = math.inf
    for i in range(4):
        j = (i + 1) % 4
        eax, eay = corners_a[j, 0] - corners_a[i, 0], corners_a[j, 1] - corners_a[i, 1]
        ebx, eby = corners_b[j, 0] - corners_b[i, 0], corners_b[j, 1] - corners_b[i, 1]
        for k in range(4):
            d2 = min(d2, _segment_d2(corners_a[k, 0], corners_a[k, 1], corners_b[i, 0], corners_b[i, 1], ebx, eby))
            d2 = min(d2, _segment_d2(corners_b[k, 0], corners_b[k, 1], corners_a[i, 0], corners_a[i, 1], eax, eay))
    return math.sqrt(d2)
