"""The compiled closed-loop kernel: eq. (3) under eq. (6a)/(6b), and the safe integrator step,
for a batch of states at once (numba).

Its data comes in a few named structures, split as MuJoCo splits ``mjModel`` from ``mjData``:

- ``Model``: what is fixed for a simulation and the same in every env (link lengths, gains,
  pair lists, sphere covers, the shield's family and constants), built once by ``pack``;
- ``World``: what may differ from env to env, each field with a leading axis of N (base
  positions, obstacle poses and sizes, link masses and inertias, and the culling bounds that
  depend on them), built by ``world_of`` and rewritten per env by ``set_world``, so a reset
  can draw a new world (domain randomization) without touching the model;
- ``Config``: the integrator's scalars (scheme, rates, tolerances, sizes);
- ``State``: every env's state, scratch and report arrays (N leading);
- ``Work``: one env's views into its scratch row (kinematics, forces, the factor of M, the
  integrator's stages), so the threads allocate nothing.

One function, :func:`_eval`, computes everything the integrator needs at one state: the
kinematics, the mass matrix, ``C(q, dq) dq``, the shield (eq. (7) over eq. (10) pairs, or
over sphere pairs) with its torque ``tau_avoid = -dW/dq`` of eq. (6b), the policy torque,
``ddq``, the Lyapunov function and the guarded gaps ``D - r``. Each equation is written here
once: the array API (``dynamics``, ``safe_distance``, ``safety``) runs these primitives over
its batch, the built-in shields' ``evaluate`` runs the shield part of ``_eval``
(``_avoidance``, eq. (6b), through :func:`shield_batch`), and the Radau reference integrator
runs ``_eval``. The plain numpy implementation is the tests' oracle (``tests/oracle/``,
the shields' eq. (6b) included); the tests hold the kernel to it at 1e-12.

An obstacle is a rectangle or a circle (``World.obs[..., 6]``: 0 or 1, ``Scene.body_shapes``);
a link against a circle takes the circle envelope (``safe_distance.circle_safe_distance``)
in the apf family, the exact ``|c_s - c_o| - R`` in the sphere family and the exact
rectangle-circle distance in the audit.

Broadphase culling (exact): a pair whose centres are at least ``bound + rho`` apart, with
``bound`` the proven upper bound on its ``r`` (``safe_distance_bound``; a link-circle pair,
``circle_safe_distance_bound``; for sphere pairs of a
link pair, the bounding radii of the two covers), has ``V = 0``, zero gradient and
``D - r >= rho > 0``, so skipping it changes no torque, no potential and no safety decision.

:func:`step_batch` advances every state of a batch by one control period with the
rejection rules of ``integrate`` (``_period``: the implicit scheme and RK4), then writes each
env's report; :func:`arm_report` is the per-arm audit of the envs (exact rectangle distance
by the separating-axis theorem, ``rect_distance``, checked against ``safety``), and
:func:`observe_batch` their observations. Batches of ``PARALLEL_MIN_BATCH`` envs or more run
over threads (numba ``prange``). Each batched kernel is a per-env body (a compiled function of
its own) and a serial and a threaded loop that call it; the loops are written out because numba
caches neither closures nor functions that take other compiled functions as arguments (measured:
both recompile in every process), and a compile in every process is what ``cache=True`` is here
to avoid. The bodies are not inlined into the loops: inlined into a ``prange`` body, the step's
came back with every failed period's status OK (numba 0.68; its state not advanced, its report
a discarded trial's), which the serial loop and ``SyncVectorEnv`` do not (tests/test_vector.py).
On one thread the threaded loop ran as fast as the serial loop (8.2 us per env for the paper
scene's step at N = 1024), on the 2 cores in 4.1 us. Python threads over the serial loop would
save the threaded loop's compile, but they cost more to start than ``prange``: 16.3 against
11.4 us per env at N = 16 (SB3's training batch), 7.2 against 5.8 at N = 64 (measured). Every
njit function is compiled with numpy's error model (``_jit``); the functions that take arrays
and return none borrow them (``_jit(borrow=True)``: no reference counting, which had cost more
than the arithmetic of an evaluation).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numba import njit, prange, vectorize

from . import safe_distance as _sd  # a module (not names): safe_distance's array API runs this kernel
from .scene import Scene

# Shield kinds and control modes as the kernel sees them.
NO_SHIELD, APF, SPHERES = 0, 1, 2
IMPEDANCE, TORQUE, BRAKE = 0, 1, 2  # BRAKE: the braking governor's law (``_accel``; apf_envs.braking)
RK4, IMPLICIT = 0, 1
# Status codes of one environment's control period.
OK, UNSAFE = 0, 1
# Batches with at least this many envs stepped run over threads (prange); smaller ones run serially.
PARALLEL_MIN_BATCH = 16
# the certificate check's allowance for rounding [m] (``_arm_report``)
FLOOR_ROUNDING = 1e-12
# the audit's branch and bound lowers every pair's lower bound by this much [m] (``_arm_report``), so
# that rounding in the bounds (far coarser than this) never skips the pair that attains a minimum
AUDIT_SLACK = 1e-9
# Coulomb friction is c tanh(dq / COULOMB_SPEED) [rad/s]: smooth, so the integrators' steps stay valid
COULOMB_SPEED = 0.05


def _jit(fn=None, *, borrow=False, **options):
    """``numba.njit`` with this module's options: cached, numpy's error model (a division by zero
    gives inf or NaN, which the finiteness checks reject, instead of raising; and 4 s less of a
    fresh process's compile, measured), plus ``options``.

    borrow: compile without numba's reference counting (NRT). Each array the function binds,
    each field it reads of a ``NamedTuple`` of arrays and each view it takes costs an atomic
    increment and decrement otherwise: measured, that was most of an evaluation with no shield
    (``_accel``: 1.07 against 0.16 us; ``_state_terms``: 3.5 against 1.2 us). A borrowing
    function borrows every array from its caller, which keeps them alive for the call, so it
    must neither allocate an array nor return one (or a view of one), nor call a non-inlined
    function that does (``_new_kin``). ``_carve`` and ``_world_row`` return views but are
    inlined (``inline="always"``): inside the borrowing step and report loops their views count
    no references either. The audit's and the observation's loops allocate, and count references
    as usual. numba holds the rule at compile time (an allocation, or a returned view, in a
    function compiled without reference counting is a TypingError), and a test checks that a
    step frees every numba allocation it makes."""
    if borrow:
        options["_nrt"] = False
    jit = njit(cache=True, error_model="numpy", **options)
    return jit if fn is None else jit(fn)


class Model(NamedTuple):
    """What every env of a simulation shares (``pack``). Bodies are numbered links first
    (arm order), then obstacles; pairs index them."""

    arm_start: np.ndarray  # (n_arms + 1,) int64: arm i's joints are arm_start[i]:arm_start[i + 1]
    lengths: np.ndarray  # (nq,) link lengths [m]
    A: np.ndarray  # (nq,) stiffness of eq. (6a) (zeros in torque mode)
    B: np.ndarray  # (nq,) damping of eq. (6a) (zeros in torque mode)
    pairs: np.ndarray  # (P, 2) int64: Scene.pairs(), the eq. (10) terms of the apf family
    s_link: np.ndarray  # (S,) int64: the link of each covering sphere (sphere family)
    s_off: np.ndarray  # (S,) offset of each sphere's centre along its link [m]
    s_rad: np.ndarray  # (S,) covering radius [m]
    lp: np.ndarray  # (K, 2) int64: link pairs whose sphere pairs are terms
    lp_start: np.ndarray  # (K + 1,) int64: lp[k]'s sphere pairs are ss[lp_start[k]:lp_start[k + 1]]
    lp_reach: np.ndarray  # (K,) bound on every sphere pair's r plus the centre offsets [m]
    ss: np.ndarray  # (n_ss, 2) int64: sphere-sphere terms
    so: np.ndarray  # (n_so, 2) int64: sphere-obstacle terms (sphere, obstacle)
    kind: int  # NO_SHIELD, APF or SPHERES
    rho: float  # avoidance range of eq. (7) [m]
    eps: float  # eq. (8)-(9)
    delta: float  # eq. (10)
    limits: np.ndarray  # (3, nq): lower and upper joint limits [rad] (-inf, inf: none; a shield guards them,
    # ``_joint_limits``) and motor torque limits [N m] (inf: none; the plant receives at most these)
    rho_joint: float  # avoidance range of a joint limit [rad]
    jointed: bool  # any finite joint limit
    limited: bool  # any finite torque limit (then the kernel computes g(q) and saturates)
    g0: float  # gravity [m/s^2] along -y
    margin: float = 0.0  # robust margin [m] added to every shield term's r (the shield keeps D >= r + margin;
    # the scene pairs' report and the cost keep eq. (10)'s own r)
    plant: bool = False  # the plant differs from the controller's model (World.com, nominal, friction)
    disturbed: bool = False  # an external joint torque acts (World.ext)
    estimated: bool = False  # the shield sees q + World.est (a state-estimation error)


class World(NamedTuple):
    """What may differ from env to env: each field has a leading axis N (``world_of``;
    ``set_world`` rewrites one env's rows from a ``Scene``)."""

    bases: np.ndarray  # (N, n_arms, 2) joint 0 of every arm [m]
    obs: np.ndarray  # (N, n_obs, 7) every obstacle's centre x, y, cos, sin of its angle, length, width, shape
    # (0.0 rectangle, 1.0 circle of diameter length = width, angle 0: Scene.body_shapes)
    sizes: np.ndarray  # (N, n_bodies, 2) (length, width) of every body [m]
    masses: np.ndarray  # (N, nq) link masses [kg]
    inertias: np.ndarray  # (N, nq) link inertias about their centres [kg m^2]
    bound: np.ndarray  # (N, P) upper bound on r of every scene pair (culling, safe_distance_bound or, a link
    # against a circle, circle_safe_distance_bound) [m]
    so_reach: np.ndarray  # (N, n_so) sphere radius plus the obstacle's half diagonal or radius (culling) [m]
    # The plant and what acts on it (apf_envs.robust; read only where a Model flag says so):
    com: np.ndarray  # (N, nq) the plant's centre of mass along each link, a fraction of its length (0.5: the
    # link centre, the controller's model) (Model.plant)
    nominal: np.ndarray  # (N, 2, nq) the controller's model, which its gravity compensation uses: link masses
    # [kg] (= masses unless the plant is mismatched) and centres of mass, fractions of the link lengths (0.5:
    # the controller's model puts them at the link centres)
    friction: np.ndarray  # (N, 2, nq) the plant's viscous [N m s/rad] and Coulomb [N m] joint friction
    ext: np.ndarray  # (N, nq) the external joint torque over the current control period [N m] (Model.disturbed)
    est: np.ndarray  # (N, nq) the shield's error in q over the current control period [rad] (Model.estimated)


class Config(NamedTuple):
    """The integrator's scalars (``VecSimulator`` builds it)."""

    mode: int  # IMPEDANCE, TORQUE or BRAKE
    scheme: int  # RK4 or IMPLICIT
    substeps: int  # sim_dt steps per control period
    sim_dt: float  # [s]
    max_halvings: int  # a rejected step is retried down to sim_dt / 2**max_halvings
    energy_tol: float  # relative slack of the energy checks
    max_dof: int  # the largest arm's joint count (scratch layout)
    n_gap: int  # terms of the acting shield
    n_pairs: int  # scene pairs (the eq. (10) report of every pair)
    cull: bool  # skip pairs proven out of range (exact)
    hdamp: float  # the damping factor h B a fresh evaluation is built with (the implicit first step)
    guard: bool = True  # reject unsafe steps and ones that break the energy checks (False: accept every finite
    # step, the last-resort fallback of a torque-limited plant that can no longer stop in time)


class State(NamedTuple):
    """Every env's state, scratch and report (N leading; ``step_batch``, ``report_batch``)."""

    Y: np.ndarray  # (N, 2 nq + 1) q, dq, supplied energy
    ACT: np.ndarray  # (N, nq) the held action: joint targets [rad] or torques [N m]
    GROWTH: np.ndarray  # (N,) the certificate's rate bound on sqrt(L) (torque mode)
    BUF: np.ndarray  # (N, scratch_size) scratch rows (``Work``)
    STACK: np.ndarray  # (N, substeps + max_halvings + 2) int64 scratch
    STATS: np.ndarray  # (N, 4) [accepted, rejected, min gap, evaluations] of the period
    PEAK: np.ndarray  # (N, n_arms) the period's peak ||tau_avoid|| per arm
    STATUS: np.ndarray  # (N,) int64 OK or UNSAFE
    OUT: np.ndarray  # (N, 3) [KE, W, active]
    GAP: np.ndarray  # (N, n_gap) D - r of the acting shield's terms
    RR: np.ndarray  # (N, n_gap) their r
    SGAP: np.ndarray  # (N, P) D - r of eq. (10) for every scene pair
    SR: np.ndarray  # (N, P) its r
    TAU: np.ndarray  # (N, nq) tau_avoid [N m]
    APPLIED: np.ndarray  # (N, nq) the period's peak |motor torque| per joint, after the limits [N m]
    EXCESS: np.ndarray  # (N, nq) the period's peak of |demanded - applied| per joint (0: never saturated) [N m]


class Kin(NamedTuple):
    """One state's kinematics (``dynamics.forward_kinematics``), (nq,) each."""

    ox: np.ndarray  # start point (joint) of every link
    oy: np.ndarray
    cx: np.ndarray  # link centres
    cy: np.ndarray
    phi: np.ndarray  # absolute link angles
    ux: np.ndarray  # cos phi, sin phi
    uy: np.ndarray


class Work(NamedTuple):
    """One env's views into its scratch row (``_carve``)."""

    head: np.ndarray  # (_HEAD,) the cache of the current state's terms: slots H_VALID .. H_ACTIVE
    kin: Kin
    fx: np.ndarray  # (nq,) link-centre forces and moments (shield, C dq)
    fy: np.ndarray
    mz: np.ndarray
    rhs: np.ndarray  # (nq,) tau_avoid - C dq
    Lf: np.ndarray  # (nq, max_dof) per-arm Cholesky factors of M (+ h B)
    gap: np.ndarray  # (n_gap,) the shield's D - r and r (NaN where culled)
    rr: np.ndarray
    tau: np.ndarray  # (nq,) tau_avoid
    dd: np.ndarray  # (nq,) ddq
    lim: np.ndarray  # (3, nq): g(q) (computed only for a model with torque limits), and the peak |applied
    # torque| and peak |demanded - applied| over one step attempt
    k1: np.ndarray  # (2 nq + 1,) the integrator's stages and states
    k2: np.ndarray
    k3: np.ndarray
    k4: np.ndarray
    ys: np.ndarray
    yn: np.ndarray
    cur: np.ndarray
    res: np.ndarray  # (nq,) the plant's residual joint torque (g_nominal - g_plant - friction + ext; _state_terms)
    px: np.ndarray  # (nq,) the plant's link centres of mass (Model.plant)
    py: np.ndarray
    qe: np.ndarray  # (nq,) the configuration the shield sees (Model.estimated)


@_jit(inline="always")
def _copy(dst, src):
    """``dst[:] = src`` element by element: a slice assignment from an array compiles numba's
    shape-error message (string formatting), 2.8 s of a fresh process's compile (measured)."""
    for i in range(dst.shape[0]):
        dst[i] = src[i]


@_jit(inline="always")  # inlined into borrowing loops: its views then count no references
def _world_row(world, b):
    """Env b's world (the same fields without the leading axis)."""
    return World(world.bases[b], world.obs[b], world.sizes[b], world.masses[b], world.inertias[b], world.bound[b],
                 world.so_reach[b], world.com[b], world.nominal[b], world.friction[b], world.ext[b], world.est[b])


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


@_jit
def _new_kin(nq):
    return Kin(np.empty(nq), np.empty(nq), np.empty(nq), np.empty(nq), np.empty(nq), np.empty(nq), np.empty(nq))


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
def _safe_distance(pose_a, pose_b, eps, delta):
    """r of eq. (10) alone (``safe_distance.safe_distance``, one pair) and D. A pose is a tuple
    (x, y, cos phi, sin phi, length, width) of a rectangle [m, -, -, m, m]."""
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
    x = _varrho_only(0.5 * (la + lb * sc + wb * ss), 0.5 * (wa + lb * ss + wb * sc), ux * cA + uy * sA,
                     uy * cA - ux * sA, eps, e2)
    y = _varrho_only(0.5 * (lb + la * sc + wa * ss), 0.5 * (wb + la * ss + wa * sc), ux * cB + uy * sB,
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
def _safe_distance_grad(pose_a, pose_b, eps, delta):
    """r of eq. (10) (eqs. (8)-(10)) and dr/dp_b (= -dr/dp_a), dr/dphi_a, dr/dphi_b
    (``safe_distance._core`` with grad, one pair)."""
    pax, pay, cA, sA, la, wa = pose_a
    pbx, pby, cB, sB, lb, wb = pose_b
    e2 = eps * eps
    dx = pbx - pax
    dy = pby - pay
    c = cA * cB + sA * sB
    sn = sA * cB - cA * sB
    sc = math.sqrt(e2 + c * c)
    ss = math.sqrt(e2 + sn * sn)
    beta_a = 0.5 * (la + lb * sc + wb * ss)
    gamma_a = 0.5 * (wa + lb * ss + wb * sc)
    beta_b = 0.5 * (lb + la * sc + wa * ss)
    gamma_b = 0.5 * (wb + la * ss + wa * sc)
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


@_jit(borrow=True)
def _sphere_obstacle(px, py, obs, o):
    """Exact distance from the point (px, py) [m] to obstacle o (a row of ``World.obs``) and its
    gradient w.r.t. the point: ``_point_rectangle`` for a rectangle, ``|p - c_o| - R`` for a circle."""
    if obs[o, 6] == 1.0:
        rx, ry = px - obs[o, 0], py - obs[o, 1]
        dist = math.sqrt(rx * rx + ry * ry)
        dm = max(dist, 1e-300)
        return dist - 0.5 * obs[o, 4], rx / dm, ry / dm
    return _point_rectangle(px, py, obs[o, 0], obs[o, 1], obs[o, 2], obs[o, 3], obs[o, 4], obs[o, 5])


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
    return obs[o, 0], obs[o, 1], obs[o, 2], obs[o, 3]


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
    filled for evaluated pairs (NaN for culled ones). w: this env's ``World`` row. A pair whose
    body b is a circular obstacle takes the circle envelope (``_circle_safe_distance``)."""
    cx, cy, ux, uy = work.kin.cx, work.kin.cy, work.kin.ux, work.kin.uy
    fx, fy, mz, gap, rr = work.fx, work.fy, work.mz, work.gap, work.rr
    pairs, sizes, obs, bound = model.pairs, w.sizes, w.obs, w.bound
    rho, eps, delta, margin = model.rho, model.eps, model.delta, model.margin
    nq = model.lengths.shape[0]
    W, gmin, active = 0.0, math.inf, 0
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
        circle = b >= nq and obs[b - nq, 6] == 1.0
        pose_a = (pax, pay, cA, sA, sizes[a, 0], sizes[a, 1])
        pose_b = (pbx, pby, cB, sB, sizes[b, 0], sizes[b, 1])
        # r alone first; the gradient only for a pair inside its range (V > 0 needs D < r + rho)
        if circle:
            r, D = _circle_safe_distance(pose_a, pbx, pby, 0.5 * sizes[b, 0], eps)
        else:
            r, D = _safe_distance(pose_a, pose_b, eps, delta)
        r += margin
        gmin = _note(gap, rr, p, D, r, gmin)
        if D >= r + rho:
            continue
        if circle:
            r, D, gbx, gby, dphia = _circle_safe_distance_grad(pose_a, pbx, pby, 0.5 * sizes[b, 0], eps)
            dphib = 0.0
        else:
            r, D, gbx, gby, dphia, dphib = _safe_distance_grad(pose_a, pose_b, eps, delta)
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
        fx[a] -= Fbx
        fy[a] -= Fby
        mz[a] -= dV_dr * dphia
        if b < nq:
            fx[b] += Fbx
            fy[b] += Fby
            mz[b] -= dV_dr * dphib
    return W, gmin, active


@_jit(borrow=True)
def _spheres(model, w, work, cull):
    """The sphere shield (``shield.SphereShield.evaluate``): eq. (7) over sphere pairs (r = r_a +
    r_b) grouped by link pair (model.lp, lp_start), and sphere-obstacle pairs (model.so) with
    the exact point-obstacle distance (``_sphere_obstacle``: point-rectangle, or |c_s - c_o| - R
    for a circle). lp_reach: per link pair, a bound on every sphere pair's r plus the centre
    offsets (culling); w.so_reach: per sphere-obstacle pair, r plus the obstacle's half diagonal
    (a circle: its radius). Returns (W, min gap, active) like ``_apf``."""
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
            ddx, ddy = px - obs[o, 0], py - obs[o, 1]
            lim = so_reach[k] + margin + rho
            if ddx * ddx + ddy * ddy >= lim * lim:
                gap[p] = math.nan
                rr[p] = math.nan
                continue
        D, gx, gy = _sphere_obstacle(px, py, obs, o)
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
def _centre_forces(dq, lo, hi, lengths, com, ux, uy, masses, coef, fx, fy):
    """Forces on the links' centres of mass of one arm [lo, hi) for its bias torques (eq. (3)):
    sign m_j a_j with a_j the accelerations of the centres of mass at ddq = 0
    (``dynamics._centre_accelerations``: Omega_k = dq_1 + ... + dq_k, a_j = -sum_{k<j} l_k
    Omega_k^2 u_k - c_j l_j Omega_j^2 u_j, c_j = com[j], 1/2 at the link centre), plus (0, m_j
    g0), with coef = (sign, g0); J^T of them at the centres of mass (``_wrench``) is sign C(q, dq)
    dq + g(q)."""
    sign, g0 = coef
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


@_jit(inline="always")  # as a call, it cost the RK4 step about 6 % (measured)
def _avoidance(q, model, w, cull, work):
    """The shield at configuration q in env world w: the kinematics (work.kin), the acting
    family's link-centre forces and moments (work.fx, fy, mz: ``_apf`` or ``_spheres``; zero
    without a shield) and tau_avoid = -dW/dq = J^T F + G^T T of eq. (6b), arm by arm
    (``_wrench``), into work.tau, plus the joint limits' terms (``_joint_limits``);
    work.gap, rr: the terms' D - r and r (NaN where culled). Returns (W, min gap over evaluated
    terms, active terms)."""
    arm_start, lengths = model.arm_start, model.lengths
    kin = work.kin
    fx, fy, mz = work.fx, work.fy, work.mz
    _kinematics(q, arm_start, lengths, w.bases, kin)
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
    power to the supplied energy, so the Lyapunov balance stays exact."""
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
    W, gmin, active = _avoidance(q, model, w, cull, work)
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
    for i in range(n_arms):
        lo, hi = arm_start[i], arm_start[i + 1]
        if model.limited or model.plant:  # the controller's g(q) = J^T of the forces (0, m_j g0) at the link
            # centres, nominal masses: the saturation in _accel, and the plant's residual
            mz[lo:hi] = 0.0
            _centre_forces(dq, lo, hi, lengths, w.nominal[1], ux, uy, w.nominal[0], (0.0, model.g0), fx, fy)
            _wrench(lo, hi, ox, oy, cx, cy, fx, fy, mz, work.lim[0])
        if model.plant:  # res = g_nominal - g_plant - friction
            _centre_forces(dq, lo, hi, lengths, com, ux, uy, masses, (0.0, model.g0), fx, fy)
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
        _centre_forces(dq, lo, hi, lengths, com, ux, uy, masses, (-1.0, 0.0), fx, fy)
        mz[lo:hi] = 0.0
        _wrench(lo, hi, ox, oy, px, py, fx, fy, mz, rhs)
        for j in range(lo, hi):
            rhs[j] += tau_sh[j]
        if model.plant or model.disturbed:
            for j in range(lo, hi):
                rhs[j] += res[j]
        n = hi - lo
        _mass_block(lo, hi, ox, oy, px, py, masses, inertias, Lf)
        for m in range(n):
            for k in range(n):
                ke += 0.5 * y[nq + lo + m] * Lf[lo + m, k] * y[nq + lo + k]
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
    return ke, W, gmin, active


@_jit(borrow=True)
def _accel(y, act, model, mode, work):
    """work.dd = ddq = (M + hdamp B)^-1 (rhs_state + tau_policy) with the factor
    ``_state_terms`` left in work.Lf; tau_policy = -A (q - act) - B dq (impedance) or act
    (torque). Returns (power, PE, excess): power = d(supplied)/dt = dq^T (tau_policy + A e)
    (impedance; = -dq^T B dq) or dq^T tau_policy (torque); PE = 1/2 e^T A e (impedance) or 0.

    With torque limits (model.limited) the motors receive the total torque the controller
    demands, g + tau_avoid + tau_policy, clipped to +-tau_lim per joint; the clipped part
    (demanded - applied) is taken off tau_policy, so M ddq = applied - g - C dq exactly, and
    off the power (the energy balance stays exact). excess: the largest |demanded - applied|
    over the joints (0: nothing saturated); work.lim[1] and work.lim[2] keep each joint's peak
    |applied| and |demanded - applied| over the evaluations since they were last zeroed.

    BRAKE (``apf_envs.braking``, the governor's brake): tau_policy = -k M(q) dq with
    k = min(kappa / sqrt(2 KE), k_max), act[0] = kappa, act[1] = k_max (inf: the uncapped brake a
    declared disturbance needs), KE = 1/2 dq^T M dq; M dq
    from the factor in work.Lf (the brake's model has B = 0, so the factor is M's)."""
    arm_start, A, B = model.arm_start, model.A, model.B
    nq = arm_start[-1]
    rhs, Lf, ddq = work.rhs, work.Lf, work.dd
    power, pe, excess = 0.0, 0.0, 0.0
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
    for j in range(nq):
        qj, dqj = y[j], y[nq + j]
        if mode == IMPEDANCE:
            e = qj - act[j]
            pol = -A[j] * e - B[j] * dqj
            power += dqj * (pol + A[j] * e)
            pe += 0.5 * A[j] * e * e
        elif mode == BRAKE:
            pol = -kb * work.fx[j]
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
            work.lim[1, j] = max(work.lim[1, j], abs(applied))
            work.lim[2, j] = max(work.lim[2, j], abs(ex))
            excess = max(excess, abs(ex))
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


# One env's scratch row: a header (cache of the current state's terms), then the views of
# ``_carve``. The cache lets a period start from the terms the previous period ended with.
_HEAD = 8
H_VALID, H_HDAMP, H_KE, H_W, H_GMIN, H_ACTIVE = range(6)  # the header's slots (two spare)


def scratch_size(nq: int, max_dof: int, n_gap: int) -> int:
    """Length of one env's float scratch row (see ``_carve``)."""
    ny = 2 * nq + 1
    return _HEAD + 20 * nq + nq * max_dof + 2 * max(n_gap, 1) + 7 * ny


@_jit(inline="always")  # inlined into borrowing loops: its views then count no references
def _carve(buf, nq, max_dof, n_gap):
    """One env's ``Work``: views into its scratch row (after the ``_HEAD`` header)."""
    ny = 2 * nq + 1
    g = max(n_gap, 1)
    v = _HEAD
    o = v + 20 * nq
    Lf = buf[o:o + nq * max_dof].reshape((nq, max_dof))
    o += nq * max_dof
    kin = Kin(buf[v:v + nq], buf[v + nq:v + 2 * nq], buf[v + 2 * nq:v + 3 * nq], buf[v + 3 * nq:v + 4 * nq],
              buf[v + 4 * nq:v + 5 * nq], buf[v + 5 * nq:v + 6 * nq], buf[v + 6 * nq:v + 7 * nq])
    return Work(buf[:_HEAD], kin, buf[v + 7 * nq:v + 8 * nq], buf[v + 8 * nq:v + 9 * nq], buf[v + 9 * nq:v + 10 * nq],
                buf[v + 10 * nq:v + 11 * nq], Lf, buf[o:o + g], buf[o + g:o + 2 * g], buf[v + 11 * nq:v + 12 * nq],
                buf[v + 12 * nq:v + 13 * nq], buf[v + 13 * nq:v + 16 * nq].reshape((3, nq)),
                buf[o + 2 * g:o + 2 * g + ny], buf[o + 2 * g + ny:o + 2 * g + 2 * ny],
                buf[o + 2 * g + 2 * ny:o + 2 * g + 3 * ny], buf[o + 2 * g + 3 * ny:o + 2 * g + 4 * ny],
                buf[o + 2 * g + 4 * ny:o + 2 * g + 5 * ny], buf[o + 2 * g + 5 * ny:o + 2 * g + 6 * ny],
                buf[o + 2 * g + 6 * ny:o + 2 * g + 7 * ny], buf[v + 16 * nq:v + 17 * nq], buf[v + 17 * nq:v + 18 * nq],
                buf[v + 18 * nq:v + 19 * nq], buf[v + 19 * nq:v + 20 * nq])


@_jit(borrow=True)
def _fill_report(b, model, w, cfg, state, work):
    """Env b's report of the state whose terms are in its scratch row: tau_avoid, KE, W,
    active, and every term's gap and r exactly (culled entries recomputed, r alone), plus the
    eq. (10) gap and r of every scene pair whatever shield acts."""
    head, OUT, GAP, RR, SGAP, SR = work.head, state.OUT[b], state.GAP[b], state.RR[b], state.SGAP[b], state.SR[b]
    gap, rr, kin, obs, sizes = work.gap, work.rr, work.kin, w.obs, w.sizes
    s_link, s_off, s_rad, lp, lp_start, ss, so = (model.s_link, model.s_off, model.s_rad, model.lp, model.lp_start,
                                                  model.ss, model.so)
    nq = model.lengths.shape[0]
    cx, cy, ux, uy = kin.cx, kin.cy, kin.ux, kin.uy
    _copy(state.TAU[b], work.tau)
    OUT[0], OUT[1], OUT[2] = head[H_KE], head[H_W], head[H_ACTIVE]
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
            D, _, _ = _sphere_obstacle(cx[l] + s_off[s] * ux[l], cy[l] + s_off[s] * uy[l], obs, o)
            rr[p] = s_rad[s] + model.margin
            gap[p] = D - rr[p]
    pairs = model.pairs
    # the apf terms are the scene pairs: their gaps are the report's, unless the shield's differ from eq. (10)'s
    # at the true state (a robust margin, an estimated state)
    same = model.kind == APF and model.margin == 0.0 and not model.estimated
    for p in range(cfg.n_pairs):
        if same and gap[p] == gap[p]:
            SGAP[p], SR[p] = gap[p], rr[p]
            continue
        a, c = pairs[p, 0], pairs[p, 1]
        pbx, pby, cB, sB = _body(c, nq, cx, cy, ux, uy, obs)
        pose_a = (cx[a], cy[a], ux[a], uy[a], sizes[a, 0], sizes[a, 1])
        if c >= nq and obs[c - nq, 6] == 1.0:  # the circle envelope
            r, D = _circle_safe_distance(pose_a, pbx, pby, 0.5 * sizes[c, 0], model.eps)
        else:
            r, D = _safe_distance(pose_a, (pbx, pby, cB, sB, sizes[c, 0], sizes[c, 1]), model.eps, model.delta)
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
    and 0 in impedance mode (dL/dt <= 0), up to energy_tol max(L_cap, 1).

    With torque limits (``_accel``), a step whose derivative at its start saturates a joint is
    taken by RK4 (the implicit step's (M + h B) treats a damping the clipped motor may not
    deliver), and any step in which a joint saturates is held to the energy balance of the RK4
    scheme (exact: the clipped torque is taken off the supplied power) instead of the
    certificate's bound, which assumes unclipped torque; the period's ``EXCESS`` tells the
    envs that the certificate's premise failed.

    A rejected step is retried as two half steps, down to sim_dt / 2**max_halvings.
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
        stats[3] += 1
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
            stats[3] += 1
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
                stats[3] += 1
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
                stats[3] += 1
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
                stats[3] += 1
                Ln = ke_n + W_n + pe
                drift = (Ln - L) - (yn[-1] - cur[-1])
                sat = max(sat, sat_n)
                ok = not cfg.guard or (gm > 0.0 and ((implicit and sat == 0.0)
                                                     or abs(drift) <= energy_tol * max(abs(L), 1.0)))
        if ok and implicit and sat == 0.0 and cfg.guard:
            root = math.sqrt(L0) + (elapsed + h) * growth
            cap = root * root
            ok = Ln <= cap + energy_tol * max(cap, 1.0)
        if ok:
            stats[0] += 1
            stats[2] = min(stats[2], gm)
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
        stats[1] += 1
        if depth >= cfg.max_halvings:
            return UNSAFE
        stack[top] = depth + 1
        stack[top + 1] = depth + 1
        top += 2
    _copy(y, cur)
    # The last evaluation was the accepted final state's: cache its terms.
    head[H_VALID], head[H_HDAMP], head[H_KE], head[H_W], head[H_GMIN], head[H_ACTIVE] = 1.0, h_k1, ke_n, W_n, gm, act_n
    return OK


@_jit(borrow=True)  # a function of its own, called by both loops: inlined into a prange body it miscompiled (issue 23)
def _period_at(b, model, world, cfg, state):
    """Env b's control period (``_period``) and, if it succeeded, its report (``_fill_report``)."""
    stats, peak = state.STATS[b], state.PEAK[b]
    stats[0], stats[1], stats[2], stats[3] = 0.0, 0.0, math.inf, 0.0
    peak[:] = 0.0
    state.APPLIED[b, :] = 0.0
    state.EXCESS[b, :] = 0.0
    w = _world_row(world, b)
    work = _carve(state.BUF[b], model.lengths.shape[0], cfg.max_dof, cfg.n_gap)
    state.STATUS[b] = _period(state.Y[b], state.ACT[b], state.GROWTH[b], model, w, cfg, work, state.STACK[b], stats,
                              (peak, state.APPLIED[b], state.EXCESS[b]))
    if state.STATUS[b] == OK:
        _fill_report(b, model, w, cfg, state, work)


@_jit(borrow=True)
def _step_serial(mask, model, world, cfg, state):
    for b in range(mask.shape[0]):
        if mask[b]:
            _period_at(b, model, world, cfg, state)


@_jit(parallel=True, borrow=True)
def _step_parallel(mask, model, world, cfg, state):
    for b in prange(mask.shape[0]):
        if mask[b]:
            _period_at(b, model, world, cfg, state)


def _threads(mask) -> bool:
    return int(np.count_nonzero(mask)) >= PARALLEL_MIN_BATCH


class Bound:
    """A batched kernel (its serial and threaded loops) called through the compiled entry
    points, each bound to the argument types of its first call.

    numba's dispatcher types every argument on every call: for these NamedTuple arguments
    that costs about 11 us a call (docs/speed.md), a twentieth of a single env's step. An
    owner (a simulator, an env core) holds one ``Bound`` per kernel and passes arguments of
    the same types on every call, its own arrays; the module-level ``step_batch`` and its
    peers go through the dispatcher and take any types."""

    __slots__ = ("name", "_loops", "_entries")

    def __init__(self, name, serial, parallel):
        self.name = name
        self._loops = (serial, parallel)
        self._entries = [None, None]

    def __reduce__(self):  # pickle and copy by name; the copy binds afresh
        return bind, (self.name,)

    def __call__(self, mask, *args):
        k = int(mask.shape[0] >= PARALLEL_MIN_BATCH and _threads(mask))
        entry = self._entries[k]
        if entry is None:
            fn = self._loops[k]
            types = tuple(fn.typeof_pyval(a) for a in (mask,) + args)
            fn.compile(types)
            entry = self._entries[k] = fn.overloads[types].entry_point
        entry(mask, *args)


def step_batch(mask, model, world, cfg, state):
    """Advance the masked envs' states (state.Y, in place) by one control period each with
    state.ACT held (``_period``) and write each stepped env's report (``_fill_report``: OUT,
    GAP, RR, SGAP, SR, TAU); STATS, PEAK, STATUS per env. Over threads for large batches."""
    (_step_parallel if _threads(mask) else _step_serial)(mask, model, world, cfg, state)


@_jit(borrow=True)  # a function of its own, called by both loops: inlined into a prange body it miscompiled (issue 23)
def _reset_at(b, model, world, cfg, state):
    w = _world_row(world, b)
    work = _carve(state.BUF[b], model.lengths.shape[0], cfg.max_dof, cfg.n_gap)
    ke, W, gm, active = _state_terms(state.Y[b], model, w, cfg.cull, cfg.hdamp, work)
    head = work.head
    head[H_VALID], head[H_HDAMP], head[H_KE] = 1.0, cfg.hdamp, ke
    head[H_W], head[H_GMIN], head[H_ACTIVE] = W, gm, active
    _fill_report(b, model, w, cfg, state, work)


@_jit(borrow=True)
def _report_serial(mask, model, world, cfg, state):
    for b in range(mask.shape[0]):
        if mask[b]:
            _reset_at(b, model, world, cfg, state)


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
    (N, n_gap) every term's D - r and r [m]; ACTIVE (N,) int64, the terms with V > 0."""

    W: np.ndarray
    TAU: np.ndarray
    GAP: np.ndarray
    RR: np.ndarray
    ACTIVE: np.ndarray


@_jit(borrow=True)
def shield_batch(model, world, Q, BUF, out):
    """The shield alone, W = sum of eq. (7) over its terms and tau_avoid = -dW/dq of eq. (6b),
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
        W, _, active = _avoidance(Q[b], model, _world_row(world, 0 if one else b), False, work)
        out.W[b] = W
        _copy(out.TAU[b], work.tau)
        _copy(out.GAP[b], work.gap[:n_gap])
        _copy(out.RR[b], work.rr[:n_gap])
        out.ACTIVE[b] = active


def pack(scene: Scene, shield, A, B, margin: float = 0.0) -> tuple[Model, int, int]:
    """The kernel's model of a scene under a shield: (``Model``, number of shield terms, number
    of scene pairs). shield: None or a shield of a compiled family (``shield.family``, and what
    the family needs from ``shield.kernel_data()``: ``apf_envs.shield``); A, B: (nq,) gains
    (zeros in torque mode); margin: the robust margin added to every shield term's r [m]."""
    f8 = np.float64
    nq = scene.nq
    arm_start = np.cumsum((0,) + scene.dofs).astype(np.int64)
    lengths = np.asarray([l for arm in scene.arms for l in arm.lengths], dtype=f8)
    pairs = scene.pairs().astype(np.int64)
    i2, e2, e1 = np.zeros((0, 2), np.int64), np.zeros(0, f8), np.zeros(0, np.int64)
    s_link, s_off, s_rad, lp, lp_start, lp_reach, ss, so = e1, e2, e2, i2, np.zeros(1, np.int64), e2, i2, i2
    family = getattr(shield, "family", None)
    data = shield.kernel_data() if family in ("apf", "spheres") else {}
    if family == "spheres":
        kind = SPHERES
        s_link = np.asarray(data["sphere_link"]).astype(np.int64)
        s_off = np.asarray(data["sphere_offset"]).astype(f8)
        s_rad = np.asarray(data["sphere_radius"]).astype(f8)
        # Link pairs in the order the sphere pairs are laid out (Scene.pairs order).
        link_pairs = [(a, b) for a, b in pairs if b < nq]
        counts = [int(np.sum(s_link == a) * np.sum(s_link == b)) for a, b in link_pairs]
        lp = np.asarray(link_pairs, dtype=np.int64).reshape(-1, 2)
        lp_start = np.cumsum([0] + counts).astype(np.int64)
        reach = [np.max(s_rad[s_link == l]) + np.max(np.abs(s_off[s_link == l])) for l in range(nq)]
        lp_reach = np.asarray([reach[a] + reach[b] for a, b in link_pairs], dtype=f8)
        ss = np.asarray(data["sphere_pairs"]).astype(np.int64).reshape(-1, 2)
        so = np.asarray(data["sphere_obstacle_pairs"]).astype(np.int64).reshape(-1, 2)
        n_gap = len(ss) + len(so)
    elif family == "apf":
        kind, n_gap = APF, len(pairs)
    elif shield is None:
        kind, n_gap = NO_SHIELD, 0
    else:
        raise ValueError(f"the compiled kernel knows the shield families 'apf' and 'spheres' and None, got "
                         f"{type(shield).__name__} (family {family!r})")
    # the avoidance range is the shield's own (its rho), the scene's without a shield
    q_lo, q_hi = scene.joint_limit_vectors()
    tau_lim = scene.torque_limit_vector()
    model = Model(arm_start, lengths, np.asarray(A, f8), np.asarray(B, f8), pairs, s_link, s_off, s_rad, lp, lp_start,
                  lp_reach, ss, so, kind, float(data.get("rho", scene.rho)), float(scene.eps), float(scene.delta),
                  np.ascontiguousarray(np.stack([q_lo, q_hi, tau_lim]), dtype=f8), float(scene.rho_joint),
                  bool(np.isfinite(q_lo).any() or np.isfinite(q_hi).any()), bool(np.isfinite(tau_lim).any()),
                  float(scene.gravity), float(margin))
    return model, n_gap, len(pairs)


def _world_fields(scene: Scene, model: Model) -> tuple:
    """One env's ``World`` fields (no leading axis) from a scene of the model's topology."""
    f8 = np.float64
    bases = np.asarray([arm.base for arm in scene.arms], dtype=f8).reshape(-1, 2)
    obs = np.asarray([(o.center[0], o.center[1], math.cos(o.angle), math.sin(o.angle), o.length, o.width,
                       float(o.shape == "circle")) for o in scene.obstacles], dtype=f8).reshape(-1, 7)
    sizes = scene.body_sizes().astype(f8)
    masses = np.asarray([m for arm in scene.arms for m in arm.masses], dtype=f8)
    inertias = np.asarray([i for arm in scene.arms for i in arm.inertias], dtype=f8)
    pairs = model.pairs
    bound = np.asarray(_sd.safe_distance_bound(sizes[pairs[:, 0]], sizes[pairs[:, 1]], eps=model.eps,
                                               delta=model.delta),
                       dtype=f8).reshape(len(pairs))
    circle = scene.body_shapes()[pairs[:, 1]] == 1  # link-circle pairs: the circle envelope's bound
    if circle.any():
        bound[circle] = _sd.circle_safe_distance_bound(sizes[pairs[circle, 0]], 0.5 * sizes[pairs[circle, 1], 0],
                                                   eps=model.eps)
    half_diag = np.where(obs[:, 6] == 1.0, 0.5 * obs[:, 4], 0.5 * np.hypot(obs[:, 4], obs[:, 5]))
    so_reach = (model.s_rad[model.so[:, 0]] + half_diag[model.so[:, 1]]).astype(f8)
    nq = len(masses)  # the plant is the controller's model, nothing disturbs it (VecSimulator.set_plant, disturb)
    com = np.full(nq, 0.5)
    return (bases, obs, sizes, masses, inertias, bound, so_reach, com, np.stack([masses, com]), np.zeros((2, nq)),
            np.zeros(nq), np.zeros(nq))


def world_of(scene: Scene, model: Model, num_envs: int) -> World:
    """The ``World`` of N envs that all hold ``scene``'s world."""
    return World(*(np.broadcast_to(f, (num_envs,) + f.shape).copy() for f in _world_fields(scene, model)))


def set_world(world: World, b: int, scene: Scene, model: Model) -> None:
    """Rewrite env b's rows of ``world`` from ``scene`` (same arms' joint counts and lengths,
    same obstacle count: what ``model`` was packed from; the caller checks)."""
    for field, value in zip(world, _world_fields(scene, model)):
        field[b] = value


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
    """Eq. (10) at B pairs (``_safe_distance``, with ``grad`` ``_safe_distance_grad``): centres
    PA, PB (B, 2) [m], angles PHA, PHB (B,) [rad], sizes SA, SB (B, 2) [m]; into OUT (B, 6) =
    [r, D, dr/dp_b (x, y), dr/dphi_a, dr/dphi_b] (the gradient columns only with grad)."""
    for k in range(PA.shape[0]):
        pose_a = (PA[k, 0], PA[k, 1], math.cos(PHA[k]), math.sin(PHA[k]), SA[k, 0], SA[k, 1])
        pose_b = (PB[k, 0], PB[k, 1], math.cos(PHB[k]), math.sin(PHB[k]), SB[k, 0], SB[k, 1])
        if grad:
            r, D, gx, gy, da, db = _safe_distance_grad(pose_a, pose_b, eps, delta)
            OUT[k, 0], OUT[k, 1], OUT[k, 2], OUT[k, 3], OUT[k, 4], OUT[k, 5] = r, D, gx, gy, da, db
        else:
            OUT[k, 0], OUT[k, 1] = _safe_distance(pose_a, pose_b, eps, delta)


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
    """``rect_distance`` at B pairs: centres CA, CB (B, 2), angles AA, AB (B,), sizes SA, SB
    (B, 2); into OUT (B,) [m]."""
    ca, cb = np.empty((4, 2)), np.empty((4, 2))
    for k in range(CA.shape[0]):
        OUT[k] = rect_distance((CA[k, 0], CA[k, 1], math.cos(AA[k]), math.sin(AA[k]), SA[k, 0], SA[k, 1]),
                               (CB[k, 0], CB[k, 1], math.cos(AB[k]), math.sin(AB[k]), SB[k, 0], SB[k, 1]), ca, cb)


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
        _centre_forces(DQ[b], 0, n, lengths, half, kin.ux, kin.uy, masses, (1.0, g0), fx, fy)
        _wrench(0, n, kin.ox, kin.oy, kin.cx, kin.cy, fx, fy, mz, OUT[b])


@_jit
def chain_wrench(J0, C, A, X, F, T, OUT):
    """J^T F + G^T T (``_wrench``) of one arm at B states: F (B, n, 2) [N] at the link centres,
    T (B, n) [N m]; into OUT (B, n) [N m]."""
    n = C.shape[1]
    for b in range(C.shape[0]):
        k = _arm_kin(J0, C, A, X, b)
        _wrench(0, n, k.ox, k.oy, k.cx, k.cy, F[b, :, 0], F[b, :, 1], T[b], OUT[b])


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
    t = min(max((dx * ex + dy * ey) / (ex * ex + ey * ey), 0.0), 1.0)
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


# Columns of the per-arm audit (``arm_report``'s OUT[..., column]).
ERROR, SPEED, CLEARANCE, EXACT, FLOOR, HOLDS, SHIELD_TORQUE, MOUNT, GUARDED = range(9)
REPORT_COLUMNS = ("error", "speed", "clearance", "exact", "floor", "holds", "shield_torque", "mount", "guarded")


@_jit  # a function of its own, called by both loops: inlined into a prange body it miscompiled (issue 23)
def _arm_report(b, model, world, audit, data):
    """One env's per-arm audit into OUT (n_arms, 8), columns ``REPORT_COLUMNS``: error
    ||q - goal||, speed ||dq||, clearance (min D - r over the arm's terms), exact (min exact
    distance over the arm's audited pairs, ``rect_distance``, or against a circular obstacle the
    exact rectangle-circle distance, ``_point_rectangle`` less the radius), floor (the certified floor,
    min over its terms, DESIGN.md 3), holds (1/0: every term at or above its floor, less
    FLOOR_ROUNDING: a term alone in its range at a reset, where V_bar = W = its V, sits on its floor
    exactly and rounding may put it an ulp below),
    shield_torque ||tau_avoid||, mount (exact distance of its first link, joint housing
    excluded, to its mount: the one audited pair no shield guards), guarded (exact over the
    audited pairs less the mount: what the braking governor's separation bound reads); IDX (n_arms,) the arm's
    closest term (-1: none). Empty minima are inf. audit: an ``Audit``; data: an
    ``AuditData`` (OUT, IDX: env b's rows written)."""
    arm_start, lengths = model.arm_start, model.lengths
    bases, sizes, obs = world.bases[b], world.sizes[b], world.obs[b]
    pairs, trim, pair_arms, n_guarded = audit.pairs, audit.trim, audit.arms, audit.n_guarded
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
        if shielded:
            r = rr[t]
            floor = _certified_floor(r, rho, root)
        for side in range(2):
            i = term_arms[t, side]
            if i < 0 or (side == 1 and i == term_arms[t, 0]):
                continue
            if g < out[i, CLEARANCE]:
                out[i, CLEARANCE], idx[i] = g, t
            if shielded:
                out[i, FLOOR] = min(out[i, FLOOR], floor)
                if g < floor - FLOOR_ROUNDING:
                    out[i, HOLDS] = 0.0
    if exact_on:
        kin = _new_kin(nq)
        _kinematics(y[:nq], arm_start, lengths, bases, kin)
        cx, cy, cs, sn = kin.cx, kin.cy, kin.ux, kin.uy
        ca, cb = np.empty((4, 2)), np.empty((4, 2))
        # Branch and bound, exact: a pair's distance lies in [D - half diagonals, D] (D: centre
        # distance; each centre is inside its rectangle; a circle's half diagonal is its radius:
        # every point of the disc is within R of its centre), so an arm's minimum is at most its
        # smallest D (ub), and a pair whose lower bound exceeds ub for each of its arms, or is
        # at least the minimum found so far, cannot be the minimum and is skipped (both over the
        # guarded pairs). Mount pairs (p >= n_guarded) are always measured: their distance is
        # reported on its own, and exact is the smaller of the two. The bounds take sqrt, not
        # hypot (a libm call, most of the audit's time), and AUDIT_SLACK covers their rounding:
        # the distances themselves are rect_distance's, whichever pairs the bounds let through.
        ub = np.full(n_arms, math.inf)
        for p in range(n_guarded):
            a, o = pairs[p, 0], pairs[p, 1]
            bx, by = (cx[o], cy[o]) if o < nq else (obs[o - nq, 0], obs[o - nq, 1])
            ax, ay = cx[a] + 0.5 * trim[p] * cs[a], cy[a] + 0.5 * trim[p] * sn[a]
            dx, dy = bx - ax, by - ay
            D = math.sqrt(dx * dx + dy * dy)
            for side in range(2):
                i = pair_arms[p, side]
                if i >= 0:
                    ub[i] = min(ub[i], D)
        for p in range(pairs.shape[0]):
            a, o = pairs[p, 0], pairs[p, 1]
            if o < nq:
                bx, by, bc, bs = cx[o], cy[o], cs[o], sn[o]
            else:
                bx, by, bc, bs = obs[o - nq, 0], obs[o - nq, 1], obs[o - nq, 2], obs[o - nq, 3]
            # body a's rectangle after the trim: centre moved by trim / 2 along its axis
            la = sizes[a, 0] - trim[p]
            ax, ay = cx[a] + 0.5 * trim[p] * cs[a], cy[a] + 0.5 * trim[p] * sn[a]
            circle = o >= nq and obs[o - nq, 6] == 1.0
            lo, wo, wa = sizes[o, 0], sizes[o, 1], sizes[a, 1]
            reach_o = 0.5 * lo if circle else 0.5 * math.sqrt(lo * lo + wo * wo)
            dx, dy = bx - ax, by - ay
            lower = math.sqrt(dx * dx + dy * dy) - (0.5 * math.sqrt(la * la + wa * wa) + reach_o) - AUDIT_SLACK
            useful = p >= n_guarded
            for side in range(2):
                i = pair_arms[p, side]
                if i >= 0 and lower <= ub[i] and lower < out[i, GUARDED]:
                    useful = True
            if not useful:
                continue
            if circle:  # the circle's centre to the (trimmed) link rectangle, less the radius
                d = _point_rectangle(bx, by, ax, ay, cs[a], sn[a], la, sizes[a, 1])[0] - 0.5 * sizes[o, 0]
            else:
                d = rect_distance((ax, ay, cs[a], sn[a], la, sizes[a, 1]), (bx, by, bc, bs, sizes[o, 0], sizes[o, 1]),
                                  ca, cb)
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
    owner = np.concatenate([scene.link_owner(), np.full(len(scene.obstacles), -1)])
    terms = scene.pairs() if term_bodies is None else np.asarray(term_bodies)
    return Audit(pairs.astype(np.int64), trim.astype(np.float64), owner[pairs].astype(np.int64).reshape(-1, 2),
                 len(scene.pairs()), owner[terms].astype(np.int64).reshape(-1, 2), bool(exact_on), bool(shielded),
                 float(scene.rho if rho is None else rho))


def arm_report(mask, model, world, audit, data):
    """``_arm_report`` for the masked envs (into data.OUT, data.IDX)."""
    (_arm_report_parallel if _threads(mask) else _arm_report_serial)(mask, model, world, audit, data)


# Observation features (``envs.observation``): one number per program row (feature, index, arm).
F_SIN_Q, F_COS_Q, F_DQ, F_SIN_GOAL, F_COS_GOAL, F_ERROR, F_X, F_Y, F_SIN_PHI, F_COS_PHI, F_CLEARANCE = range(11)


@_jit(borrow=True)
def _fill(prog, out, y, goal, sgap, kin, bases, obs, index, rho):
    """One observation vector ``out`` from its program (M, 3) rows (feature, index, arm):
    joint features of joint ``index`` (sin, cos of q and of the goal; dq and q - goal clipped
    to index.dq_max, index.err_max); pose features of body ``index`` relative to arm
    ``arm``'s base (x, y; sin, cos of its angle); the clearance clip((D - r) / rho, -1, 1) of
    scene pair ``index``."""
    nq = goal.shape[0]
    dq_max, err_max = index.dq_max, index.err_max
    for m in range(prog.shape[0]):
        f, k, i = prog[m, 0], prog[m, 1], prog[m, 2]
        if f == F_SIN_Q:
            v = math.sin(y[k])
        elif f == F_COS_Q:
            v = math.cos(y[k])
        elif f == F_DQ:
            v = min(max(y[nq + k], -dq_max), dq_max)
        elif f == F_SIN_GOAL:
            v = math.sin(goal[k])
        elif f == F_COS_GOAL:
            v = math.cos(goal[k])
        elif f == F_ERROR:
            v = min(max(y[k] - goal[k], -err_max), err_max)
        elif f == F_CLEARANCE:
            v = min(max(sgap[k] / rho, -1.0), 1.0)
        elif f == F_X:
            v = (kin.cx[k] if k < nq else obs[k - nq, 0]) - bases[i, 0]
        elif f == F_Y:
            v = (kin.cy[k] if k < nq else obs[k - nq, 1]) - bases[i, 1]
        elif k < nq:  # a link's sin, cos phi: _kinematics's, the same libm calls on the same angle
            v = kin.uy[k] if f == F_SIN_PHI else kin.ux[k]
        else:
            bp = math.atan2(obs[k - nq, 3], obs[k - nq, 2])
            v = math.sin(bp) if f == F_SIN_PHI else math.cos(bp)
        out[m] = v


@_jit  # a function of its own, called by both loops: inlined into a prange body it miscompiled (issue 23)
def _observe(b, model, world, index, data):
    """Env b's observations (every arm's, concatenated along OBS[b]) and global state from the
    programs of ``envs.observation`` (index: an ``ObsIndex``; data: an ``ObsData``)."""
    nq = model.lengths.shape[0]
    y = data.Y[b]
    kin = _new_kin(nq)
    _kinematics(y[:nq], model.arm_start, model.lengths, world.bases[b], kin)
    goal, sgap, bases, obs = data.GOAL[b], data.SGAP[b], world.bases[b], world.obs[b]
    _fill(index.obs_prog, data.OBS[b], y, goal, sgap, kin, bases, obs, index, model.rho)
    _fill(index.state_prog, data.STATE[b], y, goal, sgap, kin, bases, obs, index, model.rho)


@_jit
def _observe_serial(mask, model, world, index, data):
    for b in range(mask.shape[0]):
        if mask[b]:
            _observe(b, model, world, index, data)


@_jit(parallel=True)
def _observe_parallel(mask, model, world, index, data):
    for b in prange(mask.shape[0]):
        if mask[b]:
            _observe(b, model, world, index, data)


class ObsIndex(NamedTuple):
    """The observation programs (``envs.observation``): obs_prog (M, 3) int64 rows (feature,
    index, arm) of every arm's observation, concatenated; state_prog, the global state's;
    dq_max, err_max: the clips of velocities [rad/s] and errors [rad]."""

    obs_prog: np.ndarray
    state_prog: np.ndarray
    dq_max: float
    err_max: float


class ObsData(NamedTuple):
    """Observation inputs and outputs, N leading: Y, GOAL (N, nq), SGAP (N, P); OBS (N, sum of
    the arms' observation sizes), STATE (N, state size) float32."""

    Y: np.ndarray
    GOAL: np.ndarray
    SGAP: np.ndarray
    OBS: np.ndarray
    STATE: np.ndarray


def observe_batch(mask, model, world, index, data):
    """``_observe`` for the masked envs (into data.OBS, data.STATE)."""
    (_observe_parallel if _threads(mask) else _observe_serial)(mask, model, world, index, data)


def bind(name: str) -> Bound:
    """A ``Bound`` of a batched kernel: ``"step"`` (``step_batch``), ``"report"``
    (``report_batch``), ``"arm_report"`` or ``"observe"`` (``observe_batch``)."""
    loops = {"step": (_step_serial, _step_parallel), "report": (_report_serial, _report_parallel),
             "arm_report": (_arm_report_serial, _arm_report_parallel),
             "observe": (_observe_serial, _observe_parallel)}
    if name not in loops:
        raise ValueError(f"no batched kernel {name!r}; accepted: {sorted(loops)}")
    return Bound(name, *loops[name])
