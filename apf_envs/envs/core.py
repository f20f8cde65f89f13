"""The env core behind every env: configuration, reset, step, observation,
reward, cost and the per-step safety audit, for a batch of N envs at once.

``ArmsCore`` drives one ``VecSimulator`` (the compiled physics, shield and integrator of the
core) over N envs and turns their states into what the envs hand out. The PettingZoo and
Gymnasium envs run it with N = 1, the vector env with N = num_envs; they only adapt its
arrays to their API, and nothing here is re-typed there.
"""

from __future__ import annotations

import copy
import dataclasses
import functools
import math
import operator
from dataclasses import dataclass

import gymnasium
import numpy as np
from gymnasium import spaces

from .. import kernel, sampling
from .. import certificate as cert
from ..braking import BrakingGovernor, guarded_distances
from ..dynamics import forward_kinematics, gravity, kinetic_energy
from ..moving import BodyDriver, bodies_of, with_bodies
from ..integrate import CONTROL_MODES, DEFAULT_CTRL_DT, DEFAULT_INTEGRATOR, SCHEMES, VecSimulator, default_sim_dt
from ..render import RENDER_MODES  # one definition: the renderer's
from ..robust import DELAY_UNITS, Plant, disturbance_of, mismatch_of, noise_of
from ..sampling import NoAdmissibleStart
from ..safety import pair_distance
from ..scene import Scene, arms8x6_scene, paper_scene
from ..shield import SHIELDS, APFShield, make_shield, shield_names
from ..worlds import world_ranges
from .observation import DQ_OBS_MAX, ERR_OBS_MAX, arm_program, state_program
from ..tasks import REWARD_TERMS, TASKS, make_task, reward_terms_problem

__all__ = ["DQ_OBS_MAX", "ERR_OBS_MAX", "EnvConfig", "ArmsCore", "ArmsTask", "INFO_COMBINE",
           "SafetyConstraint", "make_config"]

SCENES = {"paper": paper_scene, "arms8x6": arms8x6_scene}
# TASKS (imported from ..tasks): the read-only registry of task names -> task classes
# SHIELDS (imported from ..shield): the read-only registry of shield names -> shield classes
OUT_OF_RANGE = ("clip", "error")
ARM_TERMINATION = ("each", "together")
# what a contact does (``EnvConfig.on_contact``): end the arm's episode, or stop the arms in contact and go on
ON_CONTACT = ("terminate", "stop")
_SAMPLE_BATCH = 256
_SAMPLE_PREFIX = 8  # draws of a batch checked before the rest
_SAMPLE_TRIES = 40  # batches
_SAMPLE_CHUNK = 32  # envs whose batches are checked in one call
_WORLD_TRIES = 32  # randomize: worlds drawn for an env before it falls back to the nominal world
# Per-arm info keys and how an env-level info combines them over arms (Gymnasium envs).
INFO_COMBINE = {"cost": "max", "clearance": "min", "exact_clearance": "min", "mount_clearance": "min",
                "certified_floor": "min", "certificate_holds": "all", "certificate": "min",
                "certificate_premises": "or", "shield_torque": "max", "shield_active": "any",
                "applied_torque": "max", "torque_excess": "max", "torque_saturated": "any",
                "joint_limit_clearance": "min", "braking_margin": "min", "joint_braking_margin": "min",
                "body_braking_margin": "min", "body_clearance": "min", "passive_contact": "any",
                "success": "all", "action_clipped": "any", "contact_stop": "any", "reward_error": "sum",
                "reward_effort": "sum",
                "reward_success": "sum",
                "reward_collision": "sum"}
# The braking governor (apf_envs.braking): near the edge of the set from which the brake stops the arms in
# the free space the brake is blended into the policy's law, wholly on the edge.
# one brake for every arm, each arm its own, or one brake with each pair charged only its own bodies' travel
# (apf_envs.braking)
GOVERNORS = ("braking", "braking_per_arm", "braking_split")
# The largest tau_max accepted [N m]: two orders of magnitude above the largest joint torques of
# industrial arms (~1e4 N m), far from where the policy torque's square (the shield's energy
# bound) loses precision; a larger scale is no arm (1e300 overflowed to inf in the step).
TAU_MAX_LIMIT = 1e6
_FOLDS = {"max": np.max, "min": np.min, "all": np.all, "any": np.any, "sum": np.sum, "or": np.bitwise_or.reduce}
# the same folds in plain Python, over an iterable of per-arm scalars (cheaper than numpy on a few numbers)
PY_FOLDS = {"max": max, "min": min, "all": all, "any": any, "sum": sum,
            "or": lambda xs: functools.reduce(operator.or_, xs, 0)}


@dataclass(frozen=True)
class SafetyConstraint:
    """The safety constraint an env declares, for constrained-RL code (``env.unwrapped.constraint``).

    The constrained MDP of Altman (1999) as safety-gymnasium and OmniSafe state it: maximize the
    return subject to ``J_C = E[sum_t info[cost_key]_t] <= cost_budget`` over an episode.

    - ``cost_key``: the info key of the cost, a per-step indicator (1.0 or 0.0), per agent in
      the PettingZoo env and per env (the max over arms) in the Gymnasium envs.
    - ``cost_budget``: the default budget ``d`` on the episode's summed cost (per agent in the
      PettingZoo env). 0 for every env, shielded or not: the constraint is "no contact"; a
      cost ends the arm's episode, so an arm's episode cost is 0 or 1 and ``J_C`` is its
      probability of a collision; a chance constraint is a budget in (0, 1). (The Gymnasium
      envs' sum counts every step some arm is in contact, so it can exceed 1.)
    - ``margin_keys``: the info keys of the signed constraint margins, with
      ``cost == 1`` if and only if some margin is ``<= 0`` (every margin > 0: safe):
      ``clearance`` [m] (``D - r`` of the guarded terms), ``exact_clearance`` [m] (exact
      rectangle distance, with ``exact_audit``), ``joint_limit_clearance`` [rad] (a scene with
      joint limits).
    - ``shield``: the shield that enforces it (None: nothing does, the policy must);
      ``certified``: whether that shield certifies a clearance floor (``certified_floor``).
    """

    cost_key: str
    cost_budget: float
    margin_keys: tuple[str, ...]
    shield: str | None
    certified: bool


@dataclass(frozen=True)
class EnvConfig:
    """Every keyword argument of the envs, with its default (the only place defaults live).

    The env manual's "Arguments" table documents these; a test checks the two agree.
    """

    scene: str | Scene = "paper"
    base_separation: float | None = None
    limits: bool = False
    governor: str | None = None
    task: str = "paper"
    control: str = "impedance"
    shield: str | None = "apf"
    ctrl_dt: float = DEFAULT_CTRL_DT
    sim_dt: float | None = None
    integrator: str = DEFAULT_INTEGRATOR
    max_cycles: int = 1500
    render_mode: str | None = None
    target_range: float = math.pi
    tau_max: float = 10.0
    out_of_range: str = "clip"
    error_weight: float = 1.0
    effort_weight: float = 0.01
    success_bonus: float = 10.0
    collision_penalty: float = 0.0
    success_tol: float = 0.1
    success_vel_tol: float = 0.1
    arm_termination: str = "each"
    on_contact: str = "terminate"
    start_margin: float = 0.05
    goal_spread: float = 0.3
    exact_audit: bool = True
    render_overlay: bool = True
    render_width: int = 720
    render_height: int = 480
    randomize: object = None
    disturbance: object = None
    mismatch: object = None
    noise: object = None
    action_delay: int = 0
    delay_unit: str = "period"
    shield_margin: float = 0.0
    bodies: object = None
    observe_action: bool = False
    integral_gain: float = 0.0
    integral_limit: float = 1.0

    def __post_init__(self):
        def choice(name, options):
            v = getattr(self, name)
            if not any(v is o or (o is not None and isinstance(v, str) and v == o) for o in options):
                raise ValueError(f"{name} must be one of {options}, got {v!r}")

        def number(name, low=0.0, strict=True, allow_none=False):
            v = getattr(self, name)
            if v is None and allow_none:
                return
            ok = isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, bool)
            ok = ok and math.isfinite(v) and (v > low if strict else v >= low)
            if not ok:
                bound = f"> {low:g}" if strict else f">= {low:g}"
                raise ValueError(f"{name} must be a finite number {bound}, got {v!r}")

        if not (isinstance(self.scene, Scene) or (isinstance(self.scene, str) and self.scene in SCENES)):
            raise ValueError(f"scene must be a Scene or one of {tuple(SCENES)}, got {self.scene!r}")
        if self.base_separation is not None and self.scene != "paper":
            raise ValueError("base_separation applies to scene='paper' only (it sets the preset's base distance)")
        number("base_separation", allow_none=True)
        for name in ("limits", "observe_action"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"{name} must be True or False, got {getattr(self, name)!r}")
        if self.limits and isinstance(self.scene, Scene):
            raise ValueError("limits=True gives a preset scene its torque and joint limits; a Scene object carries "
                             "its own (Arm.torque_limits, Arm.joint_limits)")
        if not (isinstance(self.task, str) and self.task in TASKS):
            raise ValueError(f"task must be one of {tuple(TASKS)} (apf_envs.tasks.register_task adds one), "
                             f"got {self.task!r}")
        choice("control", CONTROL_MODES)
        choice("governor", GOVERNORS + (None,))
        if self.governor == "braking_per_arm" and self.disturbance is not None:
            raise ValueError("governor='braking_per_arm' does not take a disturbance yet (its holding brake and "
                             "disturbed stopping are not tested per arm); use governor='braking'")
        if self.governor == "braking_split" and self.disturbance is not None:
            raise ValueError("governor='braking_split' does not take a disturbance: a disturbance changes each arm's "
                             "share of the kinetic energy along the brake, which its travel bound needs constant "
                             "(apf_envs.braking, 'Split travel'); use governor='braking'")
        if self.governor is not None and not self.exact_audit:
            raise ValueError("governor='braking' reads the exact clearances: it needs exact_audit=True")
        if not (self.shield is None or (isinstance(self.shield, str) and self.shield in SHIELDS)):
            raise ValueError(f"shield must be one of {shield_names() + (None,)} "
                             f"(apf_envs.shield.register_shield adds one), got {self.shield!r}")
        choice("out_of_range", OUT_OF_RANGE)
        choice("arm_termination", ARM_TERMINATION)
        choice("on_contact", ON_CONTACT)
        choice("render_mode", RENDER_MODES + (None,))
        choice("integrator", SCHEMES)
        number("sim_dt", allow_none=True)
        for name in ("ctrl_dt", "target_range", "tau_max", "success_tol", "success_vel_tol"):
            number(name)
        if self.tau_max > TAU_MAX_LIMIT:
            raise ValueError(f"tau_max must be a finite number in (0, {TAU_MAX_LIMIT:g}] N m (TAU_MAX_LIMIT: no arm's "
                             f"joint torque is larger), got {self.tau_max!r}")
        for name in ("error_weight", "effort_weight", "success_bonus", "collision_penalty", "start_margin",
                     "goal_spread", "integral_gain"):
            number(name, strict=False)
        number("integral_limit")
        if self.integral_gain > 0 and self.control != "impedance":
            raise ValueError(f"integral_gain integrates the joint-angle error into the joint target: it needs "
                             f"control='impedance', got control={self.control!r} (a torque policy integrates itself)")
        for name in ("max_cycles", "render_width", "render_height"):
            v = getattr(self, name)
            if not (isinstance(v, (int, np.integer)) and not isinstance(v, bool) and v >= 1):
                raise ValueError(f"{name} must be an integer >= 1, got {v!r}")
        for name in ("exact_audit", "render_overlay"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"{name} must be True or False, got {getattr(self, name)!r}")
        object.__setattr__(self, "randomize", world_ranges(self.randomize))  # a dict becomes WorldRanges
        object.__setattr__(self, "disturbance", disturbance_of(self.disturbance))  # dicts become apf_envs.robust's
        object.__setattr__(self, "mismatch", mismatch_of(self.mismatch))
        object.__setattr__(self, "noise", noise_of(self.noise))
        v = self.action_delay
        if not (isinstance(v, (int, np.integer)) and not isinstance(v, bool) and v >= 0):
            raise ValueError(f"action_delay must be a whole number >= 0 of delay_unit ({DELAY_UNITS}), got {v!r}")
        choice("delay_unit", DELAY_UNITS)
        # a command delayed by the episode's length never reaches the motors (and its queue, that
        # many periods long, is memory for nothing): the delay must end inside the episode
        if self.delay_unit == "step":
            sim_dt = self.sim_dt if self.sim_dt is not None else default_sim_dt(self.integrator)
            length, unit = self.max_cycles * max(1, round(self.ctrl_dt / sim_dt)), "integrator steps"
        else:
            length, unit = self.max_cycles, "control periods"
        if v >= length:
            raise ValueError(f"action_delay must be less than the episode's length, {length} {unit} (max_cycles = "
                             f"{self.max_cycles}{' times ctrl_dt / sim_dt' if self.delay_unit == 'step' else ''}), "
                             f"or no command would ever reach the motors: accepted 0 to {length - 1}, got {v!r}")
        number("shield_margin", strict=False)
        rho = self.scene.rho if isinstance(self.scene, Scene) else SCENES[self.scene]().rho
        if self.shield_margin >= rho:
            raise ValueError(f"shield_margin must be a finite number in [0, {rho:g}) m, below the scene's avoidance "
                             f"range rho (Scene.rho, eq. (7)): a robust margin covers estimation and model errors, "
                             f"not the whole range the shield acts in; got {self.shield_margin!r}")
        filtered = isinstance(self.shield, str) and self.shield in SHIELDS and SHIELDS[self.shield].family == "filter"
        if filtered and (self.shield_margin > 0 or (self.noise is not None and self.noise.est_q > 0)
                         or (self.action_delay and self.delay_unit == "step")):
            raise ValueError(f"shield={self.shield!r} filters the torque once per control period on the exact state: "
                             "shield_margin, noise.est_q and a delay in integrator steps apply to the compiled "
                             "shields (apf, spheres)")
        object.__setattr__(self, "bodies", bodies_of(self.bodies))  # dicts become apf_envs.moving.MovingBody
        if self.bodies:
            if self.randomize is not None:
                raise ValueError("bodies (moving bodies) do not take randomize yet: a drawn world moves every "
                                 "obstacle, the bodies' starts too; use randomize=None")
            if filtered:
                raise ValueError(f"shield={self.shield!r} filters the torque on a model with static obstacles: it "
                                 "cannot see a moving body (bodies); use shield='apf' with governor='braking'")
            if self.governor == "braking_per_arm":
                raise ValueError("governor='braking_per_arm' does not take moving bodies (bodies) yet: a body's travel "
                                 "is charged over the one brake's time to rest; use governor='braking' or "
                                 "'braking_split'")
            if self.governor is None:  # (the governor needs the torque limits: limits=True or a Scene's own)
                names = [b.name for b in self.bodies]
                raise ValueError(f"bodies {names}: shield={self.shield!r} alone cannot certify a moving body (its "
                                 "energy argument needs static bodies, and nothing keeps a body off an arm it walks "
                                 "into; apf_envs.moving); use governor='braking' (or 'braking_split') with "
                                 "limits=True, whose certificate covers any motion within the bodies' speed bounds")
        if self.randomize is not None and self.task == "paper":
            raise ValueError("randomize draws a new world per episode: it applies to tasks that draw their starts "
                             "(task='random' or 'crossing'), not to task='paper' (the scene's fixed start)")


def make_config(**kwargs) -> EnvConfig:
    """An ``EnvConfig`` from env keyword arguments; an unknown name is a TypeError listing the
    accepted ones (a typo must not silently fall back to a default)."""
    names = [f.name for f in dataclasses.fields(EnvConfig)]
    unknown = sorted(set(kwargs) - set(names))
    if unknown:
        raise TypeError(f"unknown keyword argument(s) {unknown}; accepted: {names}")
    return EnvConfig(**kwargs)


def _resolve_scene(config: EnvConfig) -> Scene:
    if isinstance(config.scene, Scene):
        scene = config.scene
    elif config.base_separation is not None:
        scene = SCENES[config.scene](base_separation=config.base_separation, limits=config.limits)
    else:
        scene = SCENES[config.scene](limits=config.limits)
    scene = with_bodies(scene, config.bodies)  # each moving body a disc obstacle at its start
    if config.control == "impedance" and (scene.stiffness is None or scene.damping is None):
        raise ValueError("control='impedance' needs a scene with stiffness and damping gains "
                         "(Scene(stiffness=..., damping=...)); or use control='torque'")
    return scene


class ArmsCore:
    """N envs of one scene under one shield, stepped one control period at a time, every arm.

    Actions are normalized, (N, nq) in [-1, 1] (every arm's joints concatenated): in
    impedance mode the joint target is ``goal + target_range * a`` [rad] (a = 0 is the
    paper's PD law), in torque mode the policy torque is ``tau_max * a`` [N m]. An arm whose
    episode has ended is driven by the hold action a = 0 until every arm of its env is done.
    Per-env, per-arm results are arrays with a leading (N, n_arms); ``arm_infos`` turns one
    env's into dicts. The task object ``self.task`` (``apf_envs.tasks``, built from
    ``config.task``) draws starts and goals and computes success and rewards.
    """

    def __init__(self, config: EnvConfig, num_envs: int = 1):
        self.config = config
        self.scene = _resolve_scene(config)
        scene = self.scene
        self.task = make_task(config.task, scene, config)  # refuses a scene the task cannot use
        # a filter shield (``family == "filter"``: the CBF-QP) acts on the policy's torque once per
        # control period; the simulator then runs without a compiled shield
        self.filter = None
        if isinstance(config.shield, str) and SHIELDS[config.shield].family == "filter":
            if config.control != "torque":
                raise ValueError(f"shield={config.shield!r} filters the motor torque once per control period: it needs "
                                 f"control='torque' (the impedance law runs at the integrator rate, where no QP runs)")
            self.filter = make_shield(scene, config.shield)
        self.sim = VecSimulator(scene, shield=None if self.filter is not None else config.shield,
                                control=config.control, ctrl_dt=config.ctrl_dt, sim_dt=config.sim_dt,
                                num_envs=num_envs, scheme=config.integrator, margin=config.shield_margin,
                                fault="brake")  # an admissible action never raises
        self.num_envs = N = self.sim.num_envs
        # the plant the controller does not know exactly (apf_envs.robust); None: every option off
        self.plant = None
        noise = config.noise
        if (config.disturbance, config.mismatch, noise) != (None, None, None) or config.action_delay:
            self.plant = Plant(scene.nq, N, self.sim.ctrl_dt, self.sim.substeps, config.disturbance, config.mismatch,
                               noise, config.action_delay, config.delay_unit)
            self.sim.enable_effects(plant=config.mismatch is not None, disturbed=config.disturbance is not None,
                                    estimated=noise is not None and noise.est_q > 0)
            self._obs_noise = np.zeros((N, 2 * scene.nq))
            self._ext_peak = np.zeros(N)
        # the moving bodies (apf_envs.moving): one driver for every env; None without
        self.bodies = BodyDriver(config.bodies, scene, N, self.sim.ctrl_dt) if config.bodies else None
        self._body_speed = np.zeros(N)  # the last period's largest body speed [m/s]
        self._body_over = np.zeros(N, dtype=bool)  # whether a body exceeded its declared speed bound in it
        self._last_action = np.zeros((N, scene.nq))  # every arm's last normalized action (observe_action)
        self._integral = np.zeros((N, scene.nq))  # integral action's joint-target offset [rad] (integral_gain)
        self._blend = np.ones(N)  # the braking governor's last blend factor per env (1: the policy's period)
        self.max_cycles = config.max_cycles
        self.n_arms = len(scene.arms)
        self.agents = tuple(f"arm_{i}" for i in range(self.n_arms))
        self._slices = scene.arm_slices
        self._arm_starts = np.asarray([sl.start for sl in self._slices])
        self._joint_limits = scene.joint_limit_vectors()
        self.governor = None
        if config.governor is not None:
            # the brake overcomes the disturbance's declared bound, or the governor refuses it (apf_envs.braking)
            self._brake_bound = 0.0 if config.disturbance is None else config.disturbance.bound
            try:
                self.governor = self._make_governor(scene)  # refuses a scene without torque limits
            except ValueError as e:
                if config.disturbance is None:
                    raise
                raise ValueError(f"governor={config.governor!r} cannot certify a disturbance of bound "
                                 f"{config.disturbance.bound:.6g} N m: {e}") from None
            self._governors = [self.governor] * N
            self._regovern()
        self._audit = APFShield(scene)  # eq. (10) of the scene pairs (sampling, names), whatever shield acts
        # per env: (its eq. (10) audit, the acting shield's numpy form) in its own world (the
        # world's scene itself is sim.scenes[env]), for sampling starts and the exact audit
        self._audits = [(self._audit, self.filter or self.sim.shield)] * self.num_envs
        pairs = scene.pairs()
        owner = np.concatenate([scene.link_owner(), np.full(len(scene.obstacles), -1)])
        self._pairs = pairs
        self._sizes = scene.body_sizes()
        # the guarded pairs with a moving body (Scene.moving)
        self._moving_pairs = np.isin(pairs[:, 1], scene.n_links + np.asarray(scene.moving, dtype=np.int64))
        self._pair_mask = np.array([(owner[pairs[:, 0]] == i) | (owner[pairs[:, 1]] == i)
                                    for i in range(self.n_arms)]).reshape(self.n_arms, len(pairs))
        shield = self.sim.shield
        # the certified floor (DESIGN.md 3) is eq. (7)'s with the acting shield's rho (the one its
        # compiled evaluation runs with), reported only for a shield that ``certifies``
        self._certified = shield is not None and bool(shield.certifies)
        # the theorem the certificate states (apf_envs.certificate): "braking" under the governor,
        # "energy" under a shield that certifies, None (nothing certified) otherwise
        self._theorem = "braking" if self.governor is not None else "energy" if self._certified else None
        # premises fixed by the scene: a mounted first link that its joint-0 limits do not keep off
        # its mount is an unguarded pair (the governor refuses such a scene)
        self._static_premises = np.where(cert.mount_guard(scene) > 0, 0, cert.GUARDED).astype(np.int64)
        self._rho = float(shield.kernel_data()["rho"]) if shield is not None else float(scene.rho)
        terms = shield.pair_bodies if shield is not None else pairs
        self._term_names = shield.pair_name if shield is not None else scene.pair_name
        # names of the terms, indexed by info["closest_pair_index"] (-1: no term)
        self.pair_names = tuple(self._term_names(k) for k in range(len(terms)))
        # what kernel.arm_report covers: the acting shield's terms, and every pair that can
        # physically meet (the guarded ones and each first link with its mount)
        self._audit_pairs = kernel.audit_of(scene, terms, config.exact_audit, self._certified, self._rho)
        # Bodies each arm can meet: the other side of its pairs, its own links excluded.
        self._others = []
        for i in range(self.n_arms):
            mine = pairs[self._pair_mask[i]]
            other = np.where(owner[mine[:, 0]] == i, mine[:, 1], mine[:, 0])
            self._others.append(np.unique(other[owner[other] != i]))
        # not guarded, but a sampled start must not overlap them: each first link and its mount
        self._mount_pairs = self._audit_pairs.pairs[len(pairs):]
        self._mount_trim = self._audit_pairs.trim[len(pairs):]
        self._build_spaces()
        self._armwise_plan = None  # sampling.ArmwisePlan of the last world sampled arm by arm
        self._reward_checked = False  # the task's reward checked once, at the first reset (_check_reward)
        margins = ("clearance",) + (("exact_clearance",) if config.exact_audit else ()) + (
            ("joint_limit_clearance",) if self.sim._model.jointed else ())
        self.constraint = SafetyConstraint(cost_key="cost", cost_budget=0.0, margin_keys=margins,
                                           shield=config.shield, certified=self._certified)
        self.task.check(self)  # the paper task: refuse an unsafe start or goal
        if config.randomize is not None:
            self._check_worlds()  # refuse ranges that can draw a world with no start
        self.goal = np.zeros((N, scene.nq))
        self.done = np.ones((N, self.n_arms), dtype=bool)
        self.cycles = np.zeros(N, dtype=np.int64)
        self.V_bar = np.zeros(N)
        self._started = np.zeros(N, dtype=bool)
        self._feat = None
        self._body_arm_cache = None

    # -- spaces ---------------------------------------------------------------
    def _position_bound(self, i: int) -> float:
        """A bound on |x|, |y| of every body centre relative to arm i's base [m]."""
        base = np.asarray(self.scene.arms[i].base)
        reach = [np.linalg.norm(np.asarray(a.base) - base) + sum(a.lengths) for a in self.scene.arms]
        far = [np.linalg.norm(np.asarray(o.center) - base) for o in self.scene.obstacles]
        shift = self.config.randomize.centre_shift() if self.config.randomize is not None else 0.0
        return float(max(reach + far)) + 1.0 + shift

    def _build_spaces(self):
        """Spaces, layouts and the compiled fill's programs, all from ``envs.observation``."""
        self.observation_spaces, self.action_spaces, self._layouts, progs = {}, {}, [], []
        # the task's observation extras (apf_envs.tasks): appended to every arm's observation, and per arm to the
        # state's end; the compiled fill writes the rest
        extras = tuple(getattr(self.task, "observation_extras", ()))
        self._task_extras = sum(size for _, size, _, _ in extras)
        if self.bodies is not None:  # every moving body's velocity over the last period, to every arm
            extras += tuple((f"body_velocity[{b.name}]", 2, -b.speed_bound, b.speed_bound) for b in self.bodies.bodies)
        if self.config.observe_action:  # every arm's last action, to every arm (memory for integral action)
            extras += (("last_action", self.scene.nq, -1.0, 1.0),)
        if self.config.integral_gain > 0:  # the controller's integral offsets / integral_limit, to every arm
            extras += (("integral", self.scene.nq, -1.0, 1.0),)
        self._extras = extras
        x_lo = np.concatenate([np.full(size, low, float) for _, size, low, _ in extras] + [np.zeros(0)])
        x_hi = np.concatenate([np.full(size, high, float) for _, size, _, high in extras] + [np.zeros(0)])
        self._extras_bounds = x_lo.astype(np.float32), x_hi.astype(np.float32)
        for i, (agent, arm) in enumerate(zip(self.agents, self.scene.arms)):
            rows, high, layout = arm_program(self, i)
            self.observation_spaces[agent] = spaces.Box(np.concatenate([-high, x_lo]).astype(np.float32),
                                                        np.concatenate([high, x_hi]).astype(np.float32),
                                                        dtype=np.float32)
            self.action_spaces[agent] = spaces.Box(-1.0, 1.0, shape=(arm.dof,), dtype=np.float32)
            self._layouts.append(layout + [(name, size) for name, size, _, _ in extras])
            progs.append(rows)
        rows, high, self._state_layout = state_program(self)
        self._state_base = len(rows)
        n = self.n_arms
        self.state_space = spaces.Box(np.concatenate([-high, np.tile(x_lo, n)]).astype(np.float32),
                                      np.concatenate([high, np.tile(x_hi, n)]).astype(np.float32), dtype=np.float32)
        self._state_layout += [(f"arm_{i}.{name}", size) for i in range(n) for name, size, _, _ in extras]
        self._base_ptr = np.cumsum([0] + [len(p) for p in progs])  # the compiled fill's per-arm slices
        self._obs_ptr = np.cumsum([0] + [len(p) + len(x_lo) for p in progs])
        self._obs_index = kernel.ObsIndex(np.concatenate(progs), rows, DQ_OBS_MAX, ERR_OBS_MAX)
        self._observe_kernel, self._audit_kernel = kernel.bind("observe"), kernel.bind("arm_report")
        self._build_body_spaces()

    def _build_body_spaces(self) -> None:
        """The agent bodies' (``motion="agent"``, ``apf_envs.moving``) names, spaces and observation layout:
        its position and velocity, every link's centre relative to it, and each arm's exact distance to it."""
        self.body_agents = () if self.bodies is None else tuple(self.bodies.bodies[k].name for k in self.bodies.agents)
        self.body_observation_spaces, self.body_action_spaces = {}, {}
        if not self.body_agents:
            return
        scene = self.scene
        far = [np.abs(np.asarray(a.base)) + sum(a.lengths) for a in scene.arms]
        far += [np.abs(self.bodies.lo).max(axis=0), np.abs(self.bodies.hi).max(axis=0)]
        reach = float(np.max(far)) + 1.0  # every centre and body lies within this of the origin, in x and y [m]
        self._body_reach = reach
        n, na = scene.n_links, self.n_arms
        self.body_layout = [("position", 2), ("velocity", 2), ("links", 2 * n), ("arm_distance", na)]
        for k in self.bodies.agents:
            v = float(self.bodies.bound[k])
            high = np.concatenate([np.full(2, reach), np.full(2, v), np.full(2 * n, 2 * reach), np.full(na, 4 * reach)])
            low = np.concatenate([-high[:2 + 2 + 2 * n], np.full(na, -1.0)])
            self.body_observation_spaces[self.bodies.bodies[k].name] = spaces.Box(
                low.astype(np.float32), high.astype(np.float32), dtype=np.float32)
            self.body_action_spaces[self.bodies.bodies[k].name] = spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32)

    def observe_body(self, j: int) -> np.ndarray:
        """Agent body j's observations (N, 4 + 2 n_links + n_arms) float32 (``body_layout``): its position [m]
        and velocity over the last period [m/s], every link centre relative to it [m], and each arm's smallest
        exact distance to it [m] (clipped to [-1, its bound])."""
        k = self.bodies.agents[j]
        p, v = self.bodies.p[:, k], self.bodies.v[:, k]
        centers = np.concatenate([forward_kinematics(arm, self.sim.q[:, sl]).centers
                                  for arm, sl in zip(self.scene.arms, self._slices)], axis=1)
        dist = np.minimum(np.maximum(self._body_arm_distance()[:, :, k], -1.0), 4 * self._body_reach)
        out = np.concatenate([p, v, (centers - p[:, None]).reshape(self.num_envs, -1), dist], axis=1)
        return out.astype(np.float32)

    def _body_arm_distance(self, distances=None) -> np.ndarray:
        """(N, n_arms, n_bodies) each arm's smallest exact distance to each moving body [m] (inf: none it can
        meet), at the current states, from ``distances`` (``_pair_distances``; computed when None), cached
        until the state moves."""
        if distances is not None or getattr(self, "_body_arm_cache", None) is None:
            d = self._pair_distances() if distances is None else distances
            pairs, moving = self._pairs, np.asarray(self.scene.moving) + self.scene.n_links
            out = np.full((self.num_envs, self.n_arms, len(moving)), np.inf)
            for i in range(self.n_arms):
                for k, o in enumerate(moving):
                    mine = self._pair_mask[i] & (pairs[:, 1] == o)
                    if mine.any():
                        out[:, i, k] = d[:, mine].min(axis=1)
            self._body_arm_cache = out
        return self._body_arm_cache

    def body_rewards(self, info) -> np.ndarray:
        """(N, n_agent_bodies) the agent bodies' rewards of a step, from the task (``Task.body_reward``;
        0 by default)."""
        r = np.asarray(self.task.body_reward(self, info), dtype=float)
        if r.shape != (self.num_envs, len(self.body_agents)):
            raise ValueError(f"task {self.config.task!r}: body_reward must return shape "
                             f"{(self.num_envs, len(self.body_agents))}, got {r.shape}")
        return r

    def observation_layout(self, i: int) -> list[tuple[str, int]]:
        """(name, length) blocks of arm i's observation, in order (``envs.observation``)."""
        return list(self._layouts[i])

    def state_layout(self) -> list[tuple[str, int]]:
        """(name, length) blocks of the global state, in order: each arm's own blocks (named
        ``arm_<i>.<block>``), then every scene pair's clearance (``envs.observation``)."""
        return list(self._state_layout)

    def pair_name(self, index) -> str:
        """The name of term ``index`` of ``pair_names`` (``info["closest_pair_index"]``); ``""``
        for -1 (an arm with no term)."""
        if not (isinstance(index, (int, np.integer)) and not isinstance(index, bool)
                and -1 <= index < len(self.pair_names)):
            raise ValueError(f"a pair index must be an integer in [-1, {len(self.pair_names)}) "
                             f"(info['closest_pair_index']), got {index!r}")
        return self.pair_names[index] if index >= 0 else ""

    # -- reset ----------------------------------------------------------------
    def _exact(self, q, pairs, trim=None, env: int = 0) -> np.ndarray:
        """Exact signed distance (rectangles; a circular obstacle as a disc) of body pairs at
        configurations q (..., nq) in env ``env``'s world; trim: see ``safety.pair_distance``."""
        world, audit = self.sim.scenes[env], self._audits[env][0]
        centers, angles = audit.body_poses(audit.kinematics(q))
        if self.bodies is not None:  # the moving bodies where they are now
            centers = centers.copy()
            centers[..., self.scene.n_links:, :] = self.sim._world.obs[env, :, kernel.O_X:kernel.O_Y + 1]
        return pair_distance(centers, angles, world.body_sizes(), pairs, trim, shapes=world.body_shapes())

    def _admissible(self, q, env: int = 0) -> np.ndarray:
        """(...,) whether configurations q (..., nq) keep every guarded term at D - r >=
        start_margin (+ shield_margin) and every mounted first link off its mount, in env ``env``'s world."""
        audit, shield = self._audits[env]
        kins = audit.kinematics(q)
        # with a robust margin the shield's terms are at r + shield_margin (kernel.Model.margin)
        margin = self.config.start_margin + (self.config.shield_margin if shield is not None else 0.0)
        ok = np.all(audit.clearance(kins)[0] >= margin, axis=-1)
        if shield is not None and shield.family != "apf":  # "apf": the terms are the audit's
            ok &= np.all(shield.evaluate(kins).gap >= margin, axis=-1)
        if len(self._mount_pairs):
            ok &= np.all(self._exact(q, self._mount_pairs, self._mount_trim, env) > 0, axis=-1)
        return ok

    def world_scene(self, env: int = 0) -> Scene:
        """The scene of env ``env``'s current world (the nominal scene unless ``randomize``), its moving
        bodies where they are now."""
        world = self.sim.scenes[env]
        if self.bodies is None:
            return world
        xy = self.sim._world.obs[env, :, kernel.O_X:kernel.O_Y + 1]
        return dataclasses.replace(world, obstacles=tuple(
            dataclasses.replace(o, center=tuple(xy[k])) if o.moving else o for k, o in enumerate(world.obstacles)))

    def _draw_worlds(self, rngs, idx) -> None:
        """A new world for each env in idx from its generator (``randomize``), before its
        start and goal are drawn."""
        ranges = self.config.randomize
        for b in idx:
            self._set_world(int(b), ranges.draw(self.scene, rngs[b]))
        if self.governor is not None and len(idx):
            self._regovern()

    def _set_world(self, b: int, world: Scene) -> None:
        """Put env b in ``world`` (the simulator, the audit, the shield and the governor)."""
        self.sim.set_world(b, world)
        self._audits[b] = (APFShield(world), make_shield(world, self.config.shield))
        if self.governor is not None:  # its constants depend on the world's masses
            self._governors[b] = self._make_governor(world)

    def _regovern(self) -> None:
        """All envs' governor constants (``BrakingGovernor.batch`` of their worlds') into
        ``_governing`` and into the simulator's compiled blend (``VecSimulator.govern``)."""
        self._governing = BrakingGovernor.batch(self._governors)
        self.sim.govern(self._governing.kernel_row())

    def _make_governor(self, world: Scene) -> BrakingGovernor:
        return BrakingGovernor(world, self.sim.sim_dt, disturbance_bound=self._brake_bound, pose_age=self.sim.ctrl_dt,
                               per_arm=self.config.governor == "braking_per_arm",
                               split=self.config.governor == "braking_split")

    def _check_worlds(self) -> None:
        """Refuse ``randomize`` ranges that can draw a world in which no start and goal can be
        drawn, or which the scene or the governor refuses: the task's reset is tried (from a
        fixed generator) in env 0 in the nominal world and in every corner world of the ranges
        (``WorldRanges.corners``: each range, then all together, with every draw at its low end,
        its high end or alternating). Env 0 is put back in the nominal world afterwards."""
        ranges = self.config.randomize
        saved = (self._audits[0], self._governors[0] if self.governor is not None else None)
        try:
            for label, key, make in ranges.corners(self.scene):
                what = (f"randomize = {ranges}" if key in (None, "*") else f"randomize.{key} = {getattr(ranges, key)}")
                try:
                    self._set_world(0, make())
                except ValueError as err:
                    raise ValueError(f"{what} can draw a world that is refused ({label}): {err}; narrow the "
                                     "range") from None
                try:
                    self.task.reset(self, [np.random.default_rng(0)], np.array([0]))
                except NoAdmissibleStart:
                    if key is None:  # the scene itself
                        raise
                    raise ValueError(f"{what} can draw a world with no admissible start ({label}; start_margin "
                                     f"= {self.config.start_margin} m): narrow the range") from None
        finally:
            self.sim.set_world(0, self.scene)
            self._audits[0] = saved[0]
            if self.governor is not None:
                self._governors[0] = saved[1]

    def _draw_episodes(self, rngs, idx) -> tuple[np.ndarray, np.ndarray]:
        """(start, goal) of envs idx from the task (``Task.reset``), after their worlds
        (``randomize``). A drawn world in which the task finds no admissible start
        (``NoAdmissibleStart``) is drawn again, up to ``_WORLD_TRIES`` times, then the env falls
        back to the nominal world (which ``_check_worlds`` tried at construction), with a
        warning: an autoreset never raises for ranges the env accepted. Then every env is drawn
        alone from its generator's state before the first world, so that its episode is the one
        it draws alone (a vector env's envs as single envs)."""
        if self.config.randomize is None:
            return self.task.reset(self, rngs, idx)
        states = [copy.deepcopy(rngs[b].bit_generator.state) for b in idx]
        self._draw_worlds(rngs, idx)
        try:
            return self.task.reset(self, rngs, idx)
        except NoAdmissibleStart:
            pass
        alone = len(idx) == 1  # the one env's first world was drawn and failed alone: go on from there
        if not alone:
            for b, state in zip(idx, states):
                rngs[b].bit_generator.state = state
        nq = self.scene.nq
        start, goal = np.zeros((len(idx), nq)), np.zeros((len(idx), nq))
        for k, b in enumerate(idx):
            one = np.array([b])
            for _ in range(_WORLD_TRIES - 1 if alone else _WORLD_TRIES):
                self._draw_worlds(rngs, one)
                try:
                    s, g = self.task.reset(self, rngs, one)
                    break
                except NoAdmissibleStart:
                    continue
            else:
                gymnasium.logger.warn(f"env {b}: {_WORLD_TRIES} worlds drawn from randomize = {self.config.randomize} "
                                      "had no admissible start; this episode runs in the nominal world")
                self._set_world(int(b), self.scene)
                if self.governor is not None:
                    self._regovern()
                s, g = self.task.reset(self, rngs, one)
            start[k], goal[k] = np.asarray(s)[0], np.asarray(g)[0]
        return start, goal

    def check_start(self, q0, goal):
        """Refuse a task whose start (or goal) is unsafe, naming the pair."""
        for what, q in (("initial", q0), ("goal", goal)):
            gap = self._audit.clearance(self._audit.kinematics(q))[0]
            if gap.size and not np.min(gap) > 0:
                k = int(np.argmin(gap))
                raise ValueError(f"the {what} configuration is unsafe: pair {self.scene.pair_name(k)} has "
                                 f"D - r = {gap[k]:.6g} m (eq. (10)); it must be > 0 for every pair")
        margin, shield = self.config.shield_margin, self.sim.shield
        if margin > 0 and shield is not None:  # the shield keeps its terms at D - r > shield_margin
            least = []
            for what, q in (("initial", q0), ("goal", goal)):
                gap = np.asarray(shield.evaluate(shield.kinematics(q)).gap)
                least.append((float(np.min(gap)), what, int(np.argmin(gap))) if gap.size else (math.inf, what, -1))
            floor, what, k = min(least)
            if not floor > margin:
                raise ValueError(f"shield_margin = {margin:g} m leaves the {what} configuration unsafe: the shield's "
                                 f"term {shield.pair_name(k)} starts at D - r = {floor:.6g} m, within the margin; "
                                 f"shield_margin must be in [0, {floor:.6g}) m for this scene's start and goal")
        self.sim.reset(q0)  # raises ValueError naming the pair if a term of the acting shield has D - r <= 0

    def mirror(self, q) -> np.ndarray:
        """Each arm's configuration reflected about the vertical through its base, (..., nq):
        q_1 -> pi - q_1, q_k -> -q_k (k > 1); the paper preset's start is its goal's mirror."""
        out = -np.asarray(q, dtype=float)
        out[..., self._arm_starts] += math.pi
        return out

    def sample_admissible(self, rngs, envs, centre=None) -> np.ndarray:
        """An admissible configuration per env in ``envs``, each from its own generator: up to
        ``_SAMPLE_TRIES`` batches of ``_SAMPLE_BATCH`` draws, uniform in [-pi, pi] (``centre``
        None) or in ``centre[j] +- goal_spread`` per joint (``centre``: (len(envs), nq)), cut to
        the joint limits (a uniform draw: less ``Scene.rho_joint``, the joint terms' range), the first
        admissible one kept (the envs' batches are checked together, in chunks). A uniform draw in a scene of more than
        ``sampling.UNIFORM_MAX_ARMS`` arms (``arms8x6``, where no uniform draw of every joint is
        admissible) places the arms one by one instead (``apf_envs.sampling.armwise``). Raises
        ``sampling.NoAdmissibleStart`` (a ``RuntimeError``) naming what to change when the budget
        runs out."""
        nq = self.scene.nq
        if centre is None:
            low, high = np.full((len(envs), 1, nq), -math.pi), np.full((len(envs), 1, nq), math.pi)
        else:
            spread = self.config.goal_spread
            low, high = centre[:, None] - spread, centre[:, None] + spread
        # within the joint limits (-inf, inf where a joint is free) and inside the governor's safe set at rest
        # (its joint_margin); a uniform draw also outside every joint-limit term's range (a random-task start a
        # hair inside a limit's barrier, 0.4 mrad from the limit in a randomized world, sent the period into
        # the fallback on every step: issue 23's audit benchmark). Draws around a centre (the crossing task's,
        # far from the limits) are cut to the limits as before.
        room = 0.0 if self.governor is None else self.governor.joint_margin
        if centre is None:
            room = max(room, self.scene.rho_joint)
        lo, hi = self._joint_limits
        low, high = np.maximum(low, lo + room), np.minimum(high, hi - room)
        if centre is None and self.n_arms > sampling.UNIFORM_MAX_ARMS:  # arms8x6: uniform draws are never clear
            return self._sample_armwise(rngs, envs, low[:, 0], high[:, 0])
        out = np.zeros((len(envs), nq))
        pending = list(range(len(envs)))
        for _ in range(_SAMPLE_TRIES):
            still = []
            for lo in range(0, len(pending), _SAMPLE_CHUNK):
                chunk = pending[lo:lo + _SAMPLE_CHUNK]
                q = np.stack([rngs[envs[j]].uniform(low[j], high[j], size=(_SAMPLE_BATCH, nq)) for j in chunk])
                # the first _SAMPLE_PREFIX draws of each batch are checked first, the rest only where none of
                # those is admissible: the same draw is kept, at a fraction of the checks where starts are easy
                ok = np.zeros((len(chunk), _SAMPLE_BATCH), dtype=bool)
                rows = np.arange(len(chunk))
                for part in (slice(0, _SAMPLE_PREFIX), slice(_SAMPLE_PREFIX, _SAMPLE_BATCH)):
                    if self.config.randomize is None:  # one world: the rows' draws checked in one call
                        sub = q[rows, part]
                        ok[rows, part] = self._admissible(sub.reshape(-1, nq)).reshape(sub.shape[:2])
                    else:
                        for row in rows:
                            ok[row, part] = self._admissible(q[row, part], int(envs[chunk[row]]))
                    rows = rows[~ok[rows].any(axis=1)]
                    if not len(rows):
                        break
                for row, j in enumerate(chunk):
                    good = np.flatnonzero(ok[row])
                    if len(good):
                        out[j] = q[row, good[0]]
                    else:
                        still.append(j)
            pending = still
            if not pending:
                return out
        raise NoAdmissibleStart(
            f"no admissible configuration in {_SAMPLE_TRIES * _SAMPLE_BATCH} uniform samples "
            f"(start_margin = {self.config.start_margin} m): {self._crowded_hint(centre is not None)}",
            [int(envs[j]) for j in pending])

    def _crowded_hint(self, crossing: bool) -> str:
        """What to change when no admissible configuration was found, naming only arguments this
        env's scene and task take."""
        c = self.config
        fixes = []
        if isinstance(c.scene, str) and c.scene == "paper":
            fixes.append("spread the bases (base_separation)")
        elif isinstance(c.scene, Scene):
            fixes.append("spread the arms' bases (Arm.base)")
        fixes.append("lower start_margin" + (" or shield_margin" if c.shield_margin > 0 else ""))
        if crossing:
            fixes.append("widen goal_spread")
        text = "the scene is too crowded; " + ", ".join(fixes[:-1]) + (" or " if len(fixes) > 1 else "") + fixes[-1]
        if c.randomize is not None:
            text += f"; or narrow the randomize ranges, which drew this world: {c.randomize}"
        return text

    # the earlier private names, kept for tasks written against them
    _sample, _check_start = sample_admissible, check_start

    def _sample_armwise(self, rngs, envs, low, high) -> np.ndarray:
        """``sample_admissible``'s uniform draw for a scene of more than ``sampling.UNIFORM_MAX_ARMS`` arms:
        each env's configuration placed arm by arm (``apf_envs.sampling.armwise``), in [low,
        high] (each (len(envs), nq))."""
        out = np.zeros((len(envs), self.scene.nq))
        failed = []
        for j, b in enumerate(envs):
            world = self.sim.scenes[b]
            plan = self._armwise_plan  # the last world's (the only one without randomize)
            if plan is None or plan.world is not world:
                plan = self._armwise_plan = sampling.ArmwisePlan(world, self._mount_pairs, self._mount_trim)
            q, _ = sampling.armwise(self, rngs[b], low[j], high[j], int(b), plan)
            if q is None:
                failed.append(int(b))
            else:
                out[j] = q
        if failed:
            raise NoAdmissibleStart(
                f"no admissible configuration in {sampling.RESTARTS} arm-by-arm draws (start_margin = "
                f"{self.config.start_margin} m): {self._crowded_hint(False)}", failed)
        return out

    def reset(self, rngs, mask=None) -> dict:
        """Start new episodes in the masked envs (default all); ``rngs``: one Generator per env
        (only the masked ones are used, by the tasks that draw). The task object gives the starts
        and goals (``Task.reset``). Returns the info arrays."""
        N, scene = self.num_envs, self.scene
        mask = np.ones(N, dtype=bool) if mask is None else np.asarray(mask, dtype=bool)
        idx = np.flatnonzero(mask)
        q0 = np.zeros((N, scene.nq))
        if self.bodies is not None:  # the bodies back at their starts, where the starts are drawn clear of them
            self.bodies.reset(rngs, idx)
            self.sim.move_bodies(self.bodies.p, mask)
            self._body_speed[idx], self._body_over[idx] = 0.0, False
        start, goal = self._draw_episodes(rngs, idx)
        for what, arr in (("start", start), ("goal", goal)):
            if np.shape(arr) != (len(idx), scene.nq) or not np.all(np.isfinite(arr)):
                raise ValueError(f"task {self.config.task!r}: reset must return finite (start, goal) arrays of "
                                 f"shape {(len(idx), scene.nq)}; the {what} has shape {np.shape(arr)}")
        q0[idx], self.goal[idx] = start, goal
        self._last_action[idx] = 0.0
        self._integral[idx] = 0.0
        if self.plant is not None:
            self.plant.reset(rngs, idx, self.command(np.zeros((N, scene.nq)))[idx])
            if self.config.mismatch is not None:
                for b in idx:
                    world = self.sim.scenes[b]
                    masses = np.concatenate([arm.masses for arm in world.arms])
                    inertias = np.concatenate([arm.inertias for arm in world.arms])
                    self.sim.set_plant(int(b), *self.plant.draw_plant(int(b), masses, inertias))
            self._noisy(mask)
            if self.sim._model.estimated:  # the estimator starts at the known start: the shield sees it exactly
                self.sim.estimate_error(np.zeros((N, scene.nq)), mask)
        self.sim.reset(q0, mask=mask)
        self.done[idx] = False
        self.cycles[idx] = 0
        # every V <= W at t = 0
        self.V_bar[idx] = self.sim.potential[idx] if self.sim.shield is not None else 0.0
        self._started[idx] = True
        self._feat = None
        self._body_arm_cache = None
        info = self._info(mask, np.zeros((N, self.n_arms), dtype=bool), None)
        if not self._reward_checked:
            self._check_reward(info)
        return info

    def _check_reward(self, info) -> None:
        """The task's ``reward`` once, on a reset's info (every key a step has; hold actions,
        nothing terminated), so that a result missing a term or of the wrong shape is refused
        before the first step rather than after its physics (``step`` checks it again)."""
        N = self.num_envs
        terms = self.task.reward(self, np.zeros((N, self.scene.nq)), dict(info), np.zeros((N, self.n_arms), bool))
        problem = reward_terms_problem(terms, (N, self.n_arms))
        if problem is not None:
            raise ValueError(f"task {self.config.task!r}: reward must return the terms {REWARD_TERMS}, each of "
                             f"shape {(N, self.n_arms)}: {problem} (checked at the first reset, before any step)")
        self._reward_checked = True

    # -- actions ----------------------------------------------------------------
    def check_arm_action(self, i: int, action, env: int | None = None) -> np.ndarray:
        """Arm i's normalized action as a float array: real numbers of shape (n_i,)."""
        n, agent = self.scene.arms[i].dof, self.agents[i]
        where = f" (env {env})" if env is not None else ""
        arr = np.asarray(action)
        if arr.dtype.kind not in "iuf":  # not bool, complex, str or object
            raise ValueError(f"action of {agent}{where} must be real numbers (a float array of shape ({n},)), "
                             f"got dtype {arr.dtype}")
        if arr.shape != (n,):
            raise ValueError(f"action of {agent}{where} must have shape ({n},), got {arr.shape}")
        return arr.astype(float)

    def check_actions(self, a: np.ndarray, live: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Validate flat normalized actions a (N, nq) of the live arms (N, n_arms): finite; then
        clip them to [-1, 1] (``out_of_range="clip"``, reported per arm) or refuse them
        (``"error"``). Returns (actions with done arms' entries 0, clipped (N, n_arms))."""
        a = np.array(a, dtype=float)
        starts = self._arm_starts
        bad = live & ~np.logical_and.reduceat(np.isfinite(a), starts, axis=1)
        outside = live & np.logical_or.reduceat(np.abs(a) > 1.0, starts, axis=1)
        for flags, what in ((bad, "be finite (no NaN or inf)"), (outside, "lie in [-1, 1] (out_of_range='error')")):
            if flags.any() and (flags is bad or self.config.out_of_range == "error"):
                b, i = (int(v[0]) for v in np.nonzero(flags))
                where = f" (env {b})" if self.num_envs > 1 else ""
                raise ValueError(f"action of {self.agents[i]}{where} must {what}, got {a[b, self._slices[i]].tolist()}")
        # np.minimum(np.maximum()): np.clip costs 10x more on these small arrays
        a = np.where(np.repeat(live, self.scene.dofs, axis=1), np.minimum(np.maximum(a, -1.0), 1.0), 0.0)
        return a, outside

    def command(self, a: np.ndarray) -> np.ndarray:
        """The simulator actions of flat normalized actions (N, nq): joint targets [rad] or torques [N m].
        With integral action (``integral_gain``) the controller's offset ``_integral`` is added to the target."""
        if self.config.control == "impedance":
            return self.goal + self.config.target_range * a + self._integral
        return self.config.tau_max * a

    def to_action(self, command, env: int = 0) -> np.ndarray:
        """The flat normalized action (nq,) that commands ``command`` in env ``env`` (the inverse of
        ``command`` without the integral offset: that is the controller's, added to every policy's target)."""
        command = np.asarray(command, dtype=float)
        if self.config.control == "impedance":
            return (command - self.goal[env]) / self.config.target_range
        return command / self.config.tau_max

    # -- step -------------------------------------------------------------------
    def step(self, a, mask=None, body_actions=None):
        """One control period of the masked envs (default all). ``a``: (N, nq) normalized
        actions (entries of done arms are ignored); ``body_actions``: (N, n_agent_bodies, 2) in [-1, 1]
        for the moving bodies an agent drives (``apf_envs.moving``; None: they stand still). Returns
        rewards, terminated, truncated (N, n_arms) (zeros / False outside the mask and for arms already
        done) and the info arrays (see ``arm_infos``). The moving bodies' poses the period runs with are
        those sampled at its start; they move on while it runs and are sampled again at its end."""
        N = self.num_envs
        mask = np.ones(N, dtype=bool) if mask is None else np.asarray(mask, dtype=bool)
        if not self._started[mask].all():
            raise RuntimeError("call reset() before step()")
        live = ~self.done & mask[:, None]
        a, clipped = self.check_actions(a, live)
        if self.config.observe_action:
            self._last_action[mask] = a[mask]
        cmd = self.command(a)
        first, split, residual = cmd, 0, None
        if self.plant is not None:
            cmd, first, split, residual = self._perturb(cmd, mask)
        filtered = self._filter(cmd, mask) if self.filter is not None else None
        if self.sim.shield is not None:
            self.V_bar = np.where(mask, np.maximum(self.V_bar, self.sim._energy_bound(cmd, residual)), self.V_bar)
            if split:  # the period's first steps hold the command before
                self.V_bar = np.where(mask, np.maximum(self.V_bar, self.sim._energy_bound(first, residual)), self.V_bar)
        before = self.sim.state_array if self.config.on_contact == "stop" else None
        want = self._body_velocities(body_actions) if self.bodies is not None else None
        if self.governor is not None:
            step, report = self._govern(cmd, mask, first, split)
        else:
            step, report = self.sim.step(cmd, mask, first=first, split=split, checked=True), None
        if want is not None:  # the bodies moved during the period: their new sample
            self.sim.move_bodies(self.bodies.advance(want, mask), mask)
            speed = np.hypot(*np.moveaxis(self.bodies.v, -1, 0))  # (N, n_bodies)
            self._body_speed = np.where(mask, speed.max(axis=1), self._body_speed)
            self._body_over = np.where(mask, np.any(speed > self.bodies.bound * (1 + 1e-9), axis=1), self._body_over)
            report = None
        self._feat = None
        self._body_arm_cache = None
        self.cycles[mask] += 1
        if self.plant is not None:
            self._noisy(mask)
        info = self._info(mask, clipped, step, filtered, report)
        if self.config.integral_gain > 0:
            self._integrate(mask, info["shield_active"])
        success, collided = info["success"], info["cost"] > 0
        if self.bodies is not None:  # a body walking into stopped arms, or into an APF envelope, ends nothing: the
            collided &= ~self._benign  # arms brake, and stay stopped until it has passed (``_passive_contacts``)
        if before is not None:  # the Safety-Gymnasium convention: the episode goes on, the cost reports the contact
            info["contact_stop"] = self._stop_at_contact(before, collided & live)
            success = info["success"] = success & ~info["contact_stop"]
            collided = np.zeros_like(collided)
        if self.config.arm_termination == "together":  # one team episode: all succeed, or any collision ends it
            terminated = np.repeat((success.all(axis=1) | collided.any(axis=1))[:, None], self.n_arms, axis=1)
        else:
            terminated = success | collided
        terminated &= live
        truncated = live & ~terminated & (self.cycles >= self.max_cycles)[:, None]
        self.done |= terminated | truncated
        terms = self.task.reward(self, a, info, terminated)
        if set(terms) != set(REWARD_TERMS) or any(np.shape(terms[k]) != (N, self.n_arms) for k in REWARD_TERMS):
            raise ValueError(f"task {self.config.task!r}: reward must return the terms {REWARD_TERMS}, each of "
                             f"shape {(N, self.n_arms)}; got {({k: np.shape(v) for k, v in terms.items()})}")
        for key in REWARD_TERMS:
            info[key] = np.asarray(terms[key], dtype=float)
        rewards = info["reward_error"] + info["reward_effort"] + info["reward_success"] + info["reward_collision"]
        return np.where(live, rewards, 0.0), terminated, truncated, info

    def _integrate(self, mask, shielded) -> None:
        """Integral action (``integral_gain`` k_i [1/s]) against a plant whose gravity the controller's
        compensation misses (``mismatch``): after each period, every joint's target offset
        z <- clip(z + k_i ctrl_dt (goal - q), -integral_limit, integral_limit), q as the policy observes it
        (with ``noise``, measured). Anti-windup: the clamp, and an arm integrates only at rest
        (``||dq_i|| < success_vel_tol``) in a period no avoidance torque acted on it (``shielded``, (N, n_arms))
        and the braking governor left to the policy (blend 1: neither blended nor braked); otherwise its
        offsets stay. At rest and unshielded, what keeps an arm off its goal is the plant, not the approach
        or a neighbour. The offset is part of the joint target the simulator receives: every shield and
        governor sees it as the command."""
        nq = self.scene.nq
        q = self.sim.q + (self._obs_noise[:, :nq] if self.plant is not None and self.config.noise is not None else 0.0)
        rest = self._arm_speed < self.config.success_vel_tol  # the audit's ||dq_i|| of this period's end (``_info``)
        run = np.repeat(mask[:, None] & (self._blend[:, None] >= 1.0) & ~shielded & rest, self.scene.dofs, axis=1)
        lim, k = self.config.integral_limit, self.config.integral_gain * self.sim.ctrl_dt
        z = np.minimum(np.maximum(self._integral + k * (self.goal - q), -lim), lim)
        self._integral = np.where(run, z, self._integral)

    def _body_velocities(self, body_actions) -> np.ndarray:
        """The moving bodies' desired velocities this period (``BodyDriver.desired``): the agents' from
        ``body_actions`` (N, n_agent_bodies, 2) in [-1, 1] (None: at rest), the pursuers' towards the
        nearest point of any link's centre line, a yielding body's (``keep_clear``) capped towards every link
        (``_link_surfaces``)."""
        drv, N = self.bodies, self.num_envs
        if body_actions is not None:
            shape = (N, len(drv.agents), 2)
            arr = np.asarray(body_actions)
            if arr.dtype.kind not in "iuf" or arr.shape != shape:
                raise ValueError(f"body_actions must be real numbers of shape {shape} (env, agent body, xy), got "
                                 f"{arr.dtype} of shape {arr.shape}")
            arr = arr.astype(float)
            bad = ~(np.abs(arr) <= 1.0)  # NaN is outside
            if bad.any():
                b, j = (int(v[0]) for v in np.nonzero(bad.any(axis=2)))
                raise ValueError(f"the action of moving body {drv.bodies[drv.agents[j]].name!r} (env {b}) must lie "
                                 f"in [-1, 1]^2, got {arr[b, j].tolist()}")
            body_actions = arr
        nearest = surfaces = None
        if any(b.motion == "pursuit" for b in drv.bodies):
            nearest = np.stack([self._nearest_link_point(drv.p[:, k]) for k in range(len(drv.bodies))], axis=1)
        if drv.yielding:
            towards, dist = self._link_surfaces(drv.p[:, drv.yielding])  # every yielding body at once
            surfaces = {k: (towards[:, j], dist[:, j]) for j, k in enumerate(drv.yielding)}
        return drv.desired(nearest, body_actions, surfaces)

    def _link_surfaces(self, xy) -> tuple[np.ndarray, np.ndarray]:
        """Every link's nearest surface point to each of the points ``xy`` (N, K, 2) [m], exactly (a link is its
        core rectangle swept by a disc of its rounding radius, ``Scene.body_radii``): (N, K, n_links, 2) the
        unit directions from each point towards it and (N, K, n_links) the distances to it [m] (negative
        inside)."""
        n = self.scene.n_links
        kin = [forward_kinematics(arm, self.sim.q[:, sl]) for arm, sl in zip(self.scene.arms, self._slices)]
        c = np.concatenate([k.centers for k in kin], axis=1)[:, None]  # (N, 1, n_links, 2)
        ang = np.concatenate([k.angles for k in kin], axis=1)[:, None]
        rad = self.scene.body_radii()[:n]
        half = self.scene.body_sizes()[:n] / 2 - rad[:, None]  # the core rectangle's half extents
        cos, sin = np.cos(ang), np.sin(ang)
        d = xy[:, :, None] - c
        local = np.stack([cos * d[..., 0] + sin * d[..., 1], -sin * d[..., 0] + cos * d[..., 1]], axis=-1)
        off = local - np.clip(local, -half, half)  # from the core's nearest point to xy, in the link's frame
        out = np.hypot(off[..., 0], off[..., 1])
        inside = out == 0  # xy inside the core: out through the nearer long side
        off[..., 1] = np.where(inside, np.where(local[..., 1] >= 0, 1.0, -1.0), off[..., 1])
        norm = np.maximum(np.hypot(off[..., 0], off[..., 1]), 1e-300)
        ux, uy = off[..., 0] / norm, off[..., 1] / norm
        towards = -np.stack([cos * ux - sin * uy, sin * ux + cos * uy], axis=-1)  # back into the world frame
        dist = np.where(inside, -(half[:, 1] - np.abs(local[..., 1])), out) - rad
        return towards, dist

    def _nearest_link_point(self, xy) -> np.ndarray:
        """(N, 2) the point of any link's centre line (joint to joint) nearest to ``xy`` (N, 2) [m]."""
        q, best, point = self.sim.q, np.full(self.num_envs, np.inf), np.zeros((self.num_envs, 2))
        for arm, sl in zip(self.scene.arms, self._slices):
            j = forward_kinematics(arm, q[:, sl]).joints  # (N, n + 1, 2)
            a, d = j[:, :-1], j[:, 1:] - j[:, :-1]
            t = np.clip(np.sum((xy[:, None] - a) * d, axis=-1) / np.maximum(np.sum(d * d, axis=-1), 1e-300), 0, 1)
            c = a + t[..., None] * d
            dist = np.hypot(*np.moveaxis(c - xy[:, None], -1, 0))
            k = np.argmin(dist, axis=1)
            closer = dist[np.arange(self.num_envs), k] < best
            best = np.where(closer, dist[np.arange(self.num_envs), k], best)
            point = np.where(closer[:, None], c[np.arange(self.num_envs), k], point)
        return point

    def _stop_at_contact(self, before, hit) -> np.ndarray:
        """``on_contact="stop"``: the arms ``hit`` (N, n_arms) whose period ended in contact (cost 1)
        are put back where they were at the period's start, at rest: the physics has no contact
        model, so an arm in contact stops at its last state known free of contact (an inelastic
        stop; the energy it had is lost). Putting an arm back can bring it into contact with an
        arm that moved, so the rule is applied again to the result until no arm is in contact:
        at most n_arms rounds, since with every arm put back the state is the period's start,
        which was free. ``before``: ``sim.state_array`` before the step. Returns the arms
        stopped, (N, n_arms) bool."""
        sim, nq = self.sim, self.scene.nq
        stopped = np.zeros_like(hit)
        while (new := hit & ~stopped).any():
            stopped |= new
            joints = np.repeat(stopped, self.scene.dofs, axis=1)
            Y = sim.state_array
            Y[:, :nq] = np.where(joints, before[:, :nq], Y[:, :nq])
            Y[:, nq:2 * nq] = np.where(joints, 0.0, Y[:, nq:2 * nq])
            envs = new.any(axis=1)
            sim.restore(Y, envs)
            out, _ = self._report(envs)
            hit = envs[:, None] & self._contact(out, self._limits(None))
        self._feat = None
        self._body_arm_cache = None
        return stopped

    def _contact(self, out, lims) -> np.ndarray:
        """(N, n_arms) bool: some declared margin (``constraint.margin_keys``) <= 0, from the audit
        ``out`` of the current states (``_report``) and their ``_limits``: what ``cost`` reports."""
        contact = out[..., kernel.CLEARANCE] <= 0
        if self.config.exact_audit:
            contact |= out[..., kernel.EXACT] <= 0
        if "joint_limit_clearance" in lims:
            contact |= lims["joint_limit_clearance"] <= 0
        return contact

    def _perturb(self, cmd, mask):
        """The options of ``apf_envs.robust`` for one control period of the masked envs: the delayed
        commands, the period's disturbance and the shield's estimate error given to the simulator.
        Returns (the command, the command of the period's first ``split`` integrator steps, split, the
        disturbance bound the certificate assumes (N,) [N m] or None)."""
        plant, sim, c = self.plant, self.sim, self.config
        now, first = plant.commands(cmd, mask)
        residual = None
        if c.disturbance is not None:
            ext = plant.external(self.cycles * sim.ctrl_dt, sim.dq, mask)
            sim.disturb(ext, mask)
            self._ext_peak = np.where(mask, np.max(np.abs(ext), axis=1), 0.0)
            residual = np.full(self.num_envs, c.disturbance.bound * math.sqrt(self.scene.nq))
        if c.noise is not None and c.noise.est_q > 0:
            sim.estimate_error(plant.gaussian(c.noise.est_q, mask, self.scene.nq), mask)
        return now, first, plant.split, residual

    def _noisy(self, mask) -> None:
        """Draw the masked envs' observation noise on (q, dq) (``noise.obs_q``, ``obs_dq``)."""
        noise, nq = self.config.noise, self.scene.nq
        if noise is None or (noise.obs_q == 0 and noise.obs_dq == 0):
            return
        self._obs_noise[mask, :nq] = self.plant.gaussian(noise.obs_q, mask, nq)[mask]
        self._obs_noise[mask, nq:] = self.plant.gaussian(noise.obs_dq, mask, nq)[mask]

    def _filter(self, cmd, mask) -> tuple[np.ndarray, np.ndarray]:
        """Filter the masked envs' policy torques ``cmd`` (N, nq) in place through the filter
        shield of each env's world: u = filter(q, dq, g(q) + cmd), held as u - g(q). Returns
        (status (N,) int64, index into ``cbf.STATUS_CODES``; change (N,) |u - u_ref| [N m])."""
        from ..cbf import STATUS_CODES

        status, change = np.zeros(self.num_envs, dtype=np.int64), np.zeros(self.num_envs)
        q, dq = self.sim.q, self.sim.dq
        for b in np.flatnonzero(mask):
            scene = self.sim.scenes[b]
            g = np.concatenate([gravity(arm, q[b, s], scene.gravity) for arm, s in zip(scene.arms, self._slices)])
            u, finfo = self._audits[b][1].filter(q[b], dq[b], g + cmd[b])
            cmd[b] = u - g
            status[b], change[b] = STATUS_CODES.index(finfo.status), finfo.change
        return status, change

    # -- observation, state, info -----------------------------------------------
    def _observations(self):
        """(per-arm observations concatenated, states), (N, .) float32, computed once per step
        by the compiled ``kernel.observe_batch``."""
        if self._feat is None:
            N = self.num_envs
            obs, state = np.empty((N, self._base_ptr[-1]), np.float32), np.empty((N, self._state_base), np.float32)
            sim = self.sim
            y = sim._y
            if self.plant is not None and self.config.noise is not None:  # what the policy sees
                y = y.copy()
                y[:, :-1] += self._obs_noise
            self._observe_kernel(np.ones(N, dtype=bool), sim._model, sim._world, self._obs_index,
                                 kernel.ObsData(y, self.goal, sim.scene_gap, obs, state))
            if self._extras:
                x = self._observe_extras()
                p = self._base_ptr
                obs = np.concatenate([part for i in range(self.n_arms) for part in (obs[:, p[i]:p[i + 1]], x[:, i])],
                                     axis=1)
                state = np.concatenate([state, x.reshape(N, -1)], axis=1)
            self._feat = obs, state
        return self._feat

    def _observe_extras(self) -> np.ndarray:
        """The observation extras (N, n_arms, E) float32: the task's, checked against their declaration,
        then the moving bodies' velocities, then (``observe_action``) every arm's last action, then
        (``integral_gain``) every arm's integral offsets over ``integral_limit``."""
        N, n = self.num_envs, self.n_arms
        parts = [self._task_observe_extras() if self._task_extras else np.zeros((N, n, 0), np.float32)]
        if self.bodies is not None:
            parts.append(np.broadcast_to(self.bodies.v.reshape(N, 1, -1), (N, n, self.bodies.v[0].size)))
        if self.config.observe_action:
            parts.append(np.broadcast_to(self._last_action[:, None], (N, n, self.scene.nq)))
        if self.config.integral_gain > 0:
            parts.append(np.broadcast_to(self._integral[:, None] / self.config.integral_limit, (N, n, self.scene.nq)))
        return np.concatenate(parts, axis=2).astype(np.float32)

    def _task_observe_extras(self) -> np.ndarray:
        """The task's observation extras (N, n_arms, E_task) float32, checked against their declaration."""
        name = self.config.task
        shape = (self.num_envs, self.n_arms, self._task_extras)
        x = np.asarray(self.task.observe_extras(self), dtype=np.float32)
        if x.shape != shape:
            raise ValueError(f"task {name!r}: observe_extras must return shape {shape} (N, n_arms, the "
                             f"observation_extras sizes), got {x.shape}")
        lo, hi = (b[:self._task_extras] for b in self._extras_bounds)
        bad = ~((x >= lo) & (x <= hi))  # NaN is outside
        if bad.any():
            k = int(np.flatnonzero(bad.any(axis=(0, 1)))[0])
            ends = np.cumsum([size for _, size, _, _ in self._extras])
            block = self._extras[int(np.searchsorted(ends, k, side="right"))]
            raise ValueError(f"task {name!r}: observe_extras gave a value outside block {block[0]!r}'s declared "
                             f"[{block[2]}, {block[3]}] (or not finite); declare bounds that hold its values")
        return x

    def observe(self, i: int) -> np.ndarray:
        """Arm i's observations, (N, obs_dim_i) float32 (see ``observation_layout``)."""
        return self._observations()[0][:, self._obs_ptr[i]:self._obs_ptr[i + 1]]

    def state(self) -> np.ndarray:
        """The global states, (N, state_dim) float32: every arm's own block, then every scene
        pair's clearance."""
        return self._observations()[1]

    def _info(self, mask, clipped, step, filtered=None, report=None) -> dict:
        """Per-env, per-arm info arrays (N, n_arms) (and (N,) for the env-wide keys), from the
        compiled audit (``kernel.arm_report``) of the current states. A reset (``step`` None)
        has the same keys, dtypes and order as a step: what only a control period produces
        (integrator counts, fallback, filter, reward terms) takes its no-period value, 0 / False
        (``step`` appends the reward terms after this). ``report``: the audit of the current
        states if the caller already has it (``_govern``)."""
        c, sim, N = self.config, self.sim, self.num_envs
        certified = self._certified
        K = kernel
        out, closest = self._report(mask) if report is None else report
        distances = self._pair_distances() if self.bodies is not None else None
        error, speed = out[..., K.ERROR], out[..., K.SPEED]
        self._arm_speed = speed  # (N, n_arms) ||dq_i||: the task's success test, and integral action's rest test
        info = {"error": error, "success": np.asarray(self.task.success(self, error, speed), bool),
                "clearance": out[..., K.CLEARANCE], "closest_pair_index": closest}
        if distances is not None:
            info["body_clearance"] = self._body_arm_distance(distances).min(axis=2)  # each arm's, to any body
        if c.exact_audit:
            info["exact_clearance"] = out[..., K.EXACT]
            info["mount_clearance"] = out[..., K.MOUNT]
        lims = self._limits(step)
        info.update(lims)
        info["cost"] = self._contact(out, lims).astype(float)
        if c.on_contact == "stop":  # (``step`` fills it)
            info["contact_stop"] = np.zeros((N, self.n_arms), dtype=bool)
        # no shield, one that certifies nothing, or no terms: nothing is certified, -inf (not NaN:
        # infos are compared with ==)
        floor = out[..., K.FLOOR]
        info["certified_floor"] = np.where(certified & (floor < np.inf), floor, -math.inf)
        # the certificate (apf_envs.certificate): the failed premises of the theorem that applies
        failed = np.broadcast_to(self._static_premises, (N, self.n_arms)).copy()
        saturated = lims["torque_saturated"].any(axis=1, keepdims=True) if "torque_saturated" in lims else False
        if self.governor is not None:
            # the braking certificate (apf_envs.braking): the state is in the safe set, and a braked
            # period's brake was never clipped; the policy's own periods may saturate
            stepped = step is not None
            # the bodies' poses were sampled at the period's end: their age is 0
            margins = self._braking_margins(out, age=0.0, distances=distances)
            braked = self._braked if stepped else np.zeros(N, dtype=bool)
            demand = self._brake_demand if stepped else np.zeros(N)
            info["braking_margin"], info["joint_braking_margin"] = margins[0], margins[1]
            if self.bodies is not None:
                info["body_braking_margin"] = margins[2]
            failed |= np.where(self._in_braking_set(margins), 0, cert.IN_SET)
            # the brake's torque within the limits: the whole braked period's, and the blend's brake part
            failed |= np.where((braked[:, None] & saturated) | (demand[:, None] > 1.0), cert.TORQUE, 0)
        else:  # the energy certificate: every term at or above its floor, every torque delivered
            failed |= np.where(out[..., K.HOLDS] > 0.5, 0, cert.IN_SET)
            failed |= np.where(saturated, cert.TORQUE, 0)
        if self.plant is not None:
            failed |= self._plant_info(info, step)
        if step is not None and self.governor is None:  # (the blend's theorem does not need the guard)
            failed |= np.where(step.unguarded[:, None], cert.PERIOD, 0)
        contact = (out[..., K.EXACT] <= 0) if c.exact_audit else (out[..., K.CLEARANCE] <= 0)
        if "joint_limit_clearance" in lims:
            contact = contact | (lims["joint_limit_clearance"] <= 0)
        if self.bodies is not None:  # a body that walked into arms at rest: reported, not the theorem's failure
            info["passive_contact"] = self._passive_contacts(distances, info["body_clearance"], out, lims)
            info["body_speed"] = self._body_speed.copy() if step is not None else np.zeros(N)
            failed |= np.where(self._body_over[:, None], cert.BODIES, 0)
            contact &= ~info["passive_contact"]
        failed |= np.where(contact, cert.AUDIT, 0)
        info["certificate"] = cert.certificate_codes(self._theorem is not None, failed)
        info["certificate_premises"] = failed
        info["certificate_holds"] = info["certificate"] == cert.CERTIFIED
        peak = step.peak_shield_torque if step is not None else out[..., K.SHIELD_TORQUE]
        info["shield_torque"] = peak
        info["shield_active"] = peak > 0
        info["action_clipped"] = clipped
        if step is not None:
            info["integrator_steps"] = step.steps
            info["rejected_steps"] = step.rejected
            info["fallback"] = step.fallback
            if self.governor is not None:
                info["braked"] = self._braked
                info["governor_blend"] = self._blend
            if self.sim._can_collide:
                info["unguarded"] = step.unguarded
        else:  # a reset: no period ran
            info["integrator_steps"] = np.zeros(N, dtype=np.int64)
            info["rejected_steps"] = np.zeros(N, dtype=np.int64)
            info["fallback"] = np.zeros(N, dtype=bool)
            if self.governor is not None:
                info["braked"] = np.zeros(N, dtype=bool)
                info["governor_blend"] = np.ones(N)
            if self.sim._can_collide:
                info["unguarded"] = np.zeros(N, dtype=bool)
        info["t"] = sim.t
        if self.filter is not None:  # a reset: status 0 ("ok"), nothing filtered
            status, change = filtered if filtered is not None else (np.zeros(N, dtype=np.int64), np.zeros(N))
            info["filter_status"], info["filter_change"] = status, change
        if step is None:
            for key in REWARD_TERMS:
                info[key] = np.zeros((N, self.n_arms))
        return info

    def _passive_contacts(self, distances, body, out, lims) -> np.ndarray:
        """(N, n_arms) the arms in contact (an exact distance <= 0) with a moving body only, while every arm
        of the env is at rest: a body that walked into stopped arms, ISO/TS 15066's permitted contact.
        ``distances``: ``_pair_distances``; ``body``: ``info["body_clearance"]``. Also sets ``_benign``, the
        arms whose ``cost`` ends no episode (``step``): every contact or APF envelope entry of the arm (eq.
        (10)'s D - r <= 0) is a body's, and the arms are at rest or the body is only in the envelope (the
        braking theorem keeps the true distance while the arms move; the envelope is the shield's buffer)."""
        gap = self.sim.scene_gap  # eq. (10)'s D - r of every scene pair
        static, static_gap, near = (np.full((self.num_envs, self.n_arms), np.inf) for _ in range(3))
        for i in range(self.n_arms):
            mine, theirs = self._pair_mask[i] & ~self._moving_pairs, self._pair_mask[i] & self._moving_pairs
            if mine.any():
                static[:, i], static_gap[:, i] = distances[:, mine].min(axis=1), gap[:, mine].min(axis=1)
            if theirs.any():
                near[:, i] = gap[:, theirs].min(axis=1)
        clear = (static > 0) & ~(out[..., kernel.MOUNT] <= 0)
        if "joint_limit_clearance" in lims:
            clear &= lims["joint_limit_clearance"] > 0
        rest = self._at_rest()[:, None]
        self._benign = clear & (static_gap > 0) & ((body <= 0) | (near <= 0)) & (rest | (body > 0))
        return rest & (body <= 0) & clear

    def _plant_info(self, info, step) -> np.ndarray:
        """The certificate's premises under ``apf_envs.robust``'s options: a disturbance within the
        bound the certificate assumes (``disturbance_torque``: the period's largest |d_j| [N m], an
        env key), and a controller that knows the plant and its state (no mismatch, no estimation
        noise). Returns the failed premises (N, 1) (``certificate.DISTURBANCE``, ``MODEL``)."""
        c, N = self.config, self.num_envs
        failed = np.zeros((N, 1), dtype=np.int64)
        if c.disturbance is not None:
            peak = self._ext_peak if step is not None else np.zeros(N)
            info["disturbance_torque"] = peak.copy()
            failed |= np.where(peak <= c.disturbance.bound, 0, cert.DISTURBANCE)[:, None]
        if c.mismatch is not None or (c.noise is not None and c.noise.est_q > 0):
            failed |= cert.MODEL
        return failed

    def _report(self, mask) -> tuple[np.ndarray, np.ndarray]:
        """The compiled per-arm audit (``kernel.arm_report``) of the masked envs' current states:
        (out (N, n_arms, columns ``kernel.REPORT_COLUMNS``; NaN outside the mask), closest (N, n_arms))."""
        sim = self.sim
        out = np.full((self.num_envs, self.n_arms, len(kernel.REPORT_COLUMNS)), np.nan)
        closest = np.full((self.num_envs, self.n_arms), -1, dtype=np.int64)
        gap, r = (sim.gap, sim.r) if sim.shield is not None else (sim.scene_gap, sim.scene_r)
        data = kernel.AuditData(sim._y, self.goal, gap, r, sim.shield_torque, self.V_bar, out, closest)
        self._audit_kernel(np.ascontiguousarray(mask), sim._model, sim._world, self._audit_pairs, data)
        return out, closest

    def _braking_margins(self, out, age=None, distances=None):
        """The braking certificate's slack (``BrakingGovernor.margins``, each env with its own
        world's constants) of the current states, from an audit ``out``: (pair [m], joint
        [rad]), (N, n_arms) each. With moving bodies: (pair, joint, body), ``body`` over the pairs
        with a moving body, their poses ``age`` [s] old (None: a period's, ``pose_age``), from
        ``distances`` (``_pair_distances``, computed when None)."""
        gov = self._governing
        ke = self._arm_kinetic() if gov.per_arm or gov.split else self.sim.kinetic
        if gov.split or self.bodies is not None:
            guarded = self._pair_distances() if distances is None else distances
        else:
            guarded = out[..., kernel.GUARDED]
        return gov.margins(guarded, self.sim.q, ke, bodies=self.bodies is not None, age=age)

    def _pair_distances(self) -> np.ndarray:
        """(N, P) every guarded pair's exact distance [m] at the current states, in each env's world, its
        moving bodies where they are now (``braking.guarded_distances``; the split-travel governor's and the
        moving bodies' margins)."""
        q, out = self.sim.q, np.empty((self.num_envs, len(self.scene.pairs())))
        centers = self.sim._world.obs[:, :, kernel.O_X:kernel.O_Y + 1] if self.bodies is not None else None
        worlds = {id(sc): sc for sc in self.sim.scenes}
        for key, world in worlds.items():
            envs = np.asarray([id(sc) == key for sc in self.sim.scenes])
            out[envs] = guarded_distances(world, q[envs], None if centers is None else centers[envs])
        return out

    def _in_braking_set(self, margins) -> np.ndarray:
        """(N, n_arms) whether each state is in the braking certificate's set, from ``_braking_margins``:
        every margin >= 0; with moving bodies, the body margin >= 0 or every arm of the env at rest (the
        theorem lets a body walk into arms the brake has stopped, ``apf_envs.braking``, "Moving bodies")."""
        pair, joint = margins[0], margins[1]
        ok = (pair >= 0) & (joint >= 0)
        if len(margins) == 3:
            ok &= (margins[2] >= 0) | self._at_rest()[:, None]
        return ok

    def _at_rest(self) -> np.ndarray:
        """(N,) whether every joint of the env is at rest (dq = 0 exactly: the holding brake holds it)."""
        return np.all(self.sim.dq == 0.0, axis=1)

    def _arm_kinetic(self) -> np.ndarray:
        """(N, n_arms) each arm's kinetic energy 1/2 dq_A^T M_A dq_A [J] at the current states, in each env's
        world (``dynamics.kinetic_energy``; the per-arm brake's margins)."""
        q, dq, out = self.sim.q, self.sim.dq, np.empty((self.num_envs, self.n_arms))
        worlds = {id(sc): sc for sc in self.sim.scenes}
        for key, world in worlds.items():
            envs = np.asarray([id(sc) == key for sc in self.sim.scenes])
            for i, (arm, sl) in enumerate(zip(world.arms, self._slices)):
                out[envs, i] = kinetic_energy(arm, q[envs, sl], dq[envs, sl])
        return out

    def _govern(self, cmd, mask, first, split):
        """The braking governor's control period (``apf_envs.braking``) for the masked envs: the
        policy's period under the blend (``VecSimulator.govern``: lambda policy + (1 - lambda)
        brake at every evaluation, lambda = 0 on the safe set's boundary), by RK4 in
        ``sim.governed_steps`` steps of at most RK4_SIM_DT. An env whose simulated period still
        ends outside the safe set (a negative margin: integration error, NaN counts as outside),
        or whose period the integrator could not make safe (``VecStepInfo.failed``), runs the period
        again from its start under the brake alone (``VecSimulator.brake``). Returns (the
        ``VecStepInfo``, the audit of the states it leaves (``_report``): only the braked envs are
        audited again)."""
        sim = self.sim
        start = sim.state_array
        step = sim.step(cmd, mask, fallback=False, first=first, split=split, checked=True,
                        rk4_steps=sim.governed_steps)
        blend, demand = np.where(mask, sim.blend, 1.0), np.where(mask, sim.brake_demand, 0.0)
        out, closest = self._report(mask)
        braked = mask & (~np.all(self._in_braking_set(self._braking_margins(out)), axis=1) | step.failed)
        if braked.any():
            sim.restore(start, braked)
            # under a disturbance, the brake's holding brake: the integrated brake chatters at rest, and a braked
            # arm crept (7 cm in 10 s under 0.3 N m) out of the safe set over long runs (issue 23); with moving
            # bodies, the uncapped brake stops the arms for good, so a body may only meet them at rest
            uncapped = self.governor.disturbance_bound > 0 or self.bodies is not None
            hold = self._governing.kappa_net * sim.ctrl_dt if uncapped else None
            sim.brake(braked, self._governing.brake_action, hold=hold)
            again, near = self._report(braked)
            out[braked], closest[braked] = again[braked], near[braked]
        self._braked, self._blend = braked, np.where(braked, 0.0, blend)
        self._brake_demand = np.where(braked, 0.0, demand)
        return step, (out, closest)

    def _limits(self, step) -> dict:
        """The limits' per-arm info (N, n_arms), present only for a scene with them: with torque
        limits, ``applied_torque`` [N m] the step's peak |motor torque| over the arm's joints,
        ``torque_excess`` [N m] the peak of what the motors could not deliver (demanded minus
        applied), ``torque_saturated`` whether that was > 0; with joint limits,
        ``joint_limit_clearance`` [rad] the smallest distance of a joint of the arm to its limit."""
        out, sim, starts = {}, self.sim, self._arm_starts
        if sim._model.limited:
            if step is None:  # a reset: no period, nothing applied yet
                zeros = np.zeros((self.num_envs, self.n_arms))
                out["applied_torque"], out["torque_excess"] = zeros, zeros.copy()
            else:
                out["applied_torque"] = np.maximum.reduceat(sim.applied_torque, starts, axis=1)
                out["torque_excess"] = np.maximum.reduceat(sim.torque_excess, starts, axis=1)
            out["torque_saturated"] = out["torque_excess"] > 0
        if sim._model.jointed:
            lo, hi = self._joint_limits
            q = sim.q
            out["joint_limit_clearance"] = np.minimum.reduceat(np.minimum(q - lo, hi - q), starts, axis=1)
        return out

    ENV_KEYS = ("integrator_steps", "rejected_steps", "fallback", "unguarded", "braked", "governor_blend", "body_speed",
                "filter_status", "filter_change", "disturbance_torque", "t")

    def arm_columns(self, info: dict, env: int = 0) -> dict:
        """Env ``env``'s info as Python values: a per-arm key as a list over arms, an env-wide key
        (``ENV_KEYS``) as one scalar (one ``tolist`` per key)."""
        return {key: v[env].tolist() for key, v in info.items()}

    def arm_infos(self, info: dict, env: int = 0, columns: dict | None = None) -> list[dict]:
        """One info dict per arm of env ``env`` (the manual's info keys, Python scalars); ``columns``:
        ``arm_columns(info, env)`` if the caller has it."""
        cols = self.arm_columns(info, env) if columns is None else columns
        out = [{} for _ in range(self.n_arms)]
        for key, v in cols.items():
            if key in self.ENV_KEYS:
                for d in out:
                    d[key] = v
            else:
                for d, x in zip(out, v):
                    d[key] = x
        return out

    def combined_info(self, info: dict) -> dict:
        """Env-level info arrays (N,): every per-arm key folded over arms (``INFO_COMBINE``),
        the env-wide keys, and ``closest_pair_index`` of the arm with the smallest clearance."""
        out = {key: _FOLDS[fold](info[key], axis=1) for key, fold in INFO_COMBINE.items() if key in info}
        for key in self.ENV_KEYS:
            if key in info:
                out[key] = info[key]
        arm = np.argmin(info["clearance"], axis=1)
        out["closest_pair_index"] = info["closest_pair_index"][np.arange(self.num_envs), arm]
        return out

    # -- read-only views ----------------------------------------------------------
    def joint_angles(self, env: int = 0) -> list[np.ndarray]:
        """One (n_i,) array of joint angles [rad] per arm of env ``env``, in arm order (copies)."""
        q = self.sim.q[env]
        return [q[s].copy() for s in self._slices]

    def joint_velocities(self, env: int = 0) -> list[np.ndarray]:
        """One (n_i,) array of joint velocities [rad/s] per arm of env ``env``, in arm order (copies)."""
        dq = self.sim.dq[env]
        return [dq[s].copy() for s in self._slices]

    def goals(self, env: int = 0) -> list[np.ndarray]:
        """One (n_i,) array of goal joint angles [rad] per arm of env ``env``, in arm order (copies)."""
        return [self.goal[env, s].copy() for s in self._slices]

    def render_inputs(self, env: int = 0):
        """(q, goal, gap, exact) of env ``env`` for the renderer: the configuration, the goals,
        and the eq. (10) clearance and exact distance of every scene pair."""
        q = self.sim.q[env]
        return q, self.goal[env].copy(), self.sim.scene_gap[env].copy(), self._exact(q, self._pairs, env=env)


# the env core's earlier name, kept: tasks and tests written against it still run
ArmsTask = ArmsCore
