"""A torque-level control-barrier-function QP safety filter (CBF-QP): the peer of the APF shield
under torque limits.

Where the APF shield adds a repulsive torque ``-dW/dq`` and certifies safety only while the
torques it asks for are delivered (DESIGN.md section 3: saturation voids the proof),
``CBFQP.filter`` takes any reference torque ``u_ref`` and returns the torque closest to it,
within the motors' limits ``|u_j| <= u_max_j`` (``Scene.torque_limit_vector``, hard), that keeps
every barrier function decreasing no faster than an exponential CBF allows.

Plant and barriers
------------------
All arms stacked (nq joints): ``M(q) ddq + C(q, dq) dq + g(q) = u`` (eq. (3),
``apf_envs.dynamics``). The barrier functions (``CBFQP.barriers``; ``h > 0`` is safe):

- every guarded pair k (``Scene.pairs()``): ``h_k(q) = D_k - r_k``, D the centre distance, r the
  safe distance of eq. (10) (``safe_distance_and_grad``, with the bodies' rounding radii: a
  circular obstacle takes the circle envelope). ``h_k > 0`` implies the two bodies do not overlap (the envelope is
  conservative, ``safe_distance``'s docstring). Units: m.
- every finite joint limit (``Scene.joint_limit_vectors``): ``q_j - lo_j`` and ``hi_j - q_j``,
  in that order per joint, after the pairs. Units: rad.

``dh/dq`` is analytic: the pair's partials with respect to the two bodies' centres and angles
(``dh/dp_a = -e - dr/dp_a``, ``dh/dp_b = e - dr/dp_b``, ``dh/dphi = -dr/dphi``; e the unit vector
from a to b) mapped to joint space by the same chain rule as ``APFShield.evaluate``:
``J_a^T dh/dp_a + G_a^T dh/dphi_a`` plus the same for body b when it is a link (an obstacle does
not move). ``J, G`` are ``dynamics.link_jacobians``.

The CBF condition (relative degree 2: an exponential / high-order CBF)
----------------------------------------------------------------------
With ``hdot = dh/dq . dq`` and ``hddot = dh/dq . ddq + dq^T (d^2h/dq^2) dq``, every row imposes::

    hddot + (a1 + a2) hdot + a1 a2 (h - margin) >= -s_k,   s_k >= 0,

with ``ddq = M^-1 (u - C dq - g)``. This is ``psi2 = psi1dot + a2 psi1 >= 0`` for
``psi1 = hdot + a1 (h - margin)``: the set ``{h >= margin, psi1 >= 0}`` is forward invariant in
continuous time while no slack is used. ``margin`` (default 0.01, in the barrier's own unit: m
for pairs, rad for joint limits) keeps ``h`` that far above zero, room for what the held torque
does between two solves (below). The curvature ``dq^T (d^2h/dq^2) dq`` is a central finite
difference of ``dh/dq`` along ``dq``: ``(dh/dq(q + tau e) - dh/dq(q - tau e)) . dq |dq| / (2 tau)``,
``e = dq / |dq|``, ``tau = 1e-5`` rad (``CURVATURE_STEP``): truncation ~ tau^2 times the third
derivative (the eps = 0.02 rounding of eq. (9) makes it ~1/eps^2), round-off ~ 1e-16 / tau;
about 1e-8 relative, checked against a second difference of ``h`` in the tests. Joint-limit
barriers are linear: their curvature is 0.

The QP (one per state)
----------------------
Variables ``x = (u, s)``, ``u`` (nq,) [N m], one slack per row::

    minimize    1/2 |u - u_ref|^2 + w_s sum_k s_k + 1/2 sum_k s_k^2
    subject to  n_k . u + s_k >= b_k     (the CBF rows, each divided by |dh/dq M^-1|)
                -u_max <= u <= u_max     (hard), s >= 0.

The torque cost is unweighted (each joint's N m counts the same; the limits are per joint too).
Each row is normalized (``n_k = dh_k/dq M^-1 / |dh_k/dq M^-1|``), so its slack and its multiplier
are torques [N m]. The slack penalty is an exact (L1) penalty: the slacked QP has the hard QP's
solution, with ``s = 0``, whenever the hard QP is feasible and no row's multiplier exceeds
``slack_weight`` ``w_s`` [N m] (default 1e4, far above the torque change any row can ask for
inside the limits); the ``1/2 s^2`` term only keeps the Hessian positive definite (what the
active-set solver wants) and does not change that. So ``status == "ok"`` means every row holds
exactly; ``"slack"`` means the torque limits made the conditions infeasible and the returned
torque minimizes their total (torque-equivalent) violation. ``slack_weight=None`` drops the
slack: the rows are hard, and an infeasible QP gives the fallback with ``status == "infeasible"``.

Which rows: a row that every torque within the limits satisfies (``min over the box of n_k . u
>= b_k``: ``-sum_j |n_kj| u_max_j >= b_k``) cannot bind and is left out, which is exact (the
solution does not change). On top of that (``active_range`` R [m], default 1.0; None: no cut) a
pair gets a row only while ``psi1_k / a1 = (h_k - margin) + hdot_k / a1 < R``: the clearance
predicted 1/a1 s ahead. That cut is *not* exact, and is chosen for what eq. (10) does to a
second-order CBF (limits, below): far from the boundary the rows bind only through spikes of the
curvature term, which no torque can meet, and a row whose slack is priced at ``w_s`` slams the
torque to the limits there for nothing. A pair closing fast is kept from afar (hdot < 0 lowers
psi1), which a plain distance cut ``h < R`` does not do: in the sweep below, a distance cut let
pairs in too late to brake and they overlapped. Joint-limit rows are never cut (their
curvature is 0). If the clipped reference ``clip(u_ref, limits)`` meets every row it is the
solution (the QP's unconstrained minimizer over the box, slack 0) and no solver runs
(``solve_time = 0``).

Defaults (chosen by a sweep: ``rollout`` of the paper scene with limits, 3 s, held torque over
10 ms, a stiff PD toward targets through the other arm and down to the wall, 2 target sets x 3
gain scales): ``alpha = (3, 3)`` kept every guarded pair at h > 0 in all 6 runs with the scene's
eps (0.02) and ``R = 1``; ``alpha = (5, 5)`` overlapped in 2 of 6 (in 4 of 6 with ``R = None``
or a distance cut), ``(10, 10)`` in more (rates near 1 / (10 ctrl_dt) do not survive the
held torque). ``R = None`` was safe too but needed slack at 2-3 times as many steps (65-112 of
300, against 29-51). ``eps`` (the envelope's smoothing, default the scene's) may be raised to
smooth the barrier, at a price: at 0.1 an arm held straight is already at h < 0 (eq. (9) adds
eps to a length comparable with it).

Solvers (``SOLVERS``; imported only when a ``CBFQP`` is built: ``pip install 'apf-envs[qp]'``):
``"daqp"`` (the default: a dual active-set method, for small dense QPs), ``"proxsuite"``
(ProxQP, dense backend, box constraints native) and ``"osqp"`` (ADMM; a sparse set-up every
call). Measured per QP with ``benchmarks/bench_cbf.py`` (2 shared x86-64 cores under load ~1.8,
Python 3.11, daqp 0.11.0, proxsuite 0.8.0, osqp 1.1.3) on the 300 QPs of the closed-loop test's
run (paper scene with limits: 2 arms x 4 links, 44 guarded pairs, 16 joint-limit barriers;
median 35 rows, at most 44, nq + rows variables), the solver call with the dense QP's
assembly (``CBFQP._solve``), median / 95th percentile:

    daqp        143 / 196 us   (its own solve ~27 us at 21 rows; the rest is Python)
    proxsuite  2233 / 3192 us  (answers within 3.4e-7 N m of DAQP's)
    osqp       5831 / 10914 us (4 of 300 not solved to its tolerance; within 3.2e-5 N m)

A whole ``filter`` call takes about 1.46 ms there, 1.1 ms of it the barriers (three batched
evaluations of eq. (10) and its gradient for the curvature), M and the rows in numpy.

When no QP answer can be used (the solver fails, returns something non-finite, or the hard QP is
infeasible), ``filter`` never raises: it returns the braking torque ``clip(g(q) - K dq, limits)``
(``fallback``; ``brake_gain`` K, default 2 N m s/rad: a damping the 10 ms hold keeps stable on
the light distal links) with ``status`` ``"infeasible"`` or ``"fallback"``.

Limits of the method (what the tests see and what they cannot)
--------------------------------------------------------------
- Eq. (10) is smooth but not gentle: ``s(x) = sqrt(eps^2 + x^2)`` in eq. (8) rounds ``|cos dphi|``
  and ``|sin dphi|`` over ~eps rad, so ``d^2 r / dphi^2`` reaches ~(L/2) / eps (25 m/rad^2 for a 1 m
  link, 150 for the 6 m wall) wherever two bodies pass through parallel or perpendicular. A
  link turning at omega through such an angle gives ``dq^T (d^2h/dq^2) dq`` ~ (L/2) omega^2 / eps
  for a few milliseconds (hundreds of m/s^2, seen at h = 4 m), and hdot jumps by ~L omega: a
  second-order CBF reads that as "brake now" whatever the distance. Far away the psi1 cut drops
  those rows; near the boundary they stay and are what the slack is used for.
- Feasibility under torque limits is not guaranteed: ``psi1 >= 0`` at a state does not mean the
  limits can brake every pair in time (that needs a control-invariant set, i.e. alphas chosen
  for the limits, or a backup-controller CBF). When the rows conflict with the limits the slack
  takes it and safety is not certified (``status == "slack"``). In the closed-loop test that is
  47 of 300 periods (every one checked infeasible by an LP during development: the slack is the
  limits', not the solver's), and every barrier stayed > 0.07 all the same.
- Sampled data: the guarantee is continuous-time; ``u`` is held over the control period (10 ms)
  while the state, hence ``ddq`` and the rows, drift. Nothing bounds that drift but the margin
  and the choice of small alphas; the closed-loop test measures it at every 1 ms substep.
- An arm's non-adjacent links (link j and j + 2) are never far apart (0.36 m at the paper's
  start, 0.34 m held straight), so their rows are always in the QP: a reference that folds an
  arm quickly is changed even with nothing else near.
- ``h`` of eq. (10) is conservative but not the exact distance; the model is exact here: model
  error, sensing noise and delay are not covered. A first link and the pedestal it stands on are
  not a guarded pair (``Scene.pairs``): only its joint limit keeps it off, and at the preset's
  limit (30 degrees) the audit's exact distance of that pair is already -1.2 cm.
"""

from __future__ import annotations

import math
import time
from typing import NamedTuple

import numpy as np

from ._optional import require
from .dynamics import (bias_forces, body_poses, forward_dynamics, forward_kinematics, gravity, link_jacobians,
                       mass_matrix)
from .safe_distance import safe_distance, safe_distance_and_grad
from .scene import Scene, _positive
from .shield import _SHIELDS, APFShield, Shield, ShieldOutput

__all__ = ["CURVATURE_STEP", "SOLVERS", "STATUSES", "CBFQP", "FilterInfo", "Rollout", "rollout"]

SOLVERS = ("daqp", "proxsuite", "osqp")
STATUSES = ("ok", "slack", "infeasible", "fallback")
CURVATURE_STEP = 1e-5  # [rad], the central difference of dh/dq along dq (module docstring)
_SLACK_TOL = 1e-6  # [N m]: a slack above this counts as used
_ROW_TOL = 1e-9  # the clipped reference counts as meeting a row within this (normalized, N m)


class FilterInfo(NamedTuple):
    """What ``CBFQP.filter`` did.

    status: one of ``STATUSES``: ``"ok"`` (every CBF row holds, no slack), ``"slack"`` (the QP
    needed slack: the rows conflict with the torque limits), ``"infeasible"`` (hard rows,
    ``slack_weight=None``, and no torque within the limits meets them: the fallback is
    returned), ``"fallback"`` (the solver failed: the fallback is returned).
    slack_max: the largest slack [N m] (torque-equivalent: rows are normalized), 0 without.
    n_rows: the number of CBF rows in the QP (after the row selection of the module docstring).
    min_h: the smallest barrier value over all barriers (pairs [m], joint limits [rad]).
    solve_time: wall time of the solver call [s] (0 when the clipped reference is the answer).
    change: ``|u - u_ref|`` [N m].
    """

    status: str
    slack_max: float
    n_rows: int
    min_h: float
    solve_time: float
    change: float


def _vector(name: str, value, n: int) -> np.ndarray:
    try:
        a = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be an array of {n} numbers, got {value!r}") from None
    if a.shape != (n,):
        raise ValueError(f"{name} must have shape ({n},) (all arms' joints stacked), got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name} must be finite, got {a.tolist()}")
    return a


class CBFQP:
    """The CBF-QP safety filter of the module docstring, for one ``Scene``.

    scene: the ``Scene`` (its arms, obstacles, guarded pairs, torque and joint limits).
    alpha: (a1, a2) [1/s], both > 0, default (3, 3): the exponential CBF's rates (module
    docstring). Larger lets a pair close faster and later; smaller brakes earlier and more gently.
    slack_weight: w_s [N m] > 0 of the exact L1 slack penalty (default 1e4), or None for hard rows.
    solver: one of ``SOLVERS`` (default ``"daqp"``).
    active_range: R [m] > 0 (default 1.0): a pair gets a row only while ``(h - margin) + hdot / a1
    < R`` (not exact; module docstring); None: every pair that can bind within the torque limits.
    margin: >= 0 (default 0.01), the barrier level the rows keep ``h`` above (m for pairs, rad for
    joint limits).
    eps: the envelope's smoothing in eqs. (8)-(9) for the barriers (> 0), None (the default) for
    the scene's own (the APF shield's).
    brake_gain: K [N m s/rad] > 0, a number or (nq,) (default 2), of the fallback
    ``clip(g - K dq, limits)``.

    Attributes: ``u_max`` (nq,) the torque limits [N m] (inf where unlimited); ``barrier_names``,
    ``n_pairs``, ``n_barriers``: the barriers, pairs first, in the order of ``barriers``.
    """

    def __init__(self, scene: Scene, alpha=(3.0, 3.0), slack_weight: float | None = 1e4, solver: str = "daqp",
                 active_range: float | None = 1.0, margin: float = 0.01, eps: float | None = None, brake_gain=2.0):
        if not isinstance(scene, Scene):
            raise ValueError(f"CBFQP needs a Scene, got {type(scene).__name__}")
        try:
            a1, a2 = alpha
        except (TypeError, ValueError):
            raise ValueError(f"alpha must be a pair (a1, a2) of numbers > 0 [1/s], got {alpha!r}") from None
        self.alpha = (_positive("alpha[0]", a1), _positive("alpha[1]", a2))
        self.slack_weight = None if slack_weight is None else _positive("slack_weight", slack_weight)
        if not (isinstance(solver, str) and solver in SOLVERS):
            raise ValueError(f"unknown solver {solver!r}; the accepted ones are {', '.join(SOLVERS)}")
        self.solver = solver
        self.active_range = None if active_range is None else _positive("active_range", active_range)
        if isinstance(margin, (bool, np.bool_)) or not isinstance(margin, (int, float, np.floating)) or not (
                math.isfinite(margin) and margin >= 0):
            raise ValueError(f"margin must be a finite number >= 0, got {margin!r}")
        self.margin = float(margin)
        self.eps = scene.eps if eps is None else _positive("eps", eps)
        self.delta = scene.delta
        self.scene = scene
        nq = scene.nq
        K = np.broadcast_to(np.asarray(brake_gain, dtype=float), (nq,)) if np.ndim(brake_gain) == 0 else \
            _vector("brake_gain", brake_gain, nq)
        if not np.all(np.isfinite(K) & (K > 0)):
            raise ValueError(f"brake_gain must be finite and > 0, got {brake_gain!r}")
        self.brake_gain = np.array(K, dtype=float)
        self._module = require(solver, "qp", f"CBFQP(solver={solver!r})")
        if solver == "osqp":
            self._sparse = require("scipy.sparse", "qp", "CBFQP(solver='osqp')")

        self.u_max = scene.torque_limit_vector()
        pairs = scene.pairs()
        self._a, self._b = pairs[:, 0], pairs[:, 1]
        sizes = scene.body_sizes()
        self._size_a, self._size_b = sizes[self._a], sizes[self._b]
        radii = scene.body_radii()  # rounded bodies (apf_envs.shapes): a circle pair takes the circle envelope
        self._rad_a, self._rad_b = radii[self._a], radii[self._b]
        lo, hi = scene.joint_limit_vectors()
        self._lo_j = np.flatnonzero(np.isfinite(lo))
        self._hi_j = np.flatnonzero(np.isfinite(hi))
        # joint-limit barriers, q_j - lo_j then hi_j - q_j, interleaved per joint (j ascending)
        joints = np.concatenate([self._lo_j, self._hi_j])
        signs = np.concatenate([np.ones(len(self._lo_j)), -np.ones(len(self._hi_j))])
        order = np.lexsort((-signs, joints))
        self._lim_joint, self._lim_sign = joints[order], signs[order]
        self._lim_offset = np.where(self._lim_sign > 0, -lo[self._lim_joint], hi[self._lim_joint])
        self._lim_grad = np.zeros((len(order), nq))
        self._lim_grad[np.arange(len(order)), self._lim_joint] = self._lim_sign
        names = scene.body_names()
        self.barrier_names = tuple(f"{names[a]} / {names[b]}" for a, b in pairs) + tuple(
            f"joint {j} {'lower' if s > 0 else 'upper'} limit" for j, s in zip(self._lim_joint, self._lim_sign))

    # -- barriers -----------------------------------------------------------------------------
    @property
    def n_pairs(self) -> int:
        return len(self._a)

    @property
    def n_barriers(self) -> int:
        """Guarded pairs, then joint-limit barriers (``barrier_names``)."""
        return len(self._a) + len(self._lim_joint)

    def _check_q(self, q, name="q") -> np.ndarray:
        return _vector(name, q, self.scene.nq)

    def _pairs(self, Q: np.ndarray, grad: bool = True):
        """The pairs at a batch of configurations Q (B, nq): h (B, P), dh/dq (B, P, nq) (None
        without grad) and the per-arm ``Kinematics`` (batched)."""
        scene = self.scene
        kins = [forward_kinematics(arm, qi) for arm, qi in zip(scene.arms, scene.split(Q))]
        B = Q.shape[0]
        centers, angles = body_poses(scene, kins)
        a, b = self._a, self._b
        pa, pb = centers[:, a], centers[:, b]
        phia, phib = angles[:, a], angles[:, b]
        d = pb - pa
        D = np.sqrt(np.einsum("bkc,bkc->bk", d, d))
        if not grad:
            r = safe_distance(pa, phia, self._size_a, pb, phib, self._size_b, eps=self.eps, delta=self.delta,
                              radius_a=self._rad_a, radius_b=self._rad_b)
            return D - r, None, kins
        r, dr_dpa, dr_dphia, dr_dpb, dr_dphib = safe_distance_and_grad(
            pa, phia, self._size_a, pb, phib, self._size_b, eps=self.eps, delta=self.delta, radius_a=self._rad_a,
            radius_b=self._rad_b)
        e = d / np.maximum(D, 1e-300)[..., None]
        # Translational and rotational Jacobians of every body's centre, (B, n_bodies, 2, nq) and
        # (n_bodies, nq): zero for the obstacles (they do not move) and off each arm's own block.
        nq = scene.nq
        J = np.zeros((B, scene.n_bodies, 2, nq))
        G = np.zeros((scene.n_bodies, nq))
        for arm, kin, s in zip(scene.arms, kins, scene.arm_slices):
            Ji, Gi = link_jacobians(arm, None, kin)
            J[:, s, :, s] = Ji
            G[s, s] = Gi
        dh = (np.einsum("bkcq,bkc->bkq", J[:, a], -e - dr_dpa) + G[a] * (-dr_dphia)[..., None]
              + np.einsum("bkcq,bkc->bkq", J[:, b], e - dr_dpb) + G[b] * (-dr_dphib)[..., None])
        return D - r, dh, kins

    def barriers(self, q) -> tuple[np.ndarray, np.ndarray]:
        """Every barrier at q (nq,): h (n_barriers,) and dh/dq (n_barriers, nq), in the order of
        ``barrier_names`` (pairs [m], then joint limits [rad])."""
        q = self._check_q(q)
        h, dh, _ = self._pairs(q[None])
        return self._with_limits(q, h[0], dh[0])

    def barrier_values(self, q) -> np.ndarray:
        """h (..., n_barriers) at q (..., nq) alone, without gradients (an audit's cost)."""
        q = np.asarray(q, dtype=float)
        if q.ndim == 0 or q.shape[-1] != self.scene.nq or not np.all(np.isfinite(q)):
            raise ValueError(f"q must be finite with a last axis of length {self.scene.nq}, got shape {q.shape}")
        Q = q.reshape(-1, self.scene.nq)
        h, _, _ = self._pairs(Q, grad=False)
        h_lim = self._lim_sign * Q[:, self._lim_joint] + self._lim_offset
        return np.concatenate([h, h_lim], axis=1).reshape(q.shape[:-1] + (self.n_barriers,))

    def _with_limits(self, q, h, dh):
        h_lim = self._lim_sign * q[self._lim_joint] + self._lim_offset
        return np.concatenate([h, h_lim]), np.concatenate([dh, self._lim_grad])

    def curvature(self, q, dq) -> np.ndarray:
        """dq^T (d^2 h/dq^2) dq of every barrier (n_barriers,), by the central difference of
        dh/dq along dq (step ``CURVATURE_STEP`` rad; module docstring); 0 for joint limits."""
        q, dq = self._check_q(q), self._check_q(dq, "dq")
        return self._evaluate(q, dq)[2]

    def _evaluate(self, q, dq):
        """h, dh/dq and the curvature of every barrier, and the per-arm Kinematics at q: the pairs
        at q, q + tau e and q - tau e in one batched evaluation."""
        speed = float(np.linalg.norm(dq))
        moving = speed > 0.0 and math.isfinite(speed)
        step = CURVATURE_STEP * dq / speed if moving else np.zeros_like(q)
        Q = np.stack([q, q + step, q - step]) if moving else q[None]
        h, dh, kins = self._pairs(Q)
        curv = np.zeros(self.n_barriers)
        if moving:
            curv[:self.n_pairs] = (dh[1] - dh[2]) @ dq * (speed / (2.0 * CURVATURE_STEP))
        h_all, dh_all = self._with_limits(q, h[0], dh[0])
        return h_all, dh_all, curv, [type(k)(*(x[0] for x in k)) for k in kins]

    # -- the filter ---------------------------------------------------------------------------
    def fallback(self, q, dq) -> np.ndarray:
        """The braking torque clip(g(q) - K dq, -u_max, u_max) (nq,) [N m]."""
        return self._fallback(self._check_q(q), self._check_q(dq, "dq"))

    def _fallback(self, q, dq):
        g = np.concatenate([gravity(arm, qi, self.scene.gravity) for arm, qi in
                            zip(self.scene.arms, self.scene.split(q))])
        return np.clip(g - self.brake_gain * dq, -self.u_max, self.u_max)

    def rows(self, q, dq):
        """The CBF rows at (q, dq) before the row selection: (N, b, h), each row k reading
        ``N[k] . u >= b[k]`` in normalized form (``N[k] = dh_k/dq M^-1 / |dh_k/dq M^-1|``; module
        docstring), and h the barrier values, all (n_barriers, ...)."""
        return self._rows(self._check_q(q), self._check_q(dq, "dq"))[:3]

    def _rows(self, q, dq):
        scene = self.scene
        h, dh, curv, kins = self._evaluate(q, dq)
        M = np.zeros((scene.nq, scene.nq))
        bias = np.empty(scene.nq)
        for arm, kin, dqi, s in zip(scene.arms, kins, scene.split(dq), scene.arm_slices):
            M[s, s] = mass_matrix(arm, None, kin)
            bias[s] = bias_forces(arm, None, dqi, scene.gravity, kin)
        A = np.linalg.solve(M, dh.T).T  # dh/dq M^-1 (M symmetric)
        a1, a2 = self.alpha
        hdot = dh @ dq
        # dh/dq M^-1 u >= dh/dq M^-1 (C dq + g) - curvature - (a1 + a2) hdot - a1 a2 (h - margin)
        b = A @ bias - curv - (a1 + a2) * hdot - a1 * a2 * (h - self.margin)
        norm = np.linalg.norm(A, axis=1)
        scale = np.where(norm > 1e-12, 1.0 / np.maximum(norm, 1e-300), 1.0)
        return A * scale[:, None], b * scale, h, hdot

    def filter(self, q, dq, u_ref) -> tuple[np.ndarray, FilterInfo]:
        """The filtered torque u (nq,) [N m] for the state (q, dq) (nq,) [rad, rad/s] and the
        reference u_ref (nq,) [N m], and a ``FilterInfo``. Never raises on finite input: what
        it does when the QP fails is the module docstring's fallback."""
        q, dq = self._check_q(q), self._check_q(dq, "dq")
        u_ref = _vector("u_ref", u_ref, self.scene.nq)
        try:
            N, b, h, hdot = self._rows(q, dq)
        except (ValueError, FloatingPointError, np.linalg.LinAlgError):  # pragma: no cover - defensive
            return self._give_fallback(q, dq, u_ref, "fallback", 0, -math.inf, 0.0)
        min_h = float(np.min(h)) if len(h) else math.inf
        if not (np.all(np.isfinite(N)) and np.all(np.isfinite(b))):
            return self._give_fallback(q, dq, u_ref, "fallback", 0, min_h, 0.0)
        # A row binds somewhere in the torque box unless its minimum there, -sum_j |N_kj| u_max_j,
        # already meets it; a row that moves an unlimited joint can always bind.
        limited = np.isfinite(self.u_max)
        keep = (-(np.abs(N) @ np.where(limited, self.u_max, 0.0)) < b) | np.any((N != 0) & ~limited, axis=1)
        if self.active_range is not None:  # psi1 / a1: the clearance predicted 1/a1 s ahead
            P = self.n_pairs
            keep[:P] &= (h[:P] - self.margin) + hdot[:P] / self.alpha[0] < self.active_range
        N, b = N[keep], b[keep]
        u0 = np.clip(u_ref, -self.u_max, self.u_max)
        if np.all(N @ u0 >= b - _ROW_TOL):
            return u0, FilterInfo("ok", 0.0, len(b), min_h, 0.0, float(np.linalg.norm(u0 - u_ref)))
        t0 = time.perf_counter()
        try:
            u, s, flag = self._solve(N, b, u_ref)
        except Exception:  # noqa: BLE001 - a solver's own error must not stop the robot
            u, s, flag = None, None, "fallback"
        solve_time = time.perf_counter() - t0
        if flag != "ok" or not np.all(np.isfinite(u)) or (s is not None and not np.all(np.isfinite(s))):
            return self._give_fallback(q, dq, u_ref, "fallback" if flag == "ok" else flag, len(b), min_h, solve_time)
        u = np.clip(u, -self.u_max, self.u_max)  # the solver's tolerance must not exceed a motor
        slack_max = float(np.max(s)) if s is not None and len(s) else 0.0
        status = "slack" if slack_max > _SLACK_TOL else "ok"
        return u, FilterInfo(status, max(slack_max, 0.0), len(b), min_h, solve_time,
                             float(np.linalg.norm(u - u_ref)))

    def _give_fallback(self, q, dq, u_ref, status, n_rows, min_h, solve_time):
        u = self._fallback(q, dq)
        return u, FilterInfo(status, 0.0, n_rows, min_h, solve_time, float(np.linalg.norm(u - u_ref)))

    # -- solvers ------------------------------------------------------------------------------
    def _qp(self, N, b, u_ref):
        """The QP in one dense form: min 1/2 x^T H x + f^T x, A x >= b, lb <= x <= ub."""
        nq, m = len(u_ref), len(b)
        if self.slack_weight is None:
            return np.eye(nq), -u_ref, N, b, -self.u_max, self.u_max
        H = np.eye(nq + m)
        f = np.concatenate([-u_ref, np.full(m, self.slack_weight)])
        A = np.hstack([N, np.eye(m)])
        lb = np.concatenate([-self.u_max, np.zeros(m)])
        ub = np.concatenate([self.u_max, np.full(m, math.inf)])
        return H, f, A, b, lb, ub

    def _solve(self, N, b, u_ref):
        """(u, s or None, flag) with flag "ok", "infeasible" or "fallback" (any other failure)."""
        nq = len(u_ref)
        H, f, A, lo, lb, ub = self._qp(N, b, u_ref)
        n = len(f)
        if self.solver == "daqp":
            big = 1e30  # DAQP's infinity
            bu = np.concatenate([np.minimum(ub, big), np.full(len(lo), big)])
            bl = np.concatenate([np.maximum(lb, -big), lo])
            x, _, exitflag, _ = self._module.solve(H, f, A, bu, bl)
            flag = "ok" if exitflag >= 1 else ("infeasible" if exitflag == -1 else "fallback")
        elif self.solver == "proxsuite":
            dense = self._module.proxqp.dense
            res = dense.solve(H, f, None, None, A, lo, np.full(len(lo), 1e20), l_box=np.maximum(lb, -1e20),
                              u_box=np.minimum(ub, 1e20), eps_abs=1e-9, eps_rel=0.0)
            x = np.asarray(res.x)
            st = res.info.status
            flag = "ok" if st == self._module.proxqp.QPSolverOutput.PROXQP_SOLVED else (
                "infeasible" if st == self._module.proxqp.QPSolverOutput.PROXQP_PRIMAL_INFEASIBLE else "fallback")
        else:  # osqp
            sp = self._sparse
            prob = self._module.OSQP()
            P = sp.csc_matrix(np.triu(H))
            Aall = sp.csc_matrix(np.vstack([A, np.eye(n)]))
            prob.setup(P, f, Aall, np.concatenate([lo, lb]), np.concatenate([np.full(len(lo), np.inf), ub]),
                       verbose=False, eps_abs=1e-8, eps_rel=1e-8, polishing=True, max_iter=20000)
            res = prob.solve(raise_error=False)
            x = np.asarray(res.x, dtype=float)
            name = str(res.info.status).lower()
            flag = "ok" if name.startswith("solved") and "inaccurate" not in name else (
                "infeasible" if "infeasible" in name else "fallback")
        if flag != "ok":
            return None, None, flag
        x = np.asarray(x, dtype=float)
        return x[:nq], (x[nq:] if self.slack_weight is not None else None), flag


# -- a held-torque closed loop ------------------------------------------------------------------
class Rollout(NamedTuple):
    """A held-torque run (``rollout``). t: (S+1,) substep times [s]; q, dq: (S+1, nq) the state at
    every substep [rad, rad/s]; u: (K, nq) the torque held over each control period [N m];
    info: K ``FilterInfo`` (None without a filter)."""

    t: np.ndarray
    q: np.ndarray
    dq: np.ndarray
    u: np.ndarray
    info: tuple


def _ddq(scene: Scene, q, dq, u) -> np.ndarray:
    return np.concatenate([forward_dynamics(arm, qi, dqi, ui, scene.gravity) for arm, qi, dqi, ui in
                           zip(scene.arms, scene.split(q), scene.split(dq), scene.split(u))])


def rollout(scene: Scene, reference, q0, dq0=None, duration: float = 3.0, ctrl_dt: float = 0.01,
            sim_dt: float = 0.001, cbf: CBFQP | None = None) -> Rollout:
    """Sampled control as a robot runs it: every ``ctrl_dt`` [s] the reference ``reference(q, dq, t)
    -> u_ref (nq,)`` [N m] is filtered (``cbf.filter``; without a filter, clipped to the torque
    limits) and the torque held constant while eq. (3) is integrated by classical RK4 at
    ``sim_dt`` [s] (``forward_dynamics``; a whole number of substeps per period). The test's and
    the benchmark's closed loop."""
    nq = scene.nq
    q = _vector("q0", q0, nq)
    dq = np.zeros(nq) if dq0 is None else _vector("dq0", dq0, nq)
    duration, ctrl_dt, sim_dt = (_positive(n, v) for n, v in
                                 (("duration", duration), ("ctrl_dt", ctrl_dt), ("sim_dt", sim_dt)))
    sub = max(1, int(round(ctrl_dt / sim_dt)))
    h = ctrl_dt / sub
    steps = int(round(duration / ctrl_dt))
    u_max = scene.torque_limit_vector()
    qs, dqs, us, infos = [q], [dq], [], []
    for k in range(steps):
        u_ref = np.asarray(reference(q, dq, k * ctrl_dt), dtype=float)
        if cbf is None:
            u, info = np.clip(u_ref, -u_max, u_max), None
        else:
            u, info = cbf.filter(q, dq, u_ref)
        us.append(u)
        infos.append(info)
        for _ in range(sub):
            k1q, k1v = dq, _ddq(scene, q, dq, u)
            k2q, k2v = dq + h / 2 * k1v, _ddq(scene, q + h / 2 * k1q, dq + h / 2 * k1v, u)
            k3q, k3v = dq + h / 2 * k2v, _ddq(scene, q + h / 2 * k2q, dq + h / 2 * k2v, u)
            k4q, k4v = dq + h * k3v, _ddq(scene, q + h * k3q, dq + h * k3v, u)
            q = q + h / 6 * (k1q + 2 * k2q + 2 * k3q + k4q)
            dq = dq + h / 6 * (k1v + 2 * k2v + 2 * k3v + k4v)
            qs.append(q)
            dqs.append(dq)
    t = np.arange(len(qs)) * h
    return Rollout(t, np.array(qs), np.array(dqs), np.array(us).reshape(-1, nq), tuple(infos))


STATUS_CODES = STATUSES  # FilterInfo.status as the envs' info reports it: info["filter_status"] indexes this


class CBFShield(Shield):
    """The CBF-QP as an env shield: ``EnvConfig(shield="cbf", control="torque")``.

    A filter shield (``family = "filter"``) adds no torque inside the integrator. Once per
    control period, at the period's start, the env hands it the torque the policy asks for:
    ``u_ref = g(q) + tau_policy``. It gets back the filtered motor torque ``u`` (``CBFQP.filter``)
    and holds ``u - g(q)`` over the period. The integrator adds gravity compensation at every
    evaluation, as for every shield. The plant clips to the limits as always.

    It certifies nothing (``certifies = False``): the CBF rows hold at the period's start, the
    held torque only approximately holds them over the period, and ``status == "slack"`` means
    the limits made them infeasible. The envs report ``info["filter_status"]`` (an index into
    ``STATUS_CODES``) and ``info["filter_change"]`` (``|u - u_ref|`` [N m]).

    Its terms (``pair_bodies``, ``evaluate``'s gap and r) are the scene pairs with eq. (10),
    the CBF's pair barriers h = D - r."""

    name = "cbf"
    family = "filter"
    certifies = False
    description = "CBF-QP torque filter (control='torque')"

    def __init__(self, scene: Scene, **qp_options):
        super().__init__(scene)
        self.qp = CBFQP(scene, **qp_options)
        self._clearance = APFShield(scene)

    def evaluate(self, kins) -> ShieldOutput:
        """No potential, no torque: the barriers' gap D - r and r of every scene pair."""
        gap, r = self._clearance.clearance(kins)
        batch = gap.shape[:-1]
        return ShieldOutput(np.zeros(batch)[()], np.zeros(batch + (self.scene.nq,)), gap, r,
                            np.zeros(batch, dtype=np.int64)[()])

    def filter(self, q, dq, u_ref) -> tuple[np.ndarray, FilterInfo]:
        """``CBFQP.filter``: the motor torque u (nq,) [N m] closest to u_ref within the limits."""
        return self.qp.filter(q, dq, u_ref)


_SHIELDS.register("cbf", CBFShield, builtin=True)  # here, not in shield.py: this module subclasses Shield
