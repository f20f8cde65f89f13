"""Closed-loop integration: eq. (3) under tau = g(q) + tau_avoid(q) + tau_policy.

Two rates (DESIGN.md 2c, 3b): a policy acts every ``ctrl_dt``; the integrator steps
at ``sim_dt``. Everything the safety proof relies on, gravity compensation, the shield
and the impedance term ``-A (q - q_target) - B dq``, is evaluated inside the step at
every integrator stage; only the policy's own action (the target, or the torque) is
held over ``ctrl_dt``.

Integrators:

- ``"implicit"`` (default): semi-implicit Euler with the linear damping ``-B dq`` treated
  implicitly, ``dq+ = dq + h (M + h B)^-1 (tau_avoid + tau_policy - C dq)``,
  ``q+ = q + h dq+``, at ``sim_dt`` = 10 ms (one evaluation per step). Its stability does
  not hinge on ``B / inertia``; it was chosen by measurement against the reference
  (``docs/integrator.md``). Full-size steps are always this scheme; only the retries of a
  rejected step (half steps and below) are RK4. A step is rejected when its end state
  breaks the certificate's own premise, ``L <= L_cap`` (``L`` at the period's start with the new
  action, grown in torque mode by ``|tau| / sqrt(2 lambda_min)``; see ``kernel._period``),
  so the certified floor holds for the discrete trajectory, not only the continuous one.
- ``"rk4"``: classical RK4 at ``sim_dt`` (default 5 ms); a step is also rejected when it
  breaks the Lyapunov balance ``L - supplied`` by more than ``energy_tol`` (relative, per
  step).

Both are compiled (``apf_envs.kernel``) and batched: ``VecSimulator`` steps N states in
one call, ``Simulator`` is its one-state view. With a shield, a step that puts a guarded
pair at ``D <= r`` (at any stage) or yields a non-finite state is rejected and retried as
two half steps, down to ``sim_dt / 2**max_halvings`` (``DEFAULT_MAX_HALVINGS`` = 30), within
``kernel.Config.max_evaluations`` (20,000) evaluations per period. A control period that cannot be made
safe that way is run again under the braking fallback (``VecSimulator.step``: the policy's
action replaced by pure joint damping, under which L cannot rise, so the certificate's bound
for the period still holds), and ``VecStepInfo.fallback`` says so; only a period that not
even the brake can make safe raises ``UnsafeStepError``: never an unsafe state. Near a stiff barrier that is
what makes either scheme take smaller steps only where it must. Pairs farther apart than
a proven bound on their ``r + rho`` are culled (exactly: they contribute nothing).

- ``"reference"``: scipy ``solve_ivp`` (Radau, rtol = atol = 1e-10 by default) over
  each control period, with a terminal event at ``min(D - r) = 0``, on the same compiled
  right-hand side as the two schemes (``kernel._eval``), so a comparison with it measures
  the integration alone; the kernel itself is checked against the numpy oracles of
  ``tests/oracle/`` (the shields' eq. (6b) among them), Pinocchio, shapely and finite
  differences.

The state carries one more number than (q, dq): the energy the policy and damping
have supplied, ``int dq^T (tau_policy + A e) dt`` in impedance mode (= -int dq^T B dq
for a fixed target) and ``int dq^T tau_policy dt`` in torque mode, so the Lyapunov
balance ``L(t) - L(0) - supplied(t) = 0`` can be checked on any run.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from . import kernel
from .dynamics import coriolis, forward_kinematics, gravity, mass_matrix, mass_matrix_lower_bound
from .pd import pd_torque
from .scene import Scene
from .shield import APFShield, ShieldOutput, make_shield

__all__ = ["CONTROL_MODES", "DEFAULT_CTRL_DT", "DEFAULT_INTEGRATOR", "DEFAULT_MAX_HALVINGS", "DEFAULT_SIM_DT",
           "INTEGRATORS", "RK4_SIM_DT", "SCHEMES", "Simulator", "StepInfo", "Terms", "UnsafeStepError", "VecSimulator",
           "VecStepInfo", "default_sim_dt", "energy_cap"]

CONTROL_MODES = ("impedance", "torque")
# Defaults chosen by measurement against the reference on the paper scene
# (docs/integrator.md; benchmarks/integrator_sweep.py).
DEFAULT_CTRL_DT = 0.01
DEFAULT_SIM_DT = 0.01  # the implicit scheme's step
RK4_SIM_DT = 0.005  # the rk4 scheme's step
SCHEMES = ("implicit", "rk4")  # compiled, batched
INTEGRATORS = SCHEMES + ("reference",)
DEFAULT_INTEGRATOR = "implicit"


def default_sim_dt(integrator: str) -> float:
    """The integrator step a scheme runs at unless told otherwise [s]."""
    return RK4_SIM_DT if integrator == "rk4" else DEFAULT_SIM_DT


# The braking fallback's joint damping [N m s/rad] for a scene without damping gains.
FALLBACK_DAMPING = 5.0
FAULTS = ("raise", "brake")  # VecSimulator(fault=): a period no guard nor brake can make safe


class UnsafeStepError(RuntimeError):
    """Raised when no step, however small, keeps every guarded pair outside its barrier."""


class Terms(NamedTuple):
    """Everything at one state that does not depend on the action (numpy reference)."""

    M: list  # per arm (n_i, n_i)
    coriolis: np.ndarray  # (nq,) C(q, dq) dq
    kins: list  # per arm Kinematics
    shield: ShieldOutput | None


class StepInfo(NamedTuple):
    """What one control period did: accepted integrator steps, rejected ones, the smallest
    guarded gap min(D - r) [m] seen at any accepted step (inf without a shield; pairs culled
    at a step have D - r >= rho there, so the figure is exact whenever it is below rho), and
    per arm the largest shield torque norm ||tau_avoid_i|| [N m] at the period's start and at
    the end of every accepted step (the reference integrator: start and end), (n_arms,)."""

    steps: int
    rejected: int
    min_gap: float
    peak_shield_torque: np.ndarray


class VecStepInfo(NamedTuple):
    """``StepInfo`` for a batch: steps, rejected (N,) int; min_gap (N,) [m];
    peak_shield_torque (N, n_arms) [N m]; fallback (N,) bool. Rows outside the step's mask are
    0 / inf / 0 / False."""

    steps: np.ndarray
    rejected: np.ndarray
    min_gap: np.ndarray
    peak_shield_torque: np.ndarray
    fallback: np.ndarray | None = None  # (N,) bool: the braking fallback ran the period (VecSimulator.step)
    unguarded: np.ndarray | None = None  # (N,) bool: ran unguarded: the brake failed too, or already in contact
    failed: np.ndarray | None = None  # (N,) bool: step(fallback=False) only: no safe step, the state not advanced


# The halvings a rejected step may take (down to sim_dt / 2**30, 9.3 ps at the implicit scheme's 10 ms): issue 23's
# bang-bang periods at 200 N m, with joints past 500 rad/s, needed 20 to 24 (measured: 16 left 11 to 15 periods per
# 40,000 env steps with no guarded step); the evaluation budget (kernel.Config.max_evaluations) bounds their cost.
DEFAULT_MAX_HALVINGS = 30
DEFAULT_ENERGY_TOL = 1e-6  # the energy checks' relative slack


def _check_rates(control, ctrl_dt, sim_dt, max_halvings, energy_tol) -> int:
    """Validate the shared settings; return the number of substeps per control period."""
    if control not in CONTROL_MODES:
        raise ValueError(f"control must be one of {CONTROL_MODES}, got {control!r}")
    for name, v in (("ctrl_dt", ctrl_dt), ("sim_dt", sim_dt), ("energy_tol", energy_tol)):
        if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
            raise ValueError(f"{name} must be a finite number > 0, got {v!r}")
    substeps = ctrl_dt / sim_dt
    if abs(substeps - round(substeps)) > 1e-9 * substeps or round(substeps) < 1:
        raise ValueError(f"ctrl_dt ({ctrl_dt}) must be a whole multiple of sim_dt ({sim_dt})")
    if not (isinstance(max_halvings, int) and 0 <= max_halvings <= 40):
        raise ValueError(f"max_halvings must be an integer in [0, 40], got {max_halvings!r}")
    return int(round(substeps))


class VecSimulator:
    """N states of one scene, one shield, one control mode, stepped together by the compiled
    fast integrator (``kernel.step_batch``): the core every env runs on.

    scene, shield, control, ctrl_dt, sim_dt, max_halvings: as ``Simulator`` (``energy_tol``, 1e-6,
    is an attribute: set it after construction);
    num_envs: N; scheme: ``"implicit"`` or ``"rk4"``. fault: what
    ``step`` does with an env whose period cannot be made safe and whose braking fallback fails
    too (``step``): ``"raise"`` (UnsafeStepError, no env advanced) or ``"brake"`` (the envs'
    choice: the drive faults its shield and brakes on damping alone, the period ``unguarded``,
    so an admissible action never raises).

    After every ``reset`` and ``step`` these hold the current states (N leading): ``gap``,
    ``r`` (N, n_terms): D - r and r of the acting shield's terms; ``scene_gap``,
    ``scene_r`` (N, P): the same with r of eq. (10) for every scene pair (``Scene.pairs``),
    whatever shield acts; with culling, a far pair (centre distance at least its proven bound on
    r plus rho) holds that bound instead, ``gap`` = max(D - r_bound, rho) <= its exact D - r, and
    ``r`` NaN, the mark (``exact_scene_clearance`` gives the exact values); ``shield_torque`` (N, nq)
    tau_avoid [N m]; ``kinetic``, ``potential`` (N,) 1/2 dq^T M dq and W [J]; ``active`` (N,) terms inside their range.
    """

    def __init__(self, scene: Scene, shield="apf", control: str = "impedance", ctrl_dt: float = DEFAULT_CTRL_DT,
                 sim_dt: float | None = None, num_envs: int = 1, max_halvings: int = DEFAULT_MAX_HALVINGS,
                 scheme: str = DEFAULT_INTEGRATOR, margin: float = 0.0, fault: str = "raise"):
        if not isinstance(scene, Scene):
            raise ValueError(f"scene must be a Scene, got {type(scene).__name__}")
        if fault not in FAULTS:
            raise ValueError(f"fault must be one of {FAULTS}, got {fault!r}")
        self.fault = fault
        if scheme not in SCHEMES:
            raise ValueError(f"scheme must be one of {SCHEMES}, got {scheme!r}")
        sim_dt = default_sim_dt(scheme) if sim_dt is None else sim_dt
        self.substeps = _check_rates(control, ctrl_dt, sim_dt, max_halvings, DEFAULT_ENERGY_TOL)
        if not (isinstance(num_envs, (int, np.integer)) and not isinstance(num_envs, bool) and num_envs >= 1):
            raise ValueError(f"num_envs must be an integer >= 1, got {num_envs!r}")
        self.scene = scene
        self.shield = make_shield(scene, shield)
        if getattr(self.shield, "family", None) == "filter":
            raise ValueError(f"shield {self.shield.name!r} is a torque filter the envs apply once per control period "
                             f"(EnvConfig(shield={self.shield.name!r}, control='torque')); a simulator runs the "
                             f"compiled shields only: pass shield=None and filter the torque yourself")
        self.control = control
        self.ctrl_dt, self.sim_dt = float(ctrl_dt), float(sim_dt)
        self.max_halvings = max_halvings
        self.num_envs = N = int(num_envs)
        nq = scene.nq
        if control == "impedance":
            self.A, self.B = scene.gain_vectors()
        else:
            self.A, self.B = np.zeros(nq), np.zeros(nq)
        self._mode = kernel.IMPEDANCE if control == "impedance" else kernel.TORQUE
        self.scheme = scheme
        self._scheme = kernel.RK4 if scheme == "rk4" else kernel.IMPLICIT
        if not (isinstance(margin, (int, float, np.integer, np.floating)) and math.isfinite(margin) and margin >= 0):
            raise ValueError(f"margin (the robust margin on every shield term's r) must be a finite number >= 0 [m], "
                             f"got {margin!r}")
        self.margin = float(margin)
        self._model, self.n_terms, self.n_pairs = kernel.pack(scene, self.shield, self.A, self.B, self.margin)
        # per-env worlds (kernel.World): every env starts in the scene's own; set_world changes one
        self._world = kernel.world_of(scene, self._model, N)
        self.scenes = [scene] * N
        # the moving bodies (Scene.moving): their poses are sampled once per control period (``move_bodies``), so
        # the governor charges each its travel over up to one period since (kernel.O_LAG)
        self.moving = np.asarray(scene.moving, dtype=np.int64)
        self._world.obs[:, self.moving, kernel.O_LAG] = self.ctrl_dt
        self._lambda_min = np.full(N, min(mass_matrix_lower_bound(arm) for arm in scene.arms))
        # the plant's residual torque (apf_envs.robust): a bound on |g_nominal - g_plant| and the current
        # external torque's |.|, per env [N m] (2-norms over all joints), for the integrator's energy cap
        self._gravity_residual = np.zeros(N)
        self._ext_norm = np.zeros(N)
        self._max_dof = max(scene.dofs)
        self._buf = np.zeros((N, kernel.scratch_size(nq, self._max_dof, self.n_terms)))
        # the braking governor's blended period: RK4 in the env's own steps, as many times over as make the
        # step RK4_SIM_DT or finer (``step(rk4_steps=)``)
        self.governed_steps = self.substeps * math.ceil(math.ceil(ctrl_dt / RK4_SIM_DT - 1e-9) / self.substeps)
        self._stack = np.zeros((N, max(self.substeps, self.governed_steps) + max_halvings + 2), dtype=np.int64)
        self._y = np.zeros((N, 2 * nq + 1))
        self._k = np.zeros(N, dtype=np.int64)
        self._ready = np.zeros(N, dtype=bool)
        # envs that ran a period unguarded since their reset (``_brake``): they may be in contact
        self._ran_unguarded = np.zeros(N, dtype=bool)
        self.evaluations = np.zeros(N, dtype=np.int64)  # integrator evaluations since reset
        self.gap, self.r = np.zeros((N, self.n_terms)), np.zeros((N, self.n_terms))
        self.scene_gap, self.scene_r = np.zeros((N, self.n_pairs)), np.zeros((N, self.n_pairs))
        self.shield_torque = np.zeros((N, nq))
        # the last period's peak |motor torque| and peak |demanded - applied| per joint [N m]
        # (computed with torque limits only: 0 without)
        self.applied_torque = np.zeros((N, nq))
        self.torque_excess = np.zeros((N, nq))
        self._out = np.zeros((N, 3))  # [KE, W, active]
        self._stats, self._peak = np.zeros((N, 6)), np.zeros((N, len(scene.arms)))
        self._status = np.zeros(N, dtype=np.int64)
        # the damping factor h B the cached terms are built with (the implicit first step)
        self._hdamp = self.sim_dt if scheme == "implicit" else 0.0
        self._cfg = kernel.Config(self._mode, self._scheme, self.substeps, self.sim_dt, max_halvings,
                                  DEFAULT_ENERGY_TOL, self._max_dof, self.n_terms, self.n_pairs, True, self._hdamp)
        self._step_kernel, self._report_kernel = kernel.bind("step"), kernel.bind("report")
        # the braking fallback: impedance mode with A = 0 and B the scene's damping (or
        # FALLBACK_DAMPING per joint for a scene without gains), the same shield and limits
        brake_B = scene.gain_vectors()[1] if scene.damping is not None else np.full(nq, FALLBACK_DAMPING)
        self._brake_model = kernel.pack(scene, self.shield, np.zeros(nq), brake_B, self.margin)[0]
        # the braking governor's brake: no shield, no joint-limit barrier, no gains (kernel.BRAKE)
        self._governor_model = self._brake_model._replace(kind=kernel.NO_SHIELD, jointed=False, B=np.zeros(nq))
        # the last resort of a plant with robustness options (_brake): damping alone, no shield
        self._bare_brake_model = self._brake_model._replace(kind=kernel.NO_SHIELD, jointed=False)

    @property
    def energy_tol(self) -> float:
        """The energy checks' relative slack (1e-6 unless set; a finite number > 0)."""
        return self._cfg.energy_tol

    @energy_tol.setter
    def energy_tol(self, tol: float):
        _check_rates(self.control, self.ctrl_dt, self.sim_dt, self.max_halvings, tol)
        self._cfg = self._cfg._replace(energy_tol=float(tol))

    @property
    def culling(self) -> bool:
        """Whether the kernel skips pairs beyond their proven ``r + rho`` bound (exact; True;
        set it False only to check that it changes nothing)."""
        return self._cfg.cull

    @culling.setter
    def culling(self, on: bool):
        self._cfg = self._cfg._replace(cull=bool(on))

    def _state(self, Y, actions=None, growth=None) -> kernel.State:
        """The kernel's ``State`` over the simulator's arrays (Y: the states to advance)."""
        N, nq = self.num_envs, self.scene.nq
        actions = np.zeros((N, nq)) if actions is None else actions
        growth = np.zeros(N) if growth is None else growth
        return kernel.State(Y, actions, growth, self._buf, self._stack, self._stats, self._peak, self._status,
                            self._out, self.gap, self.r, self.scene_gap, self.scene_r, self.shield_torque,
                            self.applied_torque, self.torque_excess)

    def govern(self, rows) -> None:
        """Put every env under the braking governor's blend (``apf_envs.braking``, "The blend"): rows
        (N, G) or (G,), ``BrakingGovernor.kernel_row`` (``kernel.G_KAPPA`` ..); None ends it. A governed
        env's every evaluation mixes the period's law with the brake, lambda law + (1 - lambda) brake,
        and each period reports its smallest lambda and the brake's largest demand / limit
        (``blend``, ``brake_demand``)."""
        N, nq = self.num_envs, self.scene.nq
        if rows is None:
            gov = np.zeros((N, 0))
        elif not self._model.limited:
            raise ValueError("govern needs torque limits on the simulator's scene (the blend mixes two torques "
                             "within them: Arm.torque_limits, or the envs' limits=True)")
        else:
            width = kernel.governor_columns(len(self.scene.arms), nq)
            gov = np.ascontiguousarray(np.broadcast_to(np.asarray(rows, dtype=float), (N, width)))
        self._world = self._world._replace(gov=gov.copy())
        self._buf[:, kernel.H_VALID] = 0.0

    @property
    def blend(self) -> np.ndarray:
        """(N,) the last period's smallest blend factor lambda (1: the period's law throughout, or no
        governor; ``govern``), over every evaluation the integrator made, rejected trial steps included."""
        return self._stats[:, kernel.ST_BLEND].copy()

    @property
    def brake_demand(self) -> np.ndarray:
        """(N,) the last period's largest ``|g_j - k (M dq)_j| / limit_j`` of the governor's brake over the
        evaluations where it took part (lambda < 1; 0 where none did): at most 1 - headroom by the
        governor's construction, so > 1 means a limit would have clipped it."""
        return self._stats[:, kernel.ST_BRAKE_DEMAND].copy()

    def set_world(self, b: int, scene: Scene) -> None:
        """Put env b in another world: ``scene`` has this simulator's arms (joint counts, link
        lengths and widths, mounts) and obstacle count; its base positions, obstacle poses and
        sizes, and link masses may differ (domain randomization). Takes effect at the next
        ``reset`` of env b, which must come before its next ``step``."""
        ref = self.scene
        same = (isinstance(scene, Scene) and scene.dofs == ref.dofs and len(scene.obstacles) == len(ref.obstacles)
                and all(a.lengths == r.lengths and a.widths == r.widths and a.mount == r.mount
                        for a, r in zip(scene.arms, ref.arms))
                and all(o.speed_bound == r.speed_bound for o, r in zip(scene.obstacles, ref.obstacles)))
        if not same:
            raise ValueError("set_world needs a Scene with the simulator's arms (joint counts, link lengths and "
                             "widths, mounts) and obstacle count and speed bounds; only bases, obstacle poses and "
                             "sizes, and link masses may differ")
        if not 0 <= b < self.num_envs:
            raise ValueError(f"env index must be in [0, {self.num_envs}), got {b}")
        kernel.set_world(self._world, b, scene, self._model)  # the plant: the scene's own (set_plant)
        self._world.obs[b, self.moving, kernel.O_LAG] = self.ctrl_dt
        self.scenes[b] = scene
        self._lambda_min[b] = min(mass_matrix_lower_bound(arm) for arm in scene.arms)
        self._gravity_residual[b] = 0.0
        self._ready[b] = False

    @property
    def body_centers(self) -> np.ndarray:
        """(N, n_moving, 2) a copy of every env's moving bodies' centres [m] (``Scene.moving`` order), as the
        shield and the governor see them."""
        return self._world.obs[:, self.moving, kernel.O_X:kernel.O_Y + 1].copy()

    def move_bodies(self, centers, mask=None) -> None:
        """Put the masked envs' moving bodies (``Scene.moving``) at ``centers`` (N, n_moving, 2) [m]: their
        poses sampled at the start of the next control period, which the shield and the governor see until
        the next call (the governor charges each body's travel over up to ctrl_dt since, ``kernel.O_LAG``).
        The masked envs' report (``gap``, ``scene_gap``, ...) is rebuilt at their current states. How far a
        body may move per period is its driver's to check (``apf_envs.moving``)."""
        mask = self._mask(mask)
        centers = np.asarray(centers, dtype=float)
        shape = (self.num_envs, len(self.moving), 2)
        if centers.shape != shape or not np.isfinite(centers[mask]).all():
            raise ValueError(f"centers must be finite, of shape {shape} (env, moving body, xy), got shape "
                             f"{centers.shape}")
        obs = self._world.obs
        for k, o in enumerate(self.moving):
            obs[mask, o, kernel.O_X] = centers[mask, k, 0]
            obs[mask, o, kernel.O_Y] = centers[mask, k, 1]
        self._buf[mask, kernel.H_VALID] = 0.0
        if self._ready[mask].any():
            self._report(np.ascontiguousarray(mask & self._ready))

    # -- the plant (apf_envs.robust) ----------------------------------------------
    def enable_effects(self, **flags) -> None:
        """Turn on kernel.Model flags (``plant``, ``disturbed``, ``estimated``: True) in every model the
        simulator runs (``set_plant``, ``disturb`` and ``estimate_error`` turn on their own)."""
        flags = {k: True for k, v in flags.items() if v}
        if all(getattr(self._model, k) for k in flags):
            return
        self._model, self._brake_model, self._governor_model, self._bare_brake_model = (
            m._replace(**flags) for m in (self._model, self._brake_model, self._governor_model,
                                          self._bare_brake_model))
        self._buf[:, kernel.H_VALID] = 0.0

    def set_plant(self, b: int, masses, inertias, com, friction) -> None:
        """Make env b's plant differ from the model its controller uses (model mismatch): link
        ``masses`` [kg], ``inertias`` about the centres of mass [kg m^2], ``com`` (the centre of
        mass along each link as a fraction of its length; 0.5 is the link centre), each (nq,), and
        joint ``friction`` (2, nq): viscous [N m s/rad] and Coulomb [N m] (``kernel.COULOMB_SPEED``).
        The controller keeps the world's own (``set_world``) for its gravity compensation. Call
        after ``set_world``, before ``reset`` of env b."""
        nq = self.scene.nq
        arrays = {"masses": masses, "inertias": inertias, "com": com}
        values = {k: np.asarray(v, dtype=float).reshape(-1) for k, v in arrays.items()}
        friction = np.asarray(friction, dtype=float)
        for k, v in values.items():
            if v.shape != (nq,) or not np.all(np.isfinite(v)):
                raise ValueError(f"set_plant: {k} must be {nq} finite numbers, got shape {v.shape}")
        if np.any(values["masses"] <= 0) or np.any(values["inertias"] <= 0):
            raise ValueError("set_plant: masses and inertias must be > 0")
        if np.any(values["com"] < 0) or np.any(values["com"] > 1):
            raise ValueError("set_plant: com is a fraction of each link's length: it must lie in [0, 1]")
        if friction.shape != (2, nq) or not np.all(np.isfinite(friction)) or np.any(friction < 0):
            raise ValueError(f"set_plant: friction must be (2, {nq}) finite numbers >= 0 (viscous, Coulomb)")
        w = self._world
        w.masses[b], w.inertias[b], w.com[b] = values["masses"], values["inertias"], values["com"]
        w.friction[b] = friction
        self.enable_effects(plant=True)
        self._lambda_min[b] = min(mass_matrix_lower_bound(arm, values["inertias"][sl])
                                  for arm, sl in zip(self.scene.arms, self.scene.arm_slices))
        self._gravity_residual[b] = gravity_residual_bound(self.scene, w.nominal[b, 0], values["masses"],
                                                           values["com"])
        self._ready[b] = False

    def disturb(self, ext, mask=None) -> None:
        """The external joint torque (N, nq) [N m] on the masked envs' plants over their next
        control period (held; ``apf_envs.robust.Disturbance`` draws it). Its power counts as
        supplied energy, and its norm raises the integrator's energy cap (``energy_bound``)."""
        mask = self._mask(mask)
        ext = self._batch(ext, "external torque", mask)
        self.enable_effects(disturbed=True)
        self._world.ext[mask] = ext[mask]
        self._ext_norm[mask] = np.linalg.norm(ext[mask], axis=-1)
        self._buf[mask, kernel.H_VALID] = 0.0  # the cached derivative had the last period's torque

    def estimate_error(self, err, mask=None) -> None:
        """The error (N, nq) [rad] in the configuration the shield sees, over the masked envs'
        next control period: the shield acts at q + err (state-estimation noise), the plant at q."""
        mask = self._mask(mask)
        err = self._batch(err, "estimate error", mask)
        self.enable_effects(estimated=True)
        self._world.est[mask] = err[mask]
        self._buf[mask, kernel.H_VALID] = 0.0

    @property
    def kinetic(self) -> np.ndarray:
        """(N,) 1/2 dq^T M dq [J] at the current states."""
        return self._out[:, kernel.OUT_KE]

    @property
    def potential(self) -> np.ndarray:
        """(N,) W, the sum of the shield's avoidance functions [J], at the current states."""
        return self._out[:, kernel.OUT_W]

    @property
    def active(self) -> np.ndarray:
        """(N,) shield terms inside their avoidance range at the current states."""
        return self._out[:, kernel.OUT_ACTIVE].astype(np.int64)

    # -- state --------------------------------------------------------------
    @property
    def q(self) -> np.ndarray:
        """(N, nq) joint angles [rad] (a copy)."""
        return self._y[:, : self.scene.nq].copy()

    @property
    def dq(self) -> np.ndarray:
        """(N, nq) joint velocities [rad/s] (a copy)."""
        nq = self.scene.nq
        return self._y[:, nq: 2 * nq].copy()

    @property
    def supplied(self) -> np.ndarray:
        """(N,) energy supplied by the policy and damping since reset [J]."""
        return self._y[:, -1].copy()

    @property
    def t(self) -> np.ndarray:
        """(N,) simulated time since reset [s]."""
        return self._k * self.ctrl_dt  # no drift from summing ctrl_dt

    def _mask(self, mask) -> np.ndarray:
        if mask is None:
            return np.ones(self.num_envs, dtype=bool)
        mask = np.asarray(mask)
        if mask.shape != (self.num_envs,) or mask.dtype != bool:
            raise ValueError(f"mask must be a bool array of shape ({self.num_envs},), got {mask.dtype} {mask.shape}")
        return np.ascontiguousarray(mask)

    def _batch(self, v, name, mask) -> np.ndarray:
        N, nq = self.num_envs, self.scene.nq
        arr = np.asarray(v, dtype=float)
        if arr.shape == (nq,):
            arr = np.broadcast_to(arr, (N, nq))
        if arr.shape != (N, nq):
            raise ValueError(f"{name} must have shape ({N}, {nq}) (num_envs, all arms' joints) or ({nq},), "
                             f"got {arr.shape}")
        bad = mask & ~np.all(np.isfinite(arr), axis=1)
        if bad.any():
            b = int(np.flatnonzero(bad)[0])
            raise ValueError(f"{name} must be finite (no NaN or inf), got {arr[b].tolist()} for env {b}")
        return arr

    def _where(self, b) -> str:
        return f"env {b}: " if self.num_envs > 1 else ""

    def _report(self, mask):
        """Evaluate the masked envs' current states afresh: the kernel's cache and the report."""
        self._report_kernel(mask, self._model, self._world, self._cfg, self._state(self._y))

    def reset(self, q, dq=None, mask=None) -> None:
        """Set the masked envs' states to (q, dq) ((N, nq) or (nq,); dq default 0), at t = 0;
        refuse (ValueError naming the env and pair or joint, no state changed) any with a guarded
        pair at D - r <= 0 or a joint at or past one of its limits."""
        mask = self._mask(mask)
        q = self._batch(q, "q", mask)
        dq = np.zeros_like(q) if dq is None else self._batch(dq, "dq", mask)
        nq = self.scene.nq
        old = self._y.copy(), self._ready.copy()
        lo, hi = self._model.limits[0], self._model.limits[1]
        outside = mask[:, None] & ((q <= lo) | (q >= hi))
        if outside.any():
            b, j = (int(v[0]) for v in np.nonzero(outside))
            raise ValueError(f"{self._where(b)}initial configuration is outside the joint limits: joint {j} at "
                             f"{q[b, j]:.6g} rad, limits ({lo[j]:.6g}, {hi[j]:.6g}) rad (strictly inside is accepted)")
        self._y[mask, :nq], self._y[mask, nq: 2 * nq], self._y[mask, -1] = q[mask], dq[mask], 0.0
        self._report(mask)
        if self.n_terms:
            gmin = np.where(mask, self.gap.min(axis=1), np.inf)
            if not np.all(gmin > 0):
                b = int(np.argmin(np.nan_to_num(gmin, nan=-np.inf)))
                k = int(np.nanargmin(self.gap[b]))
                message = (f"{self._where(b)}initial configuration is unsafe: pair {self.shield.pair_name(k)} has "
                           f"clearance D - r = {self.gap[b, k]:.6g} m (must be > 0 for every guarded pair)")
                self._y, self._ready = old
                self._report(mask & self._ready)  # the report of the restored states
                raise ValueError(message)
        self._k[mask] = 0
        self.evaluations[mask] = 0
        self._ran_unguarded[mask] = False
        self._ready |= mask

    def check_actions(self, actions, mask=None) -> np.ndarray:
        """Validate actions: shape (N, nq) (or (nq,) for all), finite. Raises ValueError, never clips."""
        what = "joint target q_target" if self.control == "impedance" else "policy torque"
        return self._batch(actions, f"action ({what})", self._mask(mask))

    def step(self, actions, mask=None, fallback: bool = True, first=None, split: int = 0,
             checked: bool = False, rk4_steps: int | None = None) -> VecStepInfo:
        """Advance the masked envs one control period each, actions (N, nq) held (with ``split`` s >
        0, an actuation delay: ``first`` (N, nq) is held over the period's first s integrator steps,
        ``actions`` over the rest; the report, peaks and counts are the whole period's).

        An env whose period cannot be made safe (no step down to sim_dt / 2**max_halvings keeps
        every guarded pair outside its barrier and passes the energy check) is run again from
        the same state under the braking fallback: tau_policy = -B dq (B the scene's damping;
        ``FALLBACK_DAMPING`` without gains) in place of its action, gravity compensation, the
        shield and the limits as always. Under it dL/dt = -dq^T B dq <= 0 with L = 1/2 dq^T M
        dq + W, which is at most the L the action's own bound starts from, so the certificate
        still holds; ``VecStepInfo.fallback`` marks those envs. With torque limits, an env the
        brake cannot keep safe either, or one already in contact, runs unguarded
        (``VecStepInfo.unguarded``: every finite step accepted, the contact reported by the
        audit); so does one whose plant the controller does not know exactly (``apf_envs.robust``:
        a disturbance, model mismatch, an estimated state), which without torque limits runs
        without its shield (damping alone in the brake: unclipped, a crossed barrier's torque is
        unbounded; an estimated state can jump inside it). Otherwise, if the brake fails too,
        UnsafeStepError names the env and no env is advanced, or with ``fault="brake"`` (the
        envs') the env brakes on damping alone, its shield faulted, and runs ``unguarded``. With
        ``fallback=False`` (the braking governor, which brakes such a period itself) none of that
        runs: those envs stay at their start states, marked in ``VecStepInfo.failed``.
        ``checked``: the caller has validated ``actions`` (and ``first``): float arrays of shape (N,
        nq), finite in the masked envs, and ``mask``, a bool (N,) array (the envs do): those checks
        are skipped. ``rk4_steps``: integrate the period by RK4 in that many steps (a multiple of
        ``substeps``; ``split`` is scaled with it) instead of the scheme at sim_dt: the braking
        governor's blended period (``governed_steps``; ``apf_envs.braking``, "The blend")."""
        cfg, scale = self._cfg, 1
        if rk4_steps is not None:
            if not (isinstance(rk4_steps, (int, np.integer)) and rk4_steps >= 1 and rk4_steps % self.substeps == 0):
                raise ValueError(f"rk4_steps must be a positive multiple of the {self.substeps} integrator steps of a "
                                 f"period, got {rk4_steps!r}")
            scale = int(rk4_steps) // self.substeps
            cfg = cfg._replace(scheme=kernel.RK4, substeps=int(rk4_steps), sim_dt=self.ctrl_dt / int(rk4_steps),
                               hdamp=0.0)
            self._buf[:, kernel.H_VALID] = 0.0  # the cached terms carry the scheme's damping factor
        try:
            if not split:
                return self._advance(actions, mask, fallback, cfg, cfg.substeps, True, checked)
            if not (isinstance(split, (int, np.integer)) and 0 < split < self.substeps):
                raise ValueError(f"split must be a whole number of integrator steps in [0, {self.substeps}), "
                                 f"got {split!r}")
            return self._split(actions, first, mask, fallback, cfg, int(split) * scale, checked)
        finally:
            if rk4_steps is not None:
                self._buf[:, kernel.H_VALID] = 0.0

    def _split(self, actions, first, mask, fallback, cfg, split, checked) -> VecStepInfo:
        """``step`` with an actuation delay: ``first`` over ``split`` of ``cfg``'s steps, ``actions`` after."""
        a = self._advance(first, mask, fallback, cfg, split, False, checked)
        applied, excess = self.applied_torque.copy(), self.torque_excess.copy()
        b = self._advance(actions, mask, fallback, cfg, cfg.substeps - split, True, checked)
        np.maximum(self.applied_torque, applied, out=self.applied_torque)
        np.maximum(self.torque_excess, excess, out=self.torque_excess)
        return VecStepInfo(a.steps + b.steps, a.rejected + b.rejected, np.minimum(a.min_gap, b.min_gap),
                           np.maximum(a.peak_shield_torque, b.peak_shield_torque), a.fallback | b.fallback,
                           a.unguarded | b.unguarded, None if fallback else a.failed | b.failed)

    def _advance(self, actions, mask, fallback: bool, cfg, substeps: int, whole: bool, checked: bool) -> VecStepInfo:
        """``step``'s work over ``substeps`` of ``cfg``'s integrator steps; ``whole``: the period's last
        part (t advances)."""
        if checked:
            mask, actions = np.ascontiguousarray(mask), np.ascontiguousarray(actions, dtype=float)
        else:
            mask = self._mask(mask)
            actions = np.ascontiguousarray(self.check_actions(actions, mask))
        if not self._ready[mask].all():
            raise RuntimeError("call reset() before step() (for every env that is stepped)")
        Y = self._y.copy()
        stats, peak, status = self._stats, self._peak, self._status
        if substeps != cfg.substeps:
            cfg = cfg._replace(substeps=substeps)
        state = self._state(Y, actions, self._growth(actions))
        unguarded = np.zeros(self.num_envs, dtype=bool)
        guarded = mask
        if self.shield is not None and (self._can_collide or self._ran_unguarded[mask].any()):
            # an env already in contact (a term at D - r <= 0, a joint at or past its limit: an
            # earlier unguarded period) has no safe step to find: its policy runs unguarded
            unguarded = self._in_contact() & mask
            if unguarded.any():  # (unclipped, a crossed barrier's torque is unbounded: without torque limits the
                # period runs without the shield)
                model = self._model if self._model.limited else self._model._replace(kind=kernel.NO_SHIELD,
                                                                                      jointed=False)
                self._step_kernel(np.ascontiguousarray(unguarded), model, self._world, cfg._replace(guard=False),
                                  state)
                if not self._model.limited:
                    self._buf[unguarded, kernel.H_VALID] = 0.0
                guarded = np.ascontiguousarray(mask & ~unguarded)
        self._step_kernel(guarded, self._model, self._world, cfg, state)
        failing = mask & (status != kernel.OK)  # their rows of Y are untouched (kernel._period)
        if fallback and failing.any():
            unguarded |= self._brake(Y, failing, cfg)
        self._ran_unguarded |= unguarded
        failed = np.flatnonzero(mask & (status != kernel.OK)) if fallback else ()
        if len(failed):
            self._report(mask)  # the envs that did step wrote reports of states now discarded
            b = int(failed[0])
            k = int(np.argmin(self.gap[b])) if self.n_terms else 0
            h = self.sim_dt / 2 ** self.max_halvings
            raise UnsafeStepError(
                f"{self._where(b)}t = {self.t[b]:.6f} s: no step down to {h:.3g} s (within "
                f"{cfg.max_evaluations:,} evaluations) keeps every guarded pair outside "
                f"its barrier with the {self.scheme} scheme's energy check (energy_tol = {self.energy_tol:g}; "
                f"closest pair "
                f"{self.shield.pair_name(k) if self.shield else '-'} at D - r = "
                f"{self.gap[b, k] if self.n_terms else math.nan:.3g} m); the state was not advanced")
        self._y = Y
        if whole:
            self._k[mask] += 1
        self.evaluations[mask] += stats[mask, kernel.ST_EVALUATIONS].astype(np.int64)
        steps = np.where(mask, stats[:, kernel.ST_ACCEPTED], 0).astype(np.int64)
        rejected = np.where(mask, stats[:, kernel.ST_REJECTED], 0).astype(np.int64)
        min_gap = np.where(mask, stats[:, kernel.ST_MIN_GAP], np.inf)
        return VecStepInfo(steps, rejected, min_gap, np.where(mask[:, None], peak, 0.0),
                           failing if fallback else np.zeros(self.num_envs, dtype=bool), unguarded,
                           None if fallback else failing)

    def brake(self, envs, brake_action, hold=None) -> None:
        """Run one control period of the braking governor's brake (``apf_envs.braking``,
        ``kernel.BRAKE``: tau = g - k M dq, no shield, RK4 at sim_dt, every finite step accepted:
        its safety is the governor's theorem, not the guard's) for ``envs`` (bool (N,)) from their
        current states; ``brake_action`` (2,) or per env (N, 2): kappa, k_max. Counts as the same period (t does not
        advance again); ``applied_torque`` and ``torque_excess`` are the brake's.

        hold: the holding brake's engaging speed (scalar or (N,), on ``sqrt(2 KE)`` [sqrt(J)]; None: no
        holding brake). An env at rest or no faster than ``hold`` is stopped where it is (dq = 0) and held
        (not integrated: the integrated uncapped brake chatters near rest, a disturbance makes it creep,
        and from 3e-6 J it overshot a joint margin by 8e-6 rad, stop 37), and an env the brake leaves with
        ``sqrt(2 KE) <= hold`` is stopped where it is, as a joint brake engaging at rest holds a real arm.
        Both only remove kinetic energy, at an unchanged configuration: every braking margin can only
        grow (the stopping travel S(KE) goes to 0)."""
        envs = np.ascontiguousarray(self._mask(envs))
        if not envs.any():
            return
        nq = self.scene.nq
        held = np.zeros_like(envs)
        if hold is not None:
            held = envs & (np.sqrt(2.0 * np.maximum(self.kinetic, 0.0)) <= hold)
            self._y[held, nq:2 * nq] = 0.0
        run = np.ascontiguousarray(envs & ~held)  # the envs the brake is integrated for
        act = np.zeros((self.num_envs, self.scene.nq))
        act[:, :2] = brake_action
        Y = self._y.copy()
        self._buf[run, kernel.H_VALID] = 0.0
        cfg = self._cfg._replace(mode=kernel.BRAKE, scheme=kernel.RK4, guard=False)
        self._step_kernel(run, self._governor_model, self._world, cfg, self._state(Y, act, np.zeros(self.num_envs)))
        if (self._status[run] != kernel.OK).any():
            b = int(np.flatnonzero(run & (self._status != kernel.OK))[0])
            raise UnsafeStepError(f"{self._where(b)}the braking governor's brake produced a non-finite state")
        self._y[run] = Y[run]
        self.evaluations[run] += self._stats[run, kernel.ST_EVALUATIONS].astype(np.int64)
        self.applied_torque[held], self.torque_excess[held] = 0.0, 0.0
        self._buf[envs, kernel.H_VALID] = 0.0
        self._report(envs)  # the shield's gaps and the cache of the braked states, with the real model
        if hold is not None:
            stop = run & (np.sqrt(2.0 * np.maximum(self.kinetic, 0.0)) <= hold)
            if stop.any():
                self._y[stop, nq:2 * nq] = 0.0
                self._buf[stop, kernel.H_VALID] = 0.0
                self._report(stop)

    def exact_scene_clearance(self, env: int = 0) -> tuple[np.ndarray, np.ndarray]:
        """(gap, r), (P,) each: eq. (10) D - r and r of every scene pair of env ``env`` at its current
        state, exact for every pair (``scene_gap`` and ``scene_r`` hold a bound for the far ones)."""
        if not (isinstance(env, (int, np.integer)) and not isinstance(env, bool) and 0 <= env < self.num_envs):
            raise ValueError(f"env must be an integer in [0, {self.num_envs}), got {env!r}")
        audit = APFShield(self.scenes[env])
        gap, r = audit.clearance(audit.kinematics(self.q[env]))
        return np.asarray(gap, float), np.asarray(r, float)

    def restore(self, Y, envs, rewind: bool = False) -> None:
        """Put ``envs`` (bool (N,)) back to the states ``Y`` (a copy of ``state_array`` taken before
        a step), keeping their period count (the governor re-runs that period), or with ``rewind``
        taking that period back (t as before it). Their report (``gap``, ``r``, ...) is the restored
        states' again: a step reads it (an env in contact runs unguarded)."""
        envs = self._mask(envs)
        self._y[envs] = Y[envs]
        self._report(envs)
        if rewind:
            self._k[envs] -= 1

    @property
    def state_array(self) -> np.ndarray:
        """(N, 2 nq + 1) a copy of every env's (q, dq, supplied energy)."""
        return self._y.copy()

    @property
    def _can_collide(self) -> bool:
        """Whether a period may have no safe step at all: torque limits the motors cannot exceed, or a
        plant the controller does not know exactly (a residual torque, an estimated state): then an
        env the brake cannot keep safe runs unguarded and the audit reports the contact."""
        m = self._model
        return m.limited or m.plant or m.disturbed or m.estimated

    def _in_contact(self) -> np.ndarray:
        """(N,) bool: whether the current state has a guarded term at D - r <= 0 or a joint at or
        past a limit."""
        q = self._y[:, :self.scene.nq]
        lo, hi = self._model.limits[0], self._model.limits[1]
        out = (q <= lo).any(axis=1) | (q >= hi).any(axis=1)
        if self.n_terms:
            out |= np.min(self.gap, axis=1) <= 0
        return out

    def _brake(self, Y, envs, cfg) -> np.ndarray:
        """Run the braking fallback for ``envs`` (bool (N,)) from their current states into Y; an
        env the brake cannot keep safe either (with torque limits: a joint or pair the motors
        can no longer stop in time) is run by the brake unguarded, its steps accepted whatever
        the gaps, so the contact happens and the audit reports it; an env whose brake fails even
        so (or, without torque limits, whose guarded brake finds no step: the theorem says the
        brake always can, the integrator may not) brakes on damping alone, its shield faulted.
        Returns the mask of the unguarded envs."""
        nq, status = self.scene.nq, self._status
        hold = np.ascontiguousarray(self._y[:, :nq])
        unguarded = np.zeros(self.num_envs, dtype=bool)
        for guard in (True, False) if self._model.limited else (True,):  # unlimited torque always brakes in time
            Y[envs] = self._y[envs]
            self._buf[envs, kernel.H_VALID] = 0.0  # the cache was the failed period's
            brake = cfg._replace(mode=kernel.IMPEDANCE, guard=guard)
            self._step_kernel(np.ascontiguousarray(envs), self._brake_model, self._world, brake,
                              self._state(Y, hold, self._residual() / np.sqrt(2 * self._lambda_min)))
            self._buf[envs, kernel.H_VALID] = 0.0  # built with the brake's damping, not the model's
            envs = envs & (status != kernel.OK)
            if guard:
                unguarded = envs.copy()
            if not envs.any():
                break
        if envs.any() and (self._can_collide or self.fault == "brake"):
            # a brake that failed: with torque limits not even unguarded (the shield's terms blew up
            # along the way); without them the shield's unclipped barrier torque would, once it is
            # crossed (the estimated state it acts on can jump inside), and with an exact plant and
            # unlimited torque the integrator found no step down to its smallest that passes the
            # energy check (a stiff barrier: arms8x6, bang-bang at 200 N m, issue 23). The drive
            # faults its shield and brakes on damping alone, the period is ``unguarded`` (the
            # certificate "void") and the audit reports what happens: an admissible action never
            # raises.
            Y[envs] = self._y[envs]
            self._buf[envs, kernel.H_VALID] = 0.0
            bare = cfg._replace(mode=kernel.IMPEDANCE, guard=False)
            self._step_kernel(np.ascontiguousarray(envs), self._bare_brake_model, self._world, bare,
                              self._state(Y, hold, np.zeros(self.num_envs)))
            self._buf[envs, kernel.H_VALID] = 0.0
            unguarded |= envs
        return unguarded

    # -- the certificate ------------------------------------------------------
    def lyapunov(self, actions) -> np.ndarray:
        """(N,) L = 1/2 dq^T M dq + W (+ 1/2 e^T A e in impedance mode, e = q - q_target) [J]."""
        return self._lyapunov(self.check_actions(actions))

    def _lyapunov(self, actions) -> np.ndarray:
        e = self._y[:, : self.scene.nq] - actions if self.control == "impedance" else 0.0
        return self.kinetic + self.potential + 0.5 * np.sum(self.A * e * e, axis=-1)

    def energy_bound(self, actions, residual=None) -> np.ndarray:
        """(N,) an upper bound on L, hence on every avoidance function V, over the next control
        period with ``actions`` held from the current states (DESIGN.md 3) [J].

        impedance: dL/dt = -dq^T B dq <= 0 for a fixed target, so L stays below its value now,
        computed with the new target. torque: ``dL/dt = dq^T tau <= |dq| |tau|`` and
        ``|dq| <= sqrt(2 L / lambda_min)``, lambda_min from ``mass_matrix_lower_bound``, so
        sqrt(L) grows by at most ``ctrl_dt |tau| / sqrt(2 lambda_min)``. The implicit scheme
        rejects any step that breaks this bound (with energy_tol of slack, included here), so
        it holds for the discrete trajectory; the rk4 scheme holds it to its balance check.

        A residual torque d on the plant (``apf_envs.robust``: a disturbance, the gravity of a
        mismatched model) adds ``dq^T d <= |dq| |d|``: the rate grows by ``|d| / sqrt(2
        lambda_min)`` (``residual``: (N,) a bound on ``|d|`` [N m]; default the simulator's own).
        """
        return self._energy_bound(self.check_actions(actions), residual)

    def _energy_bound(self, actions, residual=None) -> np.ndarray:
        """``energy_bound`` of actions already checked (float (N, nq))."""
        bound = energy_cap(self._lyapunov(actions), self._growth(actions, residual), self.ctrl_dt)
        if self.scheme == "implicit":  # the kernel enforces L <= bound + energy_tol max(bound, 1) on every step
            bound = bound + self.energy_tol * np.maximum(bound, 1.0)
        return bound

    def _growth(self, actions, residual=None) -> np.ndarray:
        """(N,) the rate bound ``d sqrt(L)/dt <= (|tau| + |d|) / sqrt(2 lambda_min)`` (``|tau|`` in torque
        mode; 0 in impedance mode, where dL/dt <= 0 for a held target); ``|d|``: ``residual`` (N,) [N m],
        a bound on the plant's residual torque (default the simulator's own: the current external
        torque's norm plus the gravity mismatch bound; friction only dissipates)."""
        residual = self._residual() if residual is None else residual
        if self.control == "impedance":
            return residual / np.sqrt(2 * self._lambda_min)
        return (np.linalg.norm(actions, axis=-1) + residual) / np.sqrt(2 * self._lambda_min)  # actions checked

    def _residual(self) -> np.ndarray:
        """(N,) the bound on ``|g_nominal - g_plant + ext|`` the integrator's energy cap allows [N m]."""
        return self._ext_norm + self._gravity_residual


def energy_cap(L, growth, t):
    """``(sqrt(L) + t growth)^2`` [J]: the bound on the Lyapunov function t seconds into a period
    that starts at L, when ``d sqrt(L)/dt <= growth`` (DESIGN.md 3; ``VecSimulator._growth``).
    The compiled integrator holds every step to the same cap (``kernel._period``)."""
    root = np.sqrt(np.maximum(L, 0.0)) + t * growth
    return root * root


def gravity_residual_bound(scene: Scene, nominal, masses, com) -> float:
    """A bound on ``|g_nominal(q) - g_plant(q)|`` over every q [N m] (2-norm over the scene's joints):
    the controller compensates gravity with link masses ``nominal`` at the link centres, the
    plant has ``masses`` at ``com`` (fractions of the link lengths), each (nq,).

    Per arm, g_j = g0 sum_{i >= j} l_i cos(phi_i) (c_i m_i + m_{i+1} + ... + m_n), so the
    residual is ``g0 sum_{i >= j} a_i cos(phi_i)`` with ``a_i = l_i (m_n,i / 2 - c_i m_p,i + sum_{k > i}
    (m_n,k - m_p,k))``, and ``|residual_j| <= g0 sum_{i >= j} |a_i|`` (attained with every
    ``cos phi_i = +-1``)."""
    total = 0.0
    for arm, sl in zip(scene.arms, scene.arm_slices):
        l = np.asarray(arm.lengths, dtype=float)
        mn, mp, c = (np.asarray(v, dtype=float)[sl] for v in (nominal, masses, com))
        beyond = np.concatenate([np.cumsum((mn - mp)[::-1])[::-1][1:], [0.0]])  # sum_{k > i} (m_n,k - m_p,k)
        a = np.abs(l * (0.5 * mn - c * mp + beyond))
        per_joint = scene.gravity * np.cumsum(a[::-1])[::-1]
        total += float(np.sum(per_joint ** 2))
    return math.sqrt(total)


class Simulator:
    """One state of one scene, one shield, one control mode, one integrator.

    scene: the ``Scene``; shield: ``"apf"``, ``"spheres"``, None (or a shield object);
    control: ``"impedance"`` (action = joint target q_target [rad], (nq,)) or ``"torque"``
    (action = tau_policy [N m], (nq,)); gains A, B: ``scene.stiffness`` / ``scene.damping``
    (needed in impedance mode); ctrl_dt, sim_dt [s]: control period and integrator step
    (ctrl_dt must be a whole multiple of sim_dt; None: the scheme's default); integrator:
    ``"implicit"`` or ``"rk4"`` (a one-env ``VecSimulator``) or ``"reference"`` (scipy's Radau,
    rtol/atol, on the same compiled right-hand side as the fast schemes, ``kernel.eval_batch``;
    sim_dt unused; what it reports, ``terms``, ``torques``, ``lyapunov``, is computed by the
    array API and the shields' ``evaluate``).
    """

    def __init__(
        self,
        scene: Scene,
        shield="apf",
        control: str = "impedance",
        ctrl_dt: float = DEFAULT_CTRL_DT,
        sim_dt: float | None = None,
        integrator: str = DEFAULT_INTEGRATOR,
        rtol: float = 1e-10,
        atol: float = 1e-10,
        max_halvings: int = DEFAULT_MAX_HALVINGS,
        energy_tol: float = DEFAULT_ENERGY_TOL,
    ):
        if not isinstance(scene, Scene):
            raise ValueError(f"scene must be a Scene, got {type(scene).__name__}")
        if integrator not in INTEGRATORS:
            raise ValueError(f"integrator must be one of {INTEGRATORS}, got {integrator!r}")
        sim_dt = default_sim_dt(integrator) if sim_dt is None else sim_dt
        for name, v in (("rtol", rtol), ("atol", atol)):
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a finite number > 0, got {v!r}")
        self.substeps = _check_rates(control, ctrl_dt, sim_dt, max_halvings, energy_tol)
        self.scene = scene
        self.control = control
        self.ctrl_dt = float(ctrl_dt)
        self.sim_dt = float(sim_dt)
        self.integrator = integrator
        self.rtol, self.atol = float(rtol), float(atol)
        self.max_halvings = max_halvings
        self.energy_tol = float(energy_tol)
        self._vec = None
        if integrator in SCHEMES:
            self._vec = VecSimulator(scene, shield, control, ctrl_dt, sim_dt, 1, max_halvings, scheme=integrator)
            self._vec.energy_tol = energy_tol
            self.shield = self._vec.shield
        else:
            self.shield = make_shield(scene, shield)
        nq = scene.nq
        if control == "impedance":
            self.A, self.B = scene.gain_vectors()
        else:
            self.A, self.B = np.zeros(nq), np.zeros(nq)
        if integrator == "reference":  # Radau runs the compiled kernel's right-hand side (kernel._eval)
            model, n_terms, n_pairs = kernel.pack(scene, self.shield, self.A, self.B)
            mode = kernel.IMPEDANCE if control == "impedance" else kernel.TORQUE
            cfg = kernel.Config(mode, kernel.RK4, self.substeps, self.sim_dt, max_halvings, self.energy_tol,
                                max(scene.dofs), n_terms, n_pairs, True, 0.0)
            g = max(n_terms, 1)
            ev = kernel.EvalOut(np.zeros((1, nq)), np.zeros((1, nq)), np.zeros((1, g)), np.zeros((1, g)),
                                np.zeros((1, 6)))
            buf = np.zeros((1, kernel.scratch_size(nq, cfg.max_dof, n_terms)))
            self._kernel = (model, kernel.world_of(scene, model, 1), cfg, buf, ev)
        self._slices = scene.arm_slices
        self._lambda_min = min(mass_matrix_lower_bound(arm) for arm in scene.arms)
        self.t = 0.0
        self._y = None
        self._terms = None
        self._reference_evaluations = 0

    @property
    def evaluations(self) -> int:
        """Closed-loop evaluations (dynamics and shield) since reset, in accepted and rejected
        steps alike."""
        if self._vec is not None:
            return int(self._vec.evaluations[0])
        return self._reference_evaluations

    @property
    def shield_evaluations(self) -> int:
        """Shield evaluations since reset (``evaluations`` with a shield, else 0)."""
        return self.evaluations if self.shield is not None else 0

    # -- state --------------------------------------------------------------
    @property
    def q(self) -> np.ndarray:
        return self._y[: self.scene.nq].copy()

    @property
    def dq(self) -> np.ndarray:
        nq = self.scene.nq
        return self._y[nq: 2 * nq].copy()

    @property
    def supplied(self) -> float:
        """Energy supplied by the policy and damping since reset [J] (see module docstring)."""
        return float(self._y[-1])

    def reset(self, q=None, dq=None) -> None:
        """Set the state (default: ``scene.initial``, at rest); refuse one already unsafe."""
        scene = self.scene
        if q is None:
            if scene.initial is None:
                raise ValueError("q is required: this scene has no initial configuration")
            q = scene.initial
        q = self._vector(q, "q")
        dq = np.zeros(scene.nq) if dq is None else self._vector(dq, "dq")
        if self._vec is not None:
            self._vec.reset(q, dq)
            self._y = self._vec._y[0].copy()
            self._terms = None
        else:
            self._reference_evaluations = 0
            terms = self.terms(q, dq)
            if terms.shield is not None and terms.shield.gap.size:
                k = int(np.argmin(terms.shield.gap))
                gap = float(terms.shield.gap[k])
                if not gap > 0:
                    raise ValueError(
                        f"initial configuration is unsafe: pair {self.shield.pair_name(k)} has clearance "
                        f"D - r = {gap:.6g} m (must be > 0 for every guarded pair)"
                    )
            self._y = np.concatenate((q, dq, [0.0]))
            self._terms = terms
        self.t, self._k = 0.0, 0

    def _vector(self, v, name) -> np.ndarray:
        nq = self.scene.nq
        if isinstance(v, (list, tuple)) and len(v) == len(self.scene.arms) and len(v) != nq:
            v = self.scene.flat(v, name)
        arr = np.asarray(v, dtype=float)
        if arr.shape != (nq,):
            raise ValueError(f"{name} must have shape ({nq},) (all arms' joints concatenated), got {arr.shape}")
        if not np.all(np.isfinite(arr)):
            raise ValueError(f"{name} must be finite (no NaN or inf), got {arr.tolist()}")
        return arr

    def check_action(self, action) -> np.ndarray:
        """Validate an action: shape (nq,), finite. Raises ValueError, never clips."""
        what = "joint target q_target" if self.control == "impedance" else "policy torque"
        return self._vector(action, f"action ({what})")

    # -- the closed loop (numpy reference) -------------------------------------
    def terms(self, q, dq) -> Terms:
        """M, C dq, the kinematics and the shield at (q, dq), by the numpy implementation."""
        kins, Ms, cor = [], [], []
        for arm, s in zip(self.scene.arms, self._slices):
            kin = forward_kinematics(arm, q[s])
            kins.append(kin)
            Ms.append(mass_matrix(arm, q[s], kin))
            cor.append(coriolis(arm, q[s], dq[s], kin))
        shield = self.shield.evaluate(kins) if self.shield is not None else None
        self._reference_evaluations += 1
        return Terms(Ms, np.concatenate(cor), kins, shield)

    def gravity_torque(self, terms: Terms) -> np.ndarray:
        """g(q) of every arm, (nq,) [N m], at the state of ``terms``."""
        return np.concatenate([gravity(arm, None, self.scene.gravity, kin)
                               for arm, kin in zip(self.scene.arms, terms.kins)])

    def _terms_at(self, q, dq):
        """Terms at (q, dq); at the current state (both None) the cached ones."""
        nq = self.scene.nq
        if q is None and dq is None:
            return self.current_terms, self._y[:nq], self._y[nq: 2 * nq]
        q = self._y[:nq] if q is None else np.asarray(q, dtype=float)
        dq = self._y[nq: 2 * nq] if dq is None else np.asarray(dq, dtype=float)
        return self.terms(q, dq), q, dq

    @property
    def current_terms(self) -> Terms:
        """M, C dq, kinematics and the shield output at the current state (numpy; computed once
        per state, on first use)."""
        if self._terms is None:
            nq = self.scene.nq
            count = self._reference_evaluations
            self._terms = self.terms(self._y[:nq], self._y[nq: 2 * nq])
            self._reference_evaluations = count  # a report, not an integrator evaluation
        return self._terms

    def policy_torque(self, q, dq, action) -> np.ndarray:
        """tau_policy: -A (q - q_target) - B dq (impedance) or the action itself (torque)."""
        if self.control == "impedance":
            return pd_torque(self.A, self.B, q, dq, action)
        return action

    def torques(self, action, q=None, dq=None) -> dict:
        """The torque split at the current (or given) state: total, gravity, shield, policy [N m]."""
        terms, q, dq = self._terms_at(q, dq)
        pol = self.policy_torque(q, dq, action)
        sh = terms.shield.torque if terms.shield is not None else np.zeros_like(pol)
        g = self.gravity_torque(terms)
        return {"total": g + sh + pol, "gravity": g, "shield": sh, "policy": pol}

    def lyapunov(self, action, q=None, dq=None) -> float:
        """L = 1/2 dq^T M dq + W (+ 1/2 e^T A e in impedance mode, e = q - q_target) [J]."""
        terms, q, dq = self._terms_at(q, dq)
        return self._lyapunov(np.concatenate((q, dq)), action, terms)

    def energy_bound(self, action) -> float:
        """``VecSimulator.energy_bound`` at the current state [J]."""
        action = self.check_action(action)
        if self._vec is not None:
            return float(self._vec.energy_bound(action[None])[0])
        L = self.lyapunov(action)
        if self.control == "impedance":  # dL/dt <= 0 for a held target
            return L
        return float(energy_cap(L, float(np.linalg.norm(action)) / math.sqrt(2 * self._lambda_min), self.ctrl_dt))

    def _lyapunov(self, y, action, terms: Terms) -> float:
        nq = self.scene.nq
        q, dq = y[:nq], y[nq: 2 * nq]
        ke = sum(0.5 * dq[s] @ M @ dq[s] for M, s in zip(terms.M, self._slices))
        W = float(terms.shield.potential) if terms.shield is not None else 0.0
        e = q - action if self.control == "impedance" else 0.0 * q
        return float(ke + W + 0.5 * np.sum(self.A * e * e))

    def _deriv(self, y, action, terms: Terms) -> np.ndarray:
        nq = self.scene.nq
        q, dq = y[:nq], y[nq: 2 * nq]
        pol = self.policy_torque(q, dq, action)
        # tau = g + tau_avoid + tau_policy and eq. (3) has -g: gravity compensation is exact,
        # so M ddq = tau_avoid + tau_policy - C dq (g is computed only to report torques).
        rhs = pol - terms.coriolis
        if terms.shield is not None:
            rhs = rhs + terms.shield.torque
        ddq = np.concatenate([np.linalg.solve(M, rhs[s]) for M, s in zip(terms.M, self._slices)])
        power = dq @ (pol + self.A * (q - action)) if self.control == "impedance" else dq @ pol
        return np.concatenate((dq, ddq, [power]))

    def _kernel_rhs(self, y, action) -> tuple[np.ndarray, float]:
        """(d/dt of the state y, the smallest D - r of the shield's terms evaluated; inf with
        none), by the compiled kernel (``kernel.eval_batch``: the fast schemes' own RHS)."""
        model, world, cfg, buf, ev = self._kernel
        kernel.eval_batch(model, world, cfg, np.ascontiguousarray(y)[None], action[None], buf, ev)
        self._reference_evaluations += 1
        nq = self.scene.nq
        return np.concatenate((y[nq: 2 * nq], ev.DDQ[0], ev.OUT[0, 1:2])), float(ev.OUT[0, 2])

    def rhs(self, y, action) -> tuple[np.ndarray, Terms]:
        """(d/dt of the state y = (q, dq, supplied), Terms at y), by the numpy implementation."""
        nq = self.scene.nq
        terms = self.terms(y[:nq], y[nq: 2 * nq])
        return self._deriv(y, action, terms), terms

    # -- stepping -------------------------------------------------------------
    def step(self, action) -> StepInfo:
        """Advance one control period with the action held."""
        if self._y is None:
            raise RuntimeError("call reset() before step()")
        action = self.check_action(action)
        if self._vec is not None:
            vec = self._vec
            info = vec.step(action[None])
            self._y = vec._y[0].copy()
            self._terms = None
            self._k += 1
            self.t = self._k * self.ctrl_dt  # no drift from summing ctrl_dt
            return StepInfo(int(info.steps[0]), int(info.rejected[0]), float(info.min_gap[0]),
                            info.peak_shield_torque[0])
        return self._step_reference(action)

    def _safe(self, terms: Terms, y) -> bool:
        if not np.all(np.isfinite(y)):
            return False
        if terms.shield is None:
            return True
        return bool(terms.shield.gap.size == 0 or np.min(terms.shield.gap) > 0)

    def _shield_norms(self, terms: Terms) -> np.ndarray:
        if terms.shield is None:
            return np.zeros(len(self._slices))
        return np.array([np.linalg.norm(terms.shield.torque[s]) for s in self._slices])

    def _step_reference(self, action) -> StepInfo:
        from scipy.integrate import solve_ivp

        nq = self.scene.nq

        def f(t, y):
            return self._kernel_rhs(y, action)[0]

        events = None
        if self.shield is not None:
            rho = self._kernel[0].rho

            def barrier(t, y):  # culled terms are at D - r >= rho: min(., rho) is the same event
                return min(self._kernel_rhs(y, action)[1], rho)

            barrier.terminal = True
            barrier.direction = -1
            events = [barrier]
        sol = solve_ivp(f, (self.t, self.t + self.ctrl_dt), self._y, method="Radau",
                        rtol=self.rtol, atol=self.atol, events=events)
        if sol.status == 1:
            raise UnsafeStepError(f"t = {sol.t[-1]:.6f} s: the reference trajectory reached D - r = 0")
        if not sol.success:
            raise UnsafeStepError(f"t = {self.t:.6f} s: solve_ivp failed: {sol.message}")
        peak = self._shield_norms(self.current_terms)
        y = sol.y[:, -1]
        terms = self.terms(y[:nq], y[nq: 2 * nq])
        if not self._safe(terms, y):
            raise UnsafeStepError(f"t = {self.t:.6f} s: the reference step ended inside a barrier")
        self._y, self._terms = y, terms
        self._k += 1
        self.t = self._k * self.ctrl_dt  # no drift from summing ctrl_dt
        gap = float(np.min(terms.shield.gap)) if terms.shield is not None and terms.shield.gap.size else math.inf
        return StepInfo(len(sol.t) - 1, 0, gap, np.maximum(peak, self._shield_norms(terms)))
