"""The compiled core's shared parts: its constants (shield kinds, control modes, schemes,
statuses), ``_jit`` (numba's options for every compiled function here) and the named
structures every stage takes (``Model``, ``World``, ``Config``, ``State``, ``Kin``, ``Work``).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numba import njit


# Shield kinds and control modes as the kernel sees them.
NO_SHIELD, APF, SPHERES = 0, 1, 2

IMPEDANCE, TORQUE, BRAKE = 0, 1, 2  # BRAKE: the braking governor's law (``_accel``; apf_envs.braking)

RK4, IMPLICIT = 0, 1

# The columns of a row of ``World.gov`` (``apf_envs.braking.BrakingGovernor.kernel_row``): the brake's kappa and
# k_max, KE_s, kappa_net, the margins kept at rest [m] and [rad], the blend's widths [m] and [rad]; then
# (alpha_A + alpha_max) of each arm, sigma_j, and the joint limits (lower, upper) of each joint.
G_KAPPA, G_KMAX, G_KE_SWITCH, G_KAPPA_NET, G_MARGIN, G_JOINT_MARGIN, G_BLEND, G_JOINT_BLEND, G_ALPHA = range(9)


def governor_arm_columns(n_arms: int, nq: int) -> int:
    """Where the per-arm brake's columns start in a ``World.gov`` row: its mode (0.0: one brake, 1.0: per arm,
    2.0: split travel), each arm's kappa, KE_s, kappa_net and alpha, the neighbours matrix (n_arms^2,
    row-major), then every link's alpha (nq; ``BrakingGovernor.kernel_row``)."""
    return G_ALPHA + n_arms + 3 * nq


def governor_columns(n_arms: int, nq: int) -> int:
    """The width G of a governed ``World.gov`` row."""
    return governor_arm_columns(n_arms, nq) + 1 + 4 * n_arms + n_arms * n_arms + nq

# Status codes of one environment's control period.
OK, UNSAFE = 0, 1

# The columns of an obstacle's row of ``World.obs``: its centre, the cosine and sine of its angle,
# its length and width (a circle: its diameter twice) and its shape code (``Scene.body_shapes``: the index of
# its shape in ``apf_envs.shapes.names()``; for the record, the geometry reads ``World.rad``); then its declared
# speed bound [m/s] (``Obstacle.speed_bound``; 0: static) and the age of its pose [s] (a moving body's pose is
# sampled once per control period: up to ctrl_dt old; ``VecSimulator``). The governor charges a moving body's
# pair its travel at the bound over the brake's time to rest plus that age (``governor._pair_margins``).
O_X, O_Y, O_COS, O_SIN, O_LEN, O_WID, O_SHAPE, O_SPEED, O_LAG = range(9)
OBS_COLUMNS = 9
RECTANGLE, CIRCLE, CAPSULE = 0.0, 1.0, 2.0  # the built-in shapes' codes in the O_SHAPE column

# The columns of ``State.STATS`` (one control period: accepted and rejected integrator steps, the
# smallest guarded gap of the accepted end states, evaluations) and of ``State.OUT`` (the state's
# kinetic energy, W and active terms).
ST_ACCEPTED, ST_REJECTED, ST_MIN_GAP, ST_EVALUATIONS, ST_BLEND, ST_BRAKE_DEMAND = range(6)
# (a governed world, ``World.gov``: the smallest blend factor of the period's evaluations, 1 without one, and
# the brake's largest |demanded torque| / limit over the evaluations where it took part, 0 where it took none)
OUT_KE, OUT_W, OUT_ACTIVE = range(3)

# The slots of ``Work.gv``: the blend factor lambda at the state (per arm: the smallest arm's), 1.0 where the
# world is governed (2.0: by the per-arm brake), the period's smallest lambda and the brake's largest demand /
# limit (``ST_BLEND``, ``ST_BRAKE_DEMAND``); the brake's torque, the bias and the clearances follow from GV_BRAKE,
# then each arm's kinetic energy, lambda and stopping distance (``Work.gv``).
GV_LAMBDA, GV_ON, GV_MIN, GV_DEMAND, GV_BRAKE = range(5)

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
    damping: float = 0.0  # the apf family's gap-rate damper c_0 [N s/m] (``shields._apf``; 0: none, the paper's
    # shield): a term of the shield that reads the velocities, so ``_avoidance`` fills Work.vel


class World(NamedTuple):
    """What may differ from env to env: each field has a leading axis N (``world_of``;
    ``set_world`` rewrites one env's rows from a ``Scene``)."""

    bases: np.ndarray  # (N, n_arms, 2) joint 0 of every arm [m]
    obs: np.ndarray  # (N, n_obs, OBS_COLUMNS) every obstacle's columns O_X .. O_LAG (below)
    sizes: np.ndarray  # (N, n_bodies, 2) (length, width) of every body [m]
    rad: np.ndarray  # (N, n_bodies) every body's rounding radius [m] (``Scene.body_radii``; a body is its core
    # rectangle, sizes less 2 rad, swept by a disc of this radius: 0 a rectangle, a circle's radius, half a capsule's
    # width). The geometry reads this, not the shape code (``geometry._envelope``, ``apf_envs.shapes``)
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
    gov: np.ndarray  # (N, G) the braking governor's constants (``apf_envs.braking``, the blend): G_KAPPA ..
    # G_JOINT_BLEND, then from G_ALPHA the pair alpha of every arm, sigma, and the lower and upper joint limits of
    # every joint (``governor_columns``); G = 0: no governor, the policy's law alone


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
    balance_tol: float = 1e-3  # the implicit scheme's steps gain at most this (relative) over the work supplied
    max_evaluations: int = 20_000  # a period that needs more evaluations than this fails (UNSAFE), whatever its
    # depth: the halvings' bound on the step size leaves their count unbounded


class State(NamedTuple):
    """Every env's state, scratch and report (N leading; ``step_batch``, ``report_batch``)."""

    Y: np.ndarray  # (N, 2 nq + 1) q, dq, supplied energy
    ACT: np.ndarray  # (N, nq) the held action: joint targets [rad] or torques [N m]
    GROWTH: np.ndarray  # (N,) the certificate's rate bound on sqrt(L) (torque mode)
    BUF: np.ndarray  # (N, scratch_size) scratch rows (``Work``)
    STACK: np.ndarray  # (N, substeps + max_halvings + 2) int64 scratch
    STATS: np.ndarray  # (N, 4) the period's columns ST_ACCEPTED .. ST_EVALUATIONS (below)
    PEAK: np.ndarray  # (N, n_arms) the period's peak ||tau_avoid|| per arm
    STATUS: np.ndarray  # (N,) int64 OK or UNSAFE
    OUT: np.ndarray  # (N, 3) the state's columns OUT_KE, OUT_W, OUT_ACTIVE (below)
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
    gv: np.ndarray  # (GV_BRAKE + 6 nq,) the governor's terms of the current state (``_state_terms``): slots
    # GV_LAMBDA .. GV_DEMAND, then from GV_BRAKE the brake's tau_policy = -k M dq (nq), the bias -C dq (+ the
    # plant's residual) without tau_avoid (nq), each arm's clearance c_A (n_arms, in nq slots; the per-arm brake
    # leaves its pair constraint there), and (the per-arm brake) from GV_BRAKE + 3 nq each arm's kinetic energy
    # KE_A, from GV_BRAKE + 4 nq each arm's lambda, from GV_BRAKE + 5 nq each arm's S_A(KE_A)
    ca: np.ndarray  # (4, 2) rectangle corners (``rect_distance``)
    cb: np.ndarray
    vel: np.ndarray  # (3, nq) every link centre's velocity (x, y) and angular velocity at the state the shield sees
    # (``dynamics._velocities``; filled only for a shield that reads them, Model.damping > 0)
    diss: np.ndarray  # (1,) the power of the shield's velocity terms, dq^T tau_damp <= 0 [W] (0 without them):
    # ``_accel`` adds it to the supplied power, so the energy balance stays exact


@_jit(inline="always")
def _copy(dst, src):
    """``dst[:] = src`` element by element: a slice assignment from an array compiles numba's
    shape-error message (string formatting), 2.8 s of a fresh process's compile (measured)."""
    for i in range(dst.shape[0]):
        dst[i] = src[i]


@_jit(inline="always")  # inlined into borrowing loops: its views then count no references
def _world_row(world, b):
    """Env b's world (the same fields without the leading axis)."""
    return World(world.bases[b], world.obs[b], world.sizes[b], world.rad[b], world.masses[b], world.inertias[b],
                 world.bound[b], world.so_reach[b], world.com[b], world.nominal[b], world.friction[b], world.ext[b],
                 world.est[b], world.gov[b])


def _threads(mask) -> bool:
    return int(np.count_nonzero(mask)) >= PARALLEL_MIN_BATCH
