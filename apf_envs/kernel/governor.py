"""Stage 4b, the braking governor's blend (``apf_envs.braking``, "The blend"): at one state of a
governed world, the brake's torque, every arm's exact clearance and the blend factor lambda that
``_accel`` mixes the policy's law and the brake with.
"""

from __future__ import annotations

import math

from .common import (
    AUDIT_SLACK, G_ALPHA, G_BLEND, G_JOINT_BLEND, G_JOINT_MARGIN, G_KAPPA, G_KAPPA_NET, G_KE_SWITCH, G_KMAX,
    G_MARGIN, GV_BRAKE, GV_LAMBDA, GV_ON, _jit, O_COS, O_LAG, O_SIN, O_SPEED, O_X, O_Y
)
from .geometry import _exact, _half_extent


@_jit(borrow=True)
def _stopping(ke, gov):
    """S(KE) [sqrt(kg) m / s * s]: ``BrakingGovernor.stopping`` from a ``World.gov`` row."""
    return _stopping_arm(ke, gov[G_KE_SWITCH], gov[G_KAPPA_NET], gov[G_KMAX])


@_jit(borrow=True)
def _stop_time(ke, gov):
    """The brake's time to rest [s] from kinetic energy ke (``BrakingGovernor.stop_time``): sqrt(2 KE) /
    kappa_net for the uncapped brake (k_max = inf: sqrt(2 KE) falls at kappa_net at least), inf for a capped
    one (its exponential tail never ends), 0 at rest."""
    if ke <= 0.0:
        return 0.0
    if gov[G_KMAX] == math.inf:
        return math.sqrt(2.0 * ke) / gov[G_KAPPA_NET]
    return math.inf


@_jit(borrow=True)
def _clearances(model, w, work, clear, t_stop):
    """clear[i] = c_A of arm i: the smallest exact distance of the guarded pairs (``model.pairs``,
    ``Scene.pairs``: every pair that can meet but the mounts, which the joint-0 limits hold) with a
    body of arm i, at the kinematics in work.kin (``_arm_report``'s GUARDED column; the same
    ``_exact``, the rounded bodies' distance), a moving body's pair less its travel over t_stop and
    its pose's age: ``_pair_margins`` with no arm travel charged."""
    _pair_margins(model, w, work, clear, clear, False, t_stop)


@_jit(borrow=True)
def _govern_terms(y, ke, model, w, work):
    """The governor's terms of state y (its kinetic energy ke) in the governed world w, into
    work.gv (``_state_terms`` has left M dq from GV_BRAKE and the bias after it): the brake's tau_policy = -k M dq, k =
    min(kappa / sqrt(2 KE), k_max) (``kernel.BRAKE``'s), and lambda = clip(min(H_pair / blend,
    H_joint / joint_blend), 0, 1), H_pair = min_A c_A - margin - (alpha_A + alpha_max) S(KE) and
    H_joint = min_j room_j - joint_margin - sigma_j S(KE) over the limited joints: the state's
    braking margins (``BrakingGovernor.margins``), so lambda = 0 wherever the state is on the safe
    set's boundary or outside it (NaN counts as outside). Split travel (mode 2, ``apf_envs.braking``,
    "Split travel"): the same brake; each arm's pair margin is the smallest over its guarded pairs of
    d_p - margin - (alpha_a S_A + alpha_b S_B) (``_pair_margins``), its joints' room_j - joint_margin -
    sigma_j S_A, S_A = sqrt(KE_A / KE) S(KE)."""
    gov, gv = w.gov, work.gv
    nq = model.lengths.shape[0]
    arm_start = model.arm_start
    n_arms = arm_start.shape[0] - 1
    mode = gov[G_ALPHA + n_arms + 3 * nq]  # ``governor_arm_columns``: 0 one brake, 1 per arm, 2 split travel
    if mode == 1.0:
        _govern_arms(y, model, w, work)
        return
    k = 0.0 if ke <= 0.0 else min(gov[G_KAPPA] / math.sqrt(2.0 * ke), gov[G_KMAX])
    for j in range(nq):
        gv[GV_BRAKE + j] *= -k
    clear = gv[GV_BRAKE + 2 * nq:GV_BRAKE + 2 * nq + n_arms]
    t_stop = _stop_time(ke, gov)
    if mode != 2.0:
        _clearances(model, w, work, clear, t_stop)
    s = _stopping(ke, gov)
    sa = GV_BRAKE + 5 * nq  # split: each arm's S_A = sqrt(KE_A) S(KE) / sqrt(KE)
    if mode == 2.0:
        per = (s / math.sqrt(ke) if ke >= gov[G_KE_SWITCH] and ke > 0.0 else math.sqrt(2.0) / gov[G_KMAX])
        for i in range(n_arms):
            gv[sa + i] = math.sqrt(max(gv[GV_BRAKE + 3 * nq + i], 0.0)) * per
        _pair_margins(model, w, work, gv[sa:sa + n_arms], clear, True, t_stop)
    h, finite = math.inf, True
    for i in range(n_arms):
        v = (clear[i] - gov[G_MARGIN] - (0.0 if mode == 2.0 else gov[G_ALPHA + i] * s)) / gov[G_BLEND]
        finite = finite and v == v
        h = min(h, v)
    sigma, lower, upper = G_ALPHA + n_arms, G_ALPHA + n_arms + nq, G_ALPHA + n_arms + 2 * nq
    for i in range(n_arms):
        si = gv[sa + i] if mode == 2.0 else s
        for j in range(arm_start[i], arm_start[i + 1]):
            room = min(y[j] - gov[lower + j], gov[upper + j] - y[j])
            v = (room - gov[G_JOINT_MARGIN] - gov[sigma + j] * si) / gov[G_JOINT_BLEND]
            finite = finite and v == v
            h = min(h, v)
    gv[GV_LAMBDA] = min(h, 1.0) if finite and h > 0.0 else 0.0
    gv[GV_ON] = 1.0


@_jit(borrow=True)
def _pair_margins(model, w, work, s_arm, out, charged, t_stop):
    """out[i] = the smallest d_p - (alpha_a S_A + alpha_b S_B) over arm i's guarded pairs (``model.pairs``;
    d_p the exact distance, ``_exact``; alpha_l: link l's own speed bound, from the row's link columns; S_A:
    ``s_arm``, the arm's share of the brake's travel; a static obstacle travels nothing, a moving one (its row's
    O_SPEED v > 0) v (t_stop + its pose's age O_LAG), t_stop the brake's time to rest, ``_stop_time``): the
    split set's pair constraints before the margin (``BrakingGovernor.margins``). ``charged`` False: no arm
    travel (``s_arm`` is not read), each arm's smallest distance (``_clearances``). A pair is skipped when its
    lower bound (centre distance less both half extents) less its travel is at least the minimum found so far
    on each of its arms: it cannot be that minimum."""
    arm_start, pairs, sizes, rad, obs, gov = model.arm_start, model.pairs, w.sizes, w.rad, w.obs, w.gov
    kin = work.kin
    cx, cy, ux, uy = kin.cx, kin.cy, kin.ux, kin.uy
    nq = cx.shape[0]
    n_arms = arm_start.shape[0] - 1
    la_col = G_ALPHA + n_arms + 3 * nq + 1 + 4 * n_arms + n_arms * n_arms  # every link's alpha
    for i in range(n_arms):
        out[i] = math.inf
    for p in range(pairs.shape[0]):
        a, o = pairs[p, 0], pairs[p, 1]
        ia, io = 0, -1
        while arm_start[ia + 1] <= a:
            ia += 1
        travel = gov[la_col + a] * s_arm[ia] if charged else 0.0
        if o < nq:
            io = 0
            while arm_start[io + 1] <= o:
                io += 1
            if charged:
                travel += gov[la_col + o] * s_arm[io]
            bx, by, bc, bs = cx[o], cy[o], ux[o], uy[o]
        else:
            bx, by, bc, bs = obs[o - nq, O_X], obs[o - nq, O_Y], obs[o - nq, O_COS], obs[o - nq, O_SIN]
            if obs[o - nq, O_SPEED] > 0.0:  # a moving body: wherever it can be by the time the arms are at rest
                travel += obs[o - nq, O_SPEED] * (t_stop + obs[o - nq, O_LAG])
        la, wa, lb, wb = sizes[a, 0], sizes[a, 1], sizes[o, 0], sizes[o, 1]
        low = (math.sqrt((bx - cx[a]) ** 2 + (by - cy[a]) ** 2) - _half_extent(la, wa, rad[a])
               - _half_extent(lb, wb, rad[o]) - AUDIT_SLACK - travel)
        if low >= out[ia] and (io < 0 or low >= out[io]):
            continue
        v = _exact((cx[a], cy[a], ux[a], uy[a], la, wa), rad[a], (bx, by, bc, bs, lb, wb), rad[o], work.ca,
                   work.cb) - travel
        out[ia] = min(out[ia], v)
        if io >= 0:
            out[io] = min(out[io], v)


@_jit(borrow=True)
def _stopping_arm(ke, ks, kappa, kmax):
    """S(KE) under a brake of switch energy ks, net gain kappa and cap kmax (``_stopping``; the per-arm
    brake: one arm's, from its own KE_s and kappa_net)."""
    ke = max(ke, 0.0)
    if ke >= ks:
        return (ke - ks) / kappa + math.sqrt(2.0 * ks) / kmax
    return math.sqrt(2.0 * ke) / kmax


@_jit(borrow=True)
def _govern_arms(y, model, w, work):
    """The per-arm brake's terms (``apf_envs.braking``, "Per arm") of state y in the governed world w,
    into work.gv (``_state_terms`` has left M dq from GV_BRAKE and each arm's KE_A from GV_BRAKE + 3 nq):
    each arm's brake tau_A = -k_A (M dq)_A, k_A = min(kappa_A / sqrt(2 KE_A), k_max); its pair
    constraint h_A = c_A - margin - alpha_A S_A - sum_B N[A, B] alpha_B S_B (into the clearance slots);
    and its lambda_A = clip(min(h_A / blend, its joints' (room_j - joint_margin - sigma_j S_A) /
    joint_blend, h_B / blend of every arm B whose pairs meet A's), 0, 1): every constraint whose
    rate arm A's torque enters. NaN anywhere counts as outside (every lambda 0). GV_LAMBDA: the
    smallest lambda_A; GV_ON = 2.0."""
    gov, gv = w.gov, work.gv
    arm_start = model.arm_start
    nq = model.lengths.shape[0]
    n_arms = arm_start.shape[0] - 1
    x = G_ALPHA + n_arms + 3 * nq + 1  # the per-arm columns, after the mode (``governor_arm_columns``)
    kap, ks, kn, al, nb = x, x + n_arms, x + 2 * n_arms, x + 3 * n_arms, x + 4 * n_arms
    clr, kea, lam, sa = GV_BRAKE + 2 * nq, GV_BRAKE + 3 * nq, GV_BRAKE + 4 * nq, GV_BRAKE + 5 * nq
    kmax = gov[G_KMAX]
    for i in range(n_arms):
        ke = gv[kea + i]
        k = 0.0 if ke <= 0.0 else min(gov[kap + i] / math.sqrt(2.0 * ke), kmax)
        for j in range(arm_start[i], arm_start[i + 1]):
            gv[GV_BRAKE + j] *= -k
        gv[sa + i] = _stopping_arm(ke, gov[ks + i], gov[kn + i], kmax)
    _clearances(model, w, work, gv[clr:clr + n_arms], math.inf)  # a moving body: refused (never at rest)
    finite = True
    for i in range(n_arms):
        t = gov[al + i] * gv[sa + i]
        for b in range(n_arms):
            t += gov[nb + i * n_arms + b] * gov[al + b] * gv[sa + b]
        v = (gv[clr + i] - gov[G_MARGIN] - t) / gov[G_BLEND]
        finite = finite and v == v
        gv[clr + i] = v
    sigma, lower, upper = G_ALPHA + n_arms, G_ALPHA + n_arms + nq, G_ALPHA + n_arms + 2 * nq
    least = math.inf
    for i in range(n_arms):
        h = gv[clr + i]
        for b in range(n_arms):
            if gov[nb + b * n_arms + i] != 0.0:
                h = min(h, gv[clr + b])
        for j in range(arm_start[i], arm_start[i + 1]):
            room = min(y[j] - gov[lower + j], gov[upper + j] - y[j])
            v = (room - gov[G_JOINT_MARGIN] - gov[sigma + j] * gv[sa + i]) / gov[G_JOINT_BLEND]
            finite = finite and v == v
            h = min(h, v)
        gv[lam + i] = min(h, 1.0) if h > 0.0 else 0.0
        least = min(least, gv[lam + i])
    if not finite:
        for i in range(n_arms):
            gv[lam + i] = 0.0
        least = 0.0
    gv[GV_LAMBDA] = least
    gv[GV_ON] = 2.0
