"""Stage 2, kinematics and dynamics of the planar chains: link poses (eq. (1)), the wrench of
link forces on the joints, the centre forces of ``C(q, dq) dq`` and gravity, and the mass
matrix blocks of eq. (3).
"""

from __future__ import annotations

import math

import numpy as np

from .common import _jit, Kin


@_jit(borrow=True)
def _kinematics(q, arm_start, lengths, bases, kin):
    """phi_j = q_1 + ... + q_j; o_j = o_{j-1} + l_j u_j; p_j = o_{j-1} + l_j u_j / 2 (DESIGN.md
    2, ``dynamics.forward_kinematics``) into kin (a ``Kin``): arms arm_start[i]:arm_start[i + 1]
    with link lengths ``lengths``, joint 0 of arm i at bases[i]."""
    ox, oy, cx, cy, phi, ux, uy = kin
    for i in range(arm_start.shape[0] - 1):
        x, y, ang = bases[i, 0], bases[i, 1], 0.0
        for j in range(arm_start[i], arm_start[i + 1]):
            ang += q[j]
            c, s = math.cos(ang), math.sin(ang)
            ox[j], oy[j] = x, y
            cx[j] = x + 0.5 * lengths[j] * c
            cy[j] = y + 0.5 * lengths[j] * s
            x += lengths[j] * c
            y += lengths[j] * s
            phi[j], ux[j], uy[j] = ang, c, s


@_jit(borrow=True)
def _velocities(dq, arm_start, lengths, kin, vel):
    """The time derivative of eq. (1)'s poses at joint velocities dq: Omega_j = dq_1 + ... + dq_j
    (the link's angular velocity) and the link centre's velocity v_j = sum_{k<j} l_k Omega_k
    u_k^perp + l_j Omega_j u_j^perp / 2, u^perp = (-sin phi, cos phi), into vel (3, nq): rows
    v_x, v_y, Omega, from the unit vectors of kin (a ``Kin`` filled by ``_kinematics``)."""
    ux, uy = kin.ux, kin.uy
    for i in range(arm_start.shape[0] - 1):
        om, vx, vy = 0.0, 0.0, 0.0
        for j in range(arm_start[i], arm_start[i + 1]):
            om += dq[j]
            h = 0.5 * lengths[j] * om
            vel[0, j] = vx - h * uy[j]
            vel[1, j] = vy + h * ux[j]
            vel[2, j] = om
            vx -= 2.0 * h * uy[j]
            vy += 2.0 * h * ux[j]


@_jit
def _new_kin(nq):
    return Kin(np.empty(nq), np.empty(nq), np.empty(nq), np.empty(nq), np.empty(nq), np.empty(nq), np.empty(nq))


@_jit(borrow=True)
def _wrench(lo, hi, ox, oy, cx, cy, fx, fy, mz, out):
    """tau_m = sum_{j >= m} (p_j - o_m) x F_j + T_j over one arm's links [lo, hi)
    (``dynamics.wrench_to_torque``): o the joints, p the link centres (the primitives take
    arrays, not a ``Kin``: see ``_body``)."""
    for m in range(lo, hi):
        t = 0.0
        for j in range(m, hi):
            t += (cx[j] - ox[m]) * fy[j] - (cy[j] - oy[m]) * fx[j] + mz[j]
        out[m] = t


@_jit(borrow=True)
def _centre_forces(dq, lo, hi, lengths, com, ux, uy, masses, coef, out):
    """Forces on the links' centres of mass of one arm [lo, hi) for its bias torques (eq. (3)):
    sign m_j a_j with a_j the accelerations of the centres of mass at ddq = 0
    (``dynamics._centre_accelerations``: Omega_k = dq_1 + ... + dq_k, a_j = -sum_{k<j} l_k
    Omega_k^2 u_k - c_j l_j Omega_j^2 u_j, c_j = com[j], 1/2 at the link centre), plus (0, m_j
    g0), with coef = (sign, g0), into out = (fx, fy); J^T of them at the centres of mass
    (``_wrench``) is sign C(q, dq) dq + g(q)."""
    sign, g0 = coef
    fx, fy = out
    om, ax, ay = 0.0, 0.0, 0.0
    for j in range(lo, hi):
        om += dq[j]
        w2 = om * om * lengths[j]
        sx, sy = -w2 * ux[j], -w2 * uy[j]
        fx[j] = sign * masses[j] * (ax + com[j] * sx)
        fy[j] = sign * masses[j] * (ay + com[j] * sy)
        if g0 != 0.0:
            fy[j] += masses[j] * g0
        ax += sx
        ay += sy


@_jit(borrow=True)
def _mass_block(lo, hi, ox, oy, cx, cy, masses, inertias, M):
    """One arm's M of eq. (3) into rows lo..hi, columns 0..n of M: M = sum_j m_j J_j^T J_j +
    I_j G_j^T G_j, i.e. M_mk = sum_{j >= max(m, k)} m_j (p_j - o_m).(p_j - o_k) + I_j."""
    n = hi - lo
    for m in range(n):
        for k in range(m, n):
            t = 0.0
            for j in range(lo + k, hi):
                t += masses[j] * ((cx[j] - ox[lo + m]) * (cx[j] - ox[lo + k])
                                  + (cy[j] - oy[lo + m]) * (cy[j] - oy[lo + k])) + inertias[j]
            M[lo + m, k] = t
            M[lo + k, m] = t
