"""The braking governor: a speed-and-separation certificate that holds under torque limits.

The energy certificate of the APF shield (DESIGN.md 3) assumes the motors deliver every torque
the shield asks for; with torque limits they may not (``docs/limits.md``). The governor
replaces that premise by one a real arm meets: a brake that never needs more torque than the
motors have, and a state that is never farther from stopping than the free space allows.
It is speed and separation monitoring (ISO/TS 15066; the SARA shield's "a braking trajectory
must always exist") with the braking distance proven rather than simulated.

The brake (``kernel.BRAKE``)
----------------------------
tau = g(q) - k M(q) dq with k = min(kappa / sqrt(2 KE), k_max), KE = 1/2 dq^T M dq (every arm).
With eq. (3) and the skew symmetry of dM/dt - 2C, dKE/dt = -k dq^T M dq = -2 k KE, so

- while k = kappa / sqrt(2 KE): d sqrt(KE)/dt = -kappa / sqrt(2) (sqrt(KE) falls linearly);
- while k = k_max (KE <= KE_s = (kappa / k_max)^2 / 2): sqrt(KE) decays as exp(-k_max t);

and the arm comes to rest. k_max = 0.5 / sim_dt keeps the integrated brake accurate.

Torque premise. For arm A and joint j, ``(M dq)_j = sum_{l >= j} (m_l v_l . (z x (c_l - o_j)) +
I_l w_l)``, so by Cauchy-Schwarz ``|(M dq)_j| <= gamma_j sqrt(2 KE_A)``, ``gamma_j^2 = sum_{l >= j}
(m_l d_lj^2 + I_l)``, d_lj = L_j + ... + L_{l-1} + L_l / 2 (a bound on the distance from joint j
to link l's centre). So the brake's motor torque obeys ``|tau_j| <= max_q |g_j(q)| + k gamma_j
sqrt(2 KE) <= gmax_j + kappa gamma_j``, which is within the limit when
kappa = min_j ((1 - h) tau_lim_j - gmax_j) / gamma_j (``kappa``), h the declared torque headroom
(``TORQUE_HEADROOM``, 5 %): the brake never asks for more than 95 % of a limit, so nothing is
clipped (the energy identity above is exact) and a model error below the headroom still is not.

Speeds. Link l's kinetic energy is at most KE: ``1/2 m_l |v_l|^2 + 1/2 I_l w_l^2 <= KE``, so every
point of it (at most rho_l, its half diagonal, from its centre) moves at most
``|v_l| + rho_l |w_l| <= alpha_l sqrt(2 KE)``, ``alpha_l = sqrt(1 / m_l + rho_l^2 / I_l)``; and joint
j turns at ``|w_j - w_{j-1}| <= sigma_j sqrt(2 KE)``, sigma_j = sqrt(1 / I_j + 1 / I_{j-1}); joint 0
turns link 0 about the arm's fixed base, so that link's centre moves at ``l_0 |w_0| / 2`` and its
kinetic energy alone is ``(I_0 + m_0 l_0^2 / 4) w_0^2 / 2 <= KE``: sigma_0 = 1 / sqrt(I_0 + m_0 l_0^2 / 4)
(half of sqrt(1 / I_0) for a uniform link; the first joints are the ones whose limits the governor
meets most, measured).

The certificate
---------------
Along the brake from kinetic energy KE, every point of link l travels at most alpha_l S(KE),
S(KE) = int_0^inf sqrt(2 KE(t)) dt = sqrt(2) [(KE - KE_s) / (sqrt(2) kappa) + sqrt(KE_s) / k_max]
for KE >= KE_s and sqrt(2 KE) / k_max below (``stopping``). Let c_A(q) be the smallest exact
distance between a link of arm A and any body it can meet (``kernel.arm_report``'s
``guarded`` column), and m_j(q) the distance of joint j to its nearer limit. The safe set is

    S = {x : c_A(q) >= margin + (alpha_A + alpha_max) S(KE) for every arm A,
             m_j(q) >= joint_margin + sigma_j S(KE) for every limited joint j}

(alpha_A: the largest alpha_l of arm A; alpha_max: of the scene, the other body of any pair; static
obstacles do not move; moving ones: "Moving bodies" below). **Theorem.** Under the brake, every such
constraint is non-decreasing: the exact distance between two bodies changes no faster than the sum
of their points' speeds, at most (alpha_A + alpha_max) sqrt(2 KE), while S(KE(t)) = int_t^inf sqrt(2
KE) falls at exactly that rate; joints likewise. So S is forward invariant under the brake, which
stays within the torque limits and stops the arm; on S every pair is at least ``margin`` apart and
every joint ``joint_margin`` inside its limits. **The governor** mixes the brake into the policy's
law (next section) so that S is forward invariant for the continuous-time plant whatever the policy
asks, between samples too.

Premises, each checked at run time and reported per step (``info``): the state is in S
(``braking_margin`` >= 0, ``joint_braking_margin`` >= 0); the brake's torque was never clipped
(``torque_excess`` 0 on braked steps); the model is exact (no ``mismatch``, no estimation noise;
``info["certificate"]`` is "void" with the ``model`` premise otherwise); every joint's disturbance
stays within the declared bound D (below; the ``disturbance`` premise).
Every mounted first link is held off its mount by its joint-0 limits, proven at construction
(``certificate.mount_guard``): a scene where it is not is refused, naming the arm. The theorem
is about continuous time; the integrated brake (RK4 at sim_dt) follows it to the integration
error, and the margins measure what it did.

The blend (sampled data, issue 23, item 3)
------------------------------------------
The governor is a state feedback, evaluated with the shield at every evaluation of the closed loop
(the premise the shield itself has: both run at servo rate): the motor torque is

    tau = lambda(x) tau_law + (1 - lambda(x)) tau_brake,
    lambda(x) = clip(min(H_pair(x) / BLEND, H_joint(x) / JOINT_BLEND), 0, 1),

tau_law the period's own (the policy's held action through the shield, gravity compensation and
the torque limits), tau_brake = g - k M dq the brake, H_pair the smallest pair constraint of S
(``margins``: c_A - margin - (alpha_A + alpha_max) S(KE)) and H_joint the smallest joint one
(``kernel.governor``, ``World.gov``). **Theorem (the blend).** For the continuous-time plant under
this feedback and any measurable held action, a start in S stays in S for all time. Proof: let
h_i be any constraint of S and H = min_i h_i (H_pair and H_joint in their units). Under the brake
alone dh_i/dt >= 0 at every state (the theorem above is pointwise: the distance falls no faster
than alpha sqrt(2 KE), S(KE) at exactly that rate). The torque enters dh_i/dt only through
dKE/dt, which is affine in it with coefficient dq^T, so dh_i/dt = dh_i/dt|_brake + lambda D_i(x),
D_i = -(alpha or sigma) S'(KE) dq^T (tau_law - tau_brake), and ``|D_i| <= B`` on S: ``|dq| <= sqrt(2 KE /
lambda_min)``, both torques lie within the limits, S'(KE) is 1 / kappa_net above KE_s and 1 / (k_max
sqrt(2 KE)) below, and KE is bounded on S (alpha S(KE) <= c_A, a clearance in a bounded workspace).
Since lambda <= max(H, 0) / w (w the width in H's units), dh_i/dt >= -(B / w) max(H, 0), so the
upper Dini derivative of H along a solution obeys D+H >= -(B / w) max(H, 0) (H is Lipschitz in time:
a minimum of Lipschitz functions). By the comparison lemma H(t) >= H(0) exp(-B t / w) >= 0. No integration
error enters: the theorem is about the plant, not the simulator, and lambda = 0 on the boundary of
S is all it needs of the law. The torque premise: tau_brake stays within (1 - headroom) of every
limit (``kappa``), tau_law within the limits (clipped), so tau does too, unclipped; each period
reports the brake's largest demand / limit where it took part (``VecSimulator.brake_demand``, the
``torque`` premise if above 1).

The envs integrate the blended closed loop by RK4 in steps of at most RK4_SIM_DT = 5 ms
(``VecSimulator.governed_steps``); a simulated period that still ends outside S (RK4's error, near
the boundary where lambda moves fast) or that the integrator could not make safe is run again from
its start under the brake alone (``braked``); ``in_set`` is checked on every period's simulated end.
``info["governor_blend"]`` is the period's smallest lambda (1: the policy's law throughout; 0 on a
braked period). Measured against Radau at 1e-10 (``benchmarks/sampled_data.py``, ``docs/limits.md``):
no re-integrated period leaves S at any instant checked, from starts on the boundary of S too;
with the step-doubling governor before it (an a-posteriori estimate times a measured factor, no
proof) none did either, and with the semi-implicit step before that, 5 of 11,680 kept periods ended
outside S. Why no margin that ignores the period's own torque can do it at 10 ms: ``sampled_data.py
--authority``.

Per arm (``per_arm=True``, ``governor="braking_per_arm"``)
----------------------------------------------------------
The brake above stops every arm with one gain from the scene's total kinetic energy, and one
lambda blends every arm, so an arm far from everything is braked because another nears a limit.
Arms are dynamically decoupled (M is block-diagonal), so each arm A can brake on its own:
tau_A = g_A - k_A M_A dq_A, k_A = min(kappa_A / sqrt(2 KE_A), k_max), kappa_A the smallest
spare_j / gamma_j over A's joints (the torque premise per joint is unchanged: ``(M dq)_j`` of a
joint of A involves A's links only, ``|(M dq)_j| <= gamma_j sqrt(2 KE_A)``). Everything above holds
per arm with KE_A for KE: sqrt(2 KE_A) falls as before and S_A(KE_A) is arm A's stopping travel;
every point of A moves at most alpha_A sqrt(2 KE_A) and joint j of A turns at most sigma_j
sqrt(2 KE_A) (the bounds use A's own links). A declared disturbance is refused for now: the
per-arm stopping under it (G over A's joints, kappa_A - D G_A) and its holding brake are not
tested.

The safe set is, for every arm A (``margins``; N[A, B] = 1 when some guarded pair has a link of A
and one of B, A itself included when it has non-adjacent links, ``neighbours``):

    h_A = c_A - margin - alpha_A S_A - sum_B N[A, B] alpha_B S_B >= 0,
    m_j - joint_margin - sigma_j S_A >= 0 for every limited joint j of A.

**Theorem.** Under every arm's brake, each constraint is non-decreasing. c_A is the minimum over
A's guarded pairs; the pair that attains it is with an obstacle (at rest), with A itself, or with
an arm B, N[A, B] = 1, and its distance falls at most (alpha_A sqrt(2 KE_A) + alpha_B sqrt(2 KE_B))
(alpha_A twice for A with itself), while the subtracted sum falls at exactly alpha_A sqrt(2 KE_A) +
sum_B N[A, B] alpha_B sqrt(2 KE_B), which contains that pair's terms (upper Dini derivatives, as
above). Joints as before, with S_A. **The blend** is per arm: lambda_A = clip(min over every
constraint whose rate A's torque enters, of its margin over its width, 0, 1): h_A, A's joints, and
h_B of every arm B with N[B, A] = 1 (A's torque enters dh/dt only through dKE_A/dt). At the
smallest constraint H, every arm whose torque enters it has lambda <= max(H, 0) / w, so
D+H >= -(n_arms B / w) max(H, 0) and H stays >= 0, as in "The blend". An arm whose constraints
and whose neighbours' constraints are all wider than the blend keeps its law exactly, whatever
the others do. The envs' braked fallback brakes every arm of the env on its own.

Split travel (``split=True``, ``governor="braking_split"``)
-----------------------------------------------------------
The one-gain brake above charges every arm's pair with (alpha_A + alpha_max) S(KE): both bodies as if
each were the lightest link of the scene and had all of its kinetic energy. Under that brake neither
holds. M is block-diagonal and the brake is -k M dq with one k, so dKE_A/dt = -2 k KE_A for every arm A
(the Coriolis terms are skew within an arm, gravity is cancelled), and every share KE_A / KE is constant
along the brake. So arm A's stopping travel is exactly S_A = sqrt(KE_A / KE) S(KE) (d S_A / dt = -sqrt(2
KE_A)), and an arm at rest travels nothing. And every point of link l moves at most alpha_l sqrt(2 KE_A),
alpha_l = sqrt(1 / m_l + rho_l^2 / I_l) its own (its kinetic energy is at most its arm's). The safe set
keeps the brake and the blend and charges every guarded pair p = (a, b) its own two bodies' travel:

    h_p = d_p - margin - alpha_a S_A - alpha_b S_B >= 0 for every guarded pair (an obstacle: alpha_b S_B = 0),
    m_j - joint_margin - sigma_j S_A >= 0 for every limited joint j of A

(d_p the pair's exact distance, ``guarded_distances``; A and B the arms of a and b, the same for a pair
within an arm). Each arm's pair margin is the smallest h_p over its pairs. In the paper scene the one brake
charges every pair 4 S (alpha = 2 for every arm, its light links'); a heavy link (alpha_l = 1.41) against
the wall is charged 1.41 S_A <= 1.41 S, and two heavy links of one arm 2.83 S_A. **Theorem.** Under the brake
every constraint is non-decreasing: d_p falls no faster than its two bodies' points move, at most alpha_a
sqrt(2 KE_A) + alpha_b sqrt(2 KE_B), and alpha_a S_A + alpha_b S_B falls at exactly that rate. Joints
likewise with S_A. **The blend** is unchanged (one lambda over every constraint): the torque enters dh/dt
through each dKE_A/dt = dq_A^T (tau_A - g_A - ...), affine in it, and the coefficients stay bounded on S:
d sqrt(KE_A) / dt is dKE_A/dt / (2 sqrt(KE_A)) with norm(dq_A) <= sqrt(2 KE_A / lambda_min), and S(KE) /
sqrt(KE) is sqrt(2) / k_max below KE_s and smooth above. The argument needs the shares constant, so the
one-gain brake and no disturbance (a disturbance changes them): ``split`` is refused with a disturbance and
with ``per_arm``.

Moving bodies (``Obstacle.speed_bound`` v_o > 0, ``apf_envs.moving``; issue 26)
--------------------------------------------------------------------------------
A person in the cell moves on its own, at most v_o fast; the governor sees its pose as sampled at the
start of every control period (the envs' ``move_bodies``), at most ``pose_age`` = ctrl_dt old. The brake
is then uncapped (k_max = inf, as under a disturbance), so it brings the arms to rest in finite time
T(KE) = sqrt(2 KE) / kappa_net (``stop_time``: sqrt(2 KE) falls at kappa_net at least), and every pair
p with a moving body o is charged its travel over that time and the pose's age as well:

    h_p = d_p(q, p_o(t_k)) - margin - (arm travel, as above) - v_o (T(KE) + tau),

tau = t - t_k the time since the sample (the compiled blend uses tau's bound ctrl_dt, ``O_LAG``; a
smaller h_p in the feedback only brakes earlier: the blend's theorem needs lambda <= max(h, 0) / w).
**Theorem (stop before contact).** Under the governor, no link touches a moving body while the arms
move, for every motion of the body within its speed bound. Proof: along the brake with KE > 0,
dh_p/dt >= -alpha sqrt(2 KE) + alpha sqrt(2 KE) + v_o - v_o = 0 (the sampled distance with q moving; the
arm travel as above; dT/dt = -1; dtau/dt = 1), so "The blend"'s comparison argument keeps h_p >= 0 while
the arms move; at a new sample h_p jumps up, since the body moved at most v_o ctrl_dt since the last.
The true distance is d_p(q, p_o(t)) >= d_p(q, p_o(t_k)) - v_o tau = h_p + margin + ... + v_o T >= margin
while h_p >= 0. At rest (KE = 0) h_p falls at v_o (the body may walk on into the stopped arms, and no
law of the arms can prevent that: it may walk onto a base): then lambda = 0 and the brake holds the arms
(the envs' holding brake, dq = 0), so a contact can only happen with every arm at rest: ISO/TS 15066's
speed and separation monitoring, the robot stopped before a person reaches it. The envs report it
(``passive_contact``) and the certificate's set is "h >= 0 or at rest" for the bodies' pairs
(``margins(bodies=True)``); a body beyond its declared speed bound voids it (the ``bodies`` premise).
The per-arm brake does not take moving bodies (its brakes stop at different times).

A declared disturbance (``disturbance_bound`` D [N m], every joint; the envs pass
``Disturbance.bound``)
-------------------------------------------------------------------------------------------
An external torque d with ``|d_j| <= D`` adds ``dq^T d`` to dKE/dt, and ``|dq^T d| <= D sum_j |dq_j| <=
D G sqrt(2 KE)``, ``G = min(sum_j sigma_j, sqrt(nq / lambda_min))`` (``disturbance_gain``; lambda_min:
``dynamics.mass_matrix_lower_bound``). The brake is then uncapped, k = kappa / sqrt(2 KE) at every
speed (``k_max`` = inf: a capped brake's sqrt(2 KE) only falls to D G / k_max and the arm drifts
forever), its torque bound is unchanged (k sqrt(2 KE) = kappa), and

    d sqrt(2 KE)/dt = (-kappa sqrt(2 KE) + dq^T d) / sqrt(2 KE) <= -(kappa - D G) = -kappa_net,

so the arm stops within sqrt(2 KE) / kappa_net seconds (and, in Filippov's sense, stays at rest:
sqrt(2 KE) cannot grow from 0), having moved sqrt(2 KE)^2 / (2 kappa_net) = KE / kappa_net in
sqrt(2 KE)-travel (``stopping``: S(KE) = KE / kappa_net; the disturbance's work is the difference
from KE / kappa). The invariance argument above is unchanged with this S. A bound with
D G >= kappa is refused, naming the arm and joint whose limit sets kappa and the largest D the
brake overcomes (0.359 N m in the paper scene, 0.0395 N m in arms8x6: a worst case over every
configuration and sign). At rest the integrated brake chatters on its discontinuity (RK4, sim_dt
5 ms, the power-maximizing disturbance at 0.3 N m: the stopped points drift 7 cm in 10 s); the
``in_set`` premise is checked at every period's end, so such drift voids, never passes.
"""

from __future__ import annotations

import copy
import math

import numpy as np

from .certificate import mount_guard
from .dynamics import mass_matrix_lower_bound
from .scene import Scene

# The fraction of every torque limit the brake leaves unused: its demand is at most (1 - this) of
# the limit, so a model error smaller than that never clips it (``docs/limits.md``).
TORQUE_HEADROOM = 0.05
# The blend's widths (module docstring, "The blend"): lambda = clip(min(pair margin / BLEND, joint margin /
# JOINT_BLEND), 0, 1), so the brake takes part within BLEND [m] (JOINT_BLEND [rad]) of the safe set's boundary.
BLEND = 0.02
JOINT_BLEND = 0.02


def guarded_distances(scene: Scene, q, obstacle_centers=None) -> np.ndarray:
    """(..., P) the exact distance [m] of every guarded pair (``Scene.pairs()``, the mounts left to the
    joint-0 limits) at configurations q (..., nq): the rounded bodies' (``safety.pair_distance``), what the
    split set reads (``BrakingGovernor.margins``). ``obstacle_centers`` (..., n_obs, 2): where the
    obstacles are (moving bodies move; None: the scene's poses)."""
    from .dynamics import body_poses, forward_kinematics
    from .safety import pair_distance

    q = np.asarray(q, float)
    kins = [forward_kinematics(arm, q[..., sl]) for arm, sl in zip(scene.arms, scene.arm_slices)]
    centers, angles = body_poses(scene, kins)
    if obstacle_centers is not None:
        centers = centers.copy()
        centers[..., scene.n_links:, :] = obstacle_centers
    return pair_distance(centers, angles, scene.body_sizes(), scene.pairs(), shapes=scene.body_shapes())


class BrakingGovernor:
    """The constants of the braking certificate for one scene (module docstring), and the
    margins of states against it.

    ``margin`` [m] and ``joint_margin`` [rad] are the separations kept at rest; ``sim_dt`` [s]
    sets ``k_max = 0.5 / sim_dt``; ``per_arm``: every arm brakes on its own kinetic energy (module
    docstring, "Per arm"; ``arm_kappa``, ``arm_kappa_net``, ``arm_ke_switch``, ``neighbours``);
    ``split``: the one-gain brake, every guarded pair charged only its own two bodies' share of the
    stopping travel (module docstring, "Split travel"). ``pose_age`` [s]: how old a moving body's pose
    can be (the envs sample it once per control period: ctrl_dt; module docstring, "Moving bodies").
    """

    def __init__(self, scene: Scene, sim_dt: float, margin: float = 0.005, joint_margin: float = 0.01,
                 torque_headroom: float = TORQUE_HEADROOM, disturbance_bound: float = 0.0, blend: float = BLEND,
                 joint_blend: float = JOINT_BLEND, per_arm: bool = False, split: bool = False,
                 pose_age: float = 0.0):
        if not isinstance(scene, Scene):
            raise ValueError(f"scene must be a Scene, got {type(scene).__name__}")
        for name, v in (("sim_dt", sim_dt), ("margin", margin), ("joint_margin", joint_margin), ("blend", blend),
                        ("joint_blend", joint_blend)):
            if not (isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a finite number > 0, got {v!r}")
        if not (isinstance(torque_headroom, (int, float)) and not isinstance(torque_headroom, bool)
                and 0 <= torque_headroom < 1):
            raise ValueError(f"torque_headroom must be a fraction in [0, 1) of each torque limit, got "
                             f"{torque_headroom!r}")
        if not (isinstance(disturbance_bound, (int, float, np.integer, np.floating))
                and not isinstance(disturbance_bound, bool) and math.isfinite(disturbance_bound)
                and disturbance_bound >= 0):
            raise ValueError(f"disturbance_bound must be a finite number >= 0 [N m per joint], got "
                             f"{disturbance_bound!r}")
        self.scene, self.margin, self.joint_margin = scene, float(margin), float(joint_margin)
        self.blend, self.joint_blend = float(blend), float(joint_blend)  # the blend's widths [m], [rad]
        self.torque_headroom = float(torque_headroom)
        self.k_max = 0.5 / float(sim_dt)
        guard = mount_guard(scene)
        for i, arm in enumerate(scene.arms):
            if guard[i] <= 0:
                what = ("its joint 0 has no joint limit" if arm.joint_limits is None else
                        f"its joint 0 travel ({arm.joint_limits[0][0]:.6g}, {arm.joint_limits[0][1]:.6g}) rad lets "
                        f"it come within {guard[i]:.3g} m of it (proven bound)")
                raise ValueError(f"the braking governor cannot certify arm {i}: its first link can reach its mount "
                                 f"(obstacle {arm.mount}) and {what}; give joint 0 limits that keep it clear "
                                 f"(scene.preset_joint_limits)")
        for name, v in (("per_arm", per_arm), ("split", split)):
            if not isinstance(v, bool):
                raise ValueError(f"{name} must be True or False, got {v!r}")
        if per_arm and disturbance_bound:
            raise ValueError("the per-arm brake does not take a disturbance yet (its disturbed stopping and holding "
                             "brake are not tested per arm); use per_arm=False")
        if split and (per_arm or disturbance_bound):
            raise ValueError("split=True charges each arm its share of the one-gain brake's travel, which stays "
                             "constant only without a disturbance and with one gain; it takes neither per_arm=True "
                             f"nor a disturbance (got per_arm={per_arm}, disturbance_bound={disturbance_bound!r})")
        self.per_arm, self.split = per_arm, split
        if not (isinstance(pose_age, (int, float)) and not isinstance(pose_age, bool) and math.isfinite(pose_age)
                and pose_age >= 0):
            raise ValueError(f"pose_age must be a finite number >= 0 [s] (how old a moving body's pose can be: the "
                             f"envs sample it once per control period), got {pose_age!r}")
        self.pose_age = float(pose_age)
        if scene.moving and per_arm:
            raise ValueError(f"the per-arm brake does not take moving bodies yet (scene obstacles {list(scene.moving)} "
                             "move): their travel is charged over the brake's time to rest, which the per-arm brakes "
                             "do not share; use per_arm=False")
        kappa, alpha, sigma, lo, hi, gammas, gmax, link_alpha = math.inf, [], [], [], [], [], [], []
        arm_kappa = []  # per arm: its own joints' kappa
        for i, arm in enumerate(scene.arms):
            if arm.torque_limits is None:
                raise ValueError(f"the braking governor needs torque limits on every arm (limits=True, or "
                                 f"Arm.torque_limits); arm {i} has none")
            m, inertia = np.asarray(arm.masses, float), np.asarray(arm.inertias, float)
            length, width = np.asarray(arm.lengths, float), np.asarray(arm.widths, float)
            usable = (1.0 - self.torque_headroom) * np.asarray(arm.torque_limits, float)
            worst = arm.max_gravity_torque(scene.gravity)
            spare = usable - worst
            n = len(m)
            reach = np.concatenate([[0.0], np.cumsum(length)])
            arm_kappa.append(math.inf)
            for j in range(n):
                if spare[j] <= 0:
                    raise ValueError(f"arm {i} joint {j}: torque limit {arm.torque_limits[j]:.6g} N m, less the "
                                     f"{self.torque_headroom:.0%} headroom, leaves no torque to brake with beyond "
                                     f"the worst gravity torque {worst[j]:.6g} N m")
                d = reach[j:n] - reach[j] + 0.5 * length[j:n]
                gamma = math.sqrt(float(np.sum(m[j:] * d * d + inertia[j:])))
                gammas.append(gamma)
                if spare[j] / gamma < kappa:
                    kappa, sets = spare[j] / gamma, (i, j)
                arm_kappa[i] = min(arm_kappa[i], spare[j] / gamma)
            gmax.extend(worst)
            link_alpha.extend(np.sqrt(1.0 / m + (0.25 * (length ** 2 + width ** 2)) / inertia))
            alpha.append(float(np.max(link_alpha[-n:])))
            inv = 1.0 / inertia
            rates = np.sqrt(inv + np.concatenate([[0.0], inv[:-1]]))
            # joint 0 turns link 0 about a fixed base: its centre moves at l_0 |w_0| / 2, so that link's kinetic
            # energy alone is (I_0 + m_0 l_0^2 / 4) w_0^2 / 2 <= KE (module docstring, "Speeds")
            rates[0] = 1.0 / math.sqrt(inertia[0] + m[0] * (0.5 * length[0]) ** 2)
            sigma.extend(rates)
            jl = arm.joint_limits
            lo.extend([-math.inf] * n if jl is None else [a for a, _ in jl])
            hi.extend([math.inf] * n if jl is None else [b for _, b in jl])
        self.kappa = float(kappa)  # [N m / (kg^1/2 m)]: the brake gain's scale, k = kappa / sqrt(2 KE)
        # the disturbance's power per sqrt(2 KE) and N m: |dq^T d| <= D sum_j |dq_j|, with |dq_j| <= sigma_j
        # sqrt(2 KE) and sum_j |dq_j| <= sqrt(nq) |dq| <= sqrt(nq / lambda_min) sqrt(2 KE); the smaller bound
        lam = min(mass_matrix_lower_bound(arm) for arm in scene.arms)
        self.disturbance_gain = min(float(np.sum(sigma)), math.sqrt(scene.nq / lam))  # [kg^-1/2]
        self.disturbance_bound = float(disturbance_bound)  # [N m], on every joint
        self.disturbance_power = self.disturbance_bound * self.disturbance_gain  # [N m / (kg^1/2 m)]
        if self.disturbance_power >= self.kappa:
            i, j = sets
            raise ValueError(
                f"the braking governor cannot certify a disturbance of {self.disturbance_bound:.6g} N m per joint: "
                f"its power can reach {self.disturbance_power:.6g} sqrt(2 KE) W, and the brake removes "
                f"{self.kappa:.6g} sqrt(2 KE) W (set by arm {i} joint {j}: torque limit "
                f"{scene.arms[i].torque_limits[j]:.6g} N m less headroom and gravity); the brake overcomes a "
                f"disturbance below {self.kappa / self.disturbance_gain:.6g} N m per joint")
        # kappa less the disturbance's power: sqrt(2 KE) falls at least this fast under the brake (d/dt)
        self.kappa_net = self.kappa - self.disturbance_power
        if self.disturbance_bound > 0:  # no cap: a brake capped at k_max drifts at D gain / k_max forever
            self.k_max = math.inf
        if scene.moving:  # no cap: a moving body's travel is charged over the time to rest, infinite for a capped brake
            self.k_max = math.inf
        self.gamma = np.asarray(gammas)  # (nq,) [kg^1/2 m]: |(M dq)_j| <= gamma_j sqrt(2 KE)
        self.gravity_bound = np.asarray(gmax)  # (nq,) [N m]: max_q |g_j(q)|
        # the holding brake's premise (a held joint resists gravity and the disturbance within the brake's share
        # of its limit): implied by kappa_net > 0, since spare_j >= kappa gamma_j > D G gamma_j >= D (G gamma_j >= 1:
        # sum_k sigma_k >= 1 / sqrt(I_j), lambda_min <= M_jj <= gamma_j^2); the smallest slack [N m], reported
        usable = (1.0 - self.torque_headroom) * np.concatenate([np.asarray(a.torque_limits, float) for a in scene.arms])
        self.holding_margin = float(np.min(usable - self.gravity_bound - self.disturbance_bound))
        self.alpha = np.asarray(alpha)  # (n_arms,) [kg^-1/2]: a point's speed per sqrt(2 KE)
        self.link_alpha = np.asarray(link_alpha)  # (nq,): each link's own (alpha is its arm's largest)
        self.pair_alpha = self.alpha + self.alpha.max()  # (n_arms,): the two bodies of an arm's pair
        self.sigma = np.asarray(sigma)  # (nq,) joint rate per sqrt(2 KE)
        self.lower, self.upper = np.asarray(lo), np.asarray(hi)
        self.ke_switch = 0.5 * (self.kappa / self.k_max) ** 2  # [J]
        self._arm_starts = np.cumsum((0,) + scene.dofs[:-1])
        self._arm_of_joint = np.repeat(np.arange(len(scene.arms)), scene.dofs)
        self._per_arm_constants(np.asarray(arm_kappa))

    def _per_arm_constants(self, arm_kappa) -> None:
        """The per-arm brake's constants (module docstring, "Per arm"): each arm's own kappa (no
        disturbance: it is also its kappa_net), KE_s, and which arms each arm's pairs meet
        (``neighbours``)."""
        scene, n_arms = self.scene, len(self.scene.arms)
        self.arm_kappa = arm_kappa  # (n_arms,): min over the arm's own joints of spare_j / gamma_j
        self.arm_kappa_net = arm_kappa
        self.arm_ke_switch = 0.5 * (arm_kappa / self.k_max) ** 2
        link_arm = np.repeat(np.arange(n_arms), scene.dofs)
        self.neighbours = np.zeros((n_arms, n_arms))  # [A, B] = 1: some guarded pair has a link of A and one of B
        for a, b in scene.pairs():
            if b < scene.n_links:
                self.neighbours[link_arm[a], link_arm[b]] = self.neighbours[link_arm[b], link_arm[a]] = 1.0
        # the split set's pairs (Scene.pairs() order): each side's link and arm, -1 for an obstacle
        pairs = scene.pairs()
        self._pair_links = np.where(pairs < scene.n_links, pairs, -1)
        self._pair_arms = np.where(pairs < scene.n_links, link_arm[np.minimum(pairs, scene.n_links - 1)], -1)
        self._arm_pairs = [np.any(self._pair_arms == i, axis=1) for i in range(n_arms)]  # each arm's pairs
        # each pair's moving body's speed bound [m/s] (0: both bodies are links or static obstacles)
        speeds = np.asarray([0.0] * scene.n_links + [o.speed_bound for o in scene.obstacles])
        self.pair_speed = np.where(pairs[:, 1] >= scene.n_links, speeds[pairs[:, 1]], 0.0)
        self._moving_pairs = self.pair_speed > 0

    @classmethod
    def batch(cls, governors) -> BrakingGovernor:
        """One governor for N envs whose worlds differ (randomized masses): ``kappa``,
        ``ke_switch`` (N,), ``alpha``, ``pair_alpha`` (N, n_arms) and ``sigma`` (N, nq) get a
        leading env axis, so ``margins`` and ``brake_action`` take each env's own constants. The
        governors share a scene's arms, joint limits, margins and sim_dt."""
        out = copy.copy(governors[0])
        for name in ("kappa", "kappa_net", "ke_switch", "alpha", "pair_alpha", "sigma", "arm_kappa", "arm_kappa_net",
                     "arm_ke_switch", "link_alpha"):
            setattr(out, name, np.array([getattr(g, name) for g in governors]))
        return out

    def kernel_row(self) -> np.ndarray:
        """The constants the compiled blend reads (``kernel.World.gov``, columns ``kernel.G_KAPPA`` ..):
        (G,), or (N, G) for a ``batch`` governor."""
        scalars = np.broadcast_arrays(self.kappa, self.k_max, self.ke_switch, self.kappa_net, self.margin,
                                      self.joint_margin, self.blend, self.joint_blend)
        lead = scalars[0].shape
        per = [np.broadcast_to(a, lead + a.shape[-1:]) for a in (self.pair_alpha, self.sigma)]
        limits = [np.broadcast_to(a, lead + a.shape) for a in (self.lower, self.upper)]
        # then the per-arm brake's (``kernel.governor_arm_columns``): the mode, each arm's kappa, KE_s, kappa_net and
        # alpha, the neighbours matrix, row by row, and every link's alpha
        arms = [np.full(lead + (1,), 1.0 if self.per_arm else 2.0 if self.split else 0.0)]
        arms += [np.broadcast_to(a, lead + a.shape[-1:]) for a in (self.arm_kappa, self.arm_ke_switch,
                                                                    self.arm_kappa_net, self.alpha)]
        arms.append(np.broadcast_to(self.neighbours.reshape(-1), lead + (self.neighbours.size,)))
        arms.append(np.broadcast_to(self.link_alpha, lead + self.link_alpha.shape[-1:]))  # split travel's
        return np.concatenate([np.stack(scalars, axis=-1)] + per + limits + arms, axis=-1).astype(float)

    @property
    def brake_action(self) -> np.ndarray:
        """What ``kernel.BRAKE`` reads from the held action: (kappa, k_max), (2,) or (N, 2) (``batch``)."""
        return np.stack(np.broadcast_arrays(self.kappa, self.k_max), axis=-1)

    def stopping(self, ke) -> np.ndarray:
        """S(KE) = int sqrt(2 KE(t)) dt along the brake from kinetic energy ``ke`` [J] (any shape):
        a link point's travel until rest is at most alpha times this. A per-arm governor: ``ke``
        (N, n_arms), each arm's own KE, and each arm's S_A(KE_A) under its own brake."""
        ke = np.maximum(np.asarray(ke, float), 0.0)
        if self.per_arm:
            ks, kappa = self.arm_ke_switch, self.arm_kappa_net
        else:
            ks, kappa = self.ke_switch, self.kappa_net
        kmax = self.k_max
        return np.where(ke >= ks, (ke - ks) / kappa + np.sqrt(2 * ks) / kmax, np.sqrt(2 * ke) / kmax)

    def stop_time(self, ke) -> np.ndarray:
        """The brake's time to rest [s] from total kinetic energy ``ke`` [J] (any shape): sqrt(2 KE) /
        kappa_net for the uncapped brake (k_max = inf: a disturbance or a moving body), inf for a capped one at
        KE > 0 (its exponential tail never ends), 0 at rest (``kernel.governor._stop_time``)."""
        ke = np.maximum(np.asarray(ke, float), 0.0)
        if math.isinf(self.k_max):
            return np.sqrt(2 * ke) / self.kappa_net
        return np.where(ke > 0, math.inf, 0.0)

    def split_stopping(self, ke) -> np.ndarray:
        """S_A = sqrt(KE_A / KE) S(KE) (module docstring, "Split travel"): each arm's stopping travel
        under the one-gain brake, ``ke`` (N, n_arms) each arm's KE [J], KE their sum; S(KE) / sqrt(KE)
        is sqrt(2) / k_max below KE_s (so at rest too)."""
        ke = np.maximum(np.asarray(ke, float), 0.0)
        total = ke.sum(axis=-1)
        ks, kappa, kmax = self.ke_switch, self.kappa_net, self.k_max
        with np.errstate(divide="ignore", invalid="ignore"):
            per = np.where(total >= ks, ((total - ks) / kappa + np.sqrt(2 * ks) / kmax) / np.sqrt(total),
                           math.sqrt(2.0) / kmax)
        return np.sqrt(ke) * per[..., None]

    def margins(self, guarded, q, ke, bodies: bool = False, age: float | None = None):
        """The certificate's slack at states: ``guarded`` (N, n_arms) exact clearances c_A [m],
        ``q`` (N, nq), ``ke`` (N,) [J] (per arm and split: (N, n_arms), each arm's own). Returns (pair
        (N, n_arms) [m], joint (N, n_arms) [rad]): c_A - margin - (alpha_A + alpha_max) S(KE) (per arm:
        c_A - margin - alpha_A S_A - sum_B N[A, B] alpha_B S_B; split: ``guarded`` is (N, P) every guarded
        pair's distance d_p, ``guarded_distances``, and the margin the smallest d_p - margin - alpha_a S_A -
        alpha_b S_B over the arm's pairs, S_A = sqrt(KE_A / KE) S(KE)), and per arm the smallest m_j -
        joint_margin - sigma_j S(KE) (per arm and split: S_A) over its limited joints (inf: none). The
        state is in S iff all are >= 0.

        A scene with moving bodies (module docstring, "Moving bodies") takes ``guarded`` (N, P) as split
        does, and charges each pair with a moving body its travel v (T(KE) + pose_age) on top (``stop_time``).
        ``bodies``: return (pair, joint, body), ``pair`` over the other pairs and ``body`` (inf: none) over
        the moving bodies' pairs; otherwise ``pair`` is over every pair (what the compiled blend reads).
        ``age``: the bodies' poses' age [s] (None: ``pose_age``, the most a period's sample can be; 0 for a
        pose just sampled)."""
        room = np.minimum(np.asarray(q) - self.lower, self.upper - np.asarray(q))
        if self.per_arm:  # ke (N, n_arms): c_A - margin - alpha_A S_A - sum_B N[A, B] alpha_B S_B; joints sigma_j S_A
            s = self.stopping(ke)
            travel = self.alpha * s
            pair = np.asarray(guarded) - self.margin - travel - travel @ self.neighbours.T
            joint = room - self.joint_margin - self.sigma * s[:, self._arm_of_joint]
            return self._parts(pair, np.minimum.reduceat(joint, self._arm_starts, axis=1), None, bodies)
        if not (self.split or self._moving_pairs.any()):
            s = self.stopping(ke)[:, None]
            pair = np.asarray(guarded) - self.margin - self.pair_alpha * s
            joint = room - self.joint_margin - self.sigma * s
            return self._parts(pair, np.minimum.reduceat(joint, self._arm_starts, axis=1), None, bodies)
        d = np.asarray(guarded, float)
        if d.shape[-1] != len(self._pair_arms):
            raise ValueError(f"{'split=True' if self.split else 'a scene with moving bodies'} takes every guarded "
                             f"pair's exact distance, (N, {len(self._pair_arms)}) in Scene.pairs() order, got shape "
                             f"{d.shape}")
        arm_a, arm_b = self._pair_arms.T
        total = np.asarray(ke, float).sum(axis=-1) if self.split else np.asarray(ke, float)
        h = d - self.margin
        if self._moving_pairs.any():  # (the brake is uncapped: its time to rest is finite)
            h = h - self.pair_speed * (self.stop_time(total)[:, None] + (self.pose_age if age is None else age))
        if self.split:  # each pair its own two bodies' share of the travel
            s = self.split_stopping(ke)
            a, b = self._pair_links.T
            la = np.broadcast_to(self.link_alpha, s.shape[:-1] + self.link_alpha.shape[-1:])
            h = h - la[:, a] * s[:, arm_a] - np.where(b >= 0, la[:, np.maximum(b, 0)] * s[:, np.maximum(arm_b, 0)],
                                                      0.0)
            per_arm = [h] * len(self._arm_pairs)
            joint = room - self.joint_margin - self.sigma * s[:, self._arm_of_joint]
        else:  # one brake: each arm's pairs charged (alpha_A + alpha_max) S(KE), as c_A is
            s = self.stopping(ke)[:, None]
            pa = np.broadcast_to(self.pair_alpha, (len(d), len(self._arm_pairs)))
            per_arm = [h - pa[:, i:i + 1] * s for i in range(len(self._arm_pairs))]
            joint = room - self.joint_margin - self.sigma * s
        moving = self._moving_pairs
        pair, body = (np.full((len(d), len(self._arm_pairs)), np.inf) for _ in range(2))
        for i, mine in enumerate(self._arm_pairs):
            for out, which in ((pair, mine & ~moving), (body, mine & moving)):
                if which.any():
                    out[:, i] = per_arm[i][:, which].min(axis=1)
        return self._parts(pair, np.minimum.reduceat(joint, self._arm_starts, axis=1), body, bodies)

    @staticmethod
    def _parts(pair, joint, body, bodies: bool):
        """``margins``'s result: (pair, joint, body) with ``bodies``, else (pair and body together, joint)."""
        if bodies:
            return pair, joint, np.full(pair.shape, np.inf) if body is None else body
        return (pair if body is None else np.minimum(pair, body)), joint
