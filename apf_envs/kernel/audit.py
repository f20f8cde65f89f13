"""Stage 6, the audit: per arm, the exact distances of every pair it can meet (separating axis,
branch and bound), its clearances, the certificate check, and the batched ``arm_report``.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numba import prange

from ..scene import Scene
from .common import AUDIT_SLACK, FLOOR_ROUNDING, _jit, O_COS, O_SIN, O_X, O_Y, _threads
from .geometry import _exact, _half_extent
from .dynamics import _kinematics, _new_kin
from .batch import _certified_floor


# Columns of the per-arm audit (``arm_report``'s OUT[..., column]).
ERROR, SPEED, CLEARANCE, EXACT, FLOOR, HOLDS, SHIELD_TORQUE, MOUNT, GUARDED = range(9)

REPORT_COLUMNS = ("error", "speed", "clearance", "exact", "floor", "holds", "shield_torque", "mount", "guarded")


@_jit  # a function of its own, called by both loops: inlined into a prange body it miscompiled (issue 23)
def _arm_report(b, model, world, audit, data):
    """One env's per-arm audit into OUT (n_arms, 8), columns ``REPORT_COLUMNS``: error
    ||q - goal||, speed ||dq||, clearance (min D - r over the arm's terms: exact below rho, a bound >= rho
    where every term is far), exact (min exact distance over the arm's audited pairs, ``_exact``:
    the cores' distance less the rounding radii), floor (the certified floor,
    min over its terms, DESIGN.md 3), holds (1/0: every term at or above its floor, less
    FLOOR_ROUNDING: a term alone in its range at a reset, where V_bar = W = its V, sits on its floor
    exactly and rounding may put it an ulp below),
    shield_torque ||tau_avoid||, mount (exact distance of its first link, joint housing
    excluded, to its mount: the one audited pair no shield guards), guarded (exact over the
    audited pairs less the mount: what the braking governor's separation bound reads); IDX (n_arms,) the arm's
    closest term (-1: none). Empty minima are inf. audit: an ``Audit``; data: an
    ``AuditData`` (OUT, IDX: env b's rows written)."""
    arm_start, lengths = model.arm_start, model.lengths
    bases, sizes, rad, obs = world.bases[b], world.sizes[b], world.rad[b], world.obs[b]
    pairs, pair_arms, n_guarded = audit.pairs, audit.arms, audit.n_guarded
    term_arms, exact_on, shielded, rho = audit.term_arms, audit.exact_on, audit.shielded, audit.rho
    GOAL, TAU = data.GOAL, data.TAU
    nq = lengths.shape[0]
    n_arms = arm_start.shape[0] - 1
    y = data.Y[b]
    out = data.OUT[b]
    idx = data.IDX[b]
    for i in range(n_arms):
        e2, v2, t2 = 0.0, 0.0, 0.0
        for j in range(arm_start[i], arm_start[i + 1]):
            e = y[j] - GOAL[b, j]
            e2 += e * e
            v2 += y[nq + j] * y[nq + j]
            t2 += TAU[b, j] * TAU[b, j]
        out[i, ERROR], out[i, SPEED], out[i, SHIELD_TORQUE] = math.sqrt(e2), math.sqrt(v2), math.sqrt(t2)
        out[i, CLEARANCE], out[i, EXACT], out[i, FLOOR], out[i, HOLDS] = math.inf, math.inf, math.inf, 1.0
        out[i, MOUNT], out[i, GUARDED] = math.inf, math.inf
        idx[i] = -1
    gap, rr = data.GAP[b], data.RR[b]
    root = math.sqrt(data.VBAR[b])
    for t in range(term_arms.shape[0]):
        g = gap[t]
        far = not rr[t] == rr[t]  # a far term reports a bound (``_fill_report``): its exact gap is >= rho
        if shielded:
            # a far term cannot attain the floor: its V is 0, its gap >= rho >= the floor of any r (DESIGN.md 3)
            floor = rho if far else _certified_floor(rr[t], rho, root)
        for side in range(2):
            i = term_arms[t, side]
            if i < 0 or (side == 1 and i == term_arms[t, 0]):
                continue
            if g < out[i, CLEARANCE]:
                out[i, CLEARANCE], idx[i] = g, t
            if shielded:
                out[i, FLOOR] = min(out[i, FLOOR], floor)
                if not far and g < floor - FLOOR_ROUNDING:
                    out[i, HOLDS] = 0.0
    if exact_on:
        kin = _new_kin(nq)
        _kinematics(y[:nq], arm_start, lengths, bases, kin)
        ca, cb = np.empty((4, 2)), np.empty((4, 2))
        # Branch and bound, exact: a pair's distance lies in [D - half extents, D] (D: centre
        # distance; a body lies within its half extent of its centre: its core's half diagonal
        # plus its rounding radius, ``_half_extent``). Each arm's guarded pair of least D
        # is measured first (its distance, at most that D, bounds the arm's minimum from above);
        # then a guarded pair whose lower bound is at least the minimum found so far for each of
        # its arms cannot be the minimum and is skipped: D - h >= m, tested as D^2 >= (m + h)^2
        # (no square root; m + h <= 0 skips too). Mount pairs (p >= n_guarded, their body a
        # trimmed at its joint end) are always measured: their distance is reported on its own,
        # and exact is the smaller of the two. AUDIT_SLACK covers the bounds' rounding: the
        # distances themselves are _exact's, whichever pairs the bounds let through.
        cx, cy = kin.cx, kin.cy
        hd = np.empty(sizes.shape[0])  # every body's half extent (a circle's: its radius) [m]
        for k in range(sizes.shape[0]):
            hd[k] = _half_extent(sizes[k, 0], sizes[k, 1], rad[k])
        d2 = np.empty(n_guarded)
        nearest, seed = np.full(n_arms, math.inf), np.full(n_arms, -1, dtype=np.int64)
        for p in range(n_guarded):  # untrimmed (audit_of)
            a, o = pairs[p, 0], pairs[p, 1]
            bx, by = (cx[o], cy[o]) if o < nq else (obs[o - nq, O_X], obs[o - nq, O_Y])
            dx, dy = bx - cx[a], by - cy[a]
            d2[p] = dx * dx + dy * dy
            for side in range(2):
                i = pair_arms[p, side]
                if i >= 0 and d2[p] < nearest[i]:
                    nearest[i], seed[i] = d2[p], p
        measured = np.zeros(pairs.shape[0], dtype=np.bool_)
        for i in range(n_arms):
            p = seed[i]
            if p >= 0 and not measured[p]:
                _record(out, p, _pair_distance(p, audit, sizes, rad, obs, kin, ca, cb), pair_arms, n_guarded)
                measured[p] = True
        for p in range(pairs.shape[0]):
            if measured[p]:
                continue
            useful = p >= n_guarded
            if not useful:
                h = hd[pairs[p, 0]] + hd[pairs[p, 1]] + AUDIT_SLACK
                for side in range(2):
                    i = pair_arms[p, side]
                    if i >= 0:
                        t = out[i, GUARDED] + h
                        if t > 0.0 and d2[p] < t * t:
                            useful = True
            if useful:
                _record(out, p, _pair_distance(p, audit, sizes, rad, obs, kin, ca, cb), pair_arms, n_guarded)


@_jit(borrow=True)
def _pair_distance(p, audit, sizes, rad, obs, kin, ca, cb):
    """Audited pair p's exact distance [m]: ``_exact`` of body a, trimmed at its joint end, and body b
    (their cores' distance less their rounding radii)."""
    a, o = audit.pairs[p, 0], audit.pairs[p, 1]
    nq = kin.cx.shape[0]
    cx, cy, cs, sn = kin.cx, kin.cy, kin.ux, kin.uy
    trim = audit.trim[p]
    la = sizes[a, 0] - trim
    ax, ay = cx[a] + 0.5 * trim * cs[a], cy[a] + 0.5 * trim * sn[a]
    if o < nq:
        bx, by, bc, bs = cx[o], cy[o], cs[o], sn[o]
    else:
        bx, by, bc, bs = obs[o - nq, O_X], obs[o - nq, O_Y], obs[o - nq, O_COS], obs[o - nq, O_SIN]
    return _exact((ax, ay, cs[a], sn[a], la, sizes[a, 1]), rad[a], (bx, by, bc, bs, sizes[o, 0], sizes[o, 1]), rad[o],
                  ca, cb)


@_jit(borrow=True)
def _record(out, p, d, pair_arms, n_guarded):
    """Pair p's exact distance d into its arms' rows of the report (EXACT, and MOUNT or GUARDED)."""
    for side in range(2):
        i = pair_arms[p, side]
        if i >= 0:
            out[i, EXACT] = min(out[i, EXACT], d)
            if p >= n_guarded:
                out[i, MOUNT] = d
            else:
                out[i, GUARDED] = min(out[i, GUARDED], d)


@_jit
def _arm_report_serial(mask, model, world, audit, data):
    for b in range(mask.shape[0]):
        if mask[b]:
            _arm_report(b, model, world, audit, data)


@_jit(parallel=True)
def _arm_report_parallel(mask, model, world, audit, data):
    for b in prange(mask.shape[0]):
        if mask[b]:
            _arm_report(b, model, world, audit, data)


class Audit(NamedTuple):
    """What the per-arm audit covers (``audit_of``): pairs (P, 2) int64 body indices of every
    pair that can meet (``Scene.audit_pairs``); trim (P,) [m] cut from body a at its joint end;
    arms (P, 2) int64, the arm of each side (-1: an obstacle); n_guarded: pairs[:n_guarded]
    are ``Scene.pairs()``, the rest the mount pairs; term_arms (n_terms, 2) int64, the arm of
    each side of every term of the acting shield (the scene pairs without one); exact_on: run
    the exact audit; shielded: a shield acts (the certified floor is computed); rho [m]."""

    pairs: np.ndarray
    trim: np.ndarray
    arms: np.ndarray
    n_guarded: int
    term_arms: np.ndarray
    exact_on: bool
    shielded: bool
    rho: float


class AuditData(NamedTuple):
    """The per-arm audit's inputs and outputs, N leading: Y (N, 2 nq + 1); GOAL (N, nq); GAP,
    RR (N, n_terms) the terms' D - r and r; TAU (N, nq) tau_avoid; VBAR (N,) the energy bound;
    OUT (N, n_arms, len(REPORT_COLUMNS)); IDX (N, n_arms) int64."""

    Y: np.ndarray
    GOAL: np.ndarray
    GAP: np.ndarray
    RR: np.ndarray
    TAU: np.ndarray
    VBAR: np.ndarray
    OUT: np.ndarray
    IDX: np.ndarray


def audit_of(scene: Scene, term_bodies=None, exact_on: bool = True, shielded: bool = True,
             rho: float | None = None) -> Audit:
    """The ``Audit`` of a scene: every pair that can physically meet. term_bodies (n_terms, 2):
    the bodies of each of the acting shield's terms (default: the scene pairs); shielded: a
    shield acts that certifies a floor; rho: its avoidance range (default the scene's)."""
    pairs, trim = scene.audit_pairs()
    if np.any(trim[:len(scene.pairs())] != 0.0):  # _arm_report's bounds take the guarded pairs untrimmed
        raise ValueError("Scene.audit_pairs trims only the mount pairs, after the guarded ones")
    owner = np.concatenate([scene.link_owner(), np.full(len(scene.obstacles), -1)])
    terms = scene.pairs() if term_bodies is None else np.asarray(term_bodies)
    return Audit(pairs.astype(np.int64), trim.astype(np.float64), owner[pairs].astype(np.int64).reshape(-1, 2),
                 len(scene.pairs()), owner[terms].astype(np.int64).reshape(-1, 2), bool(exact_on), bool(shielded),
                 float(scene.rho if rho is None else rho))


def arm_report(mask, model, world, audit, data):
    """``_arm_report`` for the masked envs (into data.OUT, data.IDX)."""
    (_arm_report_parallel if _threads(mask) else _arm_report_serial)(mask, model, world, audit, data)
