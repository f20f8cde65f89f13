"""Stage 4, one evaluation of the closed loop: ``_state_terms`` (kinematics, M, C dq + g, the
shield), ``_accel`` (the policy torque of eq. (6a), the brake, torque limits) and ``_eval``.
"""

from __future__ import annotations

import math

from .common import BRAKE, COULOMB_SPEED, GV_BRAKE, GV_DEMAND, GV_LAMBDA, GV_MIN, GV_ON, IMPEDANCE, _jit
from .dynamics import _centre_forces, _kinematics, _mass_block, _wrench
from .governor import _govern_terms
from .shields import _avoidance


@_jit(borrow=True)
def _state_terms(y, model, w, cull, hdamp, work):
    """Everything at state y = (q, dq, supplied) that does not depend on the action, in env
    world w: the kinematics and the shield (``_avoidance``): tau_avoid (work.tau) with its gaps
    and r (work.gap, rr; NaN where culled); rhs_state = tau_avoid - C(q, dq) dq (work.rhs); and the Cholesky
    factor of M + hdamp B (work.Lf). Returns (KE = 1/2 dq^T M dq, W, min gap over evaluated
    terms, active terms).

    The plant (``apf_envs.robust``): with ``model.estimated`` the shield acts at q + w.est (its
    estimate), the dynamics at q. With ``model.plant`` M, C dq and g are the plant's (masses
    w.masses at w.com along each link) while the controller compensates the nominal g (w.nominal
    at w.nominal's centres of mass, the link centres): work.res = g_nominal - g_plant - (viscous dq + Coulomb tanh(dq /
    COULOMB_SPEED)) (+ w.ext with ``model.disturbed``) joins rhs_state; ``_accel`` adds its
    power to the supplied energy, so the Lyapunov balance stays exact. In a governed world
    (``World.gov`` not empty) it also fills work.gv: M dq, the bias without tau_avoid, and the blend's
    terms (``_govern_terms``)."""
    arm_start, lengths, B = model.arm_start, model.lengths, model.B
    masses, inertias = w.masses, w.inertias
    nq = lengths.shape[0]
    kin = work.kin
    ox, oy, cx, cy, ux, uy = kin.ox, kin.oy, kin.cx, kin.cy, kin.ux, kin.uy
    fx, fy, mz, rhs, Lf, tau_sh, res = work.fx, work.fy, work.mz, work.rhs, work.Lf, work.tau, work.res
    q = y[:nq]
    if model.estimated:  # the shield at its estimate (one inlined _avoidance: two would double the compile)
        for j in range(nq):
            work.qe[j] = y[j] + w.est[j]
        q = work.qe
    W, gmin, active = _avoidance(q, y[nq:2 * nq], model, w, cull, work)
    if model.estimated:  # the kinematics of the true q for the dynamics
        _kinematics(y[:nq], arm_start, lengths, w.bases, kin)
    n_arms = arm_start.shape[0] - 1
    px, py = cx, cy  # the centres of mass: the link centres, unless the plant's differ
    if model.plant:
        px, py = work.px, work.py
        for j in range(nq):
            c = w.com[j] * lengths[j]
            px[j] = ox[j] + c * ux[j]
            py[j] = oy[j] + c * uy[j]
    # C(q, dq) dq = sum_j m_j J_j^T a_j with a_j the centre accelerations at ddq = 0
    # (``dynamics._centre_accelerations``); here as forces -m_j a_j. Arm i's block of M (+ hdamp
    # B) and then its Cholesky factor live in rows lo..hi of Lf.
    ke = 0.0
    dq = y[nq:2 * nq]
    com = w.com
    governed = w.gov.shape[0] > 0
    for i in range(n_arms):
        lo, hi = arm_start[i], arm_start[i + 1]
        if model.limited or model.plant:  # the controller's g(q) = J^T of the forces (0, m_j g0) at the link
            # centres, nominal masses: the saturation in _accel, and the plant's residual
            mz[lo:hi] = 0.0
            _centre_forces(dq, lo, hi, lengths, w.nominal[1], ux, uy, w.nominal[0], (0.0, model.g0), (fx, fy))
            _wrench(lo, hi, ox, oy, cx, cy, fx, fy, mz, work.lim[0])
        if model.plant:  # res = g_nominal - g_plant - friction
            _centre_forces(dq, lo, hi, lengths, com, ux, uy, masses, (0.0, model.g0), (fx, fy))
            _wrench(lo, hi, ox, oy, px, py, fx, fy, mz, res)
            for j in range(lo, hi):
                v = y[nq + j]
                res[j] = work.lim[0, j] - res[j] - w.friction[0, j] * v - w.friction[1, j] * math.tanh(
                    v / COULOMB_SPEED)
        elif model.disturbed:
            res[lo:hi] = 0.0
        if model.disturbed:
            for j in range(lo, hi):
                res[j] += w.ext[j]
        _centre_forces(dq, lo, hi, lengths, com, ux, uy, masses, (-1.0, 0.0), (fx, fy))
        mz[lo:hi] = 0.0
        _wrench(lo, hi, ox, oy, px, py, fx, fy, mz, rhs)
        if model.limited:  # the bias without tau_avoid: the limited acceleration, exact however large tau_avoid is
            for j in range(lo, hi):
                work.gv[GV_BRAKE + nq + j] = rhs[j] + res[j] if model.plant or model.disturbed else rhs[j]
        for j in range(lo, hi):
            rhs[j] += tau_sh[j]
        if model.plant or model.disturbed:
            for j in range(lo, hi):
                rhs[j] += res[j]
        n = hi - lo
        _mass_block(lo, hi, ox, oy, px, py, masses, inertias, Lf)
        ke_arm = 0.0
        for m in range(n):
            for k in range(n):
                t = 0.5 * y[nq + lo + m] * Lf[lo + m, k] * y[nq + lo + k]
                ke += t
                ke_arm += t
        if governed:  # M dq and the arm's KE, for the governor's brake (``_govern_terms``)
            work.gv[GV_BRAKE + 3 * nq + i] = ke_arm
            for m in range(n):
                t = 0.0
                for k in range(n):
                    t += Lf[lo + m, k] * y[nq + lo + k]
                work.gv[GV_BRAKE + lo + m] = t
        if hdamp > 0.0:
            for m in range(n):
                Lf[lo + m, m] += hdamp * B[lo + m]
        for m in range(n):  # Cholesky, in place (lower triangle)
            t = Lf[lo + m, m]
            for k in range(m):
                t -= Lf[lo + m, k] * Lf[lo + m, k]
            d = math.sqrt(t)
            Lf[lo + m, m] = d
            for r in range(m + 1, n):
                t = Lf[lo + r, m]
                for k in range(m):
                    t -= Lf[lo + r, k] * Lf[lo + m, k]
                Lf[lo + r, m] = t / d
    if governed:
        _govern_terms(y, ke, model, w, work)
    else:
        work.gv[GV_ON] = 0.0
    return ke, W, gmin, active


@_jit(borrow=True)
def _accel(y, act, model, mode, work):
    """work.dd = ddq = (M + hdamp B)^-1 (rhs_state + tau_policy) with the factor
    ``_state_terms`` left in work.Lf; tau_policy = -A (q - act) - B dq (impedance) or act
    (torque). Returns (power, PE, excess): power = d(supplied)/dt = dq^T (tau_policy + A e)
    (impedance; = -dq^T B dq) or dq^T tau_policy (torque), plus work.diss[0], the power of the
    shield's velocity terms (``_apf``'s damper: tau_avoid is then -dW/dq + tau_damp, and
    dL/dt = power exactly); PE = 1/2 e^T A e (impedance) or 0.

    With torque limits (model.limited) the motors receive the total torque the controller
    demands, g + tau_avoid + tau_policy, clipped to +-tau_lim per joint; the clipped part
    (demanded - applied) is taken off tau_policy, so M ddq = applied - g - C dq exactly, and
    off the power (the energy balance stays exact). excess: the largest |demanded - applied|
    over the joints (0: nothing saturated); work.lim[1] and work.lim[2] keep each joint's peak
    |applied| and |demanded - applied| over the evaluations since they were last zeroed.

    BRAKE (``apf_envs.braking``, the governor's brake): tau_policy = -k M(q) dq with
    k = min(kappa / sqrt(2 KE), k_max), act[0] = kappa, act[1] = k_max (inf: the uncapped brake a
    declared disturbance needs), KE = 1/2 dq^T M dq; M dq
    from the factor in work.Lf (the brake's model has B = 0, so the factor is M's).

    A governed world (``_govern_terms`` left work.gv, ``apf_envs.braking``'s "The blend"): the motor
    torque is lambda times the law's (clipped) plus 1 - lambda times the brake's g - k M dq, and
    M ddq = applied - g - C dq is formed from it directly; the period's smallest lambda and the
    brake's largest demand / limit where lambda < 1 go to work.gv (GV_MIN, GV_DEMAND)."""
    arm_start, A, B = model.arm_start, model.A, model.B
    nq = arm_start[-1]
    rhs, Lf, ddq = work.rhs, work.Lf, work.dd
    power, pe, excess = work.diss[0], 0.0, 0.0
    kb = 0.0
    if mode == BRAKE:  # work.fx (free once _state_terms is done) <- M dq = L (L^T dq), arm by arm
        mdq = work.fx
        ke = 0.0
        for i in range(arm_start.shape[0] - 1):
            lo, hi = arm_start[i], arm_start[i + 1]
            for m in range(hi - lo):
                t = 0.0
                for r in range(m, hi - lo):
                    t += Lf[lo + r, m] * y[nq + lo + r]
                ddq[lo + m] = t
            for m in range(hi - lo - 1, -1, -1):
                t = 0.0
                for k in range(m + 1):
                    t += Lf[lo + m, k] * ddq[lo + k]
                mdq[lo + m] = t
        for j in range(nq):
            ke += 0.5 * y[nq + j] * mdq[j]
        kb = 0.0 if ke <= 0.0 else min(act[0] / math.sqrt(2.0 * ke), act[1])  # at rest M dq = 0: no torque
    gv = work.gv
    blend = gv[GV_ON] > 0.0 and mode != BRAKE
    per_arm = gv[GV_ON] == 2.0  # the per-arm brake: each arm's own lambda and brake (``_govern_arms``)
    lam = gv[GV_LAMBDA]
    if blend:
        gv[GV_MIN] = min(gv[GV_MIN], lam)
    arm = 0
    for j in range(nq):
        qj, dqj = y[j], y[nq + j]
        if per_arm:
            while arm_start[arm + 1] <= j:
                arm += 1
            lam = gv[GV_BRAKE + 4 * nq + arm]
        if mode == IMPEDANCE:
            e = qj - act[j]
            pol = -A[j] * e - B[j] * dqj
            power += dqj * (pol + A[j] * e)
            pe += 0.5 * A[j] * e * e
        elif mode == BRAKE:
            pol = gv[GV_BRAKE + j] if per_arm else -kb * work.fx[j]  # (per arm: -k_A (M dq)_j, ``_govern_arms``)
            power += dqj * pol
        else:
            pol = act[j]
            power += dqj * pol
        if model.plant or model.disturbed:  # the plant's residual torque, already in rhs (_state_terms)
            power += dqj * work.res[j]
        if model.limited:
            demand = work.lim[0, j] + work.tau[j] + pol
            lim = model.limits[2, j]
            applied = min(max(demand, -lim), lim)
            ex = demand - applied
            pol -= ex
            power -= dqj * ex
            work.lim[2, j] = max(work.lim[2, j], abs(ex))
            excess = max(excess, abs(ex))
            if blend:  # the governor: lambda (the law's motor torque) + (1 - lambda) the brake's, g - k M dq
                brake = work.lim[0, j] + gv[GV_BRAKE + j]
                if lam < 1.0:
                    gv[GV_DEMAND] = max(gv[GV_DEMAND], abs(brake) / lim)
                applied = lam * applied + (1.0 - lam) * brake
                mixed = applied - work.lim[0, j] - work.tau[j]
                power += dqj * (mixed - pol)
                pol = mixed
            work.lim[1, j] = max(work.lim[1, j], abs(applied))
            # M ddq = applied - g - C dq, from the motor torque itself: rhs + pol would cancel tau_avoid, which
            # next to a barrier (an unguarded period) is large enough to lose the torque in rounding
            ddq[j] = gv[GV_BRAKE + nq + j] + applied - work.lim[0, j]
        else:  # (a governed world has torque limits: ``VecSimulator.govern``)
            ddq[j] = rhs[j] + pol
    for i in range(arm_start.shape[0] - 1):
        lo, hi = arm_start[i], arm_start[i + 1]
        n = hi - lo
        for m in range(n):
            t = ddq[lo + m]
            for k in range(m):
                t -= Lf[lo + m, k] * ddq[lo + k]
            ddq[lo + m] = t / Lf[lo + m, m]
        for m in range(n - 1, -1, -1):
            t = ddq[lo + m]
            for k in range(m + 1, n):
                t -= Lf[lo + k, m] * ddq[lo + k]
            ddq[lo + m] = t / Lf[lo + m, m]
    return power, pe, excess


@_jit(borrow=True)
def _eval(y, act, model, w, mode, cull, hdamp, work):
    """Everything at state y = (q, dq, supplied) under action act, in env world w: fills
    work.dd (ddq), work.tau (tau_avoid), work.gap, work.rr (the shield's terms); returns
    (L, power, min gap, KE, W, active).

    L = 1/2 dq^T M dq + W (+ 1/2 e^T A e, impedance); power = d(supplied)/dt (see ``_accel``).
    Gravity compensation is exact (eq. (6a) with g cancels eq. (3)'s g), so
    M ddq = tau_avoid + tau_policy - C dq. With hdamp = h > 0, ddq = (M + h B)^-1 (tau_avoid +
    tau_policy - C dq) instead: the velocity increment / h of a step that treats the damping
    -B dq implicitly.
    """
    ke, W, gmin, active = _state_terms(y, model, w, cull, hdamp, work)
    power, pe, _ = _accel(y, act, model, mode, work)
    return ke + W + pe, power, gmin, ke, W, active


@_jit(borrow=True)
def _all_finite(v):
    for x in v:
        if not math.isfinite(x):
            return False
    return True


@_jit(borrow=True)
def _merge_peaks(app, exc, applied, excess):
    for j in range(app.shape[0]):
        applied[j] = max(applied[j], app[j])
        excess[j] = max(excess[j], exc[j])


@_jit(borrow=True)
def _arm_norms(tau, arm_start, out):
    for i in range(arm_start.shape[0] - 1):
        s = 0.0
        for j in range(arm_start[i], arm_start[i + 1]):
            s += tau[j] * tau[j]
        out[i] = max(out[i], math.sqrt(s))
