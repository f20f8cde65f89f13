"""Stage 3, the shield families: the APF barrier over eq. (10) pairs (``_apf``), the sphere
cover (``_spheres``), the joint-limit terms, and ``_avoidance``, the avoidance torque
``tau_avoid = -dW/dq`` of eq. (6b) that dispatches between them.
"""

from __future__ import annotations

import math

from .common import APF, _jit, NO_SHIELD, O_X, O_Y, SPHERES
from .geometry import _body, _envelope, _envelope_grad, _potential, _sphere_obstacle
from .dynamics import _kinematics, _velocities, _wrench


@_jit(borrow=True)
def _note(gap, rr, p, D, r, gmin):
    """Record term p's D - r and r; return the running min gap (-inf once a gap is NaN)."""
    gap[p] = D - r
    rr[p] = r
    return min(gmin, D - r) if D - r == D - r else -math.inf


@_jit(borrow=True)
def _apf(model, w, work, cull):
    """Eq. (6b) summed over eq. (10) pairs: accumulates link forces and moments (work.fx, fy,
    mz) and returns (W, min D - r over evaluated pairs, number of active pairs). work.gap, rr:
    filled for evaluated pairs (NaN for culled ones). w: this env's ``World`` row. Every pair takes
    the envelope of its two rounded bodies (``_envelope``: two rectangles, eq. (10) itself).

    With ``model.damping`` c_0 > 0, every active pair also gets the gap-rate damper (not in the
    paper; ``shield.DampedAPFShield``): with g = D - r its gap and
    dg/dt = (n - dr/dp_b) . (v_b - v_a) - dr/dphi_a Omega_a - dr/dphi_b Omega_b (work.vel, the
    link centres' velocities; an obstacle is at rest), the generalized force
    -c(g) min(dg/dt, 0) dg/dx on each body's centre and angle, c(g) = c_0 (1 - g / rho)^2 (C^1,
    0 at the range's edge): it brakes an approach and leaves a separation alone. Its power,
    -c(g) min(dg/dt, 0)^2 <= 0 summed, goes to work.diss[0]: the damper only dissipates, so
    L = KE + W (+ PE) still rises only by the work the policy supplies and the certificate's
    bound on W is unchanged, whatever c_0."""
    cx, cy, ux, uy = work.kin.cx, work.kin.cy, work.kin.ux, work.kin.uy
    fx, fy, mz, gap, rr = work.fx, work.fy, work.mz, work.gap, work.rr
    pairs, sizes, rad, obs, bound = model.pairs, w.sizes, w.rad, w.obs, w.bound
    rho, eps, delta, margin, c0, vel = model.rho, model.eps, model.delta, model.margin, model.damping, work.vel
    nq = model.lengths.shape[0]
    W, gmin, active, diss = 0.0, math.inf, 0, 0.0
    for p in range(pairs.shape[0]):
        a, b = pairs[p, 0], pairs[p, 1]
        pax, pay, cA, sA = cx[a], cy[a], ux[a], uy[a]
        pbx, pby, cB, sB = _body(b, nq, cx, cy, ux, uy, obs)
        if cull:
            ddx, ddy = pbx - pax, pby - pay
            lim = bound[p] + margin + rho
            if ddx * ddx + ddy * ddy >= lim * lim:
                gap[p] = math.nan
                rr[p] = math.nan
                continue
        pose_a = (pax, pay, cA, sA, sizes[a, 0], sizes[a, 1])
        pose_b = (pbx, pby, cB, sB, sizes[b, 0], sizes[b, 1])
        # r alone first; the gradient only for a pair inside its range (V > 0 needs D < r + rho)
        r, D = _envelope(pose_a, rad[a], pose_b, rad[b], eps, delta)
        r += margin
        gmin = _note(gap, rr, p, D, r, gmin)
        if D >= r + rho:
            continue
        r, D, gbx, gby, dphia, dphib = _envelope_grad(pose_a, rad[a], pose_b, rad[b], eps, delta)
        r += margin
        V, dV_dD, dV_dr = _potential(D, r, rho)
        if not V > 0.0:
            if V != 0.0:
                gmin = -math.inf
            continue
        active += 1
        W += V
        Dm = max(D, 1e-300)
        nx, ny = (pbx - pax) / Dm, (pby - pay) / Dm
        # force = -dV/dp: dV/dp_b = dV/dD n + dV/dr dr/dp_b, dV/dp_a = -dV/dD n - dV/dr dr/dp_b
        Fbx = -(dV_dD * nx + dV_dr * gbx)
        Fby = -(dV_dD * ny + dV_dr * gby)
        Ma, Mb = -dV_dr * dphia, -dV_dr * dphib
        if c0 > 0.0:  # the damper: dg/dx = (-(n - gb), -dphia) on a's centre and angle, (n - gb, -dphib) on b's
            kx, ky = nx - gbx, ny - gby
            rate = -kx * vel[0, a] - ky * vel[1, a] - dphia * vel[2, a]
            if b < nq:
                rate += kx * vel[0, b] + ky * vel[1, b] - dphib * vel[2, b]
            s = 1.0 - (D - r) / rho
            k = c0 * s * s * min(rate, 0.0)  # an approach only: a separation is never slowed
            diss -= k * rate
            Fbx -= k * kx
            Fby -= k * ky
            Ma += k * dphia
            Mb += k * dphib
        fx[a] -= Fbx
        fy[a] -= Fby
        mz[a] += Ma
        if b < nq:
            fx[b] += Fbx
            fy[b] += Fby
            mz[b] += Mb
    work.diss[0] = diss
    return W, gmin, active


@_jit(borrow=True)
def _spheres(model, w, work, cull):
    """The sphere shield (``shield.SphereShield.evaluate``): eq. (7) over sphere pairs (r = r_a +
    r_b) grouped by link pair (model.lp, lp_start), and sphere-obstacle pairs (model.so) with
    the exact point-obstacle distance (``_sphere_obstacle``: to the obstacle's core less its
    rounding radius; a circle: |c_s - c_o| - R). lp_reach: per link pair, a bound on every
    sphere pair's r plus the centre offsets (culling); w.so_reach: per sphere-obstacle pair, r
    plus the obstacle's half extent
    (``_half_extent``; a circle: its radius). Returns (W, min gap, active) like ``_apf``."""
    cx, cy, ux, uy = work.kin.cx, work.kin.cy, work.kin.ux, work.kin.uy
    fx, fy, mz, gap, rr = work.fx, work.fy, work.mz, work.gap, work.rr
    s_link, s_off, s_rad, ss, so = model.s_link, model.s_off, model.s_rad, model.ss, model.so
    lp, lp_start, lp_reach, obs, so_reach, rho = model.lp, model.lp_start, model.lp_reach, w.obs, w.so_reach, model.rho
    margin = model.margin
    W, gmin, active = 0.0, math.inf, 0
    n_ss = ss.shape[0]
    for k in range(lp.shape[0]):
        la, lb = lp[k, 0], lp[k, 1]
        if cull:
            ddx, ddy = cx[lb] - cx[la], cy[lb] - cy[la]
            lim = lp_reach[k] + margin + rho
            if ddx * ddx + ddy * ddy >= lim * lim:
                for p in range(lp_start[k], lp_start[k + 1]):
                    gap[p] = math.nan
                    rr[p] = math.nan
                continue
        for p in range(lp_start[k], lp_start[k + 1]):
            sa, sb = ss[p, 0], ss[p, 1]
            ax = cx[la] + s_off[sa] * ux[la]
            ay = cy[la] + s_off[sa] * uy[la]
            bx = cx[lb] + s_off[sb] * ux[lb]
            by = cy[lb] + s_off[sb] * uy[lb]
            dx, dy = bx - ax, by - ay
            D = math.sqrt(dx * dx + dy * dy)
            r = s_rad[sa] + s_rad[sb] + margin
            gmin = _note(gap, rr, p, D, r, gmin)
            if cull and D >= r + rho:
                continue
            V, dV_dD, _ = _potential(D, r, rho)
            if not V > 0.0:
                if V != 0.0:
                    gmin = -math.inf
                continue
            active += 1
            W += V
            Dm = max(D, 1e-300)
            gx, gy = dV_dD * dx / Dm, dV_dD * dy / Dm  # dV/dc_b; force on a is +g, on b is -g
            fx[la] += gx
            fy[la] += gy
            mz[la] += s_off[sa] * (ux[la] * gy - uy[la] * gx)
            fx[lb] -= gx
            fy[lb] -= gy
            mz[lb] -= s_off[sb] * (ux[lb] * gy - uy[lb] * gx)
    for k in range(so.shape[0]):
        s, o = so[k, 0], so[k, 1]
        l = s_link[s]
        px = cx[l] + s_off[s] * ux[l]
        py = cy[l] + s_off[s] * uy[l]
        p = n_ss + k
        if cull:
            ddx, ddy = px - obs[o, O_X], py - obs[o, O_Y]
            lim = so_reach[k] + margin + rho
            if ddx * ddx + ddy * ddy >= lim * lim:
                gap[p] = math.nan
                rr[p] = math.nan
                continue
        D, gx, gy = _sphere_obstacle(px, py, obs, w.rad[cx.shape[0] + o], o)
        gmin = _note(gap, rr, p, D, s_rad[s] + margin, gmin)
        V, dV_dD, _ = _potential(D, s_rad[s] + margin, rho)
        if not V > 0.0:
            if V != 0.0:
                gmin = -math.inf
            continue
        active += 1
        W += V
        Fx, Fy = -dV_dD * gx, -dV_dD * gy
        fx[l] += Fx
        fy[l] += Fy
        mz[l] += s_off[s] * (ux[l] * Fy - uy[l] * Fx)
    return W, gmin, active


@_jit(borrow=True)
def _joint_limits(q, model, tau, W, gmin, active):
    """Every joint limit as a shield term: eq. (7) in joint space with r = 0, D the distance to
    the limit, d = q_j - q_lo_j or q_hi_j - q_j [rad], and range rho_joint:
    V = (rho_joint^2 / d^2 - 1)^2 for d < rho_joint (0 beyond), unbounded as d -> 0+, so it
    joins W (and the certificate) like a pair of bodies; its torque -dV/dq_j is added to tau. A
    crossed limit (d <= 0) makes the state unsafe: the returned min gap is then d (a negative
    number, rejected like a pair at D - r <= 0). Returns (W, min gap, active terms)."""
    rho = model.rho_joint
    for j in range(q.shape[0]):
        for side in range(2):
            d = q[j] - model.limits[0, j] if side == 0 else model.limits[1, j] - q[j]
            if d <= 0.0:
                gmin = min(gmin, d)
            elif d < rho:
                V, dV, _ = _potential(d, 0.0, rho)
                W += V
                tau[j] += -dV if side == 0 else dV
                active += 1
    return W, gmin, active


@_jit(inline="always")  # as a call, it cost the RK4 step about 6 % (measured)
def _avoidance(q, dq, model, w, cull, work):
    """The shield at the state (q, dq) in env world w: the kinematics (work.kin; with a shield
    that reads velocities, ``Model.damping``, also work.vel from dq), the acting
    family's link-centre forces and moments (work.fx, fy, mz: ``_apf`` or ``_spheres``; zero
    without a shield) and tau_avoid = -dW/dq = J^T F + G^T T of eq. (6b), arm by arm
    (``_wrench``), into work.tau, plus the joint limits' terms (``_joint_limits``);
    work.gap, rr: the terms' D - r and r (NaN where culled). Returns (W, min gap over evaluated
    terms, active terms). work.diss[0]: the velocity terms' power (0 without them)."""
    arm_start, lengths = model.arm_start, model.lengths
    kin = work.kin
    fx, fy, mz = work.fx, work.fy, work.mz
    _kinematics(q, arm_start, lengths, w.bases, kin)
    work.diss[0] = 0.0
    if model.damping > 0.0 and model.kind == APF:
        _velocities(dq, arm_start, lengths, kin, work.vel)
    fx[:] = 0.0
    fy[:] = 0.0
    mz[:] = 0.0
    W, gmin, active = 0.0, math.inf, 0
    if model.kind == APF:
        W, gmin, active = _apf(model, w, work, cull)
    elif model.kind == SPHERES:
        W, gmin, active = _spheres(model, w, work, cull)
    if model.kind == NO_SHIELD:  # no forces: tau_avoid = 0 without the J^T F pass
        work.tau[:] = 0.0
        return W, gmin, active
    for i in range(arm_start.shape[0] - 1):
        _wrench(arm_start[i], arm_start[i + 1], kin.ox, kin.oy, kin.cx, kin.cy, fx, fy, mz, work.tau)
    if model.jointed:
        W, gmin, active = _joint_limits(q, model, work.tau, W, gmin, active)
    return W, gmin, active
