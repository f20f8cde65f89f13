"""The env manual: the sections both env classes share, written once.

``PlanarArmsParallelEnv.__doc__`` and ``PlanarArmsEnv.__doc__`` are built from these, so
the two never drift; ``tests/test_envs.py`` checks the Arguments table against
``EnvConfig`` and the layout table against the live observation. The task names and the
Starting State paragraphs come from the task registry (``apf_envs.tasks``), and the shield
names of the Arguments table from the shield registry (``apf_envs.shield``), as they stand
when the envs are imported (the built-ins).
"""

import re
import textwrap

from ..shield import SHIELDS
from ..tasks import TASKS
from .observation import manual_table


def task_names_text(names) -> str:
    """``"a"``, ``"b"`` or ``"c"``: the names as the manual lists them."""
    quoted = [f'``"{n}"``' for n in names]
    return quoted[0] if len(quoted) == 1 else ", ".join(quoted[:-1]) + " or " + quoted[-1]


def shield_names_text(shields) -> str:
    """``"a"`` (its description), ... or ``None``: the registered shields as the manual's
    ``shield`` row lists them (one line: the table's meaning column)."""
    quoted = [f'``"{n}"``' + (f" ({cls.description})" if getattr(cls, "description", "") else "")
              for n, cls in shields.items()]
    return ", ".join(quoted) + " or ``None``"


def starting_state(tasks) -> str:
    """The Starting State paragraphs: one per task, its ``description``, wrapped (never inside
    an inline literal)."""
    def fill(text):
        text = re.sub(r"``.*?``", lambda m: m.group(0).replace(" ", "\0"), text)
        return textwrap.fill(text, width=94, initial_indent="    ", subsequent_indent="    ",
                             break_on_hyphens=False, break_long_words=False).replace("\0", " ")

    return "\n".join(fill(f'``task="{name}"``: {cls.description}') for name, cls in tasks.items())


COMMON = r"""
    Description
    -----------
    Several planar n-DOF revolute arms with rectangular links share a workspace with
    rectangular walls; full rigid-body dynamics ``M(q) ddq + C(q, dq) dq + g(q) = tau``
    (eq. (3) of the paper). Every control period ``ctrl_dt`` the policy's action is held
    while the integrator (compiled, with safe-step rejection, ``apf_envs.integrate``:
    ``integrator="implicit"``, the default, is semi-implicit Euler with implicit damping at
    ``sim_dt`` = 10 ms, and runs RK4 only for the half steps that retry a rejected step;
    ``"rk4"`` is RK4 throughout, at 5 ms; under ``governor="braking"`` every policy period is
    RK4, run twice (at the integrator step or 5 ms, whichever is finer, and at half that) for its
    error estimate) applies, at every stage, exact gravity
    compensation, the APF shield's avoidance torque (eq. (6b), ``apf_envs.shield``) and, in
    impedance mode, the impedance law. No two links and no link and wall ever collide with
    the shield on: a step that would put a guarded pair at ``D <= r`` is retried smaller
    (the implicit scheme also retries one that would raise the Lyapunov function above the
    certificate's bound); a control period that cannot be made safe runs under the braking
    fallback instead (``info["fallback"]``), and only one that not even the brake can make
    safe raises ``apf_envs.integrate.UnsafeStepError`` (never a silent penetration).

    Action Space
    ------------
    Per arm ``Box(-1, 1, (n_i,), float32)``, normalized:

    - ``control="impedance"`` (default): joint target
      ``q_target = goal + target_range * a`` [rad]; the env applies
      ``-A (q - q_target) - B dq`` at the integrator rate (A, B: the scene's gains). ``a = 0``
      is the paper's PD law (eq. (6a)). With ``integral_gain`` k_i > 0 the controller adds its
      integral offset z to every target: after each period
      ``z <- clip(z + k_i ctrl_dt (goal - q), +-integral_limit)`` for the joints of an arm at rest
      (``||dq_i|| < success_vel_tol``) that no avoidance torque acted on and the governor left
      alone (anti-windup); 0 at a reset. It removes the droop of a plant heavier or lighter than
      the gravity compensation's model (``mismatch``).
    - ``control="torque"``: policy torque ``tau = tau_max * a`` [N m], held over ``ctrl_dt``.

    Gravity compensation and the shield torque come on top. Without limits (the default) they
    are not bounded (the certificate needs them whole). With ``limits=True`` (or a scene whose
    arms have ``torque_limits``) the motors receive the total torque (gravity, impedance or
    policy, shield) clipped to each joint's limit, on every integrator step, and ``info`` says
    when and by how much it was clipped (``docs/limits.md``). Actions must have
    the arm's shape, a real dtype and finite values, else ``ValueError``. Values outside
    ``[-1, 1]`` are clipped with ``out_of_range="clip"`` (the default; ``info["action_clipped"]``
    says when) and refused with ``ValueError`` under ``out_of_range="error"``. An arm whose
    episode has ended is driven by the hold action ``a = 0`` until every arm is done.

    Observation Space
    -----------------
    Per arm ``i`` a float32 ``Box`` with finite bounds (``observation_layout(agent)`` lists
    the blocks live; sizes for the paper scene: 82 per arm):

@OBSERVATION_TABLE@

    The global state (``state()``, ``state_space``; the Gymnasium env's observation) is every
    arm's first six blocks in arm order, then ``clearance`` of every scene pair
    (``Scene.pairs()`` order): 92 numbers for the paper scene. Velocities and errors are
    clipped in the observation only, never in the simulated state. Blocks appended to every
    arm's observation (and, per arm, to the state's end): a task's extras, each moving body's
    velocity (``bodies``), and with ``observe_action=True`` ``last_action``: every arm's action
    of the last period as applied (clipped to [-1, 1]; 0 after a reset and for an arm done),
    the memory a policy needs for integral action against a plant it does not know
    (``mismatch``), and with ``integral_gain > 0`` ``integral``: every arm's integral offsets
    over ``integral_limit`` (in [-1, 1]).

    Rewards
    -------
    Per arm and step, named in ``info``: ``reward_error = -error_weight * ||q_i - goal_i||``,
    ``reward_effort = -effort_weight * ||a_i||^2`` (normalized action, after clipping),
    ``reward_success = success_bonus`` on the step its success ends the arm's episode,
    and ``reward_collision``, ``-collision_penalty`` on the step its collision ends it (possible
    only without a shield; set it when training unshielded, since with negative step rewards
    an early end would otherwise pay), or with ``on_contact="stop"`` on every step with a contact.
    The reward is their sum; 0 for an arm whose episode has ended.

    Costs and info
    --------------
    ``info`` per arm, every value a Python float, int or bool (numeric, so TorchRL's
    ``PettingZooWrapper`` and BenchMARL stack them into tensors), and the same keys with the same
    types at reset as at step (a reset reports the start state's audit, and 0 or False for what
    only a control period produces: ``integrator_steps``, ``rejected_steps``, ``fallback``,
    ``unguarded``, ``filter_status``, ``filter_change``, ``action_clipped`` and the reward terms):

    - ``cost``: 1.0 when any guarded term with a link of this arm is at ``D <= r`` or (exact
      audit on) any pair of its bodies that can physically meet touches or overlaps, else 0.0
      (safety-gymnasium's sense). The shield keeps every guarded pair apart, so with a shield
      the cost can only come from an unguarded pair: an arm's first link swung into the
      body it stands on (its mount: in contact at the joint by construction, so the shield
      does not guard it; joint limits are what will keep it off).
    - ``clearance`` [m]: the smallest ``D - r`` over the acting shield's terms with this arm
      (the sphere pairs for ``shield="spheres"``; the eq. (10) pairs without a shield), and
      ``closest_pair_index``, that term's index into the env's ``pair_names`` (a tuple of names
      such as ``"arm_0.link_3 / arm_1.link_3"``; ``env.pair_name(index)`` gives the name, ``""``
      for -1, an arm with no term). Before, the info held the name itself, ``closest_pair`` (a
      str, which TorchRL cannot stack).
    - ``exact_clearance`` [m]: the smallest exact rectangle distance over every pair with a
      link of this arm that can physically meet (negative: penetration depth): the guarded
      pairs and its first link against its mount, with the link's joint housing (its first
      ``w/2`` of length) left out (``Scene.audit_pairs``); computed on every step, absent
      with ``exact_audit=False``. ``mount_clearance`` [m]: that first-link-to-mount distance
      alone (``inf`` for an arm on no mount). The presets' first-joint limits keep it > 0 (their
      joint-limit terms are in ``W``, and ``certificate.mount_guard`` proves the joint's travel
      keeps the link off its mount); a scene without them leaves that pair unguarded, and the
      certificate says so (``certificate_premises``, ``guarded``).
    - With ``governor="braking"``: ``braking_margin`` [m] and ``joint_braking_margin`` [rad],
      the braking certificate's slack (``apf_envs.braking``: the exact clearance, or a joint's
      room to its limit, less what the brake needs to stop; >= 0: the state is in the safe set);
      ``governor_blend`` (env-wide, at steps), the period's smallest blend factor lambda (the
      torque is lambda times the policy's law plus 1 - lambda times the brake: 1, the policy's
      law throughout; 0, the brake alone at some instant); and ``braked`` (env-wide), whether
      the period was run again under the brake alone. The certificate is then the blend's
      theorem (both margins >= 0, the brake's part of the torque within every limit).
    - With torque limits (``limits=True``): ``applied_torque`` [N m], the step's peak
      ``|motor torque|`` over the arm's joints after the limits; ``torque_excess`` [N m], the
      peak of what the motors could not deliver (demanded minus applied; 0 when nothing
      saturated); ``torque_saturated``, whether it was > 0. A saturated step fails the energy
      certificate's premise (unclipped torque), so ``certificate`` is then "void" for every arm
      (premise ``torque``). With joint limits: ``joint_limit_clearance`` [rad], the smallest distance of one of
      the arm's joints to its limit; a shield guards each limit with a joint-space eq. (7) term
      (range ``Scene.rho_joint``) inside ``W`` and the certificate; ``cost`` is 1.0 when it is <= 0.
    - ``certified_floor`` [m]: DESIGN.md section 3 for the episode so far. ``V_bar`` is the
      largest energy bound of any control period so far (impedance: ``L`` at its start with
      the new target, ``L = 1/2 dq^T M dq + 1/2 e^T A e + W``; torque:
      ``(sqrt(L) + ctrl_dt |tau| / sqrt(2 lambda_min))^2``); each term then satisfies
      ``D - r >= sqrt(r^2 + X) - r``, ``X = ((r + rho)^2 - r^2) / (1 + sqrt(V_bar))``. The
      value is the smallest floor over this arm's terms (``-inf`` without a shield, or with a
      shield whose ``certifies`` is False: ``apf_envs.shield``), with the acting shield's
      ``rho``.
    - ``certificate`` (int): the step's certificate for this arm (``apf_envs.certificate``):
      2 ``CERTIFIED``, every premise of the theorem the configuration runs under was checked
      and holds (the ``"energy"`` theorem of a shield that certifies: every term at or above its
      floor, every torque delivered, model and state exact, the disturbance within its bound;
      the ``"braking"`` theorem under ``governor="braking"``); 0 ``VOID``, a premise failed;
      1 ``NONE``, the configuration proves nothing (no shield, a shield whose ``certifies`` is
      False, the CBF-QP filter). ``certificate.CODES[code]`` names it; the Gymnasium envs'
      env-level value is the minimum over arms. ``certificate_premises`` (int): the failed
      premises, a bit mask over ``certificate.PREMISES`` (``in_set`` 1, ``torque`` 2,
      ``disturbance`` 4, ``model`` 8, ``guarded`` 16, ``period`` 32, ``audit`` 64: the exact
      audit found a contact, ``bodies`` 128: a moving body the theorem does not cover;
      ``certificate.premise_names`` spells a mask out; env level: OR over arms).
      ``certificate_holds``: ``certificate == CERTIFIED``.
    - ``shield_torque`` [N m]: the largest ``||tau_avoid_i||`` over the step's integrator
      states; ``shield_active``: whether it was > 0.
    - ``error`` [rad] ``||q_i - goal_i||``, ``success``, the three reward terms,
      ``action_clipped``, ``integrator_steps`` and ``rejected_steps`` of the step, and ``t`` [s].
    - ``shield="cbf"`` (the CBF-QP filter, ``control="torque"`` only): ``filter_status``, an
      index into ``apf_envs.cbf.STATUS_CODES`` (0 ok, 1 slack: the limits made the barrier
      conditions infeasible, 2 infeasible, 3 fallback), and ``filter_change`` [N m],
      ``|u - u_ref|``, how far the filter moved the policy's motor torque.
    - With ``on_contact="stop"``: ``contact_stop``, whether the arm was stopped at contact this
      step (Episode End).
    - ``fallback``: whether the step ran under the braking fallback (the env's whole action
      replaced by joint damping, ``apf_envs.integrate.VecSimulator.step``) because no
      integrator step down to the smallest could keep every guarded pair apart. With torque
      limits, or a plant the controller does not know exactly (Robustness), ``unguarded``: the
      brake could not either (the motors can no longer stop a
      joint or a link in time), or the env was already in contact, so the period ran with
      every step accepted and the contact is in ``cost`` and the clearances (the simulator
      has no contact model: bodies then pass through each other, joints through their
      limits).

    Safety constraint
    -----------------
    ``env.constraint`` (``apf_envs.envs.SafetyConstraint``) declares the constrained MDP
    for constrained-RL code (safety-gymnasium's and OmniSafe's convention: maximize the return
    subject to ``J_C = E[sum_t cost_t] <= d`` per episode):

    - ``constraint.cost_key == "cost"``: the cost, a per-step indicator (1.0 or 0.0), per agent
      in the PettingZoo env, per env (max over arms) in the Gymnasium envs.
    - ``env.cost_budget`` (also ``constraint.cost_budget`` and ``metadata["cost_budget"]``):
      the default budget ``d`` on an episode's summed cost (per agent in the PettingZoo env),
      0.0 for every env, shielded or not: the constraint is "no contact", the one the shield
      enforces. A cost ends the arm's episode, so an arm's episode cost is 0 or 1 and ``J_C``
      is the probability that it collides; a budget in (0, 1) is a chance constraint. With
      ``on_contact="stop"`` the episode goes on, and its cost counts its contact steps
      (Safety-Gymnasium's budgets, such as 25, apply). (In the
      Gymnasium envs the sum counts every step on which some arm is in contact, a collided arm
      included while the others run on, so it can exceed 1; a budget of 0 means the same.)
    - ``constraint.margin_keys``: the signed constraint margins, ``clearance`` [m] (``D - r``
      of the acting shield's terms), ``exact_clearance`` [m] (with ``exact_audit``) and, with
      joint limits, ``joint_limit_clearance`` [rad]; ``cost == 1`` exactly when one of them is
      ``<= 0`` (every margin > 0: safe), so a margin is the constraint's slack for a
      Lagrangian or CBF method.
    - ``constraint.shield``: the shield that enforces it (``None``: only the policy does);
      ``constraint.certified``: whether it certifies a floor (``certified_floor``).

    Starting State
    --------------
@STARTING_STATE@
    ``base_separation`` (paper preset) is the difficulty knob: smaller crowds the arms (2.5 m
    gives the APF deadlock of DESIGN.md 2b). Other tasks: ``apf_envs.tasks.register_task``.
    A scene whose initial or goal configuration is unsafe is refused with the pair named.

    Episode End
    -----------
    An arm terminates when it succeeds (``error < success_tol`` and
    ``||dq_i|| < success_vel_tol``) or collides (``cost == 1``: possible only without a
    shield). With ``arm_termination="together"`` the arms terminate together instead: when
    every arm succeeds at the same step, or when any arm collides (no agent leaves early,
    which vectorizing wrappers such as SuperSuit's ``pettingzoo_env_to_vec_env_v1`` need).
    Every live arm is truncated, never terminated, after ``max_cycles`` control periods.

    ``on_contact="stop"`` is Safety-Gymnasium's convention instead: a contact ends nothing, the
    step's ``cost`` reports it and the episode goes on. The simulator has no contact model, so
    an arm whose period ended in contact is put back where it was at the period's start, at
    rest (an inelastic stop at its last state known free of contact; putting it back is
    repeated until no arm is in contact, which at worst restores the period's start), and
    ``contact_stop`` is True for it. The step's other info (``cost``, the clearances) describes
    the state the period reached, in contact; the observation is of the stopped state. An arm
    stopped at contact does not succeed on that step. ``collision_penalty`` is still charged on
    every step with a contact (0 by default; a Lagrangian method wants 0, the cost is its
    signal). The default, ``"terminate"``, is the behaviour described above.

    Arguments
    ---------
    =====================  ===============  ==========================================================
    name                   default          meaning
    =====================  ===============  ==========================================================
    ``scene``              ``"paper"``      a preset, ``"paper"`` (2 x 4 links) or ``"arms8x6"``
                                            (8 x 6 links), or an ``apf_envs.Scene``
    ``base_separation``    ``None``         paper preset only: distance between the bases [m] (3.0)
    ``limits``             ``False``        preset scenes: give the arms torque and joint limits
                                            (``docs/limits.md``); a Scene carries its own
    ``governor``           ``None``         ``"braking"``: keep a period only if it ends where the
                                            brake can stop within the torque limits and the free
                                            space, else brake it (``apf_envs.braking``); needs
                                            torque limits; ``"braking_per_arm"``: each arm brakes
                                            on its own energy, blended only where its own
                                            constraints need it; ``"braking_split"``: one
                                            brake, each pair charged only its own bodies'
                                            stopping travel
    ``task``               ``"paper"``      @TASK_NAMES@ (Starting State)
    ``control``            ``"impedance"``  ``"impedance"`` (joint targets) or ``"torque"``
    ``shield``             ``"apf"``        @SHIELD_NAMES@
    ``ctrl_dt``            ``0.01``         control period [s]; ``render_fps = 1 / ctrl_dt``, ``env.dt``
    ``sim_dt``             ``None``         integrator step [s] (None: 0.01 implicit, 0.005 rk4)
    ``integrator``         ``"implicit"``   ``"implicit"`` or ``"rk4"`` (``apf_envs.integrate``)
    ``max_cycles``         ``1500``         control periods before truncation (15 s at 0.01 s)
    ``render_mode``        ``None``         ``None``, ``"human"`` or ``"rgb_array"``
    ``target_range``       ``pi``           impedance: target offset of a full action [rad]
    ``tau_max``            ``10.0``         torque: policy torque of a full action [N m], in
                                            (0, 1e6] (``core.TAU_MAX_LIMIT``)
    ``out_of_range``       ``"clip"``       ``"clip"`` or ``"error"`` for actions outside [-1, 1]
    ``error_weight``       ``1.0``          weight of ``reward_error`` [1/rad]
    ``effort_weight``      ``0.01``         weight of ``reward_effort``
    ``success_bonus``      ``10.0``         ``reward_success`` on success
    ``collision_penalty``  ``0.0``          ``-reward_collision`` on a collision (no shield)
    ``success_tol``        ``0.1``          success: ``||q_i - goal_i||`` below this [rad]
    ``success_vel_tol``    ``0.1``          success: ``||dq_i||`` below this [rad/s]
    ``arm_termination``    ``"each"``       ``"each"`` arm on its own, or all ``"together"``
    ``on_contact``         ``"terminate"``  a contact ends the arm's episode, or ``"stop"``: the arm
                                            stops at contact and the episode goes on (Episode End)
    ``start_margin``       ``0.05``         random task: least ``D - r`` of a sampled start/goal [m]
    ``goal_spread``        ``0.3``          crossing task: half-width of the goal and start draws [rad]
    ``exact_audit``        ``True``         compute ``exact_clearance`` on every step
    ``render_overlay``     ``True``         draw the nearest pair's envelope and the clearance
    ``render_width``       ``720``          frame width [px]
    ``render_height``      ``480``          frame height [px]
    ``randomize``          ``None``         random and crossing tasks: a new world per episode
                                            (Starting State); ``None`` is the scene's own
    ``disturbance``        ``None``         an external joint torque on the plant (Robustness)
    ``mismatch``           ``None``         the plant's masses, centres of mass, inertias, friction
                                            drawn per episode; the controller keeps the model's
    ``noise``              ``None``         Gaussian noise on what the policy and the shield see
    ``action_delay``       ``0``            the command reaches the motors this many ``delay_unit``
                                            later (a whole number below the episode's length:
                                            ``max_cycles`` periods, or that many periods' steps)
    ``delay_unit``         ``"period"``     ``"period"`` (control periods) or ``"step"`` (integrator steps)
    ``shield_margin``      ``0.0``          robust margin [m] added to every shield term's ``r``,
                                            in [0, ``Scene.rho``) and below the fixed start's ``D - r``
    ``bodies``             ``None``         moving bodies (people) in the cell: ``MovingBody`` or
                                            dicts of its fields (``apf_envs.moving``, Moving Bodies)
    ``observe_action``     ``False``        append every arm's last action to each observation
                                            (Observation Space)
    ``integral_gain``      ``0.0``          integral action k_i [1/s] >= 0 on every joint target
                                            (impedance control; Action Space); 0: off
    ``integral_limit``     ``1.0``          the integral offset's clamp [rad] per joint, > 0
    =====================  ===============  ==========================================================

    Unknown keyword arguments raise ``TypeError`` listing the accepted ones; invalid values
    raise ``ValueError`` saying what is accepted.

    Randomized worlds
    -----------------
    ``randomize`` (a ``apf_envs.worlds.WorldRanges`` or a dict of its ranges; tasks
    ``"random"`` and ``"crossing"``) draws each env's world at every reset from that env's
    generator, before its start and goal: ``base_x`` (low, high) [m] added to each arm's base
    x (a mount under one arm only, like the paper's pedestals, moves with it; a shared one
    stays); ``obstacle_xy`` [m] added to x and y, ``obstacle_angle`` [rad] to the angle and
    ``obstacle_scale`` (factor) on the length and width of every obstacle that is no mount;
    ``mass_scale`` (factor) on every link's mass (its inertia follows). Defaults: (0, 0) for
    offsets, (1, 1) for factors. The shield, the certificate, the audit, the observations
    (poses relative to the env's own bases) and ``render`` all use the env's world; the
    observation bounds grow by the largest shift the ranges allow. An inverted, non-finite
    or non-positive-factor range is a ``ValueError`` naming it, and so is a range whose corner
    worlds (every draw at its low end, its high end, or alternating; ``WorldRanges.corners``)
    include one with no admissible start or one the scene refuses (a torque limit below the
    drawn links' gravity torque). A drawn world with no admissible start is drawn again at the
    reset (up to 32 worlds, then the nominal world, with a warning), so an autoreset never
    raises; typical ranges draw one world per reset.

    Robustness
    ----------
    The plant the controller does not know exactly (``apf_envs.robust``; every option off by
    default, and off nothing is drawn: the env runs bit for bit as without it). Each env draws
    from a generator of its own, seeded at every reset from the env's (one draw, after the start
    and goal), so the starts do not depend on the options.

    - ``disturbance`` (a ``Disturbance`` or a dict of its fields): an external joint torque on
      every joint [N m], held over each control period and evaluated at its start time t:
      ``kind`` one of ``"impulse"`` (``magnitude`` times a random sign per joint for
      ``start <= t < start + duration``), ``"step"`` (from ``start`` on), ``"uniform"``
      (in [-magnitude, magnitude] per period), ``"white_noise"`` (N(0, ``std``^2), default std
      magnitude / 3, clipped to +-magnitude), ``"brownian"`` (a random walk, ``std`` [N m /
      sqrt(s)], default magnitude, clipped), ``"periodic"`` (``magnitude sin(2 pi frequency t +
      phase)``, a random phase per joint), ``"state_dependent"`` (``magnitude tanh(dq /
      speed)``: it pushes along the motion). Defaults: start 1.0 s, duration 0.25 s, frequency
      1.0 Hz, speed 1.0 rad/s. ``info["disturbance_torque"]`` (env-wide) is the period's largest
      ``|d_j|``. The certificate assumes ``|d_j| <= bound`` (default the magnitude): its energy
      bound grows by ``ctrl_dt sqrt(nq) bound / sqrt(2 lambda_min)`` per period (in both control
      modes), and the certificate is "void" (premise ``disturbance``) in a period whose
      disturbance exceeded it. ``governor="braking"`` certifies up to ``bound`` with an uncapped
      brake whose margin shrinks by the disturbance's power, and refuses a bound its brake cannot
      overcome, naming the largest it can (``apf_envs.braking``; 0.359 N m in the paper scene).
    - ``mismatch`` (a ``Mismatch`` or a dict of its ranges): per episode, per link, the plant's
      mass and inertia scaled by factors drawn from ``mass_scale`` and ``inertia_scale``, its
      centre of mass at a fraction of the link drawn from ``com`` (the model's is 0.5), and joint
      friction ``viscous dq + coulomb tanh(dq / 0.05)`` drawn from ``viscous`` [N m s/rad] and
      ``coulomb`` [N m]; the controller's gravity compensation, the shield and the certificate
      keep the nominal model. Defaults: the identity.
    - ``noise`` (a ``Noise`` or a dict): standard deviations ``obs_q`` [rad] and ``obs_dq``
      [rad/s] of Gaussian noise on the q and dq the observations and ``state()`` are computed
      from (drawn per step; the clearance features, rewards and infos use the true state), and
      ``est_q`` [rad] on the q the shield evaluates (drawn per control period, held over it).
    - ``action_delay`` of k ``delay_unit``: the motors apply each command k periods (or k
      integrator steps: the period then switches command part way) after the policy sent it;
      before the first command arrives they apply the hold command (``a = 0``).
    - ``shield_margin`` [m]: the shield keeps every term at ``D > r + margin`` instead of
      ``D > r`` (its barrier and the integrator's guard move out by the margin; ``cost`` and
      the clearances keep eq. (10)'s own ``r``), the robust option against mismatch and noise.

    With model mismatch or estimation noise the controller no longer evaluates ``L`` with the
    plant's own model and state, so the certificate is "void" (premise ``model``); with
    any option on, an env may run ``unguarded`` (see ``fallback``). ``docs/robustness.md`` has
    the derivation and the measured margins.

    Moving Bodies
    -------------
    ``bodies``: people or parts in the cell (``apf_envs.moving.MovingBody``, or dicts of its
    fields): a disc of ``radius`` (0.25 m) from ``start``, with a declared ``speed_bound`` (1.6
    m/s, ISO/TS 15066's walking speed) and ``accel_bound`` (2 m/s^2), driven by its ``motion``:
    ``"path"`` (through ``waypoints`` and back), ``"random_walk"`` (towards waypoints drawn from
    the env's generator), ``"pursuit"`` (towards the nearest link: a scripted adversary) or
    ``"agent"`` (the velocity ``speed_bound * a / max(1, norm(a))`` of an action ``a`` in [-1, 1]^2,
    ``ArmsCore.step(body_actions=)``). A path may wait ``dwell`` [s] at each end, and a path or
    random walk with ``keep_clear`` [m] yields to the arms: it slows so that it could stop that far
    from every link at its accel bound (without it, it walks through stopped arms: there is no
    contact model). Each is an obstacle of the scene: the shield sees it, the
    audit checks it, the renderer draws it, and every arm observes its pose (``pose[<name>]``) and
    its velocity over the last period (``body_velocity[<name>]``). The period runs with the pose
    sampled at its start; the body moves on a straight segment meanwhile and is sampled again at
    its end. Info: ``body_clearance`` [m], the arm's smallest exact distance to a body;
    ``passive_contact``, the arm touches a body while every arm of the env is at rest (a body
    that walked into stopped arms; it is in ``cost`` too, and it ends no episode, nor does a body
    inside an arm's APF envelope: the arms brake and wait); ``body_speed`` [m/s] (env-wide), the
    period's fastest body; under the governor ``body_braking_margin`` [m]. The braking governor
    certifies that no arm touches a body while the arms move, for any motion within the speed
    bound (``apf_envs.braking``, "Moving bodies"); the APF shield alone certifies nothing against
    a moving body, so bodies need ``governor="braking"`` or ``"braking_split"`` (and its torque
    limits). Not yet with ``randomize``, the CBF-QP filter or ``governor="braking_per_arm"``
    (each refused).

    Version History
    ---------------
    - v0: initial release (apf-envs 0.1). Since: ``info["closest_pair"]`` (a str) is
      ``closest_pair_index`` (an int into ``pair_names``); a reset's info has every step key;
      ``dt``, ``constraint`` and ``cost_budget`` on every env.
"""
COMMON = (COMMON.replace("@STARTING_STATE@", starting_state(TASKS)).replace("@TASK_NAMES@", task_names_text(TASKS))
          .replace("@SHIELD_NAMES@", shield_names_text(SHIELDS)).replace("@OBSERVATION_TABLE@", manual_table()))
