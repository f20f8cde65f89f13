"""Stage 5, the safe integrator: one control period of the implicit scheme or RK4 with the
rejection rules of ``apf_envs.integrate`` (``_period``), each env's report, and the batched
step, report, evaluation and shield kernels (a per-env body called by a serial and a threaded
loop).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numba import prange

from .common import (
    APF, _copy, GV_BRAKE, GV_DEMAND, GV_MIN, IMPLICIT, _jit, Kin, OK, OUT_ACTIVE, OUT_KE, OUT_W,
    SPHERES, ST_ACCEPTED, ST_BLEND, ST_BRAKE_DEMAND, ST_EVALUATIONS, ST_MIN_GAP, ST_REJECTED, _threads, UNSAFE, Work,
    _world_row
)
from .geometry import _body, _envelope, _sphere_obstacle
from .shields import _avoidance
from .evaluation import _accel, _all_finite, _arm_norms, _eval, _merge_peaks, _state_terms


# One env's scratch row: a header (cache of the current state's terms), then the views of
# ``_carve``. The cache lets a period start from the terms the previous period ended with.
_HEAD = 8

H_VALID, H_HDAMP, H_KE, H_W, H_ACTIVE = range(5)  # the header's slots (three spare)


def scratch_size(nq: int, max_dof: int, n_gap: int) -> int:
    """Length of one env's float scratch row: the header and ``_carve``'s views, which tile the rest
    (``tests/test_kernel.py`` holds the two to each other)."""
    ny = 2 * nq + 1
    return _HEAD + 29 * nq + nq * max_dof + 2 * max(n_gap, 1) + 7 * ny + GV_BRAKE + 17


@_jit(inline="always")
def _take(buf, o, n):
    """The next ``n`` entries of a scratch row from offset ``o``, and the offset after them."""
    return buf[o:o + n], o + n


@_jit(inline="always")  # inlined into borrowing loops: its views then count no references
def _carve(buf, nq, max_dof, n_gap):
    """One env's ``Work``: views into its scratch row after the ``_HEAD`` header, taken in turn, each
    field's length written once beside its name."""
    ny, g = 2 * nq + 1, max(n_gap, 1)
    o = _HEAD
    ox, o = _take(buf, o, nq)
    oy, o = _take(buf, o, nq)
    cx, o = _take(buf, o, nq)
    cy, o = _take(buf, o, nq)
    phi, o = _take(buf, o, nq)
    ux, o = _take(buf, o, nq)
    uy, o = _take(buf, o, nq)
    fx, o = _take(buf, o, nq)
    fy, o = _take(buf, o, nq)
    mz, o = _take(buf, o, nq)
    rhs, o = _take(buf, o, nq)
    tau, o = _take(buf, o, nq)
    dd, o = _take(buf, o, nq)
    lim, o = _take(buf, o, 3 * nq)
    res, o = _take(buf, o, nq)
    px, o = _take(buf, o, nq)
    py, o = _take(buf, o, nq)
    qe, o = _take(buf, o, nq)
    Lf, o = _take(buf, o, nq * max_dof)
    gap, o = _take(buf, o, g)
    rr, o = _take(buf, o, g)
    k1, o = _take(buf, o, ny)
    k2, o = _take(buf, o, ny)
    k3, o = _take(buf, o, ny)
    k4, o = _take(buf, o, ny)
    ys, o = _take(buf, o, ny)
    yn, o = _take(buf, o, ny)
    cur, o = _take(buf, o, ny)
    gv, o = _take(buf, o, GV_BRAKE + 6 * nq)
    ca, o = _take(buf, o, 8)
    cb, o = _take(buf, o, 8)
    vel, o = _take(buf, o, 3 * nq)
    diss, o = _take(buf, o, 1)
    return Work(buf[:_HEAD], Kin(ox, oy, cx, cy, phi, ux, uy), fx, fy, mz, rhs, Lf.reshape((nq, max_dof)), gap, rr,
                tau, dd, lim.reshape((3, nq)), k1, k2, k3, k4, ys, yn, cur, res, px, py, qe, gv, ca.reshape((4, 2)),
                cb.reshape((4, 2)), vel.reshape((3, nq)), diss)


@_jit(borrow=True)
def _fill_report(b, model, w, cfg, state, work):
    """Env b's report of the state whose terms are in its scratch row: tau_avoid, KE, W,
    active, and every term's gap and r, plus the eq. (10) gap and r of every scene pair whatever
    shield acts. With culling, a far scene pair (centre distance D >= its proven bound on r plus
    rho, ``World.bound``) reports the bound, not its exact values: gap max(D - bound, rho) <= its
    exact D - r, and r NaN (the mark of a bound). Its exact gap is >= rho, so every clearance below
    rho, the observation's clip((D - r) / rho, -1, 1) and the certificate are unchanged
    (``_arm_report``); ``VecSimulator.exact_scene_clearance`` computes the exact values on request.
    A culled sphere term is recomputed exactly (r alone)."""
    head, OUT, GAP, RR, SGAP, SR = work.head, state.OUT[b], state.GAP[b], state.RR[b], state.SGAP[b], state.SR[b]
    gap, rr, kin, obs, sizes = work.gap, work.rr, work.kin, w.obs, w.sizes
    s_link, s_off, s_rad, lp, lp_start, ss, so = (model.s_link, model.s_off, model.s_rad, model.lp, model.lp_start,
                                                  model.ss, model.so)
    nq = model.lengths.shape[0]
    cx, cy, ux, uy = kin.cx, kin.cy, kin.ux, kin.uy
    _copy(state.TAU[b], work.tau)
    OUT[OUT_KE], OUT[OUT_W], OUT[OUT_ACTIVE] = head[H_KE], head[H_W], head[H_ACTIVE]
    if model.kind == SPHERES:
        n_ss = ss.shape[0]
        for k in range(lp.shape[0]):
            la, lb = lp[k, 0], lp[k, 1]
            for p in range(lp_start[k], lp_start[k + 1]):
                if gap[p] == gap[p]:
                    continue
                sa, sb = ss[p, 0], ss[p, 1]
                ax = cx[la] + s_off[sa] * ux[la]  # as in _spheres, to the last bit
                ay = cy[la] + s_off[sa] * uy[la]
                dx = cx[lb] + s_off[sb] * ux[lb] - ax
                dy = cy[lb] + s_off[sb] * uy[lb] - ay
                rr[p] = s_rad[sa] + s_rad[sb] + model.margin
                gap[p] = math.sqrt(dx * dx + dy * dy) - rr[p]
        for k in range(so.shape[0]):
            p = n_ss + k
            if gap[p] == gap[p]:
                continue
            s, o = so[k, 0], so[k, 1]
            l = s_link[s]
            D, _, _ = _sphere_obstacle(cx[l] + s_off[s] * ux[l], cy[l] + s_off[s] * uy[l], obs, w.rad[nq + o], o)
            rr[p] = s_rad[s] + model.margin
            gap[p] = D - rr[p]
    pairs = model.pairs
    # the apf terms are the scene pairs: their gaps are the report's, unless the shield's differ from eq. (10)'s
    # at the true state (a robust margin, an estimated state)
    same = model.kind == APF and model.margin == 0.0 and not model.estimated
    bound, rho = w.bound, model.rho
    for p in range(cfg.n_pairs):
        if same and gap[p] == gap[p]:
            SGAP[p], SR[p] = gap[p], rr[p]
            continue
        a, c = pairs[p, 0], pairs[p, 1]
        pbx, pby, cB, sB = _body(c, nq, cx, cy, ux, uy, obs)
        if cfg.cull:  # a far pair (D >= its proven bound on r, plus rho): the bound D - r_bound, r not computed (NaN)
            ddx, ddy = pbx - cx[a], pby - cy[a]
            d2, lim = ddx * ddx + ddy * ddy, bound[p] + rho
            if d2 >= lim * lim:
                SGAP[p], SR[p] = max(math.sqrt(d2) - bound[p], rho), math.nan
                continue
        r, D = _envelope((cx[a], cy[a], ux[a], uy[a], sizes[a, 0], sizes[a, 1]), w.rad[a],
                         (pbx, pby, cB, sB, sizes[c, 0], sizes[c, 1]), w.rad[c], model.eps, model.delta)
        SGAP[p], SR[p] = D - r, r
    if same:
        _copy(GAP, SGAP)
        _copy(RR, SR)
    elif model.kind == APF:  # the shield's own where it evaluated them, eq. (10)'s plus the margin where culled
        for p in range(cfg.n_pairs):
            evaluated = gap[p] == gap[p]
            GAP[p] = gap[p] if evaluated else SGAP[p] - model.margin
            RR[p] = rr[p] if evaluated else SR[p] + model.margin
    else:
        _copy(GAP, gap[:cfg.n_gap])
        _copy(RR, rr[:cfg.n_gap])


@_jit(borrow=True)
def _period(y, act, growth, model, w, cfg, work, stack, stats, peaks):
    """One control period with the action held, for one state y in env world w (modified in
    place only when the whole period succeeds). Returns OK, or UNSAFE with y untouched.

    scheme RK4: classical RK4 at sim_dt; a step is rejected when a stage or its end state is
    non-finite or has a guarded pair at D - r <= 0, or when |(L_new - L_old) - (supplied_new
    - supplied_old)| > energy_tol max(|L_old|, 1).

    scheme IMPLICIT: a step of the full size is semi-implicit Euler with the damping implicit,
    dq+ = dq + h (M + h B)^-1 (tau_avoid + tau_policy - C dq), q+ = q + h dq+ (one evaluation);
    its retries (half steps and below) are RK4, which does not gain energy on a stiff barrier
    the way a first-order step does. Every step, either kind, is rejected when its end state
    is non-finite or has a pair at D - r <= 0 (RK4: at any stage), or when L rises above the
    certificate's bound for the period: L_cap(t) = (sqrt(L_0) + t growth)^2, L_0 the L at the
    period's start (with the new action), growth = |tau| / sqrt(2 lambda_min) in torque mode
    and 0 in impedance mode (dL/dt <= 0), up to energy_tol max(L_cap, 1), or when it gains more
    than ``cfg.balance_tol`` max(|L|, 1) over the work supplied (the exact flow gains exactly
    that work: the cap, a worst case over configurations, is loose enough in torque mode to let a
    first-order step on a stiff barrier gain far more, issue 23).

    With torque limits (``_accel``), a step whose derivative at its start saturates a joint is
    taken by RK4 (the implicit step's (M + h B) treats a damping the clipped motor may not
    deliver), and any step in which a joint saturates is held to the energy balance of the RK4
    scheme (exact: the clipped torque is taken off the supplied power) instead of the
    certificate's bound, which assumes unclipped torque; the period's ``EXCESS`` tells the
    envs that the certificate's premise failed.

    A rejected step is retried as two half steps, down to sim_dt / 2**max_halvings, within
    ``cfg.max_evaluations`` evaluations for the period.
    stats: [accepted, rejected, min gap of accepted end states, evaluations]; peaks: (peak,
    applied, excess): per-arm max ||tau_avoid|| and per-joint max |applied torque| and
    |demanded - applied|, at the start and over every evaluation of accepted steps. The scratch row's header caches the
    final state's terms (and the damping factor they were built with) for the next period.
    """
    arm_start = model.arm_start
    nq = arm_start[-1]
    ny = y.shape[0]
    mode, cull, sim_dt, energy_tol = cfg.mode, cfg.cull, cfg.sim_dt, cfg.energy_tol
    head, tau, dd, k1, k2, k3, k4 = work.head, work.tau, work.dd, work.k1, work.k2, work.k3, work.k4
    ys, yn, cur = work.ys, work.yn, work.cur
    _copy(cur, y)
    implicit = cfg.scheme == IMPLICIT
    valid = head[H_VALID] == 1.0
    head[H_VALID] = 0.0
    if valid:
        h_k1, ke, W = head[H_HDAMP], head[H_KE], head[H_W]
    else:
        h_k1 = sim_dt if implicit else 0.0
        ke, W, _, _ = _state_terms(cur, model, w, cull, h_k1, work)
        stats[ST_EVALUATIONS] += 1
    peak, applied, excess = peaks
    app, exc = work.lim[1], work.lim[2]
    app[:] = 0.0
    exc[:] = 0.0
    power, pe, sat1 = _accel(cur, act, model, mode, work)
    _merge_peaks(app, exc, applied, excess)
    L = ke + W + pe
    L0 = max(L, 0.0)
    elapsed = 0.0
    _copy(k1[:nq], cur[nq:2 * nq])
    _copy(k1[nq:2 * nq], dd)
    k1[-1] = power
    _arm_norms(tau, arm_start, peak)
    substeps = cfg.substeps
    stack[:substeps] = 0
    top = substeps
    ke_n, W_n, gm, act_n, Ln, pw, sat_n = 0.0, 0.0, math.inf, 0, 0.0, 0.0, 0.0
    while top > 0:
        if stats[ST_EVALUATIONS] >= cfg.max_evaluations:
            return UNSAFE
        top -= 1
        depth = stack[top]
        h = sim_dt / 2.0 ** depth
        rk4 = not implicit or depth > 0 or sat1 > 0.0
        need = 0.0 if rk4 else h
        app[:] = 0.0
        exc[:] = 0.0
        if h_k1 != need:  # the cached derivative was built for another damping factor
            _state_terms(cur, model, w, cull, need, work)
            _, _, sat1 = _accel(cur, act, model, mode, work)
            stats[ST_EVALUATIONS] += 1
            _copy(k1[nq:2 * nq], dd)
            h_k1 = need
        sat = sat1
        ok = True
        if not rk4:
            for t in range(nq):
                yn[nq + t] = cur[nq + t] + h * k1[nq + t]
                yn[t] = cur[t] + h * yn[nq + t]
            yn[-1] = cur[-1]
            ok = _all_finite(yn)
            if ok:
                ke_n, W_n, gm, act_n = _state_terms(yn, model, w, cull, h, work)
                pw, pe, sat_n = _accel(yn, act, model, mode, work)
                stats[ST_EVALUATIONS] += 1
                Ln = ke_n + W_n + pe
                yn[-1] = cur[-1] + h * pw
                ok = gm > 0.0 or not cfg.guard
        else:
            for stage in range(3):
                c = 0.5 if stage < 2 else 1.0
                kprev = k1 if stage == 0 else (k2 if stage == 1 else k3)
                for t in range(ny):
                    ys[t] = cur[t] + c * h * kprev[t]
                _, _, gs, _ = _state_terms(ys, model, w, cull, 0.0, work)
                pws, _, sat_s = _accel(ys, act, model, mode, work)
                sat = max(sat, sat_s)
                stats[ST_EVALUATIONS] += 1
                kk = k2 if stage == 0 else (k3 if stage == 1 else k4)
                _copy(kk[:nq], ys[nq:2 * nq])
                _copy(kk[nq:2 * nq], dd)
                kk[-1] = pws
                if not (_all_finite(ys) and (gs > 0.0 or not cfg.guard)):
                    ok = False
                    break
            if ok:
                for t in range(ny):
                    yn[t] = cur[t] + (h / 6.0) * (k1[t] + 2.0 * k2[t] + 2.0 * k3[t] + k4[t])
                ok = _all_finite(yn)
            if ok:
                ke_n, W_n, gm, act_n = _state_terms(yn, model, w, cull, 0.0, work)
                pw, pe, sat_n = _accel(yn, act, model, mode, work)
                stats[ST_EVALUATIONS] += 1
                Ln = ke_n + W_n + pe
                drift = (Ln - L) - (yn[-1] - cur[-1])
                sat = max(sat, sat_n)
                ok = not cfg.guard or (gm > 0.0 and ((implicit and sat == 0.0)
                                                     or abs(drift) <= energy_tol * max(abs(L), 1.0)))
        if ok and implicit and sat == 0.0 and cfg.guard:
            root = math.sqrt(L0) + (elapsed + h) * growth
            cap = root * root
            ok = Ln <= cap + energy_tol * max(cap, 1.0)
            # and no step gains more than the work supplied: the exact flow has dL/dt = power
            ok = ok and (Ln - L) - (yn[-1] - cur[-1]) <= cfg.balance_tol * max(abs(L), 1.0)
        if ok:
            stats[ST_ACCEPTED] += 1
            stats[ST_MIN_GAP] = min(stats[ST_MIN_GAP], gm)
            _arm_norms(tau, arm_start, peak)
            _merge_peaks(app, exc, applied, excess)
            sat1 = sat_n
            _copy(cur, yn)
            L = Ln
            elapsed += h
            h_k1 = 0.0 if rk4 else h
            _copy(k1[:nq], yn[nq:2 * nq])
            _copy(k1[nq:2 * nq], dd)
            k1[-1] = pw
            continue
        stats[ST_REJECTED] += 1
        if depth >= cfg.max_halvings:
            return UNSAFE
        stack[top] = depth + 1
        stack[top + 1] = depth + 1
        top += 2
    _copy(y, cur)
    # The last evaluation was the accepted final state's: cache its terms.
    head[H_VALID], head[H_HDAMP], head[H_KE], head[H_W], head[H_ACTIVE] = 1.0, h_k1, ke_n, W_n, act_n
    return OK


@_jit(inline="always")  # into the serial loop only: see _period_at
def _period_body(b, model, world, cfg, state):
    """Env b's control period (``_period``) and, if it succeeded, its report (``_fill_report``)."""
    stats, peak = state.STATS[b], state.PEAK[b]
    stats[ST_ACCEPTED], stats[ST_REJECTED], stats[ST_MIN_GAP], stats[ST_EVALUATIONS] = 0.0, 0.0, math.inf, 0.0
    stats[ST_BLEND], stats[ST_BRAKE_DEMAND] = 1.0, 0.0
    peak[:] = 0.0
    state.APPLIED[b, :] = 0.0
    state.EXCESS[b, :] = 0.0
    w = _world_row(world, b)
    work = _carve(state.BUF[b], model.lengths.shape[0], cfg.max_dof, cfg.n_gap)
    work.gv[GV_MIN], work.gv[GV_DEMAND] = 1.0, 0.0
    state.STATUS[b] = _period(state.Y[b], state.ACT[b], state.GROWTH[b], model, w, cfg, work, state.STACK[b], stats,
                              (peak, state.APPLIED[b], state.EXCESS[b]))
    stats[ST_BLEND], stats[ST_BRAKE_DEMAND] = work.gv[GV_MIN], work.gv[GV_DEMAND]
    if state.STATUS[b] == OK:
        _fill_report(b, model, w, cfg, state, work)


@_jit(borrow=True)  # a function of its own for the threaded loop: inlined into a prange body it miscompiled (issue 23)
def _period_at(b, model, world, cfg, state):
    """``_period_body`` as a compiled function of its own, for ``_step_parallel``."""
    _period_body(b, model, world, cfg, state)


@_jit(borrow=True)
def _step_serial(mask, model, world, cfg, state):
    # the body inlined: one wrapper level less to compile (numba emits a caller's whole call tree again)
    for b in range(mask.shape[0]):
        if mask[b]:
            _period_body(b, model, world, cfg, state)


@_jit(parallel=True, borrow=True)
def _step_parallel(mask, model, world, cfg, state):
    for b in prange(mask.shape[0]):
        if mask[b]:
            _period_at(b, model, world, cfg, state)


def step_batch(mask, model, world, cfg, state):
    """Advance the masked envs' states (state.Y, in place) by one control period each with
    state.ACT held (``_period``) and write each stepped env's report (``_fill_report``: OUT,
    GAP, RR, SGAP, SR, TAU); STATS, PEAK, STATUS per env. Over threads for large batches."""
    (_step_parallel if _threads(mask) else _step_serial)(mask, model, world, cfg, state)


@_jit(inline="always")  # into the serial loop only: see _reset_at
def _reset_body(b, model, world, cfg, state):
    """Env b's terms at its current state (cached in its scratch header) and its report."""
    w = _world_row(world, b)
    work = _carve(state.BUF[b], model.lengths.shape[0], cfg.max_dof, cfg.n_gap)
    ke, W, _, active = _state_terms(state.Y[b], model, w, cfg.cull, cfg.hdamp, work)
    head = work.head
    head[H_VALID], head[H_HDAMP], head[H_KE] = 1.0, cfg.hdamp, ke
    head[H_W], head[H_ACTIVE] = W, active
    _fill_report(b, model, w, cfg, state, work)


@_jit(borrow=True)  # a function of its own for the threaded loop: inlined into a prange body it miscompiled (issue 23)
def _reset_at(b, model, world, cfg, state):
    """``_reset_body`` as a compiled function of its own, for ``_report_parallel``."""
    _reset_body(b, model, world, cfg, state)


@_jit(borrow=True)
def _report_serial(mask, model, world, cfg, state):
    for b in range(mask.shape[0]):
        if mask[b]:
            _reset_body(b, model, world, cfg, state)


@_jit(parallel=True, borrow=True)
def _report_parallel(mask, model, world, cfg, state):
    for b in prange(mask.shape[0]):
        if mask[b]:
            _reset_at(b, model, world, cfg, state)


def report_batch(mask, model, world, cfg, state):
    """Evaluate the masked envs' states afresh (after a reset or a new world): the scratch
    cache (with the factor of M + cfg.hdamp B) and the report arrays of ``step_batch``."""
    (_report_parallel if _threads(mask) else _report_serial)(mask, model, world, cfg, state)


class EvalOut(NamedTuple):
    """What ``eval_batch`` writes, N leading: DDQ, TAU (N, nq); GAP, RR (N, n_gap); OUT (N, 6)
    = [L, power, min gap, KE, W, active]."""

    DDQ: np.ndarray
    TAU: np.ndarray
    GAP: np.ndarray
    RR: np.ndarray
    OUT: np.ndarray


@_jit(borrow=True)
def eval_batch(model, world, cfg, Y, ACT, BUF, ev):
    """``_eval`` at every state of Y (env b in world b) with cfg.mode, cfg.cull, cfg.hdamp into
    ev (an ``EvalOut``). For the tests and benchmarks (the kernel against the numpy reference)."""
    nq = model.lengths.shape[0]
    for b in range(Y.shape[0]):
        work = _carve(BUF[b], nq, cfg.max_dof, cfg.n_gap)
        L, pw, gm, ke, W, active = _eval(Y[b], ACT[b], model, _world_row(world, b), cfg.mode, cfg.cull, cfg.hdamp,
                                         work)
        _copy(ev.DDQ[b], work.dd)
        _copy(ev.TAU[b], work.tau)
        _copy(ev.GAP[b, :cfg.n_gap], work.gap[:cfg.n_gap])
        _copy(ev.RR[b, :cfg.n_gap], work.rr[:cfg.n_gap])
        out = ev.OUT[b]
        out[0], out[1], out[2], out[3], out[4], out[5] = L, pw, gm, ke, W, active


class ShieldOut(NamedTuple):
    """What ``shield_batch`` writes, N leading: W (N,) [J]; TAU (N, nq) tau_avoid [N m]; GAP, RR
    (N, n_gap) every term's D - r and r [m]; ACTIVE (N,) int64, the terms with V > 0; DISS (N,)
    the power of the shield's velocity terms, dq^T tau_damp <= 0 [W] (``Work.diss``)."""

    W: np.ndarray
    TAU: np.ndarray
    GAP: np.ndarray
    RR: np.ndarray
    ACTIVE: np.ndarray
    DISS: np.ndarray


@_jit(borrow=True)
def shield_batch(model, world, Q, DQ, BUF, out):
    """The shield alone, W = sum of eq. (7) over its terms and tau_avoid = -dW/dq of eq. (6b)
    (plus the velocity terms of a shield that has them, at joint velocities DQ (N, nq)),
    at every configuration of Q (N, nq) (``_avoidance`` with culling off: every term evaluated,
    so GAP and RR hold no NaN); configuration b in world row b, or all of them in row 0 of a
    one-row world. BUF: one scratch row (``scratch_size``); into out (a ``ShieldOut``). The
    built-in shields' ``evaluate`` (``shield.APFShield``, ``shield.SphereShield``)."""
    arm_start = model.arm_start
    nq = model.lengths.shape[0]
    n_gap = out.GAP.shape[1]
    max_dof = 0
    for i in range(arm_start.shape[0] - 1):
        max_dof = max(max_dof, arm_start[i + 1] - arm_start[i])
    work = _carve(BUF, nq, max_dof, n_gap)
    one = world.bases.shape[0] == 1
    for b in range(Q.shape[0]):
        W, _, active = _avoidance(Q[b], DQ[b], model, _world_row(world, 0 if one else b), False, work)
        out.W[b] = W
        _copy(out.TAU[b], work.tau)
        _copy(out.GAP[b], work.gap[:n_gap])
        _copy(out.RR[b], work.rr[:n_gap])
        out.ACTIVE[b] = active
        out.DISS[b] = work.diss[0]
